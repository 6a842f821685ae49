"""``ChainedTrackingVectorEnv``: n chained-form tracking envs stepped as one batch.

The same :class:`chained_env.core.TrackingCore` as the scalar env, with batch shape ``(n,)``: no
second copy of the equations. Registered as the ``vector_entry_point`` of both ids::

    envs = gym.make_vec("ChainedTracking-v0", num_envs=256, vectorization_mode="vector_entry_point")

Seeding follows :class:`gymnasium.vector.SyncVectorEnv`: ``reset(seed=s)`` seeds env ``i`` with
``s + i`` (or ``seed`` may be a list), and each env draws from its own generator, so the vector env
equals ``n`` scalar envs seeded alike, step for step (observation noise included).

Autoreset (``autoreset_mode``): ``"NextStep"`` (Gymnasium's default; the step after an episode ends
resets that env and returns reward 0, ``terminated = truncated = False``), ``"SameStep"`` (the
reset observation is returned in the ending step itself, with ``info["final_obs"]`` and
``info["final_info"]``), or ``"Disabled"`` (reset through ``reset(options={"reset_mask": mask})``).

``autoreset_mode`` is also an attribute (as on Gymnasium's ``SyncVectorEnv``; TorchRL reads it).

``info`` holds numbers only, one dtype per key in every env and step (so other libraries can stack
it: TorchRL's info reader, skrl): ``t`` float64 ``(n,)``; ``x``, ``x_ref``, ``e`` float64 ``(n, 4)``;
``u``, ``d`` float64 ``(n, 2)``; ``termination_reason`` int8 ``(n,)``, a code into
:data:`chained_env.REASONS` (``0``: not terminated, ``1``: ``"error_bound"``, ``2``: ``"non_finite"``;
the scalar env gives the string itself); each with its ``_key`` mask, as Gymnasium's vector envs do.

Misuse: ``step()`` before every env has been reset raises ``gymnasium.error.ResetNeeded``. With
``Disabled``, an env stepped after its episode ended (and not reset) does not advance: it returns
its terminal observation, flags and info again with reward -1 (cost 1), as the scalar env does
(:func:`chained_env.core.post_end_outputs`), with one warning per vector env.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import logger, spaces
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .core import POST_END_WARNING, TrackingCore, _Recycler, check_action, post_end_outputs
from .params import PRESETS, EnvParams

__all__ = ["ChainedTrackingVectorEnv"]

_INFO_KEYS = ("t", "x", "x_ref", "e", "u", "d", "termination_reason")
_INFO_KEY_SET = frozenset(_INFO_KEYS)


_MASK_KEYS = tuple(f"_{k}" for k in _INFO_KEYS)


def _mask_block(n: int):
    """All-true masks for every info key, as ``({"_t": mask, ...}, owners)`` for :class:`_Recycler`
    (the masks are the owners: a caller holding one keeps the set from being reused)."""
    masks = tuple(np.ones((len(_INFO_KEYS), n), dtype=bool))
    return dict(zip(_MASK_KEYS, masks)), masks


class ChainedTrackingVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`chained_env.ChainedTrackingEnv` in one numpy batch.

    :param num_envs: number of envs, >= 1.
    :param preset: ``"default"`` (``ChainedTracking-v0``) or ``"paper"``.
    :param autoreset_mode: ``"NextStep"``, ``"SameStep"``, ``"Disabled"`` or an ``AutoresetMode``.
    :param render_mode: only ``None`` (render a scalar env instead).
    :param backend: ``"auto"`` (numba when installed, else numpy), ``"numba"`` or ``"numpy"``: how
        the batched step runs (:mod:`chained_env._fused`); the numbers are bitwise the same.
    :param kwargs: any :class:`chained_env.EnvParams` field.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        preset: str = "default",
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        backend: str = "auto",
        **kwargs: Any,
    ):
        if not (isinstance(num_envs, (int, np.integer)) and num_envs >= 1):
            raise ValueError(f"`num_envs` must be an int >= 1, got {num_envs!r}")
        if preset not in PRESETS:
            raise ValueError(f"`preset` must be one of {sorted(PRESETS)}, got {preset!r}")
        if render_mode is not None:
            raise ValueError("the vector env does not render; use a scalar env with render_mode")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(
                f"`autoreset_mode` must be one of {[m.value for m in AutoresetMode]}, got {autoreset_mode!r}"
            ) from None
        self.params = EnvParams.from_kwargs(**{**PRESETS[preset], **kwargs})
        self.num_envs = int(num_envs)
        self.render_mode = None
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode  # (as Gymnasium's SyncVectorEnv has it: libraries read the attribute)
        self._mode = mode
        self._core = core = TrackingCore(self.params, (self.num_envs,), backend)
        self.reference = core.reference
        self.disturbance_bounds = core.disturbance_bounds
        self.dt = self.params.dt
        self.u_max = core.u_max
        self.n_steps = core.n_steps
        self.single_observation_space = spaces.Box(core.obs_low, core.obs_high, dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: tuple[np.random.Generator, ...] | None = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)  # NextStep: the envs this step resets
        self._reset_next = np.zeros(0, dtype=np.int64)  # (their indices)
        self._never_reset = np.ones(self.num_envs, dtype=bool)
        self._masks = _Recycler(functools.partial(_mask_block, self.num_envs))
        self._started = False  # every env reset at least once: step() may run
        self._ended = np.zeros(self.num_envs, dtype=bool)  # Disabled: envs whose episode ended, not reset
        self._any_ended = False
        self._final = None  # Disabled: (obs, terminated, truncated, info) of each env's ending step
        self._warned_post_end = False

    def _seed(self, seed) -> None:
        if seed is None:
            if self._rngs is None:
                ss = np.random.SeedSequence()
                self._rngs = tuple(np.random.Generator(np.random.PCG64(s)) for s in ss.spawn(self.num_envs))
            return
        if isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"`seed` list must have num_envs = {self.num_envs} entries, got {len(seeds)}")
        from gymnasium.utils import seeding

        self._rngs = tuple(seeding.np_random(s)[0] for s in seeds)

    @property
    def np_random_generators(self) -> tuple[np.random.Generator, ...]:
        """The per-env generators (env ``i`` draws only from ``[i]``); a tuple, replaced as a whole
        by ``reset(seed=...)`` (the compiled resets keep their state addresses while it lives)."""
        if self._rngs is None:
            self._seed(None)
        return self._rngs

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Reset all envs (or those in ``options["reset_mask"]``); ``options`` as the scalar env's.

        ``x0``/``e0`` may be given per env as arrays of shape ``(num_envs, 4)``.
        """
        n = self.num_envs
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"reset `options` must be a dict or None, got {type(options).__name__}")
        options = {} if options is None else dict(options)
        mask = options.pop("reset_mask", None)
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != (n,) or m.dtype.kind not in "bui":
                raise ValueError(f"reset option `reset_mask` must be {n} booleans (one per env), got {mask!r:.80}")
            mask = m.astype(bool)
        rows = np.arange(n) if mask is None else np.flatnonzero(mask)
        if not len(rows) and self._never_reset.all():
            raise ValueError(
                "reset option `reset_mask` selects no env, and no env has been reset yet: the first reset must "
                "reset at least one env (call reset() without a mask)"
            )
        per_env = {}
        for k, v in options.items():
            if np.ndim(v) == 2:
                try:
                    per_env[k] = np.asarray(v, dtype=np.float64)
                except (TypeError, ValueError):
                    per_env[k] = None
                if per_env[k] is None or per_env[k].shape != (n, 4):
                    raise ValueError(f"reset option `{k}` given per env must have shape ({n}, 4), got {v!r:.80}")
        self._seed(seed)
        rngs = self.np_random_generators
        if not len(rows):
            pass  # (an all-false reset_mask: nothing to reset)
        elif per_env:
            for i in rows:
                opts = {**options, **{k: v[i] for k, v in per_env.items()}}
                self._core.reset_rows([i], rngs, opts)
        else:
            self._core.reset_rows(rows, rngs, options or None)
        self._autoreset[rows] = False
        self._reset_next = np.flatnonzero(self._autoreset)
        self._never_reset[rows] = False
        self._started = not self._never_reset.any()
        self._ended[rows] = False
        self._any_ended = bool(self._ended.any())
        obs, info = self._core.observe(rngs)  # (with u = 0, d now, termination_reason "")
        return obs, self._with_masks(info)

    def step(self, actions):
        if not self._started:
            raise ResetNeeded(
                "Call reset() before step()"
                + (f" (envs {np.flatnonzero(self._never_reset).tolist()} have never been reset)" if self._rngs else "")
            )
        core, rngs = self._core, self.np_random_generators
        if self._any_ended:
            return self._step_post_end(actions)
        if self._mode == AutoresetMode.NEXT_STEP and len(self._reset_next):
            # Envs that ended last step are reset by this step instead of advanced (as SyncVectorEnv):
            # reset them first, then one batched step that holds them (active = False) observes them.
            core.reset_rows(self._reset_next, rngs)
            # Held envs report reward 0, no flags, u = 0 (TrackingCore.step, both backends).
            obs, reward, terminated, truncated, info = core.step(actions, rngs, active=~self._autoreset)
        else:
            obs, reward, terminated, truncated, info = core.step(actions, rngs)
        done = terminated | truncated
        if self._mode == AutoresetMode.NEXT_STEP:
            self._autoreset, self._reset_next = done, core.done_rows
        elif self._mode == AutoresetMode.SAME_STEP and done.any():
            ended = np.flatnonzero(done)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in ended:
                final_obs[i] = obs[i].copy()
            final_info = self._with_masks({k: v.copy() for k, v in info.items()}, done)
            core.reset_rows(ended, rngs)
            r_obs, r_info = core.observe_rows(ended, rngs)
            obs[ended] = r_obs
            for k in ("t", "x", "x_ref", "e"):
                info[k][ended] = r_info[k]
            info.update(final_obs=final_obs, _final_obs=done.copy(), final_info=final_info, _final_info=done.copy())
        elif self._mode == AutoresetMode.DISABLED and done.any():
            self._record_ends(done, (obs, terminated, truncated, info))
        return obs, reward, terminated, truncated, self._with_masks(info)

    def _record_ends(self, new: np.ndarray, out: tuple) -> None:
        """Disabled autoreset: keep the outputs of the envs ``new`` (a mask) whose episode just ended."""
        obs, terminated, truncated, info = out
        if self._final is None:
            self._final = (obs.copy(), terminated.copy(), truncated.copy(), {k: v.copy() for k, v in info.items()})
        else:
            f_obs, f_term, f_trunc, f_info = self._final
            f_obs[new], f_term[new], f_trunc[new] = obs[new], terminated[new], truncated[new]
            for k, v in info.items():
                f_info[k][new] = v[new]
        self._ended |= new
        self._any_ended = True

    def _step_post_end(self, actions):
        """Disabled autoreset with some envs ended and not reset: those are held (no advance, no
        draw) and report their terminal outputs with reward -1 (:func:`chained_env.core.post_end_outputs`)."""
        check_action(actions, (self.num_envs,))
        if not self._warned_post_end:
            self._warned_post_end = True
            logger.warn(POST_END_WARNING)
        ended, rngs = self._ended, self.np_random_generators
        out = self._core.step(actions, rngs, active=~ended, noise_rows=np.flatnonzero(~ended))
        obs, reward, terminated, truncated, info = post_end_outputs(self._final, out, np.flatnonzero(ended))
        new = (terminated | truncated) & ~ended
        if new.any():
            self._record_ends(new, (obs, terminated, truncated, info))
        return obs, reward, terminated, truncated, self._with_masks(info)

    def _with_masks(self, info: dict[str, Any], present: np.ndarray | None = None) -> dict[str, Any]:
        keys = _INFO_KEYS if info.keys() >= _INFO_KEY_SET else [k for k in _INFO_KEYS if k in info]
        # One block, a row per key (separate memory, so the masks are independent arrays); the
        # all-true block comes from a pool: reused once nothing refers to it (fresh memory costs
        # page faults on every step).
        if present is None and len(keys) == len(_INFO_KEYS):
            info.update(self._masks.take())
            return info
        if present is None:
            masks = np.ones((len(keys), self.num_envs), dtype=bool)
        else:
            masks = np.tile(present, (len(keys), 1))
        for k, m in zip(keys, masks):
            info[f"_{k}"] = m
        return info

    def close_extras(self, **kwargs: Any) -> None:
        pass
