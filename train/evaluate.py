"""Batched rollouts of a policy on a scenario, their metrics, and aggregation with bootstrap CIs.

One scenario's seeds run as one batch on the native vector env (no autoreset): one ``predict`` per
control period for all episodes, whatever the policy (every controller of :mod:`baselines` and SB3's
``model.predict`` take batches). Episodes that end early are masked: their trajectories stop there.
The episodes are seeded exactly as ``gym.make(env_id, **kwargs).reset(seed=s)`` would be.

The fixed-time bound ``T`` (success, and the window after which residuals and chattering are
measured) is the paper's ``2 Ts`` = 5.06 s for every policy: a benchmark target, not a property of
the policy under test.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chained_env.metrics import METRICS, RolloutMetrics, summarize
from chained_env.rollout import run_episodes
from chained_env.scenarios import Scenario

__all__ = ["Episode", "benchmark_T", "rollout", "aggregate", "bootstrap_ci", "iqm", "TIME_METRICS"]

#: Metrics in seconds that are ``inf`` when the event never happens; aggregated censored at the horizon.
TIME_METRICS = ("settling_time", "settling_time_sigma1", "first_entry_time")


def benchmark_T() -> float:
    """``T = 2 Ts`` of eq. (15) with the paper's gains (5.06 s)."""
    from baselines.fixed_time import PAPER_GAINS, settling_times

    return settling_times(**PAPER_GAINS)[1]


@dataclass
class Episode:
    """One rollout: trajectories (``t (n+1,)``, ``x, x_ref, e (n+1, 4)``, ``u (n, 2)``, ``rewards (n,)``) and metrics."""

    policy: str
    scenario: str
    seed: int
    t: np.ndarray
    x: np.ndarray
    x_ref: np.ndarray
    e: np.ndarray
    u: np.ndarray
    rewards: np.ndarray
    terminated: bool
    termination_reason: str | None
    metrics: RolloutMetrics
    horizon: float = field(default=math.nan)
    policy_stats: dict[str, Any] | None = None
    """What the policy reports about this episode (``policy.episode_stats(i)`` where it has one, e.g.
    :class:`baselines.NonlinearMPC`'s solve times and fallback counts); not part of :meth:`row`."""

    def row(self) -> dict[str, Any]:
        """A flat record: policy, scenario, seed, termination reason and every metric."""
        return {
            "policy": self.policy, "scenario": self.scenario, "seed": self.seed,
            "termination_reason": self.termination_reason or "", **self.metrics.as_dict(),
        }


def rollout(
    make_policy: Callable[[Any], Any],
    scenario: Scenario,
    seeds,
    policy_name: str = "policy",
    T: float | None = None,
    deterministic: bool = True,
) -> list[Episode]:
    """Roll one episode per seed of ``scenario`` in one batch; return them with their metrics.

    :param make_policy: ``env -> policy`` (with SB3's ``predict``), called once with the vector env
        (so a controller reads that env's declared facts, e.g. ``FixedTimeExpert.for_env``).
    :param scenario: the scenario (env id and kwargs).
    :param seeds: reset seeds, one episode each (env ``i`` gets ``seeds[i]``).
    :param policy_name: label of the episodes.
    :param T: the fixed-time bound in s; ``None``: :func:`benchmark_T`.
    :param deterministic: passed to ``predict``.
    """
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    T = benchmark_T() if T is None else float(T)
    env = scenario.make_vec(n)
    try:
        policy = make_policy(env)
        p = env.unwrapped.params
        run = run_episodes(policy, env, seed=seeds, deterministic=deterministic)
        bounds = tuple(env.unwrapped.disturbance_bounds)
        stats_of = getattr(policy, "episode_stats", None)
    finally:
        env.close()
    episodes = []
    for i, s in enumerate(seeds):
        ep = run.episode(i)
        metrics = summarize(
            ep["t"], ep["e"], ep["u"], u_max=p.u_max, dt=p.dt, T=T, rewards=ep["rewards"],
            disturbance_bounds=bounds, terminated=ep["terminated"], horizon=p.horizon, e_max=p.e_max,
        )
        episodes.append(
            Episode(policy_name, scenario.name, s, ep["t"], ep["x"], ep["x_ref"], ep["e"], ep["u"], ep["rewards"],
                    ep["terminated"], ep["termination_reason"], metrics, float(p.horizon),
                    stats_of(i) if callable(stats_of) else None)
        )
    return episodes


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (by rank; the whole sample below 4 values)."""
    x = np.sort(np.asarray(x, dtype=np.float64))
    n = x.size
    if n < 4:
        return float(np.mean(x))
    lo, hi = math.floor(0.25 * n), math.ceil(0.75 * n)
    return float(np.mean(x[lo:hi]))


def bootstrap_ci(x: np.ndarray, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean, with a fixed generator (same data, same interval)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return (math.nan, math.nan)
    if x.size == 1 or np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return (float(lo), float(hi))


def aggregate(episodes: list[Episode], n_boot: int = 2000) -> list[dict[str, Any]]:
    """Per (policy, scenario, metric): ``mean``, 95% bootstrap ``ci_lo``/``ci_hi``, ``iqm``, ``n``.

    Booleans become rates. Times that never happened (``inf``) are censored at the episode horizon,
    and ``n_censored`` counts them. Other non-finite values are dropped (``n`` counts the rest).
    """
    groups: dict[tuple[str, str], list[Episode]] = {}
    for ep in episodes:
        groups.setdefault((ep.policy, ep.scenario), []).append(ep)
    out = []
    for (pol, scen), eps in groups.items():
        horizon = eps[0].horizon
        for metric in METRICS:
            v = np.array([float(getattr(ep.metrics, metric)) for ep in eps])
            censored = 0
            if metric in TIME_METRICS:
                censored = int(np.sum(np.isinf(v)))
                v = np.where(np.isinf(v), horizon, v)
            v = v[np.isfinite(v)]
            lo, hi = bootstrap_ci(v, n_boot)
            out.append({
                "policy": pol, "scenario": scen, "metric": metric,
                "mean": float(np.mean(v)) if v.size else math.nan, "ci_lo": lo, "ci_hi": hi,
                "iqm": iqm(v) if v.size else math.nan, "n": int(v.size), "n_censored": censored,
            })
    return out
