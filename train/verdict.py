"""The verdict of a comparison: each policy against the reference expert, per scenario.

Every policy but the reference is judged, with its role: learned policies, classical and MPC
controllers, the floors (``zero``, ``random``) and the other experts (``train.report.compute_verdicts``).

:func:`verdicts` pairs every judged policy's episodes with the reference expert's on the *same*
seeds of the same scenario and bootstraps over those seed pairs (one resample of seed indices
serves both policies: a paired bootstrap). For each deciding metric it gives the learned/expert
ratio of the means (for ``success``, the difference of the rates in percentage points) with a 95%
percentile interval, and a label:

- ``better`` / ``worse``: the whole interval is on that side, beyond a 5% practical margin
  (ratio below 0.95 or above 1.05; for success, the whole interval above or below 0);
- ``same`` (printed "no clear difference"): otherwise.

A *seed group* (one recipe trained with several seeds, ``groups`` of :func:`verdicts`) is judged as
one policy: its members' values form a (training seed x evaluation seed) matrix, and
:func:`paired_bootstrap_groups` resamples both axes together in each draw (training seeds, and
evaluation seeds shared with the expert, so the pairing with the expert stays), a two-level
bootstrap: the interval covers both how seeds of training and how evaluation episodes vary, and a
group whose seeds disagree gets "no clear difference" where one lucky seed alone would not.

A scenario with one seed is deterministic (fixed x0, deterministic disturbance, no noise): its one
episode is exact, the interval is the point, and the label is the margin test alone.

The overall label of a (policy, scenario) pair: the success label when success differs; otherwise
``better`` if some metric is better and none worse, ``worse`` in the mirror case, ``mixed`` if some
are better and some worse (a trade-off: the cells say which), ``same`` if none differs.

Roles (every table and figure carries one): ``expert`` (the fixed-time laws), ``optimal control``
(the NMPC controllers, ``nmpc*``), ``classical`` (the other built-in controllers and the trivial
``zero``/``random`` floors), ``learned direct``
and ``learned residual`` (SB3 models, from their ``config.json``'s ``mode``; a bare zip is direct).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "DECIDING",
    "LABELS",
    "MARGIN",
    "ROLES",
    "MetricVerdict",
    "PairVerdict",
    "display_name",
    "format_verdict",
    "in_words",
    "paired_bootstrap",
    "paired_bootstrap_groups",
    "verdict_markdown",
    "verdicts",
]

ROLES = ("expert", "optimal control", "classical", "learned direct", "learned residual")
LABELS = {"better": "better", "worse": "worse", "mixed": "mixed", "same": "no clear difference"}
MARGIN = 0.05
"""Practical margin of the ratio metrics: a ratio inside [1 - MARGIN, 1 + MARGIN] is never a difference."""

#: Deciding metrics: (key, header, how it is compared). ``chatter`` and ``peak_u`` are derived per
#: episode (see :func:`episode_values`); the others are fields of ``RolloutMetrics``.
DECIDING: tuple[tuple[str, str, str], ...] = (
    ("success", "success", "difference"),
    ("iae", "IAE", "ratio"),
    ("rms_after_T", "RMS>T", "ratio"),
    ("chatter", "chatter>T", "ratio"),
    ("peak_u", "peak|u|", "ratio"),
)
DEFINITIONS = {
    "success": "success rate, policy minus expert, in percentage points",
    "iae": "IAE = int |e| dt, policy / expert (lower is better)",
    "rms_after_T": "RMS of |e| for t >= T, policy / expert",
    "chatter": "chattering after T: mean |du_j| per step, summed over j in units of u_max_j, policy / expert",
    "peak_u": "peak |u|: max_j max_t |u_j| / u_max_j, policy / expert",
}


def episode_values(metrics: Any, u_max: Sequence[float]) -> dict[str, float]:
    """The deciding metrics of one episode (``metrics``: a ``RolloutMetrics`` or its dict)."""
    m = metrics if isinstance(metrics, dict) else metrics.as_dict()
    u1, u2 = float(u_max[0]), float(u_max[1])
    return {
        "success": float(bool(m["success"])),
        "iae": float(m["iae"]),
        "rms_after_T": float(m["rms_after_T"]),
        "chatter": float(m["chatter_u1"]) / u1 + float(m["chatter_u2"]) / u2,
        "peak_u": max(float(m["peak_u1"]) / u1, float(m["peak_u2"]) / u2),
    }


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``num / den`` with 0/0 = 1 and x/0 = inf (x > 0)."""
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = num / den
    r = np.where((den == 0) & (num == 0), 1.0, r)
    return np.where((den == 0) & (num > 0), math.inf, r)


def paired_bootstrap(
    learned: np.ndarray, expert: np.ndarray, kind: str, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """Point value and percentile CI of ``mean(learned)/mean(expert)`` (``kind="ratio"``) or of
    ``mean(learned) - mean(expert)`` (``"difference"``), resampling the seed *pairs* together."""
    if kind not in ("ratio", "difference"):
        raise ValueError(f"`kind` must be 'ratio' or 'difference', got {kind!r}")
    a, b = np.asarray(learned, dtype=np.float64), np.asarray(expert, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"`learned` and `expert` must be 1-D of the same length, got {a.shape} and {b.shape}")
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size == 0:
        return (math.nan, math.nan, math.nan)
    stat = (lambda x, y: _ratio(x.mean(axis=-1), y.mean(axis=-1))) if kind == "ratio" else (
        lambda x, y: x.mean(axis=-1) - y.mean(axis=-1))
    point = float(stat(a, b))
    if a.size == 1:
        return (point, point, point)
    idx = np.random.default_rng(seed).integers(0, a.size, size=(n_boot, a.size))
    s = stat(a[idx], b[idx])
    alpha = (1.0 - level) / 2.0
    if np.all(np.isinf(s)):
        return (point, math.inf, math.inf)
    lo, hi = np.quantile(s, [alpha, 1.0 - alpha], method="linear")
    return (point, float(lo), float(hi))


def paired_bootstrap_groups(
    learned: np.ndarray, expert: np.ndarray, kind: str, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """:func:`paired_bootstrap` for a seed group: ``learned`` is ``(training seeds, evaluation seeds)``,
    ``expert`` ``(evaluation seeds,)``. The statistic is the ratio (or difference) of the grand mean
    of ``learned`` to the mean of ``expert``; each draw resamples the training seeds and the
    evaluation seeds (the same evaluation seeds for both policies: paired). Evaluation seeds with a
    non-finite value in either are dropped. One training seed is exactly :func:`paired_bootstrap`."""
    if kind not in ("ratio", "difference"):
        raise ValueError(f"`kind` must be 'ratio' or 'difference', got {kind!r}")
    a, b = np.asarray(learned, dtype=np.float64), np.asarray(expert, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 1 or a.shape[1] != b.shape[0]:
        raise ValueError(f"`learned` must be (training seeds, evaluation seeds) and `expert` (evaluation seeds,), "
                         f"got {a.shape} and {b.shape}")
    if a.shape[0] == 1:
        return paired_bootstrap(a[0], b, kind, n_boot, seed, level)
    ok = np.all(np.isfinite(a), axis=0) & np.isfinite(b)
    a, b = a[:, ok], b[ok]
    if b.size == 0:
        return (math.nan, math.nan, math.nan)
    stat = _ratio if kind == "ratio" else np.subtract
    point = float(stat(a.mean(), b.mean()))
    m, n = a.shape
    rng = np.random.default_rng(seed)
    idx_s = rng.integers(0, n, size=(n_boot, n))
    idx_m = rng.integers(0, m, size=(n_boot, m))
    s = stat(a[idx_m[:, :, None], idx_s[:, None, :]].mean(axis=(1, 2)), b[idx_s].mean(axis=1))
    alpha = (1.0 - level) / 2.0
    if np.all(np.isinf(s)):
        return (point, math.inf, math.inf)
    lo, hi = np.quantile(s, [alpha, 1.0 - alpha], method="linear")
    return (point, float(lo), float(hi))


def _label(kind: str, better: str, point: float, lo: float, hi: float) -> str:
    if not math.isfinite(point) and not math.isinf(point):
        return "same"
    if kind == "difference":
        if lo > 0:
            return "better" if better == "higher" else "worse"
        if hi < 0:
            return "worse" if better == "higher" else "better"
        return "same"
    if hi < 1.0 - MARGIN:
        return "better"
    if lo > 1.0 + MARGIN:
        return "worse"
    return "same"


@dataclass(frozen=True)
class MetricVerdict:
    metric: str
    point: float
    lo: float
    hi: float
    label: str
    expert_mean: float
    learned_mean: float


@dataclass(frozen=True)
class PairVerdict:
    """One learned policy against the reference expert on one scenario."""

    scenario: str
    policy: str
    role: str
    n: int
    metrics: dict[str, MetricVerdict] = field(default_factory=dict)
    n_train: int = 1
    """Training seeds: more than 1 for a seed group (``n`` counts the evaluation seeds)."""

    @property
    def label(self) -> str:
        s = self.metrics["success"].label
        if s != "same":
            return s
        labels = {v.label for k, v in self.metrics.items() if k != "success"}
        if "better" in labels and "worse" in labels:
            return "mixed"
        return "better" if "better" in labels else "worse" if "worse" in labels else "same"

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario, "policy": self.policy, "role": self.role, "n": self.n, "label": self.label,
            **({"n_train": self.n_train} if self.n_train > 1 else {}),
            **{f"{k}_{f}": getattr(v, f) for k, v in self.metrics.items()
               for f in ("point", "lo", "hi", "label", "expert_mean", "learned_mean")},
        }


def verdicts(
    values: dict[tuple[str, str], dict[int, dict[str, float]]],
    reference: str,
    learned: Iterable[tuple[str, str]],
    scenarios: Iterable[str],
    n_boot: int = 2000,
    groups: dict[str, list[str]] | None = None,
) -> list[PairVerdict]:
    """Paired verdicts of every learned policy against ``reference`` on every scenario.

    :param values: ``(policy, scenario) -> {seed: episode_values(...)}``.
    :param reference: the reference expert's policy name.
    :param learned: ``(name, role)`` of the policies to judge.
    :param scenarios: scenario names, in order.
    :param groups: ``{name: [member policies]}`` of the learned names that are seed groups: judged
        on their members' values by :func:`paired_bootstrap_groups`, on the evaluation seeds every
        member and the expert ran.
    """
    learned = list(learned)
    groups = groups or {}
    out = []
    better_of = {"success": "higher"}
    for s in scenarios:
        ref = values.get((reference, s))
        if not ref:
            continue
        for name, role in learned:
            members = groups.get(name)
            runs = [values.get((m, s)) for m in members] if members else [values.get((name, s))]
            runs = [r for r in runs if r]
            if not runs:
                continue
            seeds = sorted(set(ref).intersection(*runs))
            mv = {}
            for key, _, kind in DECIDING:
                a = np.array([[r[k][key] for k in seeds] for r in runs])
                b = np.array([ref[k][key] for k in seeds])
                if members:
                    point, lo, hi = paired_bootstrap_groups(a, b, kind, n_boot)
                else:
                    point, lo, hi = paired_bootstrap(a[0], b, kind, n_boot)
                mv[key] = MetricVerdict(key, point, lo, hi, _label(kind, better_of.get(key, "lower"), point, lo, hi),
                                        float(np.mean(b)), float(np.mean(a)))
            out.append(PairVerdict(s, name, role, len(seeds), mv, len(runs)))
    return out


# -- formatting --------------------------------------------------------------------------------------
_MARK = {"better": "+", "worse": "-", "same": " ", "mixed": "~"}


def _num(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if math.isinf(x):
        return "inf"
    if x == 0 or 1e-2 <= abs(x) < 1e4:
        return f"{x:.3g}"
    return f"{x:.1e}"


def _cell(v: MetricVerdict) -> str:
    if v.metric == "success":
        return f"{v.point * 100:+.0f}pp{_MARK[v.label]}" if math.isfinite(v.point) else "-"
    if math.isinf(v.point):
        return f"inf{_MARK[v.label]}"
    if not math.isfinite(v.point):
        return "-"
    return f"{_ratio_text(v.point)}x{_MARK[v.label]}"


def _ratio_text(x: float) -> str:
    """A ratio as a plain number: ``0.53``, ``13.54``, ``145``, ``0.005``; ``1.2e+05`` only beyond 1e4 or below 1e-4."""
    if 0.01 <= x < 100:
        return f"{x:.2f}"
    if 100 <= x < 1e4:
        return f"{x:.0f}"
    if 1e-4 <= x < 0.01:
        return f"{x:.1g}"
    return f"{x:.1e}"


def _expert_cells(v: dict[str, MetricVerdict]) -> list[str]:
    return [f"{v['success'].expert_mean:.0%}"] + [_num(v[k].expert_mean) for k, _, _ in DECIDING[1:]]


def display_name(name: str, role: str) -> str:
    """``implicit`` -> ``implicit expert``; other names unchanged."""
    return f"{name} expert" if role == "expert" and not name.endswith("expert") else name


def _label_of(p: PairVerdict) -> str:
    """The policy's name; a seed group's with its number of training seeds."""
    return p.policy if p.n_train == 1 else f"{p.policy} [{p.n_train} seeds]"


_SHORT_ROLE = {"learned direct": "direct", "learned residual": "residual", "expert": "expert", "classical": "classical",
               "optimal control": "optimal"}


def format_verdict(pairs: list[PairVerdict], reference: str, seeds_note: str, width: int = 120) -> list[str]:
    """The terminal's Verdict section (plain text, at most ``width`` columns)."""
    ref_name = display_name(reference, "expert")
    lines = [
        f"Verdict: each policy against the {ref_name} (the reference), per scenario; {seeds_note}",
        "  expert rows: its means (chatter>T and peak|u| in units of u_max); other rows: policy/expert ratio of the",
        "  means (success: difference in percentage points). + better, - worse, blank: no clear difference (paired",
        f"  bootstrap over the same seeds, 95%, {MARGIN:.0%} margin). mixed: better on some metrics, worse on others.",
    ]
    if not pairs:
        return lines + ["  (no policy besides the reference expert in this run: nothing to judge)"]
    heads = [h for _, h, _ in DECIDING]
    pw = max(len(ref_name), max(len(_label_of(p)) for p in pairs))
    sw = max(8, max(len(p.scenario) for p in pairs))
    rw = 8
    cw = 10
    head = f"{'scenario':<{sw}} {'policy':<{pw}} {'role':<{rw}} " + "".join(f"{h:>{cw}}" for h in heads) + "  verdict"
    lines += ["", head[:width], "-" * min(width, len(head))]
    last = None
    for p in pairs:
        if p.scenario != last:
            note = " (1 ep.)" if p.n == 1 else ""
            ex = _expert_cells(p.metrics)
            lines.append(f"{p.scenario:<{sw}} {ref_name:<{pw}} {'expert':<{rw}} "
                         + "".join(f"{c:>{cw}}" for c in ex) + f"  reference{note}")
            last = p.scenario
        cells = [_cell(p.metrics[k]) for k, _, _ in DECIDING]
        lines.append(f"{'':<{sw}} {_label_of(p):<{pw}} {_SHORT_ROLE.get(p.role, p.role):<{rw}} "
                     + "".join(f"{c:>{cw}}" for c in cells) + f"  {LABELS[p.label]}")
    lines += ["", *wrap("In words: " + in_words(pairs, reference), width)]
    return [line[:width].rstrip() for line in lines]


def wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width=width, subsequent_indent="  ")


def _join(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def in_words(pairs: list[PairVerdict], reference: str) -> str:
    """Plain words, one sentence per role (learned residual, learned direct, optimal control, classical, other experts):
    how often it beats the reference, on which metrics it wins and loses, and in which scenarios it is worse."""
    ref_name = display_name(reference, "expert")
    heads = {k: h for k, h, _ in DECIDING}
    parts = []
    for role in ("learned residual", "learned direct", "optimal control", "classical", "expert"):
        mine = [p for p in pairs if p.role == role]
        if not mine:
            continue
        names = list(dict.fromkeys(p.policy for p in mine))
        n_pol, one = len(names), len(names) == 1
        count = {lab: sum(p.label == lab for p in mine) for lab in LABELS}
        which = f"{n_pol} {'policy' if one else 'policies'}" + (f": {_join(names)}" if n_pol <= 3 else "")
        kind = {"expert": "other expert", "optimal control": "optimal-control"}.get(role, role.split()[-1])
        s = (f"the {kind} {'policy' if one else 'policies'} ({which}) {'is' if one else 'are'} better than "
             f"the {ref_name} in {count['better']} of "
             f"{len(mine)} (policy, scenario) runs, worse in {count['worse']}, mixed in {count['mixed']}")
        wins, losses = [], []
        for key, _, _ in DECIDING:
            b = [p for p in mine if p.metrics[key].label == "better"]
            w = [p for p in mine if p.metrics[key].label == "worse"]
            if len(b) * 2 > len(mine):
                best = min(p.metrics[key].point for p in b)
                wins.append(f"{heads[key]} ({len(b)}/{len(mine)}"
                            + (f", down to {best:.2g}x" if key != "success" else "") + ")")
            if len(w) * 2 > len(mine):
                losses.append(f"{heads[key]} ({len(w)}/{len(mine)})")
        if wins:
            s += f"; {'it wins' if one else 'they win'} on {_join(wins)}"
        if losses:
            s += f"; {'it loses' if one else 'they lose'} on {_join(losses)}"
        scen = list(dict.fromkeys(p.scenario for p in mine))
        worse_s = [sc for sc in scen if any(p.scenario == sc and p.label == "worse" for p in mine)]
        if worse_s and len(worse_s) < len(scen):
            s += f"; worse somewhere on {_join(worse_s)}"
        fails = {}
        for p in mine:
            if p.metrics["success"].label == "worse":
                fails[p.policy] = fails.get(p.policy, 0) + 1
        if fails:
            s += "; fewer successes than the expert: " + _join(
                [f"{k} in {v} of {len(scen)} scenarios" for k, v in fails.items()])
        parts.append(s)
    return ". ".join(p[0].upper() + p[1:] for p in parts) + "." if parts else "nothing to judge."


def _is_reference(p: PairVerdict) -> bool:
    """Whether a policy did what the reference did on a scenario: the same success, every ratio 1.00."""
    return p.metrics["success"].point == 0 and all(
        abs(p.metrics[k].point - 1.0) < 0.005 for k, _, kind in DECIDING if kind == "ratio")


def residual_reading(pairs: list[PairVerdict], reference: str) -> str:
    """How to read the residual rows, in numbers taken from them: where a residual is the reference
    (its safety net hands over outside its training region) and, elsewhere, its IAE and peak |u|
    ratios and labels. Empty without residual rows."""
    mine = [p for p in pairs if p.role == "learned residual"]
    if not mine:
        return ""
    ref_name = display_name(reference, "expert")
    scen = list(dict.fromkeys(p.scenario for p in mine))
    same = [sc for sc in scen if all(_is_reference(p) for p in mine if p.scenario == sc)]
    rest = [p for p in mine if p.scenario not in same]
    s = "Reading the residual rows: "
    if same:
        s += f"on {_join(same)} every residual policy is the {ref_name} (same success, every ratio 1.00)"
    if rest:
        iae = [p.metrics["iae"].point for p in rest]
        peak = [p.metrics["peak_u"].point for p in rest]
        succ = {round(p.metrics["success"].point * 100) for p in rest}
        labels = sorted({LABELS[p.label] for p in rest})
        s += ("; on " if same else "on ") + (
            f"{_join(list(dict.fromkeys(p.scenario for p in rest)))} their IAE is {min(iae):.2f}-{max(iae):.2f}x the "
            f"expert's and their peak |u| {min(peak):.2f}-{max(peak):.2f}x, success "
            + ("unchanged" if succ == {0} else f"{min(succ):+d} to {max(succ):+d}pp")
            + f": labelled {_join(labels)}")
    return s + "."


def verdict_markdown(pairs: list[PairVerdict], reference: str) -> str:
    """The verdict as a markdown table (every cell with its interval), then the sentence."""
    ref_name = display_name(reference, "expert")
    head = ["scenario", "policy", "role", "n"] + [h.replace("|", "\\|") for _, h, _ in DECIDING] + ["verdict"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    last = None
    for p in pairs:
        if p.scenario != last:
            lines.append(f"| {p.scenario} | **{ref_name}** (reference) | expert | {p.n} | "
                         + " | ".join(_expert_cells(p.metrics)) + " | reference |")
            last = p.scenario
        cells = []
        for k, _, kind in DECIDING:
            v = p.metrics[k]
            c = _cell(v).rstrip("+- ~")
            if v.lo != v.hi and math.isfinite(v.lo):
                c += (f" [{v.lo * 100:+.0f}, {v.hi * 100:+.0f}]" if kind == "difference"
                      else f" [{_num(v.lo)}, {_num(v.hi)}]")
            cells.append(f"**{c}**" if v.label == "better" else f"*{c}*" if v.label == "worse" else c)
        n = p.n if p.n_train == 1 else f"{p.n_train}x{p.n}"
        lines.append(f"| {p.scenario} | {_label_of(p)} | {p.role} | {n} | " + " | ".join(cells) + f" | {LABELS[p.label]} |")
    defs = "; ".join(f"{h}: {DEFINITIONS[k]}" for k, h, _ in DECIDING)
    return "\n".join(lines) + (
        f"\n\nBold: better than the {ref_name}, italic: worse (paired bootstrap over the same seeds, 95% interval in "
        f"brackets, {MARGIN:.0%} margin on ratios; one episode of a deterministic scenario is exact). {defs}.\n\n"
        f"In words: {in_words(pairs, reference)}"
        + (f"\n\n{residual_reading(pairs, reference)}" if residual_reading(pairs, reference) else "")
    )
