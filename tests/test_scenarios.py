"""The versioned scenario suite: definitions, fingerprint, seeding, and batched rollouts."""

from __future__ import annotations

import dataclasses
import json
import math

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401
from chained_env.scenarios import (
    HELD_OUT,
    QUICK,
    SUITE,
    SUITE_VERSION,
    TRAIN_SPLIT,
    HeldOutError,
    Scenario,
    check_split,
    get_scenarios,
    held_out_match,
    suite_fingerprint,
)
from train.evaluate import aggregate, benchmark_T, bootstrap_ci, iqm, rollout

#: Pinned per suite version: if this fails, a scenario changed; bump SUITE_VERSION and re-pin.
FINGERPRINTS = {"v0": "db3a281bc13b61fd", "v1": "a9562f076ff37777", "v2": "bca04243a91c28f0"}


def test_fingerprint_is_pinned_for_this_version():
    assert suite_fingerprint() == FINGERPRINTS[SUITE_VERSION]


def test_every_scenario_is_in_one_split_and_the_fingerprint_includes_it():
    assert set(TRAIN_SPLIT) == {"nominal", "e0_small", "e0_medium", "paper_rl", "dist_x2", "sines_other"}
    assert set(TRAIN_SPLIT) | set(HELD_OUT) == set(SUITE) and not set(TRAIN_SPLIT) & set(HELD_OUT)
    assert all(SUITE[n].to_dict()["split"] == "held-out" for n in HELD_OUT)
    moved = [dataclasses.replace(s, split="held-out") if s.name == "nominal" else s for s in SUITE.values()]
    assert suite_fingerprint(moved) != suite_fingerprint()
    with pytest.raises(ValueError, match="split"):
        Scenario("x", "test", split="test")
    assert Scenario("x", "test").split == "held-out"  # a new scenario is held out until declared


def test_held_out_scenarios_and_envs_are_refused_without_the_flag():
    assert held_out_match(kwargs={"dt": 0.02}) == ["dt_2e-2"] and held_out_match() == []
    assert held_out_match("ChainedTrackingPaper-v0") == ["paper"]
    assert check_split(["nominal", "e0_small"], env_id="ChainedTracking-v0", env_kwargs={"w_rate": 0.1}) == []
    with pytest.raises(HeldOutError, match="'square'.*--allow-held-out"):
        check_split(["nominal", "square"], command="train")
    with pytest.raises(HeldOutError, match="'obs_noise'"):
        check_split(env_id="ChainedTracking-v0", env_kwargs={"obs_noise": (1e-3, 5e-3, 5e-3, 1e-2)})
    assert check_split(["square"], env_id="ChainedTracking-v0", env_kwargs={"dt": 0.05},
                       allow_held_out=True) == ["square", "dt_5e-2"]
    with pytest.raises(ValueError, match="unknown scenario"):
        check_split(["no_such"])


def test_every_scenario_builds_and_is_json_able():
    for s in SUITE.values():
        env = s.make_env()
        assert env.unwrapped.params.horizon == 10.0
        env.close()
        json.dumps(s.to_dict())
        assert len(set(s.seeds)) == len(s.seeds) >= 1
    assert set(QUICK) <= set(SUITE)


def test_quick_runs_the_papers_case_on_the_rl_settings():
    # the quick subset's paper case is paper_rl (dt = 1e-2, 1,000 steps); `paper` (dt = 1e-3,
    # 10,000 steps) is in the full suite only. No quick scenario is finer than dt = 1e-2.
    assert "paper_rl" in QUICK and "paper" not in QUICK and "paper" in SUITE
    for name in QUICK:
        env = SUITE[name].make_env()
        assert env.unwrapped.params.dt >= 1e-2, name
        env.close()


def test_families_cover_the_spec():
    families = {s.family for s in SUITE.values()}
    assert families >= {"nominal", "initial error", "disturbance size", "disturbance shape", "measurement noise",
                        "reference", "saturation", "control period"}


def test_unknown_scenario_is_refused_with_the_valid_names():
    with pytest.raises(ValueError) as err:
        get_scenarios(["nominal", "no_such_scenario"])
    assert "no_such_scenario" in str(err.value)
    for name in SUITE:
        assert name in str(err.value)
    assert [s.name for s in get_scenarios(["nominal", "paper", "nominal"])] == ["nominal", "paper"]


def test_seeds_for():
    s = Scenario("x", "test", seeds=(3, 4, 5))
    assert s.seeds_for(2) == (3, 4)
    assert s.seeds_for(5) == (3, 4, 5, 6, 7)
    assert s.seeds_for(None) == (3, 4, 5)
    assert SUITE["paper"].seeds_for(7) == (0,)  # deterministic: one episode
    with pytest.raises(ValueError, match=">= 1"):
        s.seeds_for(0)


def test_kwargs_are_read_only():
    with pytest.raises(TypeError):
        SUITE["nominal"].kwargs["dt"] = 1.0  # type: ignore[index]


class _Expert:
    """The explicit expert, built for whichever env it is given."""

    def __call__(self, env):
        from baselines import FixedTimeExpert

        return FixedTimeExpert.for_env(env)


def test_batched_rollout_equals_scalar_envs_seeded_alike():
    scen = SUITE["obs_noise"]  # noise draws per env: the strictest seeding test
    seeds = scen.seeds_for(3)
    eps = rollout(_Expert(), scen, seeds, "fixed_time")
    for ep, seed in zip(eps, seeds):
        env = scen.make_env()
        pol = _Expert()(env)
        obs, info = env.reset(seed=seed)
        np.testing.assert_array_equal(ep.e[0], info["e"])
        for k in range(50):
            obs, r, term, trunc, info = env.step(pol.predict(obs)[0])
            np.testing.assert_array_equal(ep.e[k + 1], info["e"])
            np.testing.assert_array_equal(ep.u[k], info["u"])
            assert ep.rewards[k] == r


def test_rollout_masks_terminated_episodes():
    class Wild:
        def __init__(self, env):
            self.expert = _Expert()(env)

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            a, _ = self.expert.predict(obs)
            a[0] = 1.0  # only the first env is pushed out of the error box
            return a, state

    eps = rollout(Wild, SUITE["nominal"], (0, 1), "wild")
    assert eps[0].terminated and eps[0].termination_reason == "error_bound"
    assert eps[0].t.size < eps[1].t.size == 1001
    assert eps[0].u.shape == (eps[0].t.size - 1, 2)
    assert not eps[1].terminated
    assert eps[0].metrics.settling_time == math.inf and not eps[0].metrics.success


def test_aggregate_censors_never_settled_times_at_the_horizon():
    eps = rollout(lambda env: _Zero(), SUITE["dt_5e-2"], (0, 1, 2), "zero")
    rows = {r["metric"]: r for r in aggregate(eps)}
    assert rows["settling_time"]["mean"] == 10.0 and rows["settling_time"]["n_censored"] == 3
    assert rows["success"]["mean"] == 0.0
    assert rows["episode_return"]["n"] == 3


class _Zero:
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros((obs.shape[0], 2)), state


def test_bootstrap_and_iqm():
    x = np.arange(10.0)
    lo, hi = bootstrap_ci(x)
    assert lo < 4.5 < hi and (lo, hi) == bootstrap_ci(x)  # fixed generator
    assert bootstrap_ci(np.array([2.0])) == (2.0, 2.0)
    assert iqm(np.array([0.0, 1.0, 2.0, 3.0, 100.0, -100.0, 1.5, 2.5])) == pytest.approx(np.mean([1.0, 1.5, 2.0, 2.5]))
    assert benchmark_T() == pytest.approx(5.06, abs=5e-3)


def test_batched_bootstrap_is_the_one_at_a_time_formula():
    """``bootstrap_cis`` (what ``aggregate`` uses) gives, bit for bit, the percentile bootstrap of each
    sample alone: a fresh fixed generator's draws, the resampled means, numpy's quantiles."""
    from train.evaluate import bootstrap_cis

    def one(x, n_boot=2000, level=0.95, seed=0):
        if x.size == 0:
            return (np.nan, np.nan)
        if x.size == 1 or np.all(x == x[0]):
            return (float(x[0]), float(x[0]))
        means = x[np.random.default_rng(seed).integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
        lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
        return (float(lo), float(hi))

    rng = np.random.default_rng(3)
    samples = [rng.standard_normal(int(n)) * 10.0 ** int(e) for n, e in zip(rng.integers(0, 20, 400), rng.integers(-4, 4, 400))]
    samples[5][:] = samples[5][0] if samples[5].size else 0.0  # a constant sample
    samples[7] = np.array([1.0, np.nan, 2.0])
    for kw in ({}, {"n_boot": 300, "level": 0.9, "seed": 4}):
        got = bootstrap_cis(samples, **kw)
        want = [one(x, **kw) for x in samples]
        assert all(np.array_equal(g, w, equal_nan=True) for g, w in zip(got, want))
    big = rng.standard_normal(200)  # (its draws are not kept: 400,000 indices)
    assert bootstrap_cis([big, big[:3]]) == [one(big), one(big[:3])]


def test_registered_ids_match_scenarios():
    for s in SUITE.values():
        assert s.env_id in gym.registry
