"""The Gymnasium env: conventions, contract, bad input, episode end, reward design."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import chained_env  # noqa: F401  (registers the ids)
from chained_env import CallableDisturbance, ChainedTrackingEnv, EnvParams, GeneratedReference
from baselines import FixedTimeExpert

IDS = ["ChainedTracking-v0", "ChainedTrackingPaper-v0"]
INFO_KEYS = {"t", "x", "x_ref", "e", "u", "d", "termination_reason"}


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env_no_warnings(env_id):
    # check_env wants the unwrapped env (it warns on purpose for a gym.make-wrapped one).
    env = gym.make(env_id).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)  # render checks included: both render modes, headless (conftest)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env_no_warnings(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(gym.make(env_id).unwrapped, warn=True)
    assert [str(w.message) for w in caught] == []


def test_registration_has_no_step_limit():
    for env_id in IDS:
        assert gym.spec(env_id).max_episode_steps is None
        assert gym.spec(env_id).vector_entry_point is not None


def test_defaults_per_id():
    rl, paper = gym.make(IDS[0]).unwrapped, gym.make(IDS[1]).unwrapped
    assert rl.dt == 1e-2 and paper.dt == 1e-3
    assert rl.params.horizon == paper.params.horizon == 10.0
    obs, info = paper.reset(seed=123)
    np.testing.assert_array_equal(info["x"], [10, 1, 3, 1])
    np.testing.assert_array_equal(info["e"], [10, -1, 3, 1])
    assert paper.disturbance_bounds == (1.0, 10.0) == rl.disturbance_bounds


def test_reset_and_step_outputs():
    env = gym.make(IDS[0])
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (9,) and env.observation_space.contains(obs)
    assert set(info) == INFO_KEYS and info["t"] == 0.0 and info["termination_reason"] == ""
    np.testing.assert_array_equal(info["e"], info["x"] - info["x_ref"])
    np.testing.assert_allclose(obs[:4], info["e"], rtol=1e-6)
    obs2, r, term, trunc, info2 = env.step(np.array([0.1, -0.2], dtype=np.float32))
    assert isinstance(r, float) and type(term) is bool and type(trunc) is bool
    assert set(info2) == INFO_KEYS and info2["t"] == pytest.approx(0.01)
    np.testing.assert_allclose(info2["u"], [0.1 * 50, -0.2 * 2500], rtol=1e-7)
    # the observation is a copy, not a view of internal state
    obs2[:] = 0
    assert not np.all(env.unwrapped._core.x == 0)


def test_float64_action_keeps_precision():
    env = ChainedTrackingEnv(u_max=1e4)
    env.reset(seed=0)
    a = np.array([0.123456789012345, -1e-9])
    _, _, _, _, info = env.step(a)
    assert info["u"][0] == 1e4 * a[0] and info["u"][1] == 1e4 * a[1]


def test_out_of_range_action_is_clipped():
    env = ChainedTrackingEnv()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([3.0, -7.0]))
    np.testing.assert_array_equal(info["u"], [50.0, -2500.0])


@pytest.mark.parametrize(
    "action, match",
    [(np.zeros(3), r"shape \(2,\)"), (np.zeros((1, 2)), r"shape \(2,\)"), (np.array([np.nan, 0.0]), "finite"),
     (np.array([np.inf, 0.0]), "finite")],
)
def test_bad_actions(action, match):
    env = ChainedTrackingEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    # (non-real dtypes raise TypeError: tests/test_misuse.py)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"dt": 0.0}, "`dt`"), ({"dt": 2.0}, "`dt`"), ({"horizon": 1e-4}, "`horizon`"), ({"u_max": -1.0}, "`u_max`"),
     ({"u_max": (1, 2, 3)}, "`u_max`"), ({"e_max": np.inf}, "`e_max`"), ({"substeps": 0}, "`substeps`"),
     ({"integrator": "euler"}, "`integrator`"), ({"reference": "spiral"}, "`reference`"),
     ({"disturbance": "gale"}, "`disturbance`"), ({"e0_norm": (1.0, 0.1)}, "`e0_norm`"), ({"x0": (1, 2)}, "`x0`"),
     ({"obs_noise": -0.1}, "`obs_noise`"), ({"w_error": 0, "w_control": 0, "w_rate": 0}, "must not all be 0"),
     ({"x2_ref_min": 0}, "`x2_ref_min`")],
)
def test_invalid_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(IDS[0], **kwargs)


def test_unknown_keyword_is_type_error_naming_it():
    with pytest.raises(TypeError, match="'u_maximum'"):
        gym.make(IDS[0], u_maximum=3)


def test_infeasible_reference_refused():
    ref = GeneratedReference(lambda t: -np.ones_like(t), lambda t: np.zeros_like(t), t_max=12.0)
    with pytest.raises(ValueError, match="Assumption 2"):
        gym.make(IDS[0], reference=ref)


@pytest.mark.parametrize(
    "options, match",
    [({"e1": 0}, "unknown reset option"), ({"x0": [1, 2]}, "`x0`"), ({"e0": [0, 0, np.nan, 0]}, "`e0`"),
     ({"e0": "zero"}, "`e0`"), ({"x0": np.zeros(4), "e0": np.zeros(4)}, "exclusive"),
     ({"e0": [500.0, 0, 0, 0]}, "e_max")],
)
def test_bad_reset_options(options, match):
    env = ChainedTrackingEnv()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


def test_reset_options_set_the_start():
    env = ChainedTrackingEnv()
    _, info = env.reset(seed=0, options={"e0": [0.1, 0.2, 0.3, 0.4]})
    np.testing.assert_allclose(info["e"], [0.1, 0.2, 0.3, 0.4])
    _, info = env.reset(seed=0, options={"x0": [1.0, 2.0, 3.0, 4.0]})
    np.testing.assert_array_equal(info["x"], [1, 2, 3, 4])


def test_random_start_distribution():
    env = ChainedTrackingEnv()
    norms = [np.linalg.norm(env.reset(seed=s)[1]["e"]) for s in range(300)]
    lo, hi = env.params.e0_norm
    assert min(norms) >= lo * (1 - 1e-12) and max(norms) <= hi * (1 + 1e-12)
    # log-uniform: about half of the draws below the geometric mean
    assert 0.4 < np.mean(np.array(norms) < np.sqrt(lo * hi)) < 0.6


@pytest.mark.parametrize("dt, horizon, steps", [(0.03, 1.0, 34), (0.01, 1.0, 100), (0.25, 1.0, 4)])
def test_truncation_by_time_for_any_dt(dt, horizon, steps):
    env = ChainedTrackingEnv(dt=dt, horizon=horizon)
    env.reset(seed=0)
    for k in range(steps):
        _, _, term, trunc, info = env.step(np.zeros(2))
        assert not term
        assert trunc == (k == steps - 1)
    assert info["t"] >= horizon - 1e-12


def test_termination_on_error_bound_and_penalty():
    env = ChainedTrackingEnv(e_max=5.0)
    env.reset(seed=0)
    for k in range(1, env.n_steps + 1):
        obs, r, term, trunc, info = env.step(np.array([1.0, 1.0]))
        if term:
            break
    assert term and not trunc and info["termination_reason"] == "error_bound"
    assert np.any(np.abs(info["e"]) > 5.0)
    assert r <= -(env.n_steps - k + 1) and np.all(np.isfinite(obs)) and env.observation_space.contains(obs)


def _blow_up(t):
    t = np.asarray(t, dtype=float)
    return np.stack([np.where(t > 0.05, np.inf, 0.0), np.zeros_like(t)], axis=-1)


def test_non_finite_state_terminates_cleanly():
    env = ChainedTrackingEnv(disturbance=CallableDisturbance(_blow_up, (0.0, 0.0)))
    env.reset(seed=0)
    for _ in range(20):
        obs, r, term, trunc, info = env.step(np.zeros(2))
        if term:
            break
    assert term and info["termination_reason"] == "non_finite"
    assert np.all(np.isfinite(obs)) and np.isfinite(r) and env.observation_space.contains(obs)


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out.append(np.r_[obs, r])
        if term or trunc:
            break
    return out


def test_same_seed_same_rollout_and_different_seed_differs():
    actions = np.random.default_rng(0).uniform(-0.1, 0.1, (100, 2))
    a = _rollout(ChainedTrackingEnv(), 7, actions)
    b = _rollout(ChainedTrackingEnv(), 7, actions)
    c = _rollout(ChainedTrackingEnv(), 8, actions)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


def test_pickle_round_trip_mid_episode():
    env = ChainedTrackingEnv(obs_noise=0.01)
    env.reset(seed=3)
    for _ in range(10):
        env.step(np.array([0.1, 0.0]))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(10):
        a = np.array([0.05, -0.01])
        r1, r2 = env.step(a), clone.step(a)
        assert np.array_equal(r1[0], r2[0]) and r1[1] == r2[1]
        np.testing.assert_array_equal(r1[4]["x"], r2[4]["x"])


def test_observation_noise_only_on_errors():
    env = ChainedTrackingEnv(obs_noise=0.1)
    obs, info = env.reset(seed=0)
    assert not np.allclose(obs[:4], info["e"], atol=1e-3)
    np.testing.assert_allclose(obs[4:8], [info["x_ref"][1], info["x_ref"][3], 2.0, 1.0], rtol=1e-6)


def test_params_are_frozen_and_single_source():
    p = EnvParams()
    with pytest.raises(Exception):
        p.dt = 0.5  # type: ignore[misc]
    assert EnvParams.paper().dt == 1e-3 and EnvParams.paper(dt=5e-3).dt == 5e-3


# -- reward design ---------------------------------------------------------------------------------
def _episode_return(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    total, rng = 0.0, np.random.default_rng(seed)
    while True:
        a = policy(obs, rng)
        obs, r, term, trunc, info = env.step(a)
        total += r
        if term or trunc:
            return total, term


def test_expert_beats_zero_and_random_clearly():
    env = ChainedTrackingEnv()
    expert = FixedTimeExpert.for_env(env)
    policies = {
        "expert": lambda o, rng: expert.predict(o)[0],
        "zero": lambda o, rng: np.zeros(2),
        "random": lambda o, rng: rng.uniform(-1, 1, 2),
    }
    returns = {k: np.mean([_episode_return(env, p, s)[0] for s in range(3)]) for k, p in policies.items()}
    assert returns["expert"] > 2 * returns["zero"] and returns["expert"] > 2 * returns["random"], returns
    assert -1.0 * env.n_steps <= returns["zero"] < 0


def test_diverging_early_scores_below_tracking_badly_all_along():
    env = ChainedTrackingEnv(e_max=20.0)
    # "tracks badly": holds x2 ~ x2_ref with a crude P law but never fixes x3/x4; never terminates.
    def bad_tracker(o, rng):
        return np.array([np.clip(-(o[0] + 2 * o[1]) / 50 + o[6] / 50, -1, 1), np.clip(-o[3] * 0.4, -1, 1) * 0.01])

    r_bad, term_bad = _episode_return(env, bad_tracker, 0)
    r_div, term_div = _episode_return(env, lambda o, rng: np.array([1.0, 1.0]), 0)
    assert not term_bad and term_div
    assert r_div < r_bad
