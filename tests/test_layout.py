"""The decision-vector layout z = (theta_0..theta_N, s_1..s_N): sizes, offsets, slices, packing, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sqpbmpc
from sqpbmpc import InvalidArgumentError, Layout


def test_sizes_offsets_and_slices_with_empty_intervals():
    lay = Layout((0, 3, 0, 1, 2))
    assert (lay.n_intervals, lay.n_switches, lay.n_theta, lay.size) == (5, 4, 6, 10)
    np.testing.assert_array_equal(lay.offsets, [0, 0, 3, 3, 4, 6])
    assert lay.offsets.dtype == np.int64
    assert [lay.theta_slice(i) for i in range(5)] == [slice(0, 0), slice(0, 3), slice(3, 3), slice(3, 4),
                                                       slice(4, 6)]
    assert lay.tau_slice == slice(6, 10)


def test_theta_views_share_the_memory_of_the_vector_and_copies_do_not():
    lay = Layout((0, 3, 0, 1, 2))
    th = np.arange(6.0)
    views, copies = lay.theta_views(th), lay.unpack_theta(th)
    assert [v.tolist() for v in views] == [c.tolist() for c in copies] == [[], [0, 1, 2], [], [3], [4, 5]]
    assert all(np.shares_memory(v, th) for v in views if v.size)
    assert not any(np.shares_memory(c, th) for c in copies)


def test_single_interval_has_no_switch_times():
    lay = Layout((2,))
    assert (lay.n_intervals, lay.n_switches, lay.size) == (1, 0, 2)
    assert lay.tau_slice == slice(2, 2)
    z = lay.pack([np.array([1.0, 2.0])], np.zeros(0))
    np.testing.assert_array_equal(z, [1.0, 2.0])
    theta, s = lay.unpack(z)
    np.testing.assert_array_equal(theta[0], [1.0, 2.0])
    assert s.shape == (0,)


def test_all_intervals_without_parameters():
    lay = Layout((0, 0, 0))
    assert (lay.n_theta, lay.size) == (0, 2)
    flat = lay.pack_theta([[], [], np.zeros(0)])
    assert flat.shape == (0,) and flat.dtype == np.float64
    z = lay.pack([[], [], []], [0.5, 1.5])
    np.testing.assert_array_equal(z, [0.5, 1.5])
    theta, s = lay.unpack(z)
    assert [t.shape for t in theta] == [(0,)] * 3
    np.testing.assert_array_equal(s, [0.5, 1.5])


@settings(max_examples=200, deadline=None)
@given(sizes=st.lists(st.integers(0, 4), min_size=1, max_size=7), seed=st.integers(0, 2**32 - 1))
def test_pack_unpack_round_trip(sizes, seed):
    rng = np.random.default_rng(seed)
    lay = Layout(tuple(sizes))
    theta = [rng.normal(size=p) for p in sizes]
    s = np.sort(rng.uniform(0.0, 3.0, len(sizes) - 1))
    z = lay.pack(theta, s)
    assert z.shape == (lay.size,) == (sum(sizes) + len(sizes) - 1,)
    # The blocks sit where the offsets and slices say, in interval order.
    for i, th in enumerate(theta):
        np.testing.assert_array_equal(z[lay.theta_slice(i)], th)
        np.testing.assert_array_equal(z[lay.offsets[i]:lay.offsets[i + 1]], th)
    np.testing.assert_array_equal(z[lay.tau_slice], s)
    np.testing.assert_array_equal(z, np.concatenate(theta + [s]))
    th2, s2 = lay.unpack(z)
    assert len(th2) == len(sizes)
    for a, b in zip(th2, theta):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(s2, s)
    np.testing.assert_array_equal(lay.pack_theta(lay.unpack_theta(z)), z[:lay.n_theta])
    # unpack returns copies: changing them leaves z alone.
    z0 = z.copy()
    for a in th2:
        a += 1.0
    s2 += 1.0
    np.testing.assert_array_equal(z, z0)


def test_pack_theta_accepts_sequences_scalars_and_a_2d_array():
    lay = Layout((1, 2))
    np.testing.assert_array_equal(lay.pack_theta([3.0, (1, 2)]), [3.0, 1.0, 2.0])  # a scalar is a 1-vector
    np.testing.assert_array_equal(lay.pack_theta(([3], np.array([1.0, 2.0]))), [3.0, 1.0, 2.0])
    eq = Layout((2, 2, 2))
    rows = np.arange(6.0).reshape(3, 2)  # one row per interval when every interval has the same size
    np.testing.assert_array_equal(eq.pack_theta(rows), np.arange(6.0))
    assert eq.pack_theta(rows).dtype == np.float64


@pytest.mark.parametrize("sizes, theta, match", [
    ((2, 1), [[1.0, 2.0]], r"theta has 1 parameter vectors; the problem has 2 intervals \(N \+ 1 with N = 1\)"),
    ((2, 1), [[1.0, 2.0], [1.0], [3.0]], r"theta has 3 parameter vectors; the problem has 2 intervals"),
    ((2, 1, 2), np.zeros((3, 2)), r"theta\[1\] has shape \(2,\); interval 1 expects \(1,\)"),
    ((2, 1), [[1.0], [1.0]], r"theta\[0\] has shape \(1,\); interval 0 expects \(2,\)"),
    ((0, 1), [[0.0], [1.0]], r"theta\[0\] has shape \(1,\); interval 0 expects \(0,\)"),
    ((2, 1), [[[1.0, 2.0]], [1.0]], r"theta\[0\] must be one-dimensional, got shape \(1, 2\)"),
    ((2, 1), [[1.0, np.nan], [1.0]], r"theta\[0\] contains non-finite values"),
    ((2, 1), [[1.0, 2.0], [np.inf]], r"theta\[1\] contains non-finite values"),
    ((2, 1), [[1.0, 2.0], ["a"]], r"theta\[1\] must be an array of numbers"),
    ((2, 1), [[1.0, 2.0], None], r"theta\[1\] contains non-finite values: \[nan\]"),  # None is NaN to numpy
    ((2, 1), 5.0, r"theta must be a sequence of 2 parameter vectors"),
])
def test_bad_theta_is_rejected_with_a_message_that_names_it(sizes, theta, match):
    lay = Layout(sizes)
    with pytest.raises(InvalidArgumentError, match=match):
        lay.pack_theta(theta)
    with pytest.raises(InvalidArgumentError, match=match):
        lay.pack(theta, np.zeros(len(sizes) - 1))


def test_problem_layout_follows_its_behaviors_and_rejects_bad_theta_through_the_public_calls():
    b2 = sqpbmpc.Behavior(lambda x, th: th[0] * x, 2)
    b0 = sqpbmpc.Behavior(lambda x, th: -x, 0)
    P = sqpbmpc.SwitchedProblem([b2, b0, b2], lambda x, th, e: float(x @ x), lambda x, e: 0.0, 1.0)
    assert P.layout == Layout((2, 0, 2))
    assert P.layout.size == 6
    ok = [np.array([0.1, 0.0]), np.zeros(0), np.array([0.2, 0.0])]
    assert np.isfinite(P.cost([1.0], 0.0, ok, [0.3, 0.6]))
    with pytest.raises(InvalidArgumentError, match=r"theta\[1\] has shape \(1,\); interval 1 expects \(0,\)"):
        P.cost([1.0], 0.0, [ok[0], np.zeros(1), ok[2]], [0.3, 0.6])
    with pytest.raises(InvalidArgumentError, match=r"theta\[2\] contains non-finite"):
        P.cost([1.0], 0.0, [ok[0], ok[1], np.array([np.nan, 0.0])], [0.3, 0.6])


@pytest.mark.parametrize("call, match", [
    ("pack-short-s", r"s has length 0; expected length 1 \(the relative switch times, N = 1\)"),
    ("pack-long-s", r"s has length 2; expected length 1"),
    ("pack-nan-s", r"s contains non-finite values"),
    ("pack-inf-s", r"s contains non-finite values"),
    ("pack-2d-s", r"s must be one-dimensional"),
    ("pack-text-s", r"s must be an array of numbers"),
    ("unpack-short-z", r"z has shape \(3,\); expected length 4 \(3 parameters, N = 1 switch times\)"),
    ("unpack-long-z", r"z has shape \(5,\); expected length 4"),
    ("unpack-2d-z", r"z has shape \(1, 4\); expected length 4"),
])
def test_pack_and_unpack_check_the_switch_times(call, match):
    lay = Layout((2, 1))
    theta = [[1.0, 2.0], [3.0]]
    args = {"pack-short-s": [], "pack-long-s": [0.1, 0.2], "pack-nan-s": [np.nan], "pack-inf-s": [np.inf],
            "pack-2d-s": [[0.1]], "pack-text-s": ["soon"], "unpack-short-z": np.zeros(3),
            "unpack-long-z": np.zeros(5), "unpack-2d-z": np.zeros((1, 4))}[call]
    with pytest.raises(InvalidArgumentError, match=match):
        if call.startswith("pack"):
            lay.pack(theta, args)
        else:
            lay.unpack(args)
    # The right sizes pass, and the round trip is exact.
    th, s = lay.unpack(lay.pack(theta, [0.25]))
    assert [t.tolist() for t in th] == theta and s.tolist() == [0.25]
