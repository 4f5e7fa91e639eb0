"""Damped BFGS (Nocedal & Wright, Procedure 18.2): secant, damping, definiteness, floor, resets, scaling."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sqpbmpc

ETA = 0.2


def spd(rng, n, lo=0.5, hi=2.0):
    """A random symmetric positive-definite matrix with eigenvalues in [lo, hi]."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (Q * rng.uniform(lo, hi, n)) @ Q.T


def bfgs(B, s, r):
    """The BFGS formula of the module docstring, written out independently."""
    Bs = B @ s
    return B - np.outer(Bs, Bs) / (s @ Bs) + np.outer(r, r) / (s @ r)


def orthogonal_to(s, w):
    return w - (w @ s) / (s @ s) * s


def warm(B, **kw):
    """An approximation started from ``B`` (a warm start: no Shanno-Phua rescaling)."""
    return sqpbmpc.DampedBFGS(np.ones(B.shape[0]), B=B.copy(), **kw)


def test_undamped_update_is_bfgs_and_satisfies_the_secant_equation(rng):
    for _ in range(50):
        n = int(rng.integers(2, 9))
        B, M = spd(rng, n), spd(rng, n)
        s = rng.normal(size=n)
        y = M @ s  # s^T y >= 0.5 |s|^2 >= 0.25 s^T B s > eta s^T B s: never damped
        assert s @ y >= ETA * (s @ B @ s)
        H = warm(B)
        assert H.update(s, y) is True
        assert (H.n_updates, H.n_damped, H.n_floored, H.n_resets) == (1, 0, 0, 0)
        assert np.linalg.norm(H.B @ s - y) <= 1e-10 * np.linalg.norm(y)
        np.testing.assert_allclose(H.B, bfgs(B, s, y), rtol=1e-12, atol=1e-12 * np.abs(B).max())


def test_damped_update_uses_powells_vector(rng):
    for _ in range(50):
        n = int(rng.integers(2, 9))
        B, M = spd(rng, n), spd(rng, n)
        s = rng.normal(size=n)
        y = rng.uniform(-1.0, 0.04) * (M @ s)  # s^T y <= 0.08 |s|^2 < 0.1 |s|^2 <= eta s^T B s: damped
        sBs, sy = s @ B @ s, s @ y
        assert sy < ETA * sBs
        phi = (1 - ETA) * sBs / (sBs - sy)
        r = phi * y + (1 - phi) * (B @ s)
        H = warm(B)
        assert H.update(s, y) is True
        assert (H.n_updates, H.n_damped, H.n_floored) == (1, 1, 0)
        assert 0.0 < phi < 1.0
        # Powell's bound (with equality for this phi), and the secant equation of the damped vector.
        assert s @ r >= ETA * sBs * (1 - 1e-12)
        assert s @ r == pytest.approx(ETA * sBs, rel=1e-12)
        assert np.linalg.norm(H.B @ s - r) <= 1e-10 * np.linalg.norm(r)
        assert np.linalg.norm(H.B @ s - y) > 1e-3 * np.linalg.norm(y)  # y itself was not used
        np.testing.assert_allclose(H.B, bfgs(B, s, r), rtol=1e-10, atol=1e-12 * np.abs(B).max())


def test_damping_threshold_is_eta(rng):
    """Just above eta s^T B s the pair is used as it is; just below it is damped."""
    B = spd(rng, 4)
    s = rng.normal(size=4)
    Bs = B @ s
    w = orthogonal_to(s, rng.normal(size=4))
    sBs = s @ Bs
    for ratio, damped in ((ETA * 1.001, 0), (ETA * 0.999, 1)):
        y = ratio * sBs / (s @ s) * s + w
        assert (s @ y >= ETA * sBs) == (not damped)
        H = warm(B)
        H.update(s, y)
        assert H.n_damped == damped


PAIRS = ["random", "negative-curvature", "orthogonal", "zero-y", "tiny-y", "huge-y", "minus-Bs"]


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), kind=st.sampled_from(PAIRS),
       log_cond=st.floats(0.0, 6.0), log_scale=st.floats(-4.0, 4.0),
       max_condition=st.sampled_from([1e2, 1e4, 1e8]), steps=st.integers(1, 6))
def test_update_stays_symmetric_positive_definite_and_within_the_condition_bound(
        seed, n, kind, log_cond, log_scale, max_condition, steps):
    rng = np.random.default_rng(seed)
    scale = 10.0 ** log_scale
    B0 = spd(rng, n, scale, scale * 10.0 ** min(log_cond, np.log10(max_condition)))
    H = warm(B0, max_condition=max_condition)
    for _ in range(steps):
        s = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3)
        Bs = H.B @ s
        y = {"random": rng.normal(size=n) * np.linalg.norm(Bs),
             "negative-curvature": -rng.uniform(0.1, 10.0) * (s / (s @ s)) * (s @ Bs) + rng.normal(size=n),
             "orthogonal": orthogonal_to(s, rng.normal(size=n)),
             "zero-y": np.zeros(n),
             "tiny-y": 1e-12 * rng.normal(size=n),
             "huge-y": 1e6 * np.linalg.norm(Bs) * rng.normal(size=n),
             "minus-Bs": -Bs}[kind]
        H.update(s, y)
        B = H.B
        assert np.all(np.isfinite(B))
        assert np.array_equal(B, B.T)
        lam = np.linalg.eigvalsh(B)
        assert lam[0] > 0.0, lam
        assert lam[-1] / lam[0] <= max_condition * (1 + 1e-6), (lam[-1] / lam[0], max_condition)


def test_floor_raises_small_eigenvalues_to_lambda_max_over_max_condition(rng):
    """Repeated y = 0 along a direction drives its curvature to zero; the floor stops it."""
    n = 4
    H = warm(np.eye(n), max_condition=1e3)
    for k in range(30):
        s = np.zeros(n)
        s[k % 2] = 1.0
        H.update(s, np.zeros(n))  # no curvature at all along e_0 and e_1
    lam = np.linalg.eigvalsh(H.B)
    assert H.n_floored > 0 and H.n_resets == 0
    assert lam[0] == pytest.approx(lam[-1] / 1e3, rel=1e-8)
    # Without the floor (a huge bound) the same pairs leave a much worse-conditioned matrix.
    G = warm(np.eye(n), max_condition=1e300)
    for k in range(30):
        s = np.zeros(n)
        s[k % 2] = 1.0
        G.update(s, np.zeros(n))
    lam_g = np.linalg.eigvalsh(G.B)
    assert G.n_floored == 0 and lam_g[-1] / lam_g[0] > 1e4


def _floored_by_eigh(Bn, max_condition):
    """The eigenvalue floor as the module documents it, always by eigh (the reference of the shortcut)."""
    lam, V = np.linalg.eigh(Bn)
    floor = lam[-1] / max_condition
    if lam[0] < floor:
        Bn = (V * np.maximum(lam, floor)) @ V.T
        return 0.5 * (Bn + Bn.T), True
    return Bn, False


@pytest.mark.parametrize("max_condition", [1e3, 1e8])
def test_the_floor_is_eighs_whether_or_not_a_cholesky_test_skips_it(max_condition, rng):
    """Updates that need the floor, that do not, and that sit next to it: eigh's matrix to the bit, both paths."""
    from sqpbmpc.hessian import _FLOORED, _damped_update

    cases = skipped = 0
    for k in range(300):
        n = int(rng.integers(2, 9))
        Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
        lam = np.exp(rng.uniform(-2.0, 2.0, n))
        lam[: int(rng.integers(0, n))] = lam.max() / max_condition * rng.choice([0.5, 1.0, 1.0 + 1e-9, 3.0])
        B = (Q * lam) @ Q.T
        B = 0.5 * (B + B.T)
        s = rng.normal(size=n)
        y = B @ s * rng.choice([1.0, 0.0, 1e-3]) + (0.0 if k % 2 else 1e-3 * rng.normal(size=n))
        for fn in (_damped_update, _damped_update.py_func):
            got, code = fn(B, s, y, 0.2, max_condition)
            if code < 0:
                continue
            # The update before the floor, as the kernel forms it (floor-free: a condition bound of 1e300).
            Bn, code_free = _damped_update.py_func(B, s, y, 0.2, 1e300)
            want, floored = _floored_by_eigh(Bn, max_condition)
            np.testing.assert_array_equal(got, want)
            assert bool(code & _FLOORED) == floored and code & ~_FLOORED == code_free
            cases += 1
            skipped += not floored
    assert cases > 400 and 50 < skipped < cases  # both paths ran


@pytest.mark.parametrize("s, y", [
    ([1.0, 2.0, 3.0], [np.nan, 0.0, 1.0]),
    ([1.0, 2.0, 3.0], [np.inf, 0.0, 1.0]),
    ([1.0, -np.inf, 3.0], [1.0, 0.0, 1.0]),
    ([0.0, 0.0, 0.0], [1.0, 0.0, 1.0]),
])
@pytest.mark.parametrize("fresh", [True, False])
def test_non_finite_or_zero_pair_is_skipped_and_changes_nothing(s, y, fresh, rng):
    """The update's docstring: such a pair is skipped (returns False), the matrix is kept as it is."""
    scale = np.array([0.5, 2.0, 3.0])
    H = sqpbmpc.DampedBFGS(scale, gamma=1.7)
    if not fresh:
        H.update(rng.normal(size=3), rng.normal(size=3))
    B, gamma, counts = H.B.copy(), H.gamma, (H.n_updates, H.n_damped, H.n_resets, H.n_floored)
    assert H.update(np.array(s), np.array(y)) is False
    assert np.array_equal(H.B, B) and H.gamma == gamma
    assert (H.n_updates, H.n_damped, H.n_resets, H.n_floored) == counts
    # The next good pair is handled as if the skipped one had never been seen.
    s2, y2 = np.array([0.3, -0.2, 0.5]), np.array([1.0, -0.4, 0.2])
    ref = sqpbmpc.DampedBFGS(scale, gamma=1.7) if fresh else warm(B)
    assert H.update(s2, y2) == ref.update(s2, y2)
    np.testing.assert_array_equal(H.B, ref.B)


def test_non_finite_update_resets_to_the_scaled_diagonal(rng):
    """Finite data whose update overflows: back to gamma diag(1/D^2), and the next pair rescales again."""
    scale = np.array([0.5, 2.0, 3.0])
    H = sqpbmpc.DampedBFGS(scale)
    assert H.update(np.array([0.1, 0.2, -0.3]), np.array([0.4, 0.1, -0.2])) is True
    gamma = H.gamma
    assert not np.allclose(H.B, H.initial())
    with np.errstate(over="ignore", invalid="ignore"):
        assert H.update(np.array([1.0, 1.0, 0.0]), np.array([1e200, 1e200, 0.0])) is False
    assert H.n_resets == 1 and H.n_updates == 1
    np.testing.assert_array_equal(H.B, np.diag(gamma / scale**2))
    # After the reset the next pair applies the Shanno-Phua rescaling once more.
    s, y = np.array([0.2, 0.1, 0.4]), np.array([3.0, 0.2, 0.1])
    ss, ys = s / scale, y * scale
    assert H.update(s, y) is True
    assert H.gamma == pytest.approx((ys @ ys) / (ss @ ys), rel=1e-14)


# The candidate gamma is the 1e8 clip (y^T y overflows), or NaN (s^T y overflows too: inf / inf).
@pytest.mark.parametrize("s, y", [([1.0, 1.0, 0.0], [1e200, 1e200, 0.0]), ([1e10, 1e10, 0.0], [1e300, 1e300, 0.0])])
def test_rejected_first_pair_does_not_change_the_scaling(s, y):
    """A finite first pair whose update overflows: gamma and B as before (gamma and B commit together)."""
    scale = np.array([0.5, 2.0, 3.0])
    H = sqpbmpc.DampedBFGS(scale, gamma=1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        assert H.update(np.array(s), np.array(y)) is False
    assert H.gamma == 1.0 and H.n_updates == 0 and H.n_resets == 1
    np.testing.assert_array_equal(H.B, np.diag(1.0 / scale**2))
    # Still fresh: the next good pair applies the Shanno-Phua rescaling.
    s, y = np.array([0.2, 0.1, 0.4]), np.array([3.0, 0.2, 0.1])
    ss, ys = s / scale, y * scale
    assert H.update(s, y) is True
    assert H.gamma == pytest.approx((ys @ ys) / (ss @ ys), rel=1e-14)


def test_skipped_first_pair_changes_nothing():
    scale = np.array([0.5, 2.0, 3.0])
    H = sqpbmpc.DampedBFGS(scale, gamma=2.0)
    for s, y in ((np.zeros(3), np.ones(3)), (np.ones(3), np.array([1.0, np.nan, 0.0]))):
        assert H.update(s, y) is False
    assert H.gamma == 2.0 and H.n_updates == H.n_resets == 0
    np.testing.assert_array_equal(H.B, np.diag(2.0 / scale**2))


def test_initial_matrix_is_the_scaled_diagonal():
    scale = np.array([0.5, 2.0, 3.0, 10.0])
    H = sqpbmpc.DampedBFGS(scale, gamma=2.5)
    np.testing.assert_array_equal(H.B, np.diag(2.5 / scale**2))
    np.testing.assert_array_equal(H.initial(), H.B)
    assert H.n_updates == 0


def _first_update_reference(scale, gamma0, s, y):
    """The fresh matrix rescaled by Shanno-Phua (if s^T y > 0), then one damped update."""
    ss, ys = s / scale, y * scale
    gamma = float(np.clip((ys @ ys) / (ss @ ys), 1e-8, 1e8)) if ss @ ys > 0 else gamma0
    B0 = np.diag(gamma / scale**2)
    sBs, sy = s @ B0 @ s, s @ y
    phi = 1.0 if sy >= ETA * sBs else (1 - ETA) * sBs / (sBs - sy)
    r = phi * y + (1 - phi) * (B0 @ s)
    return gamma, bfgs(B0, s, r), phi


def test_first_update_applies_the_shanno_phua_rescaling(rng):
    scale = np.array([0.5, 2.0, 3.0, 10.0])
    for _ in range(30):
        s = rng.normal(size=4) * scale
        ss = s / scale
        y = (spd(rng, 4, 3.0, 6.0) @ ss) / scale  # in scaled variables y = M s with M SPD, eigenvalues in [3, 6]
        H = sqpbmpc.DampedBFGS(scale, gamma=1.0)
        assert H.update(s, y) is True
        gamma, B, phi = _first_update_reference(scale, 1.0, s, y)
        assert phi == 1.0 and H.n_damped == 0  # M's condition number <= 2: the rescaled pair is never damped
        # r = y, so this is the docstring's gamma = r^T r / s^T r in the scaled variables; here in [3, 6].
        ys = y * scale
        assert H.gamma == pytest.approx((ys @ ys) / (ss @ ys), rel=1e-14)
        assert 3.0 <= H.gamma <= 6.0
        np.testing.assert_allclose(H.B, B, rtol=1e-10, atol=1e-12 * np.abs(B).max())
        assert np.linalg.norm(H.B @ s - y) <= 1e-10 * np.linalg.norm(y)
        # The second update does not rescale again.
        s2, y2 = rng.normal(size=4), rng.normal(size=4)
        B1 = H.B.copy()
        H.update(s2, y2)
        assert H.gamma == pytest.approx(gamma, rel=1e-14)
        ref = warm(B1)
        ref.update(s2, y2)
        np.testing.assert_allclose(H.B, ref.B, rtol=1e-12, atol=1e-14 * np.abs(B1).max())


def test_first_pair_that_is_damped_after_rescaling():
    """gamma comes from y (Nocedal & Wright eq. 6.20: y^T y / s^T y, scaled), then Powell's damping acts."""
    scale = np.array([2.0, 0.5])
    ss = np.array([1.0, 10.0])
    s = ss * scale
    y = np.array([100.0, 0.1]) / scale  # scaled: y = diag(100, 0.01) s, cos^2(s, y) ~ 0.01 < eta
    H = sqpbmpc.DampedBFGS(scale)
    assert H.update(s, y) is True
    gamma, B, phi = _first_update_reference(scale, 1.0, s, y)
    assert phi < 1.0 and H.n_damped == 1
    assert H.gamma == pytest.approx(10000.01 / 101.0, rel=1e-14) == gamma
    np.testing.assert_allclose(H.B, B, rtol=1e-10, atol=1e-12 * np.abs(B).max())


def test_first_pair_without_positive_curvature_keeps_gamma_and_is_damped(rng):
    scale = np.array([0.5, 2.0, 3.0])
    s = np.array([0.2, -0.5, 1.0])
    y = -0.7 * s / scale**2  # s^T y < 0
    H = sqpbmpc.DampedBFGS(scale, gamma=3.0)
    assert H.update(s, y) is True
    gamma, B, phi = _first_update_reference(scale, 3.0, s, y)
    assert H.gamma == 3.0 == gamma and phi < 1.0 and H.n_damped == 1
    np.testing.assert_allclose(H.B, B, rtol=1e-12)


def test_shanno_phua_gamma_is_clipped():
    scale = np.ones(2)
    s = np.array([1.0, 0.0])
    H = sqpbmpc.DampedBFGS(scale)
    H.update(s, np.array([1e9, 0.0]))  # curvature 1e9 along s
    assert H.gamma == 1e8
    L = sqpbmpc.DampedBFGS(scale)
    L.update(s, np.array([1e-10, 0.0]))
    assert L.gamma == 1e-8


def test_warm_start_matrix_is_used_without_rescaling(rng):
    B = spd(rng, 3)
    H = sqpbmpc.DampedBFGS(np.array([1.0, 5.0, 0.1]), B=B)
    np.testing.assert_array_equal(H.B, B)
    s, y = rng.normal(size=3), spd(rng, 3) @ rng.normal(size=3)
    H.update(s, y)
    assert H.gamma == 1.0
    ref = warm(B)
    ref.update(s, y)
    np.testing.assert_array_equal(H.B, ref.B)
