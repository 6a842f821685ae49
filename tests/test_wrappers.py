"""ResidualAction and MultiScaleObservation: zero-residual identity, composition, bounds, env checker."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401
from baselines import FixedTimeExpert
from chained_env.wrappers import (
    MultiScaleObservation,
    PowerAction,
    ResidualAction,
    multiscale_features,
    power_action,
    residual_control,
    residual_gate,
)

try:
    from baselines.implicit import ImplicitFixedTimeExpert
except ImportError:  # pragma: no cover - the implicit expert lands separately
    ImplicitFixedTimeExpert = None

EXPERTS = [FixedTimeExpert] + ([ImplicitFixedTimeExpert] if ImplicitFixedTimeExpert is not None else [])
SHORT = {"horizon": 3.0}  # past Ts = 2.53 s, so the expert's switch is covered


def _run_base(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    state, start, out = None, True, []
    done = False
    while not done:
        a, state = policy.predict(obs, state, np.array([start]), True)
        obs, r, term, trunc, info = env.step(a)
        out.append((obs.copy(), r, info["u"].copy(), info["e"].copy()))
        start, done = False, term or trunc
    return out


def _run_residual(env, action_fn, seed):
    obs, _ = env.reset(seed=seed)
    out, done = [], False
    while not done:
        obs, r, term, trunc, info = env.step(action_fn(obs))
        out.append((obs[:9].copy(), r, info["u"].copy(), info["e"].copy()))
        done = term or trunc
    return out


@pytest.mark.parametrize("expert_cls", EXPERTS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("t_off", [None, 1.0])
def test_zero_residual_reproduces_base_bitwise(expert_cls, t_off):
    env = gym.make("ChainedTracking-v0", **SHORT)
    ref = _run_base(env, expert_cls.for_env(env), seed=3)
    wrapped = ResidualAction(gym.make("ChainedTracking-v0", **SHORT), expert_cls.for_env(env), scale=20.0, t_off=t_off)
    got = _run_residual(wrapped, lambda o: np.zeros(2, np.float32), seed=3)
    assert len(got) == len(ref)
    for (o1, r1, u1, e1), (o2, r2, u2, e2) in zip(ref, got):
        assert np.array_equal(o1, o2) and r1 == r2 and np.array_equal(u1, u2) and np.array_equal(e1, e2)


def test_residual_after_t_off_has_no_effect_and_before_adds_scale():
    env = gym.make("ChainedTracking-v0", **SHORT)
    expert = FixedTimeExpert.for_env(env)
    ref = _run_base(env, expert, seed=1)
    wrapped = ResidualAction(gym.make("ChainedTracking-v0", **SHORT), expert, scale=(2.0, 5.0), t_off=1.0)
    wrapped.reset(seed=1)
    a = np.array([0.5, -0.25])
    _, _, _, _, info = wrapped.step(a)
    assert np.allclose(info["u"], info["u_base"] + np.array([1.0, -1.25]), rtol=0, atol=1e-9)
    assert info["residual_gate"] == 1.0
    while wrapped.unwrapped.t < 1.0 - 1e-9:
        wrapped.step(a)
    _, _, _, _, info = wrapped.step(a)
    assert info["residual_gate"] == 0.0
    np.testing.assert_allclose(info["u"], info["u_base"], rtol=1e-15, atol=0)  # u_max * (u / u_max)
    assert len(ref) == wrapped.unwrapped.n_steps


def test_residual_clips_to_u_max_and_appends_base_action():
    env = gym.make("ChainedTracking-v0", u_max=(5.0, 5.0))
    expert = FixedTimeExpert.for_env(env)
    wrapped = ResidualAction(env, expert, scale=1e3, append_base_action=True)
    assert wrapped.observation_space.shape == (11,)
    obs, _ = wrapped.reset(seed=0)
    assert wrapped.observation_space.contains(obs)
    a_base, _ = expert.predict(obs[:9])
    np.testing.assert_array_equal(obs[9:], a_base.astype(np.float32))
    _, _, _, _, info = wrapped.step(np.array([1.0, -1.0]))
    np.testing.assert_array_equal(info["u"], [5.0, -5.0])


def test_base_with_only_predict_gives_the_same_rollout():
    class PredictOnly:
        def __init__(self, p):
            self.p = p

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return self.p.predict(obs, state, episode_start, deterministic)

    env = gym.make("ChainedTracking-v0", **SHORT)
    expert = FixedTimeExpert.for_env(env)
    a = _run_residual(ResidualAction(gym.make("ChainedTracking-v0", **SHORT), expert), lambda o: np.zeros(2), 2)
    b = _run_residual(
        ResidualAction(gym.make("ChainedTracking-v0", **SHORT), PredictOnly(expert)), lambda o: np.zeros(2), 2
    )
    for x, y in zip(a, b):
        np.testing.assert_allclose(x[2], y[2], rtol=1e-12, atol=1e-9)


def test_residual_control_and_gate_math():
    u_max = np.array([50.0, 2500.0])
    u_base = np.array([[10.0, -3000.0]])
    np.testing.assert_array_equal(
        residual_control(u_base, np.zeros((1, 2)), 20.0, u_max), np.clip(u_base / u_max, -1, 1)
    )
    np.testing.assert_allclose(residual_control(u_base, np.ones((1, 2)), 20.0, u_max, gate=0.5), [[0.4, -1.0]])
    np.testing.assert_array_equal(residual_gate(np.array([0.0, 2.0, 3.0]), 2.0), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(residual_gate(np.array([0.0, 2.5, 4.0]), 2.0, 1.0), [1.0, 0.5, 0.0])
    np.testing.assert_array_equal(residual_gate(np.array([0.0, 9.0]), None), [1.0, 1.0])
    np.testing.assert_allclose(power_action(np.array([0.1, -0.5, 2.0]), 3.0), [1e-3, -0.125, 1.0])
    np.testing.assert_array_equal(power_action(np.array([0.3, -0.2]), 1.0), [0.3, -0.2])


def test_power_action_maps_into_the_env():
    env = PowerAction(gym.make("ChainedTracking-v0"), power=3.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.1, -0.2], np.float32))
    np.testing.assert_allclose(
        info["u"], np.array([50.0, 2500.0]) * np.array([0.1, -0.2], np.float32).astype(float) ** 3, rtol=1e-12
    )
    with pytest.raises(ValueError, match="power"):
        PowerAction(gym.make("ChainedTracking-v0"), power=0.5)


def test_bad_arguments_raise_value_or_type_error():
    env = gym.make("ChainedTracking-v0")
    expert = FixedTimeExpert.for_env(env)
    with pytest.raises(ValueError, match="scale"):
        ResidualAction(env, expert, scale=-1.0)
    with pytest.raises(ValueError, match="t_off"):
        ResidualAction(env, expert, t_off=-1.0)
    with pytest.raises(TypeError, match="control"):
        ResidualAction(env, object())
    with pytest.raises(ValueError, match="scales"):
        MultiScaleObservation(env, scales=(0.0,))
    wrapped = ResidualAction(env, expert)
    wrapped.reset(seed=0)
    with pytest.raises(ValueError, match="residual action"):
        wrapped.step(np.array([np.nan, 0.0]))


def test_multiscale_features_shape_bounds_and_passthrough():
    env = MultiScaleObservation(
        ResidualAction(
            gym.make("ChainedTracking-v0"),
            FixedTimeExpert.for_env(gym.make("ChainedTracking-v0")),
            append_base_action=True,
        )
    )
    assert env.observation_space.shape == (16 + 5 + 2,)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    raw = np.array([1e-3, -0.1, 5.0, 0.0, 3.0, 0.0, 2.0, 1.0, 0.5, 0.25, -0.5], np.float32)
    high = env.unwrapped.observation_space.high
    f = multiscale_features(raw, high)
    np.testing.assert_allclose(f[:4], np.tanh(1e-3 / np.array([0.01, 0.1, 1.0, 10.0])), rtol=1e-6)
    np.testing.assert_array_equal(f[-2:], raw[-2:])
    np.testing.assert_allclose(f[20], 0.5 / high[8], rtol=1e-6)


def test_env_checker_has_no_warnings_on_the_wrapped_env():
    from gymnasium.utils.env_checker import check_env

    base = FixedTimeExpert.for_env(gym.make("ChainedTracking-v0"))
    env = MultiScaleObservation(ResidualAction(gym.make("ChainedTracking-v0").unwrapped, base, append_base_action=True))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # The checker always notes that a wrapped env is not the raw one; that is the point here.
    assert [str(w.message) for w in caught if "raw environment" not in str(w.message)] == []


def test_chained_env_does_not_import_baselines_or_sb3():
    code = "import sys, chained_env.wrappers; bad = [m for m in ('baselines', 'stable_baselines3', 'torch') if m in sys.modules]; print(bad); assert not bad"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
