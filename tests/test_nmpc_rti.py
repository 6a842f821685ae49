"""CondensedNMPC (baselines.nmpc_rti): NonlinearMPC's problem by condensed Gauss-Newton SQP in numba.

Converged (``nmpc_condensed``) it applies FATROP's solution; one step per period (``nmpc_rti``) it
is a real-time iteration; unconverged solves otherwise fall back; the box QP meets its KKT
conditions; its role is "optimal control".
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("numba")

import chained_env  # noqa: F401  (registers the ids)
from baselines import CondensedNMPC
from baselines.nmpc_rti import _box_qp
from chained_env import OBS_INDEX
from chained_env.metrics import default_band
from tests.helpers import assert_batched_equals_row_by_row, batched_rollout

T = 5.06


def _kkt_violation(H, g, lo, hi, y):
    grad = H @ y + g
    at_lo, at_hi = np.isclose(y, lo, atol=1e-12), np.isclose(y, hi, atol=1e-12)
    free = ~(at_lo | at_hi)
    return max(np.abs(grad[free]).max(initial=0.0), np.maximum(-grad[at_lo], 0).max(initial=0.0),
               np.maximum(grad[at_hi], 0).max(initial=0.0))


def test_the_box_qp_meets_its_kkt_conditions():
    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(1, 21))
        M = rng.standard_normal((n + 3, n))
        H = M.T @ M + 1e-3 * np.eye(n)
        g = rng.standard_normal(n) * 5
        lo, hi = -rng.uniform(0.0, 1.0, n), rng.uniform(0.0, 1.0, n)
        y = np.zeros(n)
        steps = _box_qp(H, g, lo, hi, y, 10 * n + 10)
        assert steps > 0
        assert np.all(y >= lo) and np.all(y <= hi)
        assert _kkt_violation(H, g, lo, hi, y) < 1e-8 * max(1.0, np.abs(g).max())


def test_converged_it_applies_fatrops_solution():
    pytest.importorskip("casadi")
    from baselines import NonlinearMPC

    env = gym.make_vec("ChainedTracking-v0", num_envs=2, vectorization_mode="vector_entry_point", autoreset_mode="Disabled")
    fatrop, ours = NonlinearMPC.for_env(env), CondensedNMPC.for_env(env)
    obs, _ = env.reset(seed=4)
    sf = so = None
    start = np.ones(2, dtype=bool)
    for _ in range(150):
        a, sf = fatrop.predict(obs, sf, start)
        b, so = ours.predict(obs, so, start)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-6)  # (actions in units of u_max)
        start = np.zeros(2, dtype=bool)
        obs, *_ = env.step(a)
    assert ours.counters["failures"] == 0 and fatrop.counters["failures"] == 0
    env.close()


def test_the_real_time_iteration_tracks_into_the_bands():
    env = gym.make("ChainedTracking-v0")
    pol = CondensedNMPC.for_env(env, max_iter=1, real_time_iteration=True)
    r = batched_rollout(pol, 2, seed=3, disturbance="zero", horizon=6.0)
    assert not r["terminated"].any()
    assert np.all(np.abs(r["e"][:, r["t"] >= T]) < default_band(0.01))
    assert pol.counters["failures"] == 0 and set(pol.iterations) == {1}


def test_an_unconverged_solve_falls_back_unless_real_time_iteration():
    env = gym.make("ChainedTracking-v0")
    obs = np.array(env.reset(seed=0)[0], dtype=np.float64)[None]
    for name, v in zip(("e1", "e2", "e3", "e4"), (5.0, -3.0, 4.0, 2.0)):
        obs[0, OBS_INDEX[name]] = v  # far from the reference: one Gauss-Newton step does not converge
    strict = CondensedNMPC.for_env(env, max_iter=1)
    strict.predict(obs)
    assert strict.counters["failures"] == 1 and strict.counters["fallback_expert"] == 1
    rti = CondensedNMPC.for_env(env, max_iter=1, real_time_iteration=True)
    rti.predict(obs)
    assert rti.counters["failures"] == 0


def test_batched_equals_row_by_row():
    _, env, _, _ = assert_batched_equals_row_by_row(CondensedNMPC, 20, horizon=6)
    env.close()


def test_registered_as_optimal_control_not_in_the_quick_run():
    from train import policies, registry
    from train.report import policy_role

    assert {"nmpc_condensed", "nmpc_rti"} <= set(registry.OPTIMAL_CONTROL)
    assert policy_role("nmpc_condensed", "builtin", "nmpc_condensed", registry.EXPERTS) == "optimal control"
    # Not in --quick: its 18 rows in the quick run's one big lockstep unit add ~7 s wall (docs/nmpc.md).
    assert not any(n.startswith("nmpc") for q in (True, False) for n in policies.default_policies(quick=q))
