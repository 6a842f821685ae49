"""The one evaluation loop of train/: batched rollouts of policies, their metrics, and aggregation.

- :func:`run_policies` is the loop: policies in lockstep on one native vector env, then every
  episode's metrics; :func:`rollout` (one policy on a scenario), :func:`rollout_group` (several,
  sharing the implicit expert's law per step: :class:`PolicyGroup`) and :func:`evaluate_control`
  (a policy on an env id's test seeds, as ``train.train`` and ``train.policies`` score models)
  are thin entry points to it.
- :func:`aggregate`: mean, bootstrap CI, IQM and CVaR per (policy, scenario, metric);
  :func:`aggregate_seed_groups`: the same for a group of training seeds as one policy (per-seed
  means first, then across seeds); :func:`mean_metrics`: the mean/median line of a test table.

One scenario's seeds run as one batch on the native vector env (no autoreset): one ``predict`` per
control period for all episodes, whatever the policy (every controller of :mod:`baselines` and SB3's
``model.predict`` take batches). Episodes that end early are masked: their trajectories stop there.
The episodes are seeded exactly as ``gym.make(env_id, **kwargs).reset(seed=s)`` would be.

The fixed-time bound ``T`` (success, and the window after which residuals and chattering are
measured) is the paper's ``2 Ts`` = 5.06 s for every policy: a benchmark target, not a property of
the policy under test.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chained_env.metrics import CVAR_ALPHA, METRICS, RolloutMetrics, cvar, summarize
from chained_env.rollout import run_episodes_together
from chained_env.scenarios import Scenario

__all__ = [
    "TIME_METRICS",
    "Episode",
    "PolicyGroup",
    "aggregate",
    "aggregate_seed_groups",
    "benchmark_T",
    "bootstrap_ci",
    "bootstrap_cis",
    "evaluate_control",
    "iqm",
    "mean_metrics",
    "rollout",
    "rollout_group",
    "rollout_scenarios",
    "run_policies",
    "run_policies_together",
]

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
    u_max: tuple[float, float] = (math.nan, math.nan)
    """The env's action bounds (physical units)."""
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
    return rollout_group([make_policy], scenario, seeds, [policy_name], T, deterministic)[0]


def run_policies(policies: list[Any], env, seeds, names: list[str], scenario: str, T: float | None = None,
                 deterministic: bool = True) -> list[list[Episode]]:
    """The one evaluation loop: ``policies`` (built for ``env``) in lockstep on the native vector env
    ``env`` of ``len(policies) * len(seeds)`` envs (policy ``j`` on rows ``[j n, (j + 1) n)``, each
    block seeded with ``seeds``; one policy runs as itself, several as a :class:`PolicyGroup`), then
    every episode's metrics (:func:`chained_env.metrics.summarize`). Returns the episodes per policy.

    ``Episode.policy_stats`` holds what a policy reports per episode (``episode_stats(i)``, e.g.
    the MPC's solve times) and, for a policy behind a safety net (``policy.safety``), the
    ``intervention_rate``: the fraction of the episode's steps where the net overrode the policy,
    and the ``handover_rate``: the fraction in the policy's designed hand-over to its expert (a
    gated residual past ``t_off``; not counted as interventions, :mod:`baselines.safety`).
    The caller closes ``env``.
    """
    return run_policies_together([(policies, env, seeds, scenario)], names, T, deterministic)[0]


def run_policies_together(blocks: list[tuple[list[Any], Any, Any, str]], names: list[str], T: float | None = None,
                          deterministic: bool = True) -> list[list[list[Episode]]]:
    """:func:`run_policies` of several scenarios in one lockstep: ``blocks`` of ``(policies, env,
    seeds, scenario name)``, each as :func:`run_policies` takes them (the same ``names``, the same
    number of seeds and of steps), all their policies as one :class:`PolicyGroup` over the rows of
    every env (:func:`chained_env.rollout.run_episodes_together`). Policies of different scenarios
    that are interchangeable (the same expert's parameters, one family's networks, the same safety
    net's) then share one call per step, as those of one scenario do; every row still gets the bits
    it gets alone. Returns, per block, the episodes per policy."""
    if not blocks:
        return []
    seeds_of = [[int(s) for s in seeds] for _, _, seeds, _ in blocks]
    n, k = len(seeds_of[0]), len(blocks[0][0])
    for (policies, env, _, scen), seeds in zip(blocks, seeds_of):
        if len(seeds) != n or len(policies) != k:
            raise ValueError(f"blocks run together need one number of seeds and of policies ({n}, {k}), "
                             f"got {len(seeds)} and {len(policies)} for {scen!r}")
        if env.num_envs != n * k:
            raise ValueError(f"`env` must have len(policies) * len(seeds) = {n * k} envs, got {env.num_envs}")
    T = benchmark_T() if T is None else float(T)
    every = [p for policies, _, _, _ in blocks for p in policies]
    nets = [getattr(p, "safety", None) for p in every]
    for net in nets:
        if net is not None:
            net.reset_stats()
    group = every[0] if len(every) == 1 else PolicyGroup(every, n)
    runs = run_episodes_together(group, [env for _, env, _, _ in blocks], [seeds * k for seeds in seeds_of],
                                 deterministic=deterministic)
    return [_episodes_of(policies, env, seeds, names, scen, T, nets[b * k:(b + 1) * k], run)
            for b, ((policies, env, _, scen), seeds, run) in enumerate(zip(blocks, seeds_of, runs))]


def _episodes_of(policies, env, seeds, names, scenario, T, nets, run) -> list[list[Episode]]:
    """The :class:`Episode` list per policy of one env's run (:func:`run_policies_together`)."""
    n = len(seeds)
    p = env.unwrapped.params
    bounds = tuple(env.unwrapped.disturbance_bounds)
    u_max = (float(p.u_max[0]), float(p.u_max[1]))
    out = []
    for j, name in enumerate(names):
        stats_of = getattr(policies[j], "episode_stats", None)  # rows of policy j's own block
        lengths = run.length[j * n : (j + 1) * n]
        rates = None if nets[j] is None else nets[j].episode_rates(lengths)
        handover = None if nets[j] is None else nets[j].episode_handover_rates(lengths)
        eps = []
        for i, s in enumerate(seeds):
            ep = run.episode(j * n + i)
            metrics = summarize(
                ep["t"], ep["e"], ep["u"], u_max=p.u_max, dt=p.dt, T=T, rewards=ep["rewards"],
                disturbance_bounds=bounds, terminated=ep["terminated"], horizon=p.horizon, e_max=p.e_max,
            )
            stats = stats_of(i) if callable(stats_of) else None
            if rates is not None:
                stats = {**(stats or {}), "intervention_rate": float(rates[i]), "handover_rate": float(handover[i])}
            eps.append(Episode(name, scenario, s, ep["t"], ep["x"], ep["x_ref"], ep["e"], ep["u"], ep["rewards"],
                               ep["terminated"], ep["termination_reason"], metrics, float(p.horizon), u_max, stats))
        out.append(eps)
    return out


def evaluate_control(
    policy: Any,
    seeds,
    env_id: str = "ChainedTracking-v0",
    env_kwargs: dict | None = None,
    T: float | None = None,
    deterministic: bool = True,
) -> list[dict[str, Any]]:
    """Roll ``policy`` once per seed (one batch on the native vector env); metrics per episode.

    Episodes are seeded exactly as ``gym.make(env_id, **env_kwargs).reset(seed=s)`` would be.

    :param policy: anything with SB3's ``predict`` returning normalised env actions.
    :param seeds: the reset seeds (one episode each).
    :param T: the fixed-time bound for success (default: the paper's 2 Ts = 5.06 s).
    :returns: one dict per seed: ``seed`` and every :class:`chained_env.metrics.RolloutMetrics` field,
        plus ``intervention_rate`` (the fraction of the episode's steps where the safety net
        overrode the policy) and ``handover_rate`` (the fraction in the policy's designed hand-over
        to its expert) for a policy with a ``safety`` filter.
    """
    import gymnasium as gym

    from chained_env import PRESETS, ChainedTrackingVectorEnv

    seeds = [int(s) for s in seeds]
    preset = gym.spec(env_id).kwargs.get("preset", "default") if env_id in gym.registry else "default"
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r} of {env_id!r}")
    venv = ChainedTrackingVectorEnv(len(seeds), preset=preset, autoreset_mode="Disabled", **(env_kwargs or {}))
    try:
        (episodes,) = run_policies([policy], venv, seeds, ["policy"], env_id, T, deterministic)
    finally:
        venv.close()
    out = []
    for ep in episodes:
        out.append({"seed": ep.seed, **ep.metrics.as_dict()})
        if ep.policy_stats is not None and "intervention_rate" in ep.policy_stats:
            out[-1]["intervention_rate"] = ep.policy_stats["intervention_rate"]
            out[-1]["handover_rate"] = ep.policy_stats["handover_rate"]
    return out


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
    return bootstrap_cis([x], n_boot, level, seed)[0]


#: Index draws up to this many entries are kept for reuse (0.8 MB each; a comparison's samples are
#: 1-10 seeds times 2,000 resamples): a larger sample's are drawn afresh, as before.
_RESAMPLES_KEPT = 100_000


def _resamples(size: int, n_boot: int, seed: int) -> np.ndarray:
    """The bootstrap's index draws for a sample of ``size`` (read-only): a fixed generator's, so
    the same for every sample of that size."""
    if size * n_boot <= _RESAMPLES_KEPT:
        return _kept_resamples(size, n_boot, seed)
    return np.random.default_rng(seed).integers(0, size, size=(n_boot, size))


@functools.lru_cache(maxsize=64)
def _kept_resamples(size: int, n_boot: int, seed: int) -> np.ndarray:
    idx = np.random.default_rng(seed).integers(0, size, size=(n_boot, size))
    idx.flags.writeable = False
    return idx


def bootstrap_cis(samples: list[np.ndarray], n_boot: int = 2000, level: float = 0.95,
                  seed: int = 0) -> list[tuple[float, float]]:
    """:func:`bootstrap_ci` of each sample: the same numbers as one at a time, about three times
    faster for the many small samples of a comparison (the index draws made once per size, one
    quantile call along rows per size; each sample's means reduced on their own, as numpy's
    summation order of a mean depends on the array's shape)."""
    out: list[tuple[float, float] | None] = [None] * len(samples)
    by_size: dict[int, list[int]] = {}
    xs = [np.asarray(x, dtype=np.float64).reshape(-1) for x in samples]
    for i, x in enumerate(xs):
        if x.size == 0:
            out[i] = (math.nan, math.nan)
        elif x.size == 1 or np.all(x == x[0]):
            out[i] = (float(x[0]), float(x[0]))
        else:
            by_size.setdefault(x.size, []).append(i)
    a = (1.0 - level) / 2.0
    for size, rows in by_size.items():
        idx = _resamples(size, n_boot, seed)
        means = np.stack([xs[i][idx].mean(axis=1) for i in rows])
        q = np.quantile(means, [a, 1.0 - a], axis=1)
        for k, i in enumerate(rows):
            out[i] = (float(q[0, k]), float(q[1, k]))
    return out


def _values(eps: list[Episode], metric: str) -> tuple[np.ndarray, int]:
    """A metric's finite values over episodes (times that never happened censored at the horizon)
    and how many were censored."""
    v = np.array([float(getattr(ep.metrics, metric)) for ep in eps])
    censored = 0
    if metric in TIME_METRICS:
        censored = int(np.sum(np.isinf(v)))
        v = np.where(np.isinf(v), eps[0].horizon, v)
    return v[np.isfinite(v)], censored


def _cvar(v: np.ndarray, metric: str) -> float:
    return cvar(v, CVAR_ALPHA, higher_is_better=METRICS[metric][1] == "higher") if v.size else math.nan


def aggregate(episodes: list[Episode], n_boot: int = 2000) -> list[dict[str, Any]]:
    """Per (policy, scenario, metric): ``mean``, 95% bootstrap ``ci_lo``/``ci_hi``, ``iqm``, ``n``, and
    ``cvar``: the mean of the worst 10% of episodes (:func:`chained_env.metrics.cvar`, in the
    metric's worse direction; for ``episode_return`` that is minus the CVaR of the episode cost).

    Booleans become rates. Times that never happened (``inf``) are censored at the episode horizon,
    and ``n_censored`` counts them. Other non-finite values are dropped (``n`` counts the rest).
    """
    groups: dict[tuple[str, str], list[Episode]] = {}
    for ep in episodes:
        groups.setdefault((ep.policy, ep.scenario), []).append(ep)
    out = []
    for (pol, scen), eps in groups.items():
        values = {metric: _values(eps, metric) for metric in METRICS}
        cis = bootstrap_cis([v for v, _ in values.values()], n_boot)
        for (metric, (v, censored)), (lo, hi) in zip(values.items(), cis):
            out.append({
                "policy": pol, "scenario": scen, "metric": metric,
                "mean": float(np.mean(v)) if v.size else math.nan, "ci_lo": lo, "ci_hi": hi,
                "iqm": iqm(v) if v.size else math.nan, "n": int(v.size), "n_censored": censored,
                "cvar": _cvar(v, metric),
            })
    return out


def aggregate_seed_groups(episodes: list[Episode], groups: dict[str, list[str]], n_boot: int = 2000) -> list[dict[str, Any]]:
    """Per (group, scenario, metric): a group of policies (the same recipe trained with several
    seeds, ``groups = {group name: [member policy names]}``) as one row, rliable style.

    Each member's (training seed's) metric is first averaged over its episodes (the evaluation
    seeds, censoring and dropping as :func:`aggregate` does); then, across the members: ``mean``
    and ``iqm`` of those per-seed means, ``ci_lo``/``ci_hi`` the 95% percentile bootstrap of their
    mean (resampling training seeds), ``n`` the number of training seeds, ``spread_lo``/``spread_hi``
    the smallest and largest per-seed mean and ``std`` their standard deviation (ddof 1); ``cvar``
    and ``n_censored`` pool every episode of the group; ``n_episodes`` counts them.
    """
    by: dict[tuple[str, str], list[Episode]] = {}
    for ep in episodes:
        by.setdefault((ep.policy, ep.scenario), []).append(ep)
    scenarios = list(dict.fromkeys(ep.scenario for ep in episodes))
    out = []
    for name, members in groups.items():
        for scen in scenarios:
            per = [by[(m, scen)] for m in members if (m, scen) in by]
            if not per:
                continue
            by_metric = {metric: [_values(eps, metric) for eps in per] for metric in METRICS}
            all_means = {metric: np.array([float(np.mean(v)) for v, _ in vals if v.size]) for metric, vals in by_metric.items()}
            cis = bootstrap_cis(list(all_means.values()), n_boot)
            for (metric, vals), (lo, hi) in zip(by_metric.items(), cis):
                means = all_means[metric]
                pooled = np.concatenate([v for v, _ in vals])
                out.append({
                    "policy": name, "scenario": scen, "metric": metric,
                    "mean": float(np.mean(means)) if means.size else math.nan, "ci_lo": lo, "ci_hi": hi,
                    "iqm": iqm(means) if means.size else math.nan, "n": int(means.size),
                    "n_censored": sum(c for _, c in vals), "cvar": _cvar(pooled, metric),
                    "n_episodes": int(pooled.size),
                    "spread_lo": float(means.min()) if means.size else math.nan,
                    "spread_hi": float(means.max()) if means.size else math.nan,
                    "std": float(np.std(means, ddof=1)) if means.size > 1 else 0.0,
                })
    return out


def mean_metrics(rows: list[dict[str, Any]]) -> dict[str, float]:
    """The per-policy line of a test table from :func:`evaluate_control`'s rows: the mean over
    episodes of every numeric metric (``success`` becomes the rate), the median for times, and
    ``n_episodes`` (``train.policies.aggregate``, ``train.train``'s ``eval.json``)."""
    keys = [k for k in rows[0] if k != "seed"]
    out = {}
    for k in keys:
        v = np.array([float(r[k]) for r in rows])
        if k in TIME_METRICS:
            out[k] = float(np.median(v))
        else:
            finite = np.isfinite(v)
            with np.errstate(invalid="ignore"):
                if finite.all() or k in ("success", "terminated"):
                    out[k] = float(np.mean(v))
                else:  # the mean over the finite values (NaN when there are none, without a warning)
                    out[k] = float(np.nanmean(np.where(finite, v, np.nan))) if finite.any() else float("nan")
    out["n_episodes"] = len(rows)
    return out


# -- several policies in lockstep on one scenario -------------------------------------------------------
def _share_key(expert: Any) -> str | None:
    """What makes two base experts interchangeable: their class and every parameter (``None``: never shared)."""
    try:
        from baselines.implicit import ImplicitFixedTimeExpert
    except ImportError:  # pragma: no cover - baselines is part of the repository
        return None
    if type(expert) is not ImplicitFixedTimeExpert:
        return None
    items = []
    for k, v in sorted(vars(expert).items()):
        if k == "_solvers":
            continue
        r = repr(v)
        if " at 0x" in r:  # an object without a value repr: compare its own fields
            r = repr(sorted((a, repr(b)) for a, b in vars(v).items())) if hasattr(v, "__dict__") else None
            if r is None or " at 0x" in r:
                return None
        items.append((k, r))
    return repr(items)


def _base_of(policy: Any) -> Any:
    """The implicit expert whose ``control`` a policy's ``predict`` calls once per step: the policy
    itself (an expert) or a residual's base (``train.policies.LoadedPolicy``); ``None`` otherwise."""
    if _share_key(policy) is not None:
        return policy
    base = getattr(policy, "base_policy", None)
    if getattr(policy, "mode", None) == "residual" and _share_key(base) is not None:
        return base
    return None


_ChainedPolicy = None  # baselines.policy.ChainedPolicy, imported on first use


class PolicyGroup:
    """Several policies as one batched policy over ``len(policies) * n`` envs: policy ``i`` acts on
    rows ``[i n, (i + 1) n)``, with its own memory.

    The implicit experts inside the policies (a policy that is one, the base of a residual, and the
    fallback of a residual's safety net) that have the same parameters share one ``control`` call
    per step on all their rows, each row with its own memory: the expert's law is row-wise
    (elementwise arithmetic and row-by-row solves), so each row gets the bits it would get alone
    (``tests/test_compare.py`` checks it against separate rollouts, residuals with their safety
    nets included). An expert policy whose law ran in that call takes its action from it.

    A *family* (policies with one ``family_key()``: the same class and settings, different network
    weights, e.g. a seed group) runs as one call per step on all its rows: its class's
    ``predict_many`` or ``propose_many`` with the members' networks stacked
    (:class:`train.inference.StackedActor`); only with ``deterministic=True``. Interchangeable
    safety nets certify all their policies' rows in one ``certify_action`` call."""

    def __init__(self, policies: list[Any], n: int):
        self.policies, self.n = list(policies), int(n)
        self._rows = [np.arange(i * self.n, (i + 1) * self.n) for i in range(len(self.policies))]
        nets: dict[str, list[int]] = {}
        for i, p in enumerate(self.policies):
            key = _net_key(p)
            if key is not None:
                nets.setdefault(key, []).append(i)
        #: policies whose safety nets have the same parameters: one ``certify_action`` per step for all.
        self.shared_nets = [members for members in nets.values() if len(members) > 1]
        in_shared_net = {i for members in self.shared_nets for i in members}
        #: ``(policy indices, expert, "base" | "fallback")`` of every shareable expert: a policy's
        #: own or its base (``"base"``), or the fallback of its safety net, or of a shared net (all
        #: its policies' rows, the net's ``certify_action`` calls it once for them).
        self.experts: list[tuple[tuple[int, ...], Any, str]] = []
        for i, p in enumerate(self.policies):
            base = _base_of(p)
            if base is not None:
                self.experts.append(((i,), base, "base"))
            fallback = getattr(getattr(p, "safety", None), "fallback", None)
            if (fallback is not None and fallback is not base and i not in in_shared_net
                    and _share_key(fallback) is not None):
                self.experts.append(((i,), fallback, "fallback"))
        for members in self.shared_nets:
            fallback = self.policies[members[0]].safety.fallback
            if _share_key(fallback) is not None and all(fallback is not _base_of(self.policies[i]) for i in members):
                self.experts.append((tuple(members), fallback, "fallback"))
        groups: dict[str, list[int]] = {}
        for k, (_, expert, _) in enumerate(self.experts):  # (found once: the key is a repr of every parameter)
            groups.setdefault(_share_key(expert), []).append(k)
        self.shared = [members for members in groups.values() if len(members) > 1]
        #: ``(members, stacked actor)`` of the families: policies of one class and every setting but
        #: their network's weights (a seed group), run as one call per step (``predict_many`` or
        #: ``propose_many`` of their class, one :class:`train.inference.StackedActor`).
        self.families: list[tuple[list[int], Any]] = []
        fams: dict[str, list[int]] = {}
        for i, p in enumerate(self.policies):
            key = _family_key(p)
            if key is not None:
                fams.setdefault(key, []).append(i)
        from train.inference import stack_actors

        for members in fams.values():
            actor = stack_actors([self.policies[i]._actor for i in members]) if len(members) > 1 else None
            if actor is not None:
                self.families.append((members, actor))

    def _memory(self, k: int, states: list[Any]) -> np.ndarray:
        """The memory rows the ``k``-th shareable expert is called with this step (fresh rows where
        its policy has no state yet)."""
        owners, expert, kind = self.experts[k]
        mems = []
        for i in owners:
            if kind == "base":
                x = _base_memory(self.policies[i], states[i])
            else:
                net_state = None if states[i] is None else states[i][1]  # LoadedPolicy: (base memory, filter memory)
                x = None if net_state is None or not expert.estimate else np.asarray(net_state, dtype=np.float64)[:, :-1]
            mems.append(expert.initial_state(self.n) if x is None else np.asarray(x, np.float64))  # (SafetyFilter: (fallback memory, latch))
        return mems[0] if len(mems) == 1 else np.concatenate(mems)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        global _ChainedPolicy
        if _ChainedPolicy is None:
            from baselines.policy import ChainedPolicy as _ChainedPolicy
        n, k = self.n, len(self.policies)
        obs = np.asarray(observation)
        starts = np.ones(n * k, bool) if episode_start is None else np.asarray(episode_start, bool)
        states = [None] * k if state is None else list(state)
        cached: dict[int, Any] = {}  # id -> expert whose control is the shared call's rows this step
        try:
            for members in self.shared:
                expert0 = self.experts[members[0]][1]
                rows = np.concatenate([self._rows[i] for m in members for i in self.experts[m][0]])
                mem = np.concatenate([self._memory(m, states) for m in members])
                u, new = expert0.control(np.asarray(obs[rows], dtype=np.float64), mem, starts[rows])
                at = 0
                for m in members:
                    owners, expert = self.experts[m][:2]
                    sl = slice(at, at + len(owners) * n)
                    at = sl.stop
                    expert.control = _Cached(u[sl], None if new is None else new[sl])
                    cached[id(expert)] = expert
            actions: list[Any] = [None] * k
            out_states: list[Any] = [None] * k
            proposed: dict[int, tuple[Any, Any]] = {}  # policy -> (its actions before its safety net, base memory)
            if deterministic:
                for members, actor in self.families:
                    self._propose_family(members, actor, obs, states, starts, proposed)
            for members in self.shared_nets:
                self._certify_together(members, obs, states, starts, deterministic, actions, out_states, proposed)
            for i, p in enumerate(self.policies):
                if actions[i] is not None:
                    continue
                sl = slice(i * n, (i + 1) * n)
                if i in proposed:
                    a, s = proposed[i]
                    net = getattr(p, "safety", None)
                    if net is not None:  # LoadedPolicy.predict: propose, then certify
                        net_state = None if states[i] is None else states[i][1]
                        a, net_state = net.certify_action(obs[sl], a, net_state, starts[sl], _handover(p, obs[sl]))
                        s = (s, net_state)
                elif id(p) in cached:  # an expert policy whose law ran in the shared call: its action from that
                    a, s = _ChainedPolicy.predict(p, obs[sl], states[i], starts[sl], deterministic)
                else:
                    a, s = p.predict(obs[sl], states[i], starts[sl], deterministic)
                actions[i] = np.asarray(a, dtype=np.float64).reshape(n, 2)
                out_states[i] = s
        finally:
            for expert in cached.values():
                vars(expert).pop("control", None)
        return np.concatenate(actions), out_states

    def _propose_family(self, members, actor, obs, states, starts, proposed) -> None:
        """A family's actions in one call: ``predict_many`` (a policy without a safety net and
        without ``propose``) or ``propose_many`` (the actions its safety net then certifies)."""
        n = self.n
        rows = np.concatenate([np.arange(i * n, (i + 1) * n) for i in members])
        first = self.policies[members[0]]
        if callable(getattr(first, "propose", None)):
            netted = getattr(first, "safety", None) is not None
            base = [None if states[i] is None else (states[i][0] if netted else states[i]) for i in members]
            act, new = type(first).propose_many([self.policies[i] for i in members], actor, obs[rows], base, starts[rows])
        else:
            act, new = type(first).predict_many([self.policies[i] for i in members], actor, obs[rows],
                                                [states[i] for i in members], starts[rows])
        act = np.asarray(act, dtype=np.float64).reshape(-1, 2)
        for j, i in enumerate(members):
            proposed[i] = (act[j * n : (j + 1) * n], new[j])

    def _certify_together(self, members, obs, states, starts, deterministic, actions, out_states, proposed) -> None:
        """Policies ``members`` (their nets interchangeable): each proposes its actions
        (``LoadedPolicy.propose``, or its family's call in ``proposed``), the first net certifies all
        their rows in one call (row-wise: the same bits per row), and each net gets its own rows'
        statistics and history."""
        n = self.n
        rows = [np.arange(i * n, (i + 1) * n) for i in members]
        proposals, net_states = [], []
        for i, r in zip(members, rows):
            base_state, net_state = (None, None) if states[i] is None else states[i]
            if i in proposed:
                act, base_state = proposed[i]
            else:
                act, base_state = self.policies[i].propose(np.asarray(obs[r]), base_state, starts[r], deterministic)
            proposals.append((act, base_state))
            net_states.append(self.policies[i].safety.initial_state(n) if net_state is None
                              else np.asarray(net_state, dtype=np.float64))
        net0 = self.policies[members[0]].safety
        kept = (list(net0.history), list(net0.handover_history), dict(net0.stats))
        all_rows = np.concatenate(rows)
        state_in = np.concatenate(net_states)
        handover = np.concatenate([_handover(self.policies[i], obs[r]) for i, r in zip(members, rows)])
        out, new = net0.certify_action(np.asarray(obs[all_rows], dtype=np.float64),
                                       np.concatenate([a for a, _ in proposals]), state_in, starts[all_rows], handover)
        info = net0.last_info
        net0.history, net0.handover_history, net0.stats = kept
        _record_certify_blocks([self.policies[i].safety for i in members], info, state_in, starts[all_rows], n)
        for j, i in enumerate(members):
            sl = slice(j * n, (j + 1) * n)
            actions[i] = out[sl]
            out_states[i] = (proposals[j][1], new[sl])


def _family_key(policy: Any) -> str | None:
    """A policy's family (``policy.family_key()``: policies with one key differ only in their
    network's weights), or ``None``."""
    key = getattr(policy, "family_key", None)
    if not callable(key) or not (callable(getattr(type(policy), "propose_many", None))
                                 or callable(getattr(type(policy), "predict_many", None))):
        return None
    k = key()
    return None if k is None else f"{type(policy).__module__}.{type(policy).__qualname__}:{k}"


def _handover(policy: Any, obs: np.ndarray) -> np.ndarray | None:
    """The rows of ``obs`` in ``policy``'s designed hand-over to its expert (``policy.handover(obs)``,
    e.g. :meth:`train.policies.LoadedPolicy.handover`), or ``None`` (a policy without one)."""
    mark = getattr(policy, "handover", None)
    return None if not callable(mark) else np.asarray(mark(np.asarray(obs)), dtype=bool)


def _record_certify_blocks(nets: list[Any], info: dict[str, np.ndarray], state_in: np.ndarray, starts: np.ndarray,
                           n: int) -> None:
    """What ``SafetyFilter.certify_action`` records about its rows (history, counters, ``last_info``),
    for the nets of a shared call, net ``j`` on rows ``[j n, (j + 1) n)`` (the counts of all blocks
    in one pass). Mirrors the bookkeeping at the end of ``baselines.safety.SafetyFilter.certify_action``;
    ``tests/test_compare.py`` checks the episodes' intervention rates and each net's counters
    against separate rollouts."""
    m = len(nets)
    override, handover = info["overridden"].copy(), info["handover"].copy()
    latched = (state_in[:, -1] > 0.5) & ~starts  # the latch flag is the memory's last column
    counts = np.stack([override, info["region"] & ~latched, info["predicted"] & ~latched, handover,
                       info["intervened"]]).reshape(5, m, n).sum(axis=2)
    fresh = starts.reshape(m, n).all(axis=1)
    for j, net in enumerate(nets):
        sl = slice(j * n, (j + 1) * n)
        if fresh[j]:
            net.history = []
            net.handover_history = []
        net.history.append(override[sl])
        net.handover_history.append(handover[sl])
        stats = net.stats
        stats["steps"] += n
        stats["interventions"] += int(counts[0, j])
        stats["handover"] += int(counts[3, j])
        stats["replaced"] += int(counts[4, j])
        stats["region"] += int(counts[1, j])
        stats["predicted"] += int(counts[2, j])
        net.last_info = {key: v[sl] for key, v in info.items()}


def _net_key(policy: Any) -> str | None:
    """What makes two policies' safety nets interchangeable in one ``certify_action`` call: the
    same class and every parameter, the fallback expert's included (``None``: never shared, e.g.
    a policy without a net or without ``propose``)."""
    net = getattr(policy, "safety", None)
    if net is None or not callable(getattr(policy, "propose", None)) or type(net).__name__ != "SafetyFilter":
        return None
    fallback = _share_key(getattr(net, "fallback", None))
    if fallback is None:
        return None
    items = [("class", f"{type(net).__module__}.{type(net).__qualname__}"), ("fallback", fallback)]
    for k, v in sorted(vars(net).items()):
        if k in ("fallback", "stats", "history", "handover_history", "last_info"):
            continue
        if k == "region":
            r = repr((getattr(v, "params", None), getattr(v, "facts", None)))
        elif isinstance(v, np.ndarray):
            r = repr((v.dtype.str, v.shape, v.tolist()))
        else:
            r = repr(v)
        if " at 0x" in r:
            return None
        items.append((k, r))
    return repr(items)


def _base_memory(policy: Any, state: Any) -> Any:
    """The base expert's memory in a policy's ``state``: the state itself, or its first part for a
    policy behind a safety net (``train.policies.LoadedPolicy``: ``(base memory, filter memory)``)."""
    if state is not None and getattr(policy, "safety", None) is not None:
        return state[0]
    return state


class _Cached:
    """A one-step, one-call stand-in for an expert's ``control``: the rows the group computed for it."""

    def __init__(self, u, state):
        self.u, self.state, self.used = u, state, False

    def __call__(self, obs, state=None, episode_start=None):
        if obs.shape[0] != self.u.shape[0] or self.used:
            raise RuntimeError("PolicyGroup: a shared expert was called on rows it was not computed for")
        self.used = True
        return self.u, self.state


def rollout_group(
    makers: list[Callable[[Any], Any]],
    scenario: Scenario,
    seeds,
    names: list[str],
    T: float | None = None,
    deterministic: bool = True,
) -> list[list[Episode]]:
    """:func:`rollout` of several policies at once: one vector env of ``len(makers) * len(seeds)``
    envs (each policy's block seeded with ``seeds``), stepped in lockstep (:class:`PolicyGroup`).
    Returns the episodes per policy, in order; each equals what :func:`rollout` gives it alone."""
    return rollout_scenarios(makers, [scenario], [seeds], names, T, deterministic)[0]


def rollout_scenarios(
    makers: list[Callable[[Any], Any]],
    scenarios: list[Scenario],
    seeds: list,
    names: list[str],
    T: float | None = None,
    deterministic: bool = True,
) -> list[list[list[Episode]]]:
    """:func:`rollout_group` of several scenarios in one lockstep (:func:`run_policies_together`):
    ``seeds[j]`` for ``scenarios[j]`` (one number of seeds, and one number of steps, for all).
    Returns, per scenario, the episodes per policy; each equals what :func:`rollout` gives it alone."""
    envs = []
    try:
        blocks = []
        for scen, sd in zip(scenarios, seeds, strict=True):
            sd = [int(s) for s in sd]
            env = scen.make_vec(len(sd) * len(makers))
            envs.append(env)
            blocks.append(([make(env) for make in makers], env, sd, scen.name))
        return run_policies_together(blocks, list(names), T, deterministic)
    finally:
        for env in envs:
            env.close()
