"""Wrappers for learning on the chained-form tracking env: residual control and observation scaling.

- :class:`ResidualAction`: the agent corrects a base controller, ``u = clip(u_base + g(t) scale a)``.
- :class:`MultiScaleObservation`: errors spanning 1e-3 to 1e2 as ``tanh(e_i / s)`` features.
- :class:`PowerAction`: ``a_env = sig(a)^p``, fine resolution near 0 for a direct policy (with
  ``u2_max = 2500`` a linear map puts the expert's typical ``|u2| ~ 1`` at ``|a2| ~ 4e-4``).
- :class:`VectorResidualAction`, :class:`VectorMultiScaleObservation`: the same two transforms on a
  batched ``gymnasium.vector.VectorEnv`` (``chained_env.ChainedTrackingVectorEnv``, ``SameStep``
  autoreset): one batched base-policy call per vector step instead of one per env.

The pure functions behind them (:func:`residual_control`, :func:`residual_gate`,
:func:`multiscale_features`) are what :func:`train.policies.load_policy` applies to reproduce a
trained policy outside the wrapper stack, so a wrapper and a loaded policy cannot drift apart.

Dependency direction: ``chained_env`` never imports ``baselines`` or SB3. A base policy is any
object with ``control(obs, state, episode_start) -> (u, state)`` (physical, as
:class:`baselines.ChainedPolicy`) or, failing that, SB3's ``predict(obs, state, episode_start,
deterministic) -> (a, state)`` (normalised actions).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .core import OBS_INDEX, OBS_NAMES

__all__ = [
    "MULTISCALE_SCALES",
    "MultiScaleObservation",
    "PowerAction",
    "ResidualAction",
    "VectorMultiScaleObservation",
    "VectorResidualAction",
    "autoresets_in_same_step",
    "base_control",
    "multiscale_features",
    "power_action",
    "residual_control",
    "residual_gate",
]

OBS_DIM = len(OBS_NAMES)
MULTISCALE_SCALES = (0.01, 0.1, 1.0, 10.0)


def base_control(policy: Any, obs: np.ndarray, state: Any, episode_start: np.ndarray, u_max: np.ndarray):
    """Physical control ``u (N, 2)`` of a base policy for observations ``obs (N, >= 9)``.

    Uses ``policy.control`` when it exists (unclipped physical ``u``, as
    :meth:`baselines.ChainedPolicy.predict` computes it: same float64 cast of the observation),
    else ``policy.predict(..., deterministic=True)`` scaled by ``u_max``.
    """
    obs = np.asarray(obs, dtype=np.float64)
    if hasattr(policy, "control"):
        u, state = policy.control(obs, state, episode_start)
        return np.asarray(u, dtype=np.float64), state
    if hasattr(policy, "predict"):
        a, state = policy.predict(obs, state, episode_start, True)
        return np.asarray(a, dtype=np.float64).reshape(obs.shape[0], 2) * u_max, state
    raise TypeError(f"base policy must have control() or predict(), got {type(policy).__name__}")


def residual_gate(t: np.ndarray, t_off: float | None, t_fade: float = 0.0) -> np.ndarray:
    """Residual weight ``g(t)`` in [0, 1]: 1 before ``t_off``, 0 after ``t_off + t_fade`` (linear fade).

    ``t_off = None`` keeps the residual on for the whole episode (``g = 1``).
    """
    t = np.asarray(t, dtype=np.float64)
    if t_off is None:
        return np.ones_like(t)
    if t_fade <= 0:
        return (t < t_off).astype(np.float64)
    return np.clip((t_off + t_fade - t) / t_fade, 0.0, 1.0)


def residual_control(u_base, a, scale, u_max, gate=1.0) -> np.ndarray:
    """Normalised env action of ``u = clip(u_base + gate * scale * a, -u_max, u_max)``, in float64.

    With ``a = 0`` the result equals ``clip(u_base / u_max, -1, 1)`` bitwise, which is what
    :meth:`baselines.ChainedPolicy.predict` returns: a zero residual reproduces the base policy.

    :param u_base: physical base control ``(..., 2)``.
    :param a: residual action ``(..., 2)`` in [-1, 1] (clipped).
    :param scale: physical units per residual unit, a number or one per input.
    :param u_max: the env's physical bound per input.
    :param gate: residual weight ``(...)`` or a number (see :func:`residual_gate`).
    """
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    gate = np.asarray(gate, dtype=np.float64)[..., None]
    u = np.clip(np.asarray(u_base, dtype=np.float64) + gate * np.asarray(scale) * a, -u_max, u_max)
    return u / u_max


def power_action(a, power: float) -> np.ndarray:
    """``sig(a)^power = sign(a) |a|^power`` of ``a`` clipped to [-1, 1], in float64 (``power = 1``: identity)."""
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    return a if power == 1 else np.sign(a) * np.abs(a) ** power


def multiscale_features(obs: np.ndarray, high: np.ndarray, scales=MULTISCALE_SCALES) -> np.ndarray:
    """Scale-free features of a batch of raw observations ``(..., >= 9)``, as float32.

    ``[tanh(e_i / s) for i in 1..4 for s in scales]`` (16 features with the default scales), the
    reference entries and ``t`` divided by their observation bounds ``high`` (so in [-1, 1] and
    [0, 1]), then any trailing extra features (e.g. the base action) unchanged.
    """
    obs = np.asarray(obs, dtype=np.float64)
    e = obs[..., :4]
    s = np.asarray(scales, dtype=np.float64)
    feats = np.tanh(e[..., :, None] / s).reshape(obs.shape[:-1] + (4 * s.size,))
    rest = obs[..., 4:OBS_DIM] / np.asarray(high[4:OBS_DIM], dtype=np.float64)
    return np.concatenate([feats, rest, obs[..., OBS_DIM:]], axis=-1).astype(np.float32)


def _params(env: gym.Env):
    base = env.unwrapped
    if not hasattr(base, "params"):
        raise TypeError(f"expected a chained-form tracking env underneath, got {type(base).__name__}")
    return base



def _residual_settings(wrapper, base_policy, scale, *, append_base_action, t_off, t_fade) -> None:
    """Validate a residual wrapper's settings (scalar and vector alike) and set them on ``wrapper``."""
    if not (hasattr(base_policy, "control") or hasattr(base_policy, "predict")):
        raise TypeError(f"`base_policy` must have control() or predict(), got {type(base_policy).__name__}")
    sc = np.broadcast_to(np.asarray(scale, dtype=np.float64), (2,))
    if sc.shape != (2,) or not np.all(np.isfinite(sc)) or np.any(sc < 0):
        raise ValueError(f"`scale` must be a number or 2 numbers, finite and >= 0, got {scale!r}")
    if t_off is not None and not (np.isfinite(t_off) and t_off >= 0):
        raise ValueError(f"`t_off` must be None or a finite time >= 0 s, got {t_off!r}")
    if not (np.isfinite(t_fade) and t_fade >= 0):
        raise ValueError(f"`t_fade` must be a finite duration >= 0 s, got {t_fade!r}")
    wrapper.base_policy = base_policy
    wrapper.scale = sc.copy()
    wrapper.append_base_action = bool(append_base_action)
    wrapper.t_off = None if t_off is None else float(t_off)
    wrapper.t_fade = float(t_fade)


class ResidualAction(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Residual control on top of a base policy: ``u = clip(u_base(obs) + g(t) * scale * a, +-u_max)``.

    The agent's action ``a`` lives in ``Box(-1, 1, (2,))``; ``u_base`` is the base policy's physical
    control for the observation the env just returned (float32, as any policy sees it), and the
    composed control is handed to the inner env as the float64 normalised action ``u / u_max``, so
    no precision is lost. A zero action reproduces the base policy's rollout bitwise.

    The base policy's memory (``state``, ``episode_start``, SB3-style) is kept inside the wrapper and
    reset on ``reset()``.

    ``info`` gains ``u_base`` (physical base control applied in the step) and ``residual_gate``.

    :param env: a chained-form tracking env (possibly wrapped; its observation must be the raw one).
    :param base_policy: an object with ``control()`` or ``predict()`` (see :func:`base_control`),
        e.g. ``baselines.FixedTimeExpert.for_env(env)``.
    :param scale: physical units per residual unit, a number or one per input (u1, u2), >= 0.
    :param append_base_action: append the base's normalised action ``clip(u_base/u_max, -1, 1)``
        to the observation (2 extra features in [-1, 1]).
    :param t_off: residual active only while ``t < t_off`` (s); ``None`` (default): always on.
    :param t_fade: linear fade-out of the residual over ``[t_off, t_off + t_fade]`` (s), >= 0.
    """

    def __init__(
        self,
        env: gym.Env,
        base_policy: Any,
        scale: float | tuple[float, float] = 20.0,
        append_base_action: bool = False,
        t_off: float | None = None,
        t_fade: float = 0.0,
    ):
        gym.utils.RecordConstructorArgs.__init__(
            self,
            base_policy=base_policy,
            scale=scale,
            append_base_action=append_base_action,
            t_off=t_off,
            t_fade=t_fade,
        )
        gym.Wrapper.__init__(self, env)
        _residual_settings(self, base_policy, scale, append_base_action=append_base_action, t_off=t_off, t_fade=t_fade)
        self.u_max = np.asarray(_params(env).u_max, dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        if self.append_base_action:
            low, high = env.observation_space.low, env.observation_space.high
            self.observation_space = spaces.Box(
                np.concatenate([low, -np.ones(2, np.float32)]),
                np.concatenate([high, np.ones(2, np.float32)]),
                dtype=np.float32,
            )
        self._state: Any = None
        self._u_base = np.zeros(2)
        self._t = 0.0

    def _update_base(self, obs: np.ndarray, episode_start: bool) -> np.ndarray:
        u, self._state = base_control(self.base_policy, obs[None], self._state, np.array([episode_start]), self.u_max)
        self._u_base = u[0]
        self._t = float(obs[OBS_INDEX["t"]])
        if self.append_base_action:
            a_base = np.clip(self._u_base / self.u_max, -1.0, 1.0).astype(np.float32)
            return np.concatenate([obs, a_base])
        return obs

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._state = None
        return self._update_base(obs, True), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"residual action must be 2 finite numbers in [-1, 1], got {action!r}")
        gate = residual_gate(self._t, self.t_off, self.t_fade)
        env_action = residual_control(self._u_base, a, self.scale, self.u_max, gate)
        u_base = self._u_base
        obs, reward, terminated, truncated, info = self.env.step(env_action)
        info["u_base"], info["residual_gate"] = u_base, float(gate)
        return self._update_base(obs, False), reward, terminated, truncated, info


class MultiScaleObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Observation ``-> multiscale_features(obs)``: ``tanh(e_i/s)`` for each scale, bounded reference
    and time features, then any extra trailing features (e.g. :class:`ResidualAction`'s base action).

    Errors span 1e-3 to 1e2 in this env; a single linear scale (or VecNormalize's running std) hides
    the small ones, which decide the precision bands after the settling time.

    :param env: a chained-form tracking env, possibly wrapped (extra trailing features pass through).
    :param scales: the error scales ``s`` (> 0).
    """

    def __init__(self, env: gym.Env, scales: tuple[float, ...] = MULTISCALE_SCALES):
        gym.utils.RecordConstructorArgs.__init__(self, scales=scales)
        gym.ObservationWrapper.__init__(self, env)
        s = np.atleast_1d(np.asarray(scales, dtype=np.float64))
        if s.ndim != 1 or s.size == 0 or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"`scales` must be one or more finite numbers > 0, got {scales!r}")
        self.scales = tuple(float(v) for v in s)
        self.high = np.asarray(_params(env).observation_space.high, dtype=np.float64)
        n_extra = env.observation_space.shape[0] - OBS_DIM
        if n_extra < 0:
            raise ValueError(f"expected at least {OBS_DIM} observation features, got {env.observation_space.shape}")
        n_ref = OBS_DIM - 4
        low = np.concatenate([-np.ones(4 * s.size + n_ref), env.observation_space.low[OBS_DIM:]]).astype(np.float32)
        low[4 * s.size + n_ref - 1] = 0.0  # t >= 0
        high = np.concatenate([np.ones(4 * s.size + n_ref), env.observation_space.high[OBS_DIM:]]).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

    def observation(self, observation):
        return multiscale_features(observation, self.high, self.scales)


class PowerAction(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Agent action ``a`` in [-1, 1]^2 -> env action ``sig(a)^power`` (float64): same range, finer near 0.

    With ``power = 3``, ``a = 0.1`` is 1e-3 of ``u_max`` (2.5 in u2 at the default 2500) and
    ``a = 1`` still reaches ``u_max``; exploration noise near 0 shrinks accordingly.

    :param env: a chained-form tracking env (possibly wrapped) with actions in [-1, 1]^2.
    :param power: the exponent, >= 1.
    """

    def __init__(self, env: gym.Env, power: float = 3.0):
        gym.utils.RecordConstructorArgs.__init__(self, power=power)
        gym.ActionWrapper.__init__(self, env)
        if not (np.isfinite(power) and power >= 1):
            raise ValueError(f"`power` must be finite and >= 1, got {power!r}")
        self.power = float(power)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def action(self, action):
        return power_action(action, self.power)


# -- the same transforms on a batched vector env -----------------------------------------------------
def autoresets_in_same_step(env) -> bool:
    """Whether the vector env ``env`` declares ``autoreset_mode`` SameStep in its metadata."""
    from gymnasium.vector import AutoresetMode

    try:
        return AutoresetMode(env.metadata.get("autoreset_mode")) == AutoresetMode.SAME_STEP
    except ValueError:
        return False


def _same_step(env) -> None:
    mode = env.metadata.get("autoreset_mode")
    if not autoresets_in_same_step(env):
        raise ValueError(
            f"the vector env must use autoreset_mode='SameStep' (an env that ends is reset in the same step, "
            f"its last observation in info['final_obs']), got {mode!r}"
        )


def _map_final_obs(info: dict, done: np.ndarray, fn) -> dict:
    """``info`` with ``fn(rows (k, d), index (k,)) -> (k, d')`` applied to the final observations of ``done``."""
    if not done.any() or "final_obs" not in info:
        return info
    idx = np.flatnonzero(done)
    rows = fn(np.stack([np.asarray(info["final_obs"][i]) for i in idx]), idx)
    final_obs = np.full(len(done), None, dtype=object)
    for j, i in enumerate(idx):
        final_obs[i] = rows[j]
    return {**info, "final_obs": final_obs}


class VectorResidualAction(gym.vector.VectorWrapper):
    """:class:`ResidualAction` on a batched vector env: ``u = clip(u_base(obs) + g(t) scale a, +-u_max)``
    for all envs at once, the base policy called once per vector step on the whole batch.

    Same arithmetic as :class:`ResidualAction` row by row (float32 observation into the base
    policy, float64 composition), so env ``i`` of a vector env seeded ``seed + i`` follows the same
    trajectory as a single wrapped env seeded ``seed + i`` given the same residual actions. The
    base policy's memory rows are reset for the envs that end (``SameStep`` autoreset: the step's
    observation of an ended env is its reset observation). ``info["final_obs"]`` rows gain the base
    action of the last observation (computed from the memory before the reset).

    ``info`` gains ``u_base`` ``(N, 2)`` and ``residual_gate`` ``(N,)``.

    :param env: a ``VectorEnv`` over the chained-form tracking env with ``autoreset_mode="SameStep"``
        (e.g. ``ChainedTrackingVectorEnv(n, autoreset_mode="SameStep")``), raw observations.
    :param base_policy: a batched policy with ``control()`` or ``predict()`` (see :func:`base_control`).
    :param scale: as :class:`ResidualAction`.
    :param append_base_action: as :class:`ResidualAction`.
    :param t_off: as :class:`ResidualAction`.
    :param t_fade: as :class:`ResidualAction`.
    """

    def __init__(
        self,
        env,
        base_policy: Any,
        scale: float | tuple[float, float] = 20.0,
        append_base_action: bool = False,
        t_off: float | None = None,
        t_fade: float = 0.0,
    ):
        super().__init__(env)
        _same_step(env)
        _residual_settings(self, base_policy, scale, append_base_action=append_base_action, t_off=t_off, t_fade=t_fade)
        self.u_max = np.asarray(env.unwrapped.u_max, dtype=np.float64)
        n = self.num_envs
        self.single_action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)
        if self.append_base_action:
            so = env.single_observation_space
            self.single_observation_space = spaces.Box(
                np.concatenate([so.low, -np.ones(2, np.float32)]),
                np.concatenate([so.high, np.ones(2, np.float32)]),
                dtype=np.float32,
            )
            self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self._state: Any = None
        self._u_base = np.zeros((n, 2))
        self._t = np.zeros(n)

    def _augment(self, obs: np.ndarray, u_base: np.ndarray) -> np.ndarray:
        if not self.append_base_action:
            return obs
        a_base = np.clip(u_base / self.u_max, -1.0, 1.0).astype(np.float32)
        return np.concatenate([obs, a_base], axis=-1)

    def _update_base(self, obs: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        self._u_base, self._state = base_control(self.base_policy, obs, self._state, episode_start, self.u_max)
        self._t = np.asarray(obs[:, OBS_INDEX["t"]], dtype=np.float64)
        return self._augment(obs, self._u_base)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._state = None
        return self._update_base(obs, np.ones(self.num_envs, dtype=bool)), info

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 2) or not np.all(np.isfinite(a)):
            raise ValueError(
                f"residual actions must be finite numbers in [-1, 1] of shape ({self.num_envs}, 2), got shape {a.shape}"
            )
        gate = residual_gate(self._t, self.t_off, self.t_fade)
        u_base, state_before = self._u_base, self._state
        obs, reward, terminated, truncated, info = self.env.step(
            residual_control(u_base, a, self.scale, self.u_max, gate)
        )
        done = np.asarray(terminated | truncated)

        def final_rows(rows, idx):
            mem = None if state_before is None else np.asarray(state_before)[idx]
            u, _ = base_control(self.base_policy, rows, mem, np.zeros(len(idx), dtype=bool), self.u_max)
            return self._augment(rows, u)

        info = _map_final_obs(info, done, final_rows)
        info = {**info, "u_base": u_base, "residual_gate": gate}
        return self._update_base(obs, done), reward, terminated, truncated, info


class VectorMultiScaleObservation(gym.vector.VectorWrapper):
    """:class:`MultiScaleObservation` on a batched ``SameStep`` vector env (the final observations too).

    :param env: a ``VectorEnv`` over the chained-form tracking env (possibly with
        :class:`VectorResidualAction`'s extra features), ``autoreset_mode="SameStep"``.
    :param scales: the error scales ``s`` (> 0).
    """

    def __init__(self, env, scales: tuple[float, ...] = MULTISCALE_SCALES):
        super().__init__(env)
        _same_step(env)
        s = np.atleast_1d(np.asarray(scales, dtype=np.float64))
        if s.ndim != 1 or s.size == 0 or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"`scales` must be one or more finite numbers > 0, got {scales!r}")
        self.scales = tuple(float(v) for v in s)
        self.high = np.asarray(env.unwrapped.single_observation_space.high, dtype=np.float64)
        so = env.single_observation_space
        n_extra = so.shape[0] - OBS_DIM
        if n_extra < 0:
            raise ValueError(f"expected at least {OBS_DIM} observation features, got {so.shape}")
        n_ref = OBS_DIM - 4
        low = np.concatenate([-np.ones(4 * s.size + n_ref), so.low[OBS_DIM:]]).astype(np.float32)
        low[4 * s.size + n_ref - 1] = 0.0
        high = np.concatenate([np.ones(4 * s.size + n_ref), so.high[OBS_DIM:]]).astype(np.float32)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)

    def _features(self, obs):
        return multiscale_features(obs, self.high, self.scales)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._features(obs), info

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        info = _map_final_obs(info, np.asarray(terminated | truncated), lambda rows, idx: self._features(rows))
        return self._features(obs), reward, terminated, truncated, info
