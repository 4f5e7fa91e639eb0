"""Soak: thousands of consecutive MPC steps with a faulty sensor and a failing QP backend (slow).

Random navigation scenes (obstacles and start poses drawn anew every 150
steps, or when the robot arrives or collides), range scans with Gaussian
noise and, at random, NaN, infinite, duplicated, missing and malformed points,
a QP backend that fails at random in every way the fault campaign knows, and
now and then a time budget below one iteration. The run must have no crash,
no infeasible plan, no growth of memory and no growth of the time per step.

The random schedule (scenes, noise, faults) restarts from the same seed at
every quarter of the run, while the controller carries on: the first and the
last quarter do the same work, so a difference in their CPU time per step is
growth, not a harder scene.

Run with ``python -m pytest -m slow tests/test_soak.py -s`` (two to three
minutes on two cores); ``-s`` shows the figures.
"""

from __future__ import annotations

import gc
import time
import tracemalloc
from collections import Counter

import numpy as np
import pytest
import qpsolvers
from sqpbmpc.problems import navigation_problem
from sqpbmpc.problems.navigation import Environment, range_scan

from sqpbmpc import MPCController, SQPOptions

from .fault_campaign import FaultyBackend, advance, plan_ok

STEPS = 3000
WARMUP = 300  # steps before the memory baseline (JIT, caches, first scenes)


def _scene(rng) -> Environment:
    k = int(rng.integers(3, 9))
    circles = tuple((float(rng.uniform(2.0, 8.5)), float(rng.uniform(-3.0, 3.0)), float(rng.uniform(0.3, 0.8)))
                    for _ in range(k))
    return Environment("random", goal=(10.0, 0.0), circles=circles)


def _start(rng) -> np.ndarray:
    return np.array([rng.uniform(-1.0, 1.5), rng.uniform(-2.5, 2.5), rng.uniform(-np.pi, np.pi)])


def _noisy(scan: np.ndarray, rng):
    """The true scan with sensor noise and, at random, faulty points."""
    pts = scan + rng.normal(0.0, 0.02, scan.shape)
    u = rng.random()
    if u < 0.10:
        pts = np.vstack((pts, [[np.nan, rng.normal()]] * int(rng.integers(1, 4))))
    elif u < 0.15:
        pts = np.vstack((pts, [[np.inf, -np.inf]] * int(rng.integers(1, 3))))
    elif u < 0.20 and len(pts):
        pts = np.vstack((pts, pts[rng.integers(0, len(pts), 2)]))
    elif u < 0.23:
        pts = np.zeros((0, 2))
    elif u < 0.24:
        return "malformed message"
    return pts[rng.permutation(len(pts))] if isinstance(pts, np.ndarray) and len(pts) else pts


class RandomlyFailing(FaultyBackend):
    """DAQP, failing on 15 % of the calls in a random way."""

    MODES = ("raise", "notfound", "nan", "violating")

    def __init__(self, rng):
        super().__init__("daqp")
        self.rng = rng
        self.injected = Counter()

    def __call__(self, problem: qpsolvers.Problem) -> qpsolvers.Solution:
        self.mode = None
        if self.rng.random() < 0.15:
            self.mode = self.MODES[int(self.rng.integers(len(self.MODES)))]
            self.injected[self.mode] += 1
        return super().__call__(problem)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096


@pytest.mark.slow
def test_soak_thousands_of_faulty_steps():
    seed = 20261212
    rng = np.random.default_rng(seed)
    sc = navigation_problem("forest", 2)
    backend = RandomlyFailing(rng)
    options = SQPOptions.for_mpc(max_iter=15)
    ctl = MPCController(sc.problem, sc.dt, qp_solver=backend, options=options, theta0=sc.theta0,
                        env_filter=sc.env_filter)
    goal = np.array([10.0, 0.0])
    # Compile the kernels before tracing (numba's first compilation is slow under tracemalloc).
    MPCController(sc.problem, sc.dt, theta0=sc.theta0).step(sc.x0, 0.0, sc.sense(sc.x0))
    crashes, bad_plans, scenes, tiny = [], 0, 0, 0
    statuses: Counter = Counter()
    faults: Counter = Counter()
    times = np.empty(STEPS)
    cpu = np.empty(STEPS)
    q = STEPS // 4
    t = 0.0
    env = x = None
    age = 0
    mem0 = rss0 = 0
    tracemalloc.start()
    try:
        for k in range(STEPS):
            if k % q == 0:  # the same schedule in every quarter
                rng = backend.rng = np.random.default_rng(seed)
                env = None
            if env is None or age >= 150 or np.hypot(*(x[:2] - goal)) < 0.3 or env.clearance(x) < 0.2:
                env, x, age = _scene(rng), _start(rng), 0
                scenes += 1
            scan = _noisy(range_scan(env, x), rng)
            squeeze = rng.random() < 0.01  # a time budget below one iteration
            if squeeze:
                ctl.options = options.replace(max_time=1e-9)
                tiny += 1
            tic, tic_cpu = time.perf_counter(), time.process_time()
            try:
                st = ctl.step(x, t, scan)
            except Exception as exc:  # counted: the assertion below shows them
                crashes.append(f"step {k}: {type(exc).__name__}: {exc}")
                st = None
            times[k] = time.perf_counter() - tic
            cpu[k] = time.process_time() - tic_cpu
            ctl.options = options
            if st is not None:
                statuses[st.status] += 1
                faults.update(st.faults)
                if not plan_ok(ctl, t, st):
                    bad_plans += 1
                x = advance(sc.problem, st, x, sc.dt)
            t += sc.dt
            age += 1
            if k + 1 == WARMUP:
                gc.collect()
                mem0, rss0 = tracemalloc.get_traced_memory()[0], _rss_bytes()
        gc.collect()
        mem1, peak = tracemalloc.get_traced_memory()
        rss1 = _rss_bytes()
    finally:
        tracemalloc.stop()
    first, last = float(np.median(cpu[:q])), float(np.median(cpu[-q:]))
    print(f"\nsoak: {STEPS} steps, {scenes} scenes, {sum(backend.injected.values())} injected QP failures "
          f"{dict(backend.injected)}, {tiny} tiny budgets\n  statuses {dict(statuses)}\n  faults {dict(faults)}\n"
          f"  crashes {len(crashes)}, infeasible plans {bad_plans}\n"
          f"  wall time per step: median {1e3 * np.median(times):.2f} ms, first quarter "
          f"{1e3 * np.median(times[:q]):.2f} ms, last quarter {1e3 * np.median(times[-q:]):.2f} ms, "
          f"max {1e3 * times.max():.1f} ms\n"
          f"  CPU time per step (the same schedule in both): first quarter {1e3 * first:.2f} ms, "
          f"last quarter {1e3 * last:.2f} ms\n"
          f"  traced memory after warm-up {mem0 / 1e6:.2f} MB, at the end {mem1 / 1e6:.2f} MB "
          f"(growth {(mem1 - mem0) / 1e3:.1f} kB, peak {peak / 1e6:.2f} MB); RSS growth {(rss1 - rss0) / 1e6:.1f} MB")
    assert not crashes, crashes[:5]
    assert bad_plans == 0
    assert sum(statuses.values()) == STEPS
    # Every kind of fault was met, and handled.
    assert set(backend.injected) == set(RandomlyFailing.MODES)
    for fault in ("sensor", "sensor-rejected", "qp-failure", "time-overrun"):
        assert faults[fault] > 0, fault
    assert statuses["held"] <= faults["sensor-rejected"] + faults["simulation"] + faults["sqp-error"]
    assert mem1 - mem0 < 1_000_000, (mem0, mem1)  # no Python-level leak (a step allocates far more)
    assert rss1 - rss0 < 50_000_000, (rss0, rss1)
    assert last <= 1.25 * first + 5e-4, (first, last)
