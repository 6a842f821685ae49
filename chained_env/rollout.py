"""Batched episodes of any policy on the native vector env: the one closed-loop runner.

:func:`run_episodes` steps ``n`` envs of one :class:`~chained_env.vector_env.ChainedTrackingVectorEnv`
(autoreset disabled) with one ``predict`` per control period for all of them, until every episode
has ended, and returns the trajectories as NaN-padded arrays. Any object with SB3's
``predict(obs, state, episode_start, deterministic) -> (action, state)`` works: every controller of
``baselines``, an SB3 model, a loaded residual policy. Memory (``state``) is threaded through, and
``episode_start`` is true on the first step only, as in SB3's ``evaluate_policy``.
:func:`run_episodes_together` runs several vector envs (of one number of steps) in one lockstep:
one ``predict`` per period on all their rows (``train.evaluate`` runs several scenarios so).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from .model import REASONS
from .vector_env import ChainedTrackingVectorEnv

__all__ = ["Episodes", "run_episodes", "run_episodes_together"]

_FIELDS = ("t", "x", "x_ref", "e", "u", "rewards")
_REASON_NAMES = np.array(REASONS, dtype=object)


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
    return run_episodes_together(policy, [env], [seed], [options], deterministic, record)[0]


def run_episodes_together(
    policy: Any,
    envs: list[ChainedTrackingVectorEnv],
    seeds: list[int | list[int] | None] | None = None,
    options: list[dict[str, Any] | None] | None = None,
    deterministic: bool = True,
    record: tuple[str, ...] = _FIELDS,
) -> list[Episodes]:
    """:func:`run_episodes` of several vector envs in one lockstep: one ``predict`` per control
    period on the observations of all their envs, stacked in order (env ``j``'s rows after those
    of the envs before it), the actions split back. The envs may differ in anything but their
    number of steps (their ``n_steps``). A policy whose rows are independent (every controller
    here, :class:`train.evaluate.PolicyGroup`) gives each env's episodes the bits it gives them
    in :func:`run_episodes` alone. An env whose episodes have all ended is held (stepped, its
    outputs unused) until every env's have. Returns one :class:`Episodes` per env.

    :param seeds: per env, what :func:`run_episodes` takes as ``seed`` (default: ``None`` each).
    :param options: per env, its reset options (default: ``None`` each).
    """
    unknown = sorted(set(record) - set(_FIELDS))
    if unknown:
        raise ValueError(f"`record` entries must be among {_FIELDS}, got {unknown}")
    envs = list(envs)
    if not envs:
        raise ValueError("`envs` must hold at least one vector env")
    if len({id(env.unwrapped) for env in envs}) != len(envs):
        raise ValueError("`envs` must be distinct vector envs (one env given twice would be stepped twice a period)")
    seeds = [None] * len(envs) if seeds is None else list(seeds)
    options = [None] * len(envs) if options is None else list(options)
    if len(seeds) != len(envs) or len(options) != len(envs):
        raise ValueError(f"`seeds` and `options` must have one entry per env ({len(envs)}), "
                         f"got {len(seeds)} and {len(options)}")
    for env in envs:
        mode = env.metadata.get("autoreset_mode")
        if getattr(mode, "value", mode) != "Disabled":
            raise ValueError(f"run_episodes needs a vector env with autoreset_mode='Disabled', got {mode!r}")
    steps = envs[0].unwrapped.n_steps
    if any(env.unwrapped.n_steps != steps for env in envs):
        raise ValueError(f"envs run together must have one number of steps, got {[e.unwrapped.n_steps for e in envs]}")
    runs, obs = [], []
    for env, seed, opts in zip(envs, seeds, options):
        n = env.num_envs
        shapes = {"t": (n, steps + 1), "x": (n, steps + 1, 4), "x_ref": (n, steps + 1, 4), "e": (n, steps + 1, 4),
                  "u": (n, steps, 2), "rewards": (n, steps)}
        rec = {name: np.full(shapes[name], np.nan) for name in record}
        o, info = env.reset(seed=seed, options=opts)
        for name in set(record) & {"t", "x", "x_ref", "e"}:
            rec[name][:, 0] = info[name]
        runs.append(_Run(env, n, rec, steps))
        obs.append(o)
    with warnings.catch_warnings():
        # Ended envs are held until all have ended (chained_env.core.post_end_outputs); their outputs
        # are masked below, so the env's warning about stepping them is not for this loop's caller.
        warnings.filterwarnings("ignore", message=r".*step\(\) called after the episode ended")
        _run(policy, runs, steps, obs, deterministic)
    return [run.episodes() for run in runs]


class _Run:
    """One env's records and episode bookkeeping in :func:`_run`."""

    def __init__(self, env, n: int, rec: dict[str, np.ndarray], steps: int):
        self.env, self.n, self.rec = env, n, rec
        self.length = np.full(n, steps)
        self.alive = np.ones(n, dtype=bool)
        self.terminated = np.zeros(n, dtype=bool)
        self.reason = np.full(n, "", dtype=object)

    def step(self, action: np.ndarray, k: int):
        """Step the env with its rows' ``action``; record; returns the observations."""
        obs, r, term, trunc, info = self.env.step(action)
        alive = self.alive
        rows = slice(None) if alive.all() else alive.copy()  # (every row alive: a plain copy)
        for name, v in self.rec.items():
            if name == "rewards":
                v[rows, k] = r[rows]
            elif name == "u":
                v[rows, k] = info["u"][rows]
            else:
                v[rows, k + 1] = info[name][rows]
        ended = alive & (term | trunc)
        new_term = alive & term
        self.terminated |= new_term
        self.reason[new_term] = _REASON_NAMES[info["termination_reason"][new_term]]  # (the vector env gives codes)
        self.length[ended] = k + 1
        alive &= ~ended
        return obs

    def episodes(self) -> Episodes:
        return Episodes(**{name: self.rec.get(name) for name in _FIELDS}, length=self.length,
                        terminated=self.terminated, termination_reason=self.reason)


def _run(policy, runs: list[_Run], steps: int, obs: list[np.ndarray], deterministic: bool) -> None:
    sizes = [run.n for run in runs]
    total = sum(sizes)
    bounds = np.cumsum([0, *sizes]).tolist()
    state, starts = None, np.ones(total, dtype=bool)
    for k in range(steps):
        batch = obs[0] if len(runs) == 1 else np.concatenate(obs)
        action, state = policy.predict(batch, state, starts, deterministic)
        starts = np.zeros(total, dtype=bool)
        action = np.asarray(action, dtype=np.float64).reshape(total, 2)
        obs = [run.step(action[a:b], k) for run, a, b in zip(runs, bounds, bounds[1:])]
        if not any(run.alive.any() for run in runs):
            break
