"""Stable-Baselines3 on the native vector env: :class:`GymnasiumVecEnvToSB3`.

SB3 trains on its own ``VecEnv`` API, not on a ``gymnasium.vector.VectorEnv`` (SB3 issue #1608):
``reset()`` returns the observations only, ``step`` returns ``obs, rewards, dones, infos`` with one
info dict per env, and an env that ends is reset in the same step, its last observation in
``infos[i]["terminal_observation"]`` and time-limit endings flagged by
``infos[i]["TimeLimit.truncated"]``. That is exactly Gymnasium's ``SameStep`` autoreset, so the
adapter runs :class:`chained_env.ChainedTrackingVectorEnv` with ``autoreset_mode="SameStep"`` and
only translates::

    from stable_baselines3 import PPO
    from chained_env.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env(num_envs=64, seed=0)              # any EnvParams keyword too
    PPO("MlpPolicy", venv).learn(100_000)

The per-env physics runs as one numpy batch instead of ``num_envs`` Python envs (``DummyVecEnv``).
SB3 is the optional ``train`` extra: this module imports it, ``chained_env`` itself never does.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled
from gymnasium.vector import VectorEnv

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise DependencyNotInstalled(
        'chained_env.sb3 needs Stable-Baselines3: pip install "chained-env[train]"'
    ) from err

from .model import REASONS
from .vector_env import ChainedTrackingVectorEnv
from .wrappers import autoresets_in_same_step

__all__ = ["GymnasiumVecEnvToSB3", "make_sb3_vec_env"]


class GymnasiumVecEnvToSB3(VecEnv):
    """An SB3 ``VecEnv`` over a Gymnasium ``VectorEnv`` with ``SameStep`` autoreset.

    :param venv: the vector env; its ``metadata["autoreset_mode"]`` must be ``SameStep`` (the only
        mode whose step returns what SB3 expects: the reset observation of an env that ended).
    :param info_keys: keys of the vector env's batched ``info`` copied into each env's info dict, each
        value as the scalar env gives it (``termination_reason`` a name)
        (e.g. ``("termination_reason", "e")``). Default none: building thousands of small dicts per
        step is what costs, and SB3 itself reads only the two keys the adapter always sets.

    Attributes are shared by all envs of one batched env, so :meth:`get_attr` returns the vector
    env's attribute once per index, and :meth:`set_attr` refuses to set it for some envs only.
    """

    def __init__(self, venv: VectorEnv, info_keys: Iterable[str] = ()):
        mode = venv.metadata.get("autoreset_mode")
        if not autoresets_in_same_step(venv):
            raise ValueError(
                f"the vector env must use autoreset_mode='SameStep' (SB3's semantics), got {mode!r}; "
                "build it with autoreset_mode='SameStep' or use make_sb3_vec_env"
            )
        self.venv = venv
        self.info_keys = tuple(info_keys)
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    # -- VecEnv API ------------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        if seeds is not None and any(s is None for s in seeds):
            raise ValueError(f"seed either all envs or none, got seeds {seeds}")
        options = self._options[0] if all(o == self._options[0] for o in self._options) else None
        if options is None:
            raise ValueError("per-env reset options differ; pass per-env arrays in one options dict instead")
        obs, info = self.venv.reset(seed=seeds, options=options or None)
        self.reset_infos = self._split(info, np.ones(self.num_envs, dtype=bool))
        self._reset_seeds()
        self._reset_options()
        return np.ascontiguousarray(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos = [{"TimeLimit.truncated": v} for v in (truncated & ~terminated).tolist()]
        for key in self.info_keys:
            for i, v in enumerate(info[key]):
                infos[i][key] = _one_env(key, v)
        if dones.any():
            final_obs = info["final_obs"]
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = final_obs[i]
        return np.ascontiguousarray(obs), rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        if sorted(set(self._indices(indices))) != list(range(self.num_envs)):
            raise ValueError(
                f"`{attr_name}` is shared by all {self.num_envs} envs of the batched env; "
                f"it cannot be set for indices {indices!r} only"
            )
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        # One batched env, no per-env Gymnasium wrappers: only the vector env's own wrappers count.
        env, wrapped = self.venv, False
        while env is not None and not wrapped:
            wrapped = isinstance(env, wrapper_class)
            env = getattr(env, "env", None)
        return [wrapped for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]

    # -- helpers ---------------------------------------------------------------------------------
    def _split(self, info: dict[str, Any], present: np.ndarray) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key in self.info_keys:
            if key in info:
                for i in np.flatnonzero(present):
                    out[i][key] = _one_env(key, info[key][i])
        return out


def _one_env(key: str, value: Any) -> Any:
    """One env's info value, as the scalar env gives it (``termination_reason``: the name, not the
    vector env's code into :data:`chained_env.model.REASONS`)."""
    return REASONS[int(value)] if key == "termination_reason" else value


def make_sb3_vec_env(num_envs: int = 8, seed: int | None = None, info_keys: Iterable[str] = (), **kwargs: Any):
    """A :class:`GymnasiumVecEnvToSB3` over ``ChainedTrackingVectorEnv(num_envs, autoreset_mode="SameStep", **kwargs)``.

    :param num_envs: envs in the batch, >= 1.
    :param seed: if given, env ``i`` is seeded with ``seed + i`` at the first reset (SB3's convention).
    :param info_keys: see :class:`GymnasiumVecEnvToSB3`.
    :param kwargs: ``preset``, ``backend`` or any :class:`chained_env.EnvParams` field.
    """
    venv = GymnasiumVecEnvToSB3(ChainedTrackingVectorEnv(num_envs, autoreset_mode="SameStep", **kwargs), info_keys)
    if seed is not None:
        venv.seed(seed)
    return venv
