"""One score per policy: the normalised episode cost, aggregated over scenarios and training seeds.

**Per (policy, scenario)**: ``score = 100 * (C_zero - C) / (C_zero - C_expert)``, with ``C`` the
policy's mean episode cost (``-return``) over the scenario's evaluation seeds and ``C_zero``,
``C_expert`` those of the two anchors on the same seeds: the zero-action policy (``zero``, score 0)
and the implicit expert (``implicit``, score 100). Above 100 is cheaper than the expert, below 0
costlier than doing nothing. A scenario where the expert is not cheaper than the zero action
(``C_zero - C_expert <= 1e-9 C_zero``) has no scale and is left out (:data:`MIN_SPAN`).

**Across scenarios and training seeds** (Agarwal et al. 2021, "Deep RL at the edge of the
statistical precipice", as rliable computes it): a policy's scores form a (run x scenario) matrix,
one run per training seed (a seed group's members; one run for a single policy or a controller).
The aggregate is the **IQM** of all its entries (the mean of the middle 50%,
:func:`train.evaluate.iqm`: ``scipy.stats.trim_mean(x, 0.25)``). Its 95% interval is a
**stratified bootstrap** (:func:`stratified_bootstrap`): each draw resamples, within every scenario
independently, the runs with replacement (rliable's ``StratifiedBootstrap``), and recomputes the IQM;
the interval is the 2.5 and 97.5 percentiles of the draws. A policy with a single run has nothing to
resample across training seeds; its draws resample the evaluation episodes of every scenario instead
(stratified the same way), so its interval says how the evaluation seeds vary. The table says which.

**The leaderboard** (:func:`leaderboard`, :func:`leaderboard_lines`, :func:`leaderboard_markdown`):
one row per policy with its role, and per split of the suite (``train``, ``held-out``:
:mod:`chained_env.scenarios`) its score IQM with the interval and its success rate (over every
episode of the split's scenarios). ``python -m train.compare`` prints it first, above the verdict.
The anchors are rolled on the comparison's own seeds when the comparison did not run them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chained_env.scenarios import SPLITS, SUITE

from .evaluate import iqm, rollout
from .registry import make_controller

__all__ = ["ANCHORS", "MIN_SPAN", "LeaderRow", "anchor_costs", "leaderboard", "leaderboard_lines",
           "leaderboard_markdown", "normalised", "stratified_bootstrap", "stratified_iqm_ci"]

#: The anchors of the score: ``(0, 100)`` = ``(zero action, implicit expert)``.
ANCHORS = ("zero", "implicit")
#: The smallest anchor span ``C_zero - C_expert``, relative to ``|C_zero|``, that gives a scenario a scale.
MIN_SPAN = 1e-9


def normalised(cost, zero_cost: float, expert_cost: float):
    """``100 (C_zero - cost) / (C_zero - C_expert)`` (``cost`` a number or an array); NaN without a scale."""
    span = zero_cost - expert_cost
    if not (math.isfinite(span) and span > MIN_SPAN * max(abs(zero_cost), 1.0)):
        return np.full(np.shape(cost), np.nan) if np.ndim(cost) else float("nan")
    return 100.0 * (zero_cost - np.asarray(cost, dtype=np.float64)) / span if np.ndim(cost) else \
        100.0 * (zero_cost - float(cost)) / span


def stratified_bootstrap(strata: Sequence[np.ndarray], stat: Callable[[list[np.ndarray]], float], reps: int = 2000,
                         seed: int = 0, alpha: float = 0.05) -> tuple[float, float]:
    """The ``(alpha/2, 1 - alpha/2)`` percentile interval of ``stat`` under resampling with
    replacement within each stratum independently (``strata[s]``: the units of stratum ``s``, e.g. the
    runs' scores on scenario ``s``). ``stat`` receives the list of resampled strata. A fixed generator
    (``seed``): reruns give the same interval."""
    strata = [np.asarray(a, dtype=np.float64) for a in strata]
    rng = np.random.default_rng(seed)
    draws = np.empty(reps)
    for b in range(reps):
        draws[b] = stat([a[rng.integers(0, len(a), len(a))] for a in strata])
    lo, hi = np.percentile(draws, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return float(lo), float(hi)


def _iqm_of_all(strata: list[np.ndarray]) -> float:
    return iqm(np.concatenate(strata))


def stratified_iqm_ci(scores: np.ndarray, reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """``(IQM, lo, hi)`` of a ``(runs, tasks)`` score matrix: the IQM of all entries and the
    stratified-bootstrap interval over runs (rliable's ``get_interval_estimates`` with
    ``aggregate_iqm``, up to its random draws)."""
    scores = np.asarray(scores, dtype=np.float64)
    lo, hi = stratified_bootstrap([scores[:, j] for j in range(scores.shape[1])], _iqm_of_all, reps, seed)
    return iqm(scores.ravel()), lo, hi


@dataclass
class LeaderRow:
    """One policy of the leaderboard: per split, ``(IQM, lo, hi)``, the success rate and the counts."""

    policy: str
    role: str
    runs: int
    score: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    success: dict[str, float] = field(default_factory=dict)
    scenarios: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"policy": self.policy, "role": self.role, "runs": self.runs,
                **{f"{sp}_{k}": v for sp in self.score for k, v in zip(("iqm", "lo", "hi"), self.score[sp])},
                **{f"{sp}_success": v for sp, v in self.success.items()},
                **{f"{sp}_scenarios": v for sp, v in self.scenarios.items()}}


def anchor_costs(episodes, scenarios: Sequence[str], T: float | None = None) -> dict[str, dict[str, dict[int, float]]]:
    """``anchor -> scenario -> {seed: cost}`` of :data:`ANCHORS` on the seeds the comparison ran
    on each scenario: from ``episodes`` where it ran the anchor (by name), else rolled here."""
    costs: dict[str, dict[str, dict[int, float]]] = {a: {} for a in ANCHORS}
    seeds_of: dict[str, set[int]] = {}
    for ep in episodes:
        seeds_of.setdefault(ep.scenario, set()).add(int(ep.seed))
        if ep.policy in ANCHORS:
            costs[ep.policy].setdefault(ep.scenario, {})[int(ep.seed)] = -float(ep.metrics.episode_return)
    for a in ANCHORS:
        for s in scenarios:
            want = sorted(seeds_of.get(s, ()))
            if want and not set(want) <= set(costs[a].get(s, {})):
                eps = rollout(make_controller(a), SUITE[s], want, a, T)
                costs[a].setdefault(s, {}).update({int(e.seed): -float(e.metrics.episode_return) for e in eps})
    return costs


def leaderboard(episodes, names: Sequence[str], roles: dict[str, str], scenarios: Sequence[str],
                groups: dict[str, list[str]] | None = None, anchors: dict | None = None, reps: int = 2000,
                seed: int = 0, T: float | None = None) -> list[LeaderRow]:
    """The rows of every policy in ``names`` (module docstring), best held-out score first.

    :param episodes: a comparison's :class:`train.evaluate.Episode` list.
    :param groups: ``{seed group: [member policies]}``: a group's runs are its members.
    :param anchors: :func:`anchor_costs` (``None``: computed here).
    """
    groups = groups or {}
    anchors = anchor_costs(episodes, scenarios, T) if anchors is None else anchors
    by: dict[tuple[str, str], dict[int, Any]] = {}
    for ep in episodes:
        by.setdefault((ep.policy, ep.scenario), {})[int(ep.seed)] = ep
    rows = []
    for name in names:
        runs = groups.get(name) or [name]
        row = LeaderRow(name, roles.get(name, "?"), len(runs))
        for split in SPLITS:
            tasks = [s for s in scenarios if s in SUITE and SUITE[s].split == split]
            per_task, successes = [], []  # per task: (runs, episodes) scores
            for s in tasks:
                zero, expert = anchors["zero"].get(s, {}), anchors["implicit"].get(s, {})
                runs_eps = [by.get((r, s), {}) for r in runs]
                seeds = sorted(set(zero) & set(expert) & set.intersection(*(set(e) for e in runs_eps)))
                if not seeds:
                    continue
                z = float(np.mean([zero[k] for k in seeds]))
                x = float(np.mean([expert[k] for k in seeds]))
                cost = np.array([[-float(e[k].metrics.episode_return) for k in seeds] for e in runs_eps])
                sc = normalised(cost, z, x)
                successes += [float(e[k].metrics.success) for e in runs_eps for k in seeds]
                if np.isfinite(sc).all():
                    per_task.append(sc)
            row.scenarios[split] = len(per_task)
            row.success[split] = float(np.mean(successes)) if successes else float("nan")
            if not per_task:
                row.score[split] = (float("nan"),) * 3
            elif len(runs) > 1:  # resample the training seeds within each scenario
                row.score[split] = stratified_iqm_ci(np.stack([t.mean(axis=1) for t in per_task], axis=1), reps, seed)
            else:  # one run: resample its evaluation episodes within each scenario
                point = iqm(np.array([t.mean() for t in per_task]))
                lo, hi = stratified_bootstrap([t[0] for t in per_task], lambda st: iqm(np.array([a.mean() for a in st])),
                                              reps, seed)
                row.score[split] = (point, lo, hi)
        rows.append(row)
    key = [sp for sp in ("held-out", "train")]
    rows.sort(key=lambda r: tuple(-r.score[sp][0] if math.isfinite(r.score[sp][0]) else math.inf for sp in key))
    return rows


def _score_text(v: tuple[float, float, float]) -> str:
    point, lo, hi = v
    if not math.isfinite(point):
        return "-"
    return f"{_int(point)} [{_int(lo)}, {_int(hi)}]"


def _int(x: float) -> str:
    """``x`` to the nearest integer, without a ``-0``."""
    t = f"{x:.0f}"
    return "0" if t == "-0" else t


_SHORT = {"expert": "expert", "optimal control": "optimal", "classical": "classical", "learned direct": "direct",
          "learned residual": "residual"}
CAPTION = ("score: 0 = the zero action, 100 = the implicit expert, on the mean episode cost (-return) per scenario; "
           "IQM over scenarios x training seeds, [95% stratified-bootstrap CI]: over training seeds for a seed group "
           "(runs > 1), over evaluation seeds otherwise; success: over every episode of the split")


def leaderboard_lines(rows: list[LeaderRow], width: int = 120) -> list[str]:
    """The leaderboard for the terminal (at most ``width`` columns)."""
    if not rows:
        return []
    n = {sp: max(r.scenarios.get(sp, 0) for r in rows) for sp in SPLITS}
    pw = max(6, max(len(r.policy) + (len(f" [{r.runs} seeds]") if r.runs > 1 else 0) for r in rows))
    head = (f"{'policy':<{pw}} {'role':<9} " + "".join(f"{sp + ' score':>17}{sp + ' success':>17}" for sp in SPLITS))
    lines = [f"Leaderboard ({', '.join(f'{n[sp]} {sp} scenarios' for sp in SPLITS)}):", *_wrap(CAPTION, width),
             "", head, "-" * min(width, len(head))]
    for r in rows:
        label = r.policy + (f" [{r.runs} seeds]" if r.runs > 1 else "")
        cells = "".join(f"{_score_text(r.score[sp]):>17}"
                        + f"{'-' if not math.isfinite(r.success[sp]) else format(r.success[sp], '.0%'):>17}"
                        for sp in SPLITS)
        lines.append(f"{label:<{pw}} {_SHORT.get(r.role, r.role):<9} {cells}")
    return [line[:width].rstrip() for line in lines]


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width=width, subsequent_indent="  ")


def leaderboard_markdown(rows: list[LeaderRow]) -> str:
    """The leaderboard as a markdown table, with its caption."""
    head = ["policy", "role", "runs"] + [f"{sp} {k}" for sp in SPLITS for k in ("score [95% CI]", "success", "scenarios")]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for r in rows:
        cells = []
        for sp in SPLITS:
            s = r.success[sp]
            cells += [_score_text(r.score[sp]), "-" if not math.isfinite(s) else f"{s:.0%}", str(r.scenarios[sp])]
        lines.append(f"| {r.policy} | {r.role} | {r.runs} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n{CAPTION[0].upper() + CAPTION[1:]}."
