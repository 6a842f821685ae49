"""Batched episodes of any policy on the native vector env: the one closed-loop runner.

:func:`run_episodes` steps ``n`` envs of one :class:`~chained_env.vector_env.ChainedTrackingVectorEnv`
(autoreset disabled) with one ``predict`` per control period for all of them, until every episode
has ended, and returns the trajectories as NaN-padded arrays. Any object with SB3's
``predict(obs, state, episode_start, deterministic) -> (action, state)`` works: every controller of
``baselines``, an SB3 model, a loaded residual policy. Memory (``state``) is threaded through, and
``episode_start`` is true on the first step only, as in SB3's ``evaluate_policy``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from .vector_env import ChainedTrackingVectorEnv

__all__ = ["Episodes", "run_episodes"]

_FIELDS = ("t", "x", "x_ref", "e", "u", "rewards")


@dataclass
class Episodes:
    """Trajectories of ``n`` episodes, padded with NaN after each one's end.

    ``t, x, x_ref, e``: the samples (reset, then after every step), shapes ``(n, steps+1)`` and
    ``(n, steps+1, 4)``; ``u`` (applied physical control) ``(n, steps, 2)``; ``rewards``
    ``(n, steps)``; ``length`` the number of steps of each episode; ``terminated`` and
    ``termination_reason`` per episode. Fields not asked for in ``record`` are ``None``.
    """

    t: np.ndarray | None
    x: np.ndarray | None
    x_ref: np.ndarray | None
    e: np.ndarray | None
    u: np.ndarray | None
    rewards: np.ndarray | None
    length: np.ndarray
    terminated: np.ndarray
    termination_reason: np.ndarray

    def episode(self, i: int) -> dict[str, Any]:
        """Episode ``i`` trimmed to its length (samples ``length + 1``, steps ``length``)."""
        m = int(self.length[i])
        out: dict[str, Any] = {"terminated": bool(self.terminated[i]), "termination_reason": self.termination_reason[i]}
        for name in _FIELDS:
            v = getattr(self, name)
            if v is not None:
                out[name] = v[i, : m + (name not in ("u", "rewards"))]
        return out


def run_episodes(
    policy: Any,
    env: ChainedTrackingVectorEnv,
    seed: int | list[int] | None = None,
    options: dict[str, Any] | None = None,
    deterministic: bool = True,
    record: tuple[str, ...] = _FIELDS,
) -> Episodes:
    """Run one episode in each of ``env``'s envs with ``policy``; return the trajectories.

    :param policy: anything with SB3's ``predict`` on batches of observations.
    :param env: a native vector env (wrapped or not) built with ``autoreset_mode="Disabled"``.
    :param seed: passed to ``env.reset`` (an int seeds env ``i`` with ``seed + i``; or a list).
    :param options: reset options (``x0``/``e0`` may be ``(n, 4)`` arrays, one row per env).
    :param deterministic: passed to ``predict``.
    :param record: which of ``t, x, x_ref, e, u, rewards`` to keep (memory: ``n * steps`` each).
    """
    unknown = sorted(set(record) - set(_FIELDS))
    if unknown:
        raise ValueError(f"`record` entries must be among {_FIELDS}, got {unknown}")
    mode = env.metadata.get("autoreset_mode")
    if getattr(mode, "value", mode) != "Disabled":
        raise ValueError(f"run_episodes needs a vector env with autoreset_mode='Disabled', got {mode!r}")
    n, steps = env.num_envs, env.unwrapped.n_steps
    shapes = {"t": (n, steps + 1), "x": (n, steps + 1, 4), "x_ref": (n, steps + 1, 4), "e": (n, steps + 1, 4),
              "u": (n, steps, 2), "rewards": (n, steps)}
    rec = {name: np.full(shapes[name], np.nan) for name in record}
    obs, info = env.reset(seed=seed, options=options)
    for name in set(record) & {"t", "x", "x_ref", "e"}:
        rec[name][:, 0] = info[name]
    state, starts = None, np.ones(n, dtype=bool)
    with warnings.catch_warnings():
        # Ended envs are held until all have ended (chained_env.core.post_end_outputs); their outputs
        # are masked below, so the env's warning about stepping them is not for this loop's caller.
        warnings.filterwarnings("ignore", message=r".*step\(\) called after the episode ended")
        return _run(policy, env, n, steps, obs, rec, state, starts, deterministic)


def _run(policy, env, n, steps, obs, rec, state, starts, deterministic) -> Episodes:
    length = np.full(n, steps)
    alive = np.ones(n, dtype=bool)
    terminated = np.zeros(n, dtype=bool)
    reason = np.full(n, None, dtype=object)
    for k in range(steps):
        action, state = policy.predict(obs, state, starts, deterministic)
        starts = np.zeros(n, dtype=bool)
        obs, r, term, trunc, info = env.step(np.asarray(action, dtype=np.float64).reshape(n, 2))
        rows = alive.copy()
        for name, v in rec.items():
            if name == "rewards":
                v[rows, k] = r[rows]
            elif name == "u":
                v[rows, k] = info["u"][rows]
            else:
                v[rows, k + 1] = info[name][rows]
        ended = alive & (term | trunc)
        new_term = alive & term
        terminated |= new_term
        reason[new_term] = info["termination_reason"][new_term]
        length[ended] = k + 1
        alive &= ~ended
        if not alive.any():
            break
    return Episodes(**{name: rec.get(name) for name in _FIELDS}, length=length, terminated=terminated,
                    termination_reason=reason)
