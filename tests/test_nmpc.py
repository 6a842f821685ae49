"""NonlinearMPC: tracking, robustness to the nominal disturbance, fallbacks, batching, install hint, validation."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("casadi")

import chained_env  # noqa: F401  (registers the ids)
from baselines import NonlinearMPC
from baselines.nmpc import OUTCOMES
from chained_env.disturbances import ZeroDisturbance
from chained_env.dynamics import zoh_step
from chained_env.metrics import default_band
from chained_env.scenarios import Scenario
from tests.helpers import assert_batched_equals_row_by_row, batched_rollout

T = 5.06  # the benchmark's fixed-time bound (2 Ts with the paper's gains)


def test_the_model_is_the_envs_exact_step_without_disturbance():
    pol = NonlinearMPC(horizon=2)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((20, 4)) * 5
    u = rng.standard_normal((20, 2)) * 100
    ours = np.stack([np.asarray(pol._F(xi, ui)).ravel() for xi, ui in zip(x, u)])
    np.testing.assert_allclose(ours, zoh_step(x, u, 0.0, pol.dt, ZeroDisturbance()), rtol=1e-13, atol=1e-12)


def test_tracks_into_the_bands_by_T_without_disturbance():
    env = gym.make("ChainedTracking-v0")
    pol = NonlinearMPC.for_env(env)
    r = batched_rollout(pol, 2, seed=3, disturbance="zero", horizon=6.0)
    assert not r["terminated"].any()
    after = r["t"] >= T
    band = default_band(0.01)
    assert np.all(np.abs(r["e"][:, after]) < band), np.abs(r["e"][:, after]).max(axis=(0, 1))
    assert pol.counters["failures"] == 0


def test_never_diverges_with_the_nominal_disturbance():
    env = gym.make("ChainedTracking-v0")
    pol = NonlinearMPC.for_env(env, disturbance="nominal")
    r = batched_rollout(pol, 2, seed=11)  # ChainedTracking-v0 defaults: random-phase paper disturbance, 10 s
    assert not r["terminated"].any()
    e = r["e"]
    assert np.all(np.isfinite(e))
    # Bounded by the bands' order of magnitude after T, and never far from the start before it.
    assert np.all(np.abs(e[:, r["t"] >= T]) < 2 * default_band(0.01))
    assert np.abs(e).max() < 1.0


class _FailingSolver:
    """Wraps the real solver: its result is returned, but from call ``start`` on the status says failure."""

    def __init__(self, solver, start):
        self.solver, self.start, self.calls = solver, start, 0

    def __call__(self, **kw):
        self.calls += 1
        if self.calls > self.start + 3:
            raise RuntimeError("forced solver crash")
        return self.solver(**kw)

    def stats(self):
        return {"success": self.calls <= self.start}


def test_a_failing_solver_falls_back_and_is_counted():
    env = gym.make("ChainedTracking-v0")
    pol = NonlinearMPC.for_env(env, horizon=5)
    pol._nlpsol = _FailingSolver(pol._nlpsol, start=10)
    r = batched_rollout(pol, 1, seed=0, disturbance="zero", horizon=1.0)  # 100 steps
    assert not r["terminated"].any() and np.all(np.isfinite(r["u"]))
    c = pol.counters
    # 10 solves, then the previous solution shifted 4 times (N - 1), then the implicit expert.
    assert c["solves"] == 100 and c["failures"] == 90
    assert c["fallback_shifted"] == 4
    assert c["fallback_expert"] == 86 and c["fallback_feedforward"] == 0
    stats = pol.episode_stats(0)
    assert stats["fallbacks"] == {"shifted": 4, "expert": 86, "feedforward": 0}
    assert list(stats["outcomes"][:15]) == [0] * 10 + [1] * 4 + [2]
    summary = pol.solve_time_summary()
    assert summary["failures"] == 90 and summary["n"] == 100


def test_non_finite_observation_gives_the_clipped_feedforward():
    pol = NonlinearMPC(horizon=3)
    obs = np.array([np.nan, 0, 0, 0, 2.0, 0.0, 3.0, 1.0, 0.0])
    a, _ = pol.predict(obs)
    np.testing.assert_allclose(a, np.array([3.0, 1.0]) / pol.u_max)
    assert pol.counters["fallback_feedforward"] == 1


def test_batched_equals_row_by_row():
    pol, env, obs, state = assert_batched_equals_row_by_row(NonlinearMPC, 25, check_states=True, horizon=6)
    # episode_start resets the memory: the first action again equals a fresh policy's.
    a0, _ = pol.predict(obs, state, np.ones(3, dtype=bool))
    np.testing.assert_array_equal(a0, pol.predict(obs)[0])
    env.close()


def test_missing_casadi_gives_the_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "casadi", None)  # makes `import casadi` raise ImportError
    with pytest.raises(ImportError, match=r"pip install \"chained-env\[mpc\]\""):
        NonlinearMPC()


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"horizon": 0}, "horizon"),
        ({"horizon": 2.5}, "horizon"),
        ({"q": -1.0}, "q"),
        ({"q": 0.0}, "q"),
        ({"r": "x"}, "r"),
        ({"r_rate": (1, 2, 3)}, "r_rate"),
        ({"q_terminal": -1}, "q_terminal"),
        ({"disturbance": "observer"}, "disturbance"),
        ({"solver": "acados"}, "solver"),
        ({"max_iter": 0}, "max_iter"),
        ({"tol": 0.0}, "tol"),
        ({"dt": 0.0}, "dt"),
        ({"u_max": -1.0}, "u_max"),
        ({"d2max": -1.0}, "d2max"),
        ({"band": (0, 1, 1, 1)}, "band"),
        ({"reference": "paper"}, "reference"),
    ],
)
def test_invalid_configuration_names_the_parameter(kwargs, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        NonlinearMPC(**kwargs)


def test_compare_registers_nmpc_and_reports_solve_times():
    from train.compare import available_policies, resolve_policies, solve_time_markdown, solve_time_rows
    from train.evaluate import rollout

    assert {"nmpc", "nmpc_nominal", "nmpc_long", "nmpc_ipopt"} <= set(available_policies())
    (spec,) = resolve_policies(["nmpc"])
    scen = Scenario("short", "1 s of the nominal scenario", {"horizon": 1.0})
    eps = rollout(spec.make, scen, [0, 1], "nmpc")
    assert all(ep.policy_stats["solve_times"].shape == (100,) for ep in eps)
    (row,) = solve_time_rows(eps)
    assert row["n_solves"] == 200 and row["fallbacks"] == 0 and row["dt_ms"] == 10.0
    assert 0 < row["mean_ms"] <= row["p99_ms"] <= row["max_ms"]
    assert "| short | nmpc | 200 |" in solve_time_markdown([row])
    assert set(OUTCOMES) == {"solved", "shifted", "expert", "feedforward"}
    from train.nmpc_report import table

    md = table(eps, ["nmpc"], ["short"])
    assert "| short | nmpc | 2 |" in md and "solve mean / p99 / max [ms]" in md


def test_dt_map_builds_the_nmpc_row():
    from baselines.dt_map import UNSATURATED, make_controller

    pol = make_controller("nmpc", 5e-2, UNSATURATED)
    assert isinstance(pol, NonlinearMPC) and pol.dt == 5e-2
    np.testing.assert_array_equal(pol.u_scale, [50.0, 2500.0])
    with pytest.raises(ValueError, match="`u_scale`"):
        NonlinearMPC(u_scale=0.0)


def test_a_huge_u_max_is_no_bound():
    # A finite 1e300 bound wrecked FATROP's barrier (the solve never returned); it must be dropped.
    pol = NonlinearMPC(horizon=3, u_max=1e300, u_scale=(50.0, 2500.0))
    assert np.all(np.isinf(pol._ubz[4:6])) and np.all(np.isinf(pol._lbz[4:6]))
    obs = np.array([20.0, -5.0, 10.0, 3.0, 2.0, 0.0, 2.0, 1.0, 0.0])
    _, state = pol.predict(obs)
    pol.predict(obs, state)
    assert pol.counters["failures"] == 0
