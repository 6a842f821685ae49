"""What :mod:`train.compare` prints and how it draws: roles, the verdict's inputs, the short terminal
report, progress that suits a log file, and the line styles of the figures.

- :func:`policy_role`: every policy's role (``expert``, ``optimal control``, ``classical``,
  ``learned direct``, ``learned residual``), shown in every table and figure.
- :func:`verdict_values`: the per-episode values the verdict (:mod:`train.verdict`) bootstraps.
- :func:`terminal_report`: the default terminal output (the leaderboard of :mod:`train.score`
  first, then the Verdict, then the success rate of every policy per scenario, then where the full
  table is): about 90 lines and <= 120 columns for
  the quick run with the shipped models; ``--full`` adds the full table.
- :class:`Progress`: a tqdm bar on a terminal; on a pipe or a file, one plain line every ~10% of
  the work (a log gets a dozen short lines, not one 14,000-character line of carriage returns).
- :func:`styles`: experts solid/dashed black on top, optimal control (NMPC) dark green dashed,
  classical controllers grey, learned policies in a 10-colour palette (solid: residual, dash-dot: direct).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from .verdict import PairVerdict, display_name, format_verdict, verdicts

__all__ = ["LEARNED_PALETTE", "OPTIMAL_CONTROL_COLORS", "Progress", "policy_role", "styles", "success_matrix",
           "terminal_report", "verdict_values"]

#: Ten colours that stay distinct from each other and from the experts' black and the classical grey
#: (tab10 without its grey, plus navy).
#: The experts other than the reference (dashed): a colour of their own, not black (the reference's).
OTHER_EXPERT_COLOR = "#8b0000"
LEARNED_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#bcbd22",
                   "#17becf", "#000080")
#: The optimal-control peers (NMPC): dark greens, dashed, neither the experts' nor the palette's colours.
OPTIMAL_CONTROL_COLORS = ("#006400", "#3cb371", "#2f4f4f", "#808000")


def policy_role(name: str, source: str, key: str, experts: tuple[str, ...]) -> str:
    """The role of a policy: ``expert`` (a fixed-time law in ``experts``), ``optimal control`` (the
    NMPC controllers, :data:`train.registry.OPTIMAL_CONTROL`), ``classical`` (another built-in
    controller, or the ``zero``/``random`` floors), ``learned residual`` or ``learned direct`` (an
    SB3 model: its ``config.json``'s ``mode``; a bare zip is direct)."""
    if source == "builtin":
        from .registry import OPTIMAL_CONTROL

        if (key or name) in experts:
            return "expert"
        return "optimal control" if (key or name) in OPTIMAL_CONTROL else "classical"
    path = Path(source)
    cfg = (path if path.is_dir() else path.parent) / "config.json"
    mode = "direct"
    if cfg.is_file():
        try:
            mode = json.loads(cfg.read_text()).get("mode", "direct")
        except (OSError, json.JSONDecodeError):
            mode = "direct"
    return "learned residual" if mode == "residual" else "learned direct"


def verdict_values(episodes) -> dict[tuple[str, str], dict[int, dict[str, float]]]:
    """``(policy, scenario) -> {seed: deciding metric values}`` from compare's episodes."""
    from .verdict import episode_values

    out: dict[tuple[str, str], dict[int, dict[str, float]]] = {}
    for ep in episodes:
        out.setdefault((ep.policy, ep.scenario), {})[ep.seed] = episode_values(ep.metrics, ep.u_max)
    return out


def reference_expert(names: list[str], roles: dict[str, str]) -> str | None:
    """The reference of the verdict: ``implicit`` if evaluated, else the first expert, else ``None``."""
    if "implicit" in names and roles.get("implicit") == "expert":
        return "implicit"
    return next((n for n in names if roles.get(n) == "expert"), None)


def compute_verdicts(episodes, names: list[str], roles: dict[str, str], scenarios: list[str],
                     n_boot: int, groups: dict[str, list[str]] | None = None) -> tuple[str | None, list[PairVerdict]]:
    """The reference expert and the verdict of every other policy in ``names`` against it, each
    with its role (learned, classical and MPC controllers, the other experts; ``groups``: the seed
    groups among ``names``, ``{name: [members]}``; see :func:`train.verdict.verdicts`)."""
    ref = reference_expert(names, roles)
    if ref is None:
        return None, []
    others = [(n, roles[n]) for n in names if n != ref]
    return ref, verdicts(verdict_values(episodes), ref, others, scenarios, n_boot, groups=groups)


_SHORT = {"expert": "expert", "optimal control": "optimal", "classical": "classical", "learned direct": "direct",
          "learned residual": "residual"}


def success_matrix(summary, names: list[str], roles: dict[str, str], scenarios: list[str], width: int = 120) -> list[str]:
    """Success rate of every policy (with its role) per scenario: one line per policy; scenarios in
    several blocks if they do not fit in ``width``."""
    idx = {(r["policy"], r["scenario"]): r for r in summary if r["metric"] == "success"}
    labels = {n: display_name(n, roles[n]) for n in names}
    pw = max(len(v) for v in labels.values())
    lead = pw + 1 + 10
    cw = max(8, max(len(s) for s in scenarios) + 1)
    per = max(1, (width - lead) // cw)
    lines = ["Success rate (settled by T and in the band at the end), every policy:"]
    for k in range(0, len(scenarios), per):
        block = scenarios[k : k + per]
        lines.append(f"{'policy':<{pw}} {'role':<9} " + "".join(f"{s:>{cw}}" for s in block))
        for n in names:
            cells = []
            for s in block:
                r = idx.get((n, s))
                cells.append("-" if r is None else f"{r['mean']:.0%}")
            lines.append(f"{labels[n]:<{pw}} {_SHORT.get(roles[n], roles[n]):<9} " + "".join(f"{c:>{cw}}" for c in cells))
    return [line[:width].rstrip() for line in lines]


def terminal_report(title: str, ref: str | None, pairs: list[PairVerdict], summary, names: list[str],
                    roles: dict[str, str], scenarios: list[str], seeds_note: str, width: int = 120,
                    board: list[str] | None = None) -> list[str]:
    """The default terminal output: the title, the leaderboard (``board``: :func:`train.score.leaderboard_lines`),
    the Verdict, the success matrix (see the module docstring)."""
    import textwrap

    lines = textwrap.wrap(title, width=width)
    lines.append("")
    if board:
        lines += [*board, ""]
    if ref is None:
        lines += ["Verdict: no expert among the policies, so no verdict (add `implicit` to --policies)."]
    else:
        lines += format_verdict(pairs, ref, seeds_note, width)
    lines += ["", *success_matrix(summary, names, roles, scenarios, width)]
    return lines


class Progress:
    """``update(label)`` per finished item: a tqdm bar on a terminal, else a line every ~10%."""

    def __init__(self, total: int, desc: str = "compare", stream=None, unit: str = "run"):
        self.total, self.desc, self.n, self.unit = total, desc, 0, unit
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.perf_counter()
        self.bar = None
        self.every = max(1, math.ceil(total / 10))
        isatty = getattr(self.stream, "isatty", None)
        if isatty is not None and isatty():
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True)

    def set_postfix_str(self, label: str) -> None:
        """The label of the item under way (tqdm's name): the next :meth:`update` without one shows it."""
        self.label = label

    def update(self, label: str = "") -> None:
        self.n += 1
        label = label or getattr(self, "label", "")
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update()
        elif self.n % self.every == 0 or self.n == self.total:
            print(f"{self.desc}: {self.n}/{self.total} {self.unit}s, {time.perf_counter() - self.t0:.0f} s"
                  + (f" (last: {label})" if label else ""), file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def styles(names: list[str], roles: dict[str, str]) -> dict[str, dict[str, Any]]:
    """Matplotlib keyword arguments per policy: ``color``, ``ls``, ``lw``, ``zorder``, ``label`` (name and role).

    Experts: the reference (``implicit``) solid black and on top, other experts dashed dark red. Optimal
    control (NMPC): :data:`OPTIMAL_CONTROL_COLORS` in order, dashed. Classical: greys, dotted. Learned:
    :data:`LEARNED_PALETTE` in order (wrapping after 10), solid for residual, dash-dot for direct.
    """
    out: dict[str, dict[str, Any]] = {}
    k_learned = k_classical = k_expert = k_optimal = 0
    greys = ("0.45", "0.6", "0.3", "0.7")
    for n in names:
        role = roles.get(n, "classical")
        label = f"{display_name(n, role)} ({role})" if role != "expert" else f"{display_name(n, role)}"
        if role == "expert":
            ls = "-" if (n == "implicit" or k_expert == 0 and "implicit" not in names) else "--"
            out[n] = {"color": "black" if ls == "-" else OTHER_EXPERT_COLOR, "ls": ls, "lw": 1.8 if ls == "-" else 1.2,
                      "zorder": 5 if ls == "-" else 4, "label": label}
            k_expert += 1
        elif role == "optimal control":
            out[n] = {"color": OPTIMAL_CONTROL_COLORS[k_optimal % len(OPTIMAL_CONTROL_COLORS)], "ls": "--", "lw": 1.2,
                      "zorder": 4, "label": label}
            k_optimal += 1
        elif role == "classical":
            out[n] = {"color": greys[k_classical % len(greys)], "ls": ":", "lw": 1.1, "zorder": 2, "label": label}
            k_classical += 1
        else:
            out[n] = {"color": LEARNED_PALETTE[k_learned % len(LEARNED_PALETTE)],
                      "ls": "-" if role == "learned residual" else "-.", "lw": 0.9, "zorder": 3, "label": label}
            k_learned += 1
    return out
