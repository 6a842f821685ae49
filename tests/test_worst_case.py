"""Issue 13: in-bound disturbances, the worst-case search, the default expert's first stage, the observer."""

from __future__ import annotations

import numpy as np
import pytest

import chained_env  # noqa: F401  (registers the ids)
from baselines import worst_case
from baselines.implicit import KALMAN_FIELDS, LEGACY_OPTIONS, MEMORY_FIELDS, ImplicitFixedTimeExpert
from chained_env import ChainedTrackingVectorEnv, jit
from chained_env.disturbances import (
    INBOUND_FAMILIES,
    CasesDisturbance,
    InBoundDisturbance,
    make_disturbance,
    worst_case_data,
)
from chained_env.metrics import cvar

NOISE = (1e-3, 5e-3, 5e-3, 1e-2)  # the suite's obs_noise


def _cost_rows(result):
    return result["all_terminated"], result["all_success"]


# -- the families ------------------------------------------------------------------------------------
@pytest.mark.parametrize("family", INBOUND_FAMILIES)
def test_inbound_families_stay_inside_their_bounds(family):
    rng = np.random.default_rng(0)
    d = InBoundDisturbance(family=family).realize(rng, (64,))
    t = np.linspace(0.0, 10.0, 2001)[None, :].repeat(64, axis=0)
    v = d.value(t)
    assert v.shape == (64, 2001, 2)
    assert np.all(np.abs(v[..., 0]) <= 1.0 + 1e-12) and np.all(np.abs(v[..., 1]) <= 10.0 + 1e-12)
    assert np.ptp(v) > 0  # not all zero


def test_inbound_rejects_bad_parameters():
    with pytest.raises(ValueError, match="params"):
        InBoundDisturbance(np.full((2, 6), 1.5))
    with pytest.raises(ValueError, match="family"):
        InBoundDisturbance(family="nope")
    with pytest.raises(ValueError, match="dmax"):
        InBoundDisturbance(dmax=(-1.0, 1.0))


def test_batched_inbound_env_matches_single_envs():
    """Row i of a batched disturbance drives env i exactly as the same parameters in a scalar env."""
    rng = np.random.default_rng(1)
    u = rng.random((3, 2, 6))
    batched = ChainedTrackingVectorEnv(3, autoreset_mode="Disabled", disturbance=InBoundDisturbance(u, batch_shape=(3,)),
                                       backend="numpy")
    _, info = batched.reset(seed=[5, 6, 7])
    for _ in range(5):
        _, _, _, _, info = batched.step(np.full((3, 2), 0.1))
    for i in range(3):
        single = ChainedTrackingVectorEnv(1, autoreset_mode="Disabled", disturbance=InBoundDisturbance(u[i]), backend="numpy")
        single.reset(seed=[5 + i])
        for _ in range(5):
            _, _, _, _, inf1 = single.step(np.full((1, 2), 0.1))
        np.testing.assert_allclose(inf1["x"][0], info["x"][i], rtol=1e-12, atol=1e-12)


def test_shipped_worst_cases_load_and_are_in_the_suite():
    data = worst_case_data("v1")
    assert data["schema"] == "chained-env/worst-cases/v1" and len(data["cases"]) >= 5
    d = make_disturbance("worst_case_v1")
    assert isinstance(d, CasesDisturbance) and d.bounds == (1.0, 10.0)
    from chained_env.scenarios import SUITE

    assert SUITE["inbound_worst"].family == SUITE["inbound_random"].family == "in-bound worst case"


def test_cvar_is_the_mean_of_the_worst_tail():
    v = np.arange(1.0, 21.0)  # 20 values
    assert cvar(v, 0.1) == pytest.approx(19.5)  # costs: the two largest
    assert cvar(v, 0.1, higher_is_better=True) == pytest.approx(1.5)
    assert cvar([3.0], 0.1) == 3.0
    with pytest.raises(ValueError, match="alpha"):
        cvar(v, 0.0)


# -- the search ---------------------------------------------------------------------------------------
def test_worst_case_search_smoke_finds_the_literal_first_stage_failure():
    """CMA-ES over constant in-bound biases: the paper's literal first stage is terminated (e3 drifts
    open loop before Ts), the default first stage is not."""
    short = {"horizon": 3.0}  # past Ts: the literal stage's terminations happen before it
    lit = worst_case.search_family("constant", lambda env: ImplicitFixedTimeExpert.for_env(env, first_stage="literal"),
                                   trials=6, popsize=6, seeds=[0], progress=False, env_kwargs=short)
    assert lit[0].terminated and lit[0].cost >= 1000
    new = worst_case.search_family("constant", ImplicitFixedTimeExpert.for_env, trials=6, popsize=6, seeds=[0],
                                   progress=False, env_kwargs=short)
    assert not any(c.terminated for c in new)


def test_worst_case_de_sampler_runs():
    cands = worst_case.search_family("drift", ImplicitFixedTimeExpert.for_env, trials=12, popsize=12, seeds=[0],
                                     sampler="de", progress=False, env_kwargs={"horizon": 1.0})
    assert len(cands) >= 12 and cands[0].cost >= cands[-1].cost


# -- the default expert on in-bound disturbances ------------------------------------------------------
def test_default_expert_survives_found_worst_cases_and_random_inbound():
    cases = np.stack([np.asarray(c["params"]) for c in worst_case_data("v1")["cases"]])
    rng = np.random.default_rng(7)
    params = np.concatenate([cases, rng.random((12, 2, 6))])
    r = worst_case.evaluate_params(ImplicitFixedTimeExpert.for_env, params, seeds=[11])
    assert not r["all_terminated"].any()
    # the paper's literal first stage is terminated by some of them (before Ts)
    r_lit = worst_case.evaluate_params(lambda env: ImplicitFixedTimeExpert.for_env(env, **LEGACY_OPTIONS), params, seeds=[11],
                                       env_kwargs={"horizon": 3.0})
    assert r_lit["all_terminated"].any()


def test_literal_first_stage_and_legacy_options_still_available():
    pol = ImplicitFixedTimeExpert(first_stage="literal")
    assert pol.first_stage == "literal" and not pol.cancel_first_stage
    assert ImplicitFixedTimeExpert(cancel_first_stage=False).first_stage == "literal"
    assert ImplicitFixedTimeExpert(cancel_first_stage=True).first_stage == "cancel"
    assert ImplicitFixedTimeExpert().first_stage == "cancel"
    with pytest.raises(ValueError, match="first_stage"):
        ImplicitFixedTimeExpert(first_stage="open")
    with pytest.raises(ValueError, match="contradicts"):
        ImplicitFixedTimeExpert(first_stage="closed", cancel_first_stage=True)
    with pytest.raises(ValueError, match="observer"):
        ImplicitFixedTimeExpert(observer="luenberger")
    with pytest.raises(ValueError, match="obs_noise"):
        ImplicitFixedTimeExpert(obs_noise=(1.0, -1.0, 0.0, 0.0))


# -- the observer -------------------------------------------------------------------------------------
def test_observer_is_chosen_from_the_declared_noise():
    quiet = ChainedTrackingVectorEnv(2)
    noisy = ChainedTrackingVectorEnv(2, obs_noise=NOISE)
    assert ImplicitFixedTimeExpert.for_env(quiet).observer == "one_step"
    pol = ImplicitFixedTimeExpert.for_env(noisy)
    assert pol.observer == "kalman" and pol.memory_fields == KALMAN_FIELDS
    assert ImplicitFixedTimeExpert.for_env(noisy, observer="one_step").memory_fields == MEMORY_FIELDS


def _noisy_success(policy_kwargs, n=24, seed=100):
    from baselines.bench_implicit import SUITE_NOISE, _noise_success

    assert SUITE_NOISE == NOISE
    return _noise_success(n, seed, **policy_kwargs)[0]


def test_observer_settles_under_the_suites_noise_where_the_one_step_estimate_does_not():
    assert _noisy_success({}) >= 0.9
    assert _noisy_success({"observer": "one_step"}, n=6) <= 0.2


@pytest.mark.skipif(not jit.AVAILABLE, reason="numba is not installed")
def test_observer_numba_equals_numpy_bitwise():
    n, runs = 16, []
    for backend in ("numba", "numpy"):
        env = ChainedTrackingVectorEnv(n, obs_noise=NOISE)
        policy = ImplicitFixedTimeExpert.for_env(env, backend=backend)
        assert policy.observer == "kalman"
        obs, _ = env.reset(seed=4)
        state, start, trace = None, np.ones(n, dtype=bool), []
        for _ in range(300):  # past Ts: both subsystems solve
            a, state = policy.predict(obs, state, start, True)
            obs, _, term, trunc, _ = env.step(a)
            start = term | trunc
            trace.append((a.copy(), state.copy()))
        runs.append(trace)
    for (a, m), (a2, m2) in zip(*runs):
        assert a.tobytes() == a2.tobytes() and m.tobytes() == m2.tobytes()


def test_shipped_residual_models_keep_the_expert_they_were_trained_on():
    """Pre-issue-13 configs pin the old options (a config without ``base_defaults`` gets them too);
    the issue-14 residuals (``base_defaults`` recorded) use the default expert."""
    import json
    from pathlib import Path

    from train.policies import BASE_DEFAULTS, base_kwargs_of

    root = Path(__file__).resolve().parent.parent / "models"
    residual = [json.loads(p.read_text())["residual"] for p in root.glob("*/config.json")]
    residual = [r for r in residual if r]
    assert residual
    for r in residual:
        assert base_kwargs_of(r) == ({} if r.get("base_defaults") == BASE_DEFAULTS else LEGACY_OPTIONS)
    assert any(r.get("base_defaults") is None for r in residual)
    assert base_kwargs_of({"base_policy": "implicit", "base_kwargs": {}}) == LEGACY_OPTIONS
    assert base_kwargs_of({"base_policy": "implicit", "base_kwargs": {}, "base_defaults": BASE_DEFAULTS}) == {}
    assert base_kwargs_of({"base_policy": "fixed_time", "base_kwargs": {}}) == {}
