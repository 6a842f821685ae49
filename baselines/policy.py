"""The policy protocol shared by every controller in :mod:`baselines`.

A controller is a *policy*: a function of the observation (layout ``chained_env.OBS_NAMES``),
its own gains, and the facts an env declares (``dt``, ``u_max``, disturbance bounds, reference),
never of the env's internal state or of the true disturbance. :meth:`ChainedPolicy.predict` has
SB3's signature, so ``stable_baselines3.common.evaluation.evaluate_policy(policy, env)`` scores a
controller exactly like a trained agent. Memory, where a controller needs it, travels through
``state`` and ``episode_start`` as in SB3's recurrent policies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from chained_env import OBS_INDEX, OBS_NAMES
from chained_env.references import Reference

__all__ = [
    "ChainedPolicy", "EnvFacts", "as_observation", "bounded_facts", "check_actions_finite", "check_episode_start",
    "env_facts", "sig", "unpack_obs",
]

OBS_DIM = len(OBS_NAMES)


def sig(z: np.ndarray, p: float) -> np.ndarray:
    """``sig(z)^p = sign(z) |z|^p`` (the paper's floor-ceil bracket). Never ``z ** p``.

    The powers the laws use are exact IEEE operations: ``sqrt`` for 1/2, products for 2 and 3
    (numpy's ``|z| ** 3`` goes through a vectorised ``pow`` whose last bit depends on the CPU's
    instruction set). So the result is the same on every machine, for floats and arrays, in numpy
    and compiled (:mod:`baselines.fixed_time`'s numba loop). Other powers use ``** p``.
    """
    a = np.abs(z)
    if p == 0.5:
        m = np.sqrt(a)
    elif p == 2:
        m = a * a
    elif p == 3:
        m = a * a * a
    else:
        m = a**p
    return np.sign(z) * m


def as_observation(observation) -> np.ndarray:
    """``observation`` as float64 ``(9+,)`` or ``(N, 9+)``; ``TypeError`` for non-real dtypes
    (complex, bool, str, object), ``ValueError`` for other shapes. Messages name the observation."""
    try:
        obs = np.asarray(observation)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"observation must be an array of real numbers, got {type(observation).__name__} ({exc})") from None
    if obs.dtype.kind not in "fiu":
        raise TypeError(f"observation must hold real numbers (a float or int array), got dtype {obs.dtype}")
    if obs.ndim not in (1, 2) or obs.shape[-1] < OBS_DIM:
        raise ValueError(
            f"observation must have shape ({OBS_DIM},) or (N, {OBS_DIM}) (extra trailing features "
            f"are ignored), got {obs.shape}"
        )
    return obs.astype(np.float64, copy=False)


def check_episode_start(episode_start, n: int) -> np.ndarray | None:
    """``episode_start`` as ``(n,)`` or ``(1,)`` booleans (``None`` passes); ``ValueError`` naming it otherwise."""
    if episode_start is None:
        return None
    try:
        start = np.atleast_1d(np.asarray(episode_start, dtype=bool))
    except (TypeError, ValueError):
        start = None
    if start is None or start.ndim != 1 or start.shape[0] not in (1, n):
        raise ValueError(
            f"`episode_start` must be None or {n} booleans (one per observation), got {episode_start!r:.80}"
        )
    return start


def check_actions_finite(a: np.ndarray, observation) -> None:
    """``ValueError`` naming the observation when a (clipped) action is NaN: the env never returns
    a non-finite observation, so a NaN one (or one far outside the observation box) is the caller's."""
    if np.isnan(a.sum()):
        rows = np.flatnonzero(np.isnan(a.reshape(-1, 2)).any(axis=1))
        raise ValueError(
            f"observation row(s) {rows[:8].tolist()} give a non-finite action: observations must be finite "
            "(and inside the env's observation box); got non-finite or overflowing entries"
        )


def unpack_obs(obs: np.ndarray) -> dict[str, np.ndarray]:
    """Named float64 views of a batch of observations ``(N, >= 9)``."""
    return {name: obs[..., i] for name, i in OBS_INDEX.items()}


@dataclass(frozen=True)
class EnvFacts:
    """What an env declares to a controller: nothing it could not know in practice."""

    dt: float
    u_max: tuple[float, float]
    disturbance_bounds: tuple[float, float]
    reference: Reference | None = None
    #: std of the sensor's noise on the observed errors (the env's declared ``obs_noise``).
    obs_noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


def env_facts(env: Any) -> EnvFacts:
    """Read the declared facts from a Gymnasium env (wrapped or not), a Gymnasium vector env, or an
    SB3 ``VecEnv`` (through ``get_attr``)."""
    if hasattr(env, "get_attr") and not hasattr(env, "unwrapped"):  # SB3 VecEnv
        params = env.get_attr("params", [0])[0]
        bounds = env.get_attr("disturbance_bounds", [0])[0]
        reference = env.get_attr("reference", [0])[0]
    else:
        base = env.unwrapped if hasattr(env, "unwrapped") else env
        if not hasattr(base, "params") and hasattr(env, "get_attr"):
            base = env  # a wrapped SB3 VecEnv
            params = env.get_attr("params", [0])[0]
            bounds = env.get_attr("disturbance_bounds", [0])[0]
            reference = env.get_attr("reference", [0])[0]
        else:
            params, bounds, reference = base.params, base.disturbance_bounds, base.reference
    return EnvFacts(float(params.dt), tuple(params.u_max), tuple(bounds), reference, tuple(params.obs_noise))


def bounded_facts(facts: EnvFacts) -> dict[str, Any]:
    """Constructor keywords of a controller that uses the declared bounds: ``u_max``, ``d1max``, ``d2max``."""
    d1, d2 = facts.disturbance_bounds
    return {"u_max": facts.u_max, "d1max": d1, "d2max": d2}


class ChainedPolicy:
    """Base class: subclasses implement :meth:`control` on a batch of observations.

    :param u_max: the env's physical action bound per input; actions are ``clip(u / u_max, -1, 1)``.
    """

    def __init__(self, u_max: float | tuple[float, float] = (1.0, 1.0)):
        u = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (2,))
        if not np.all(np.isfinite(u)) or np.any(u <= 0):
            raise ValueError(f"`u_max` must be finite and > 0, got {u_max!r}")
        self.u_max = u.copy()

    def control(
        self, obs: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None
    ) -> tuple[np.ndarray, Any]:
        """Physical control ``u (N, 2)`` (float64, unclipped) for observations ``obs (N, >= 9)``."""
        raise NotImplementedError

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``: normalised action(s) in [-1, 1] (float64) and the next state.

        :param observation: one observation ``(>= 9,)`` or a batch ``(N, >= 9)``.
        :param state: the controller's memory (``None`` for memoryless ones).
        :param episode_start: ``(N,)`` booleans; where true, memory is reset.
        :param deterministic: ignored (the controllers are deterministic).
        """
        obs = as_observation(observation)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        episode_start = check_episode_start(episode_start, obs.shape[0])
        u, state = self.control(obs, state, episode_start)
        a = np.clip(u / self.u_max, -1.0, 1.0)
        check_actions_finite(a, observation)
        return (a[0] if single else a), state

    @classmethod
    def for_env(cls, env: Any, **overrides: Any) -> "ChainedPolicy":
        """Build the controller from what ``env`` declares; keywords override."""
        return cls(**{**cls._from_facts(env_facts(env)), **overrides})

    @classmethod
    def _from_facts(cls, facts: EnvFacts) -> dict[str, Any]:
        return {"u_max": facts.u_max}
