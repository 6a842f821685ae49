"""What :mod:`train.compare` writes: the tables (terminal, markdown), the solve-time table, the
output files (CSV, JSON) and the rewriting of the docs (``--update-docs``).

The terminal's verdict and success matrix are :mod:`train.report`'s; the figures are
:mod:`train.compare_figures`'.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from chained_env.scenarios import QUICK, SUITE, SUITE_VERSION, suite_fingerprint

from .cli import command_line as _command_line
from .cli import replace_between
from .evaluate import Episode
from .reproducibility import machine

__all__ = [
    "HEADLINE",
    "cell",
    "command_line",
    "docs_command",
    "fmt",
    "jsonable",
    "markdown_table",
    "print_table",
    "scenarios_markdown",
    "seeds_description",
    "solve_time_markdown",
    "solve_time_rows",
    "table_rows",
    "update_docs",
    "write_csv",
]

REPO = Path(__file__).resolve().parent.parent
#: The figures ``--update-docs`` copies to docs/figures/ (as ``compare_<name>.png``).
DOCS_FIGURES = ("errors_paper_rl", "controls_paper_rl", "paths_ref_circle", "bars_success", "bars_settling_time", "bars_rms_after_T")


#: Columns of the terminal and markdown tables: (metric, header).
HEADLINE = (
    ("success", "success"),
    ("settling_time", "settle [s]"),
    ("iae", "IAE"),
    ("rms_after_T", "RMS e, t>=T"),
    ("peak_u1", "peak u1"),
    ("chatter_u2", "chatter u2"),
    ("saturation_ratio", "saturated"),
    ("episode_return", "return"),
    ("episode_return:cvar_cost", "CVaR10 cost"),  # mean episode cost (-return) of the worst 10% of episodes
)


# -- formatting --------------------------------------------------------------------------------------
def fmt(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if x == 0 or 1e-3 <= abs(x) < 1e4:
        return f"{x:.3g}"
    return f"{x:.2e}"


def _pct(v: float) -> str:
    return "0%" if v == 0 else f"{v:.2%}" if v < 0.01 else f"{v:.1%}" if v < 0.1 else f"{v:.0%}"


def cell(row: dict[str, Any], sep: str = " ") -> str:
    """``mean [lo, hi]`` (just the mean when the interval is a point); ``sep`` between the two."""
    m, lo, hi = row["mean"], row["ci_lo"], row["ci_hi"]
    if row["n_censored"] and row["n_censored"] == row["n"]:
        return "never"
    f = _pct if row["metric"] in ("success", "saturation_ratio") else fmt
    if lo == hi or any(isinstance(v, float) and math.isnan(v) for v in (lo, hi)):
        return f(m)
    return f"{f(m)}{sep}[{f(lo)}, {f(hi)}]"


def _index(summary: list[dict[str, Any]]) -> dict[tuple[str, str, str], dict[str, Any]]:
    return {(r["policy"], r["scenario"], r["metric"]): r for r in summary}


def table_rows(summary, policies: list[str], scenarios: list[str], sep: str = " ",
               roles: dict[str, str] | None = None) -> list[list[str]]:
    """One row per (scenario, policy): scenario, policy, [role,] n, then the HEADLINE cells."""
    idx = _index(summary)
    rows = []
    for s in scenarios:
        for p in policies:
            n = idx[(p, s, "success")]["n"]
            role = [] if roles is None else [roles.get(p, "")]
            rows.append([s, p, *role, str(n)] + [
                fmt(-idx[(p, s, m.split(":")[0])]["cvar"]) if m.endswith(":cvar_cost") else cell(idx[(p, s, m)], sep)
                for m, _ in HEADLINE
            ])
    return rows


def markdown_table(summary, policies: list[str], scenarios: list[str], roles: dict[str, str] | None = None) -> str:
    head = ["scenario", "policy", *([] if roles is None else ["role"]), "n"] + [h for _, h in HEADLINE]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(summary, policies, scenarios, roles=roles)]
    return "\n".join(lines)


def print_table(summary, policies: list[str], scenarios: list[str], title: str, roles: dict[str, str] | None = None) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        print(title)
        print(markdown_table(summary, policies, scenarios, roles))
        return
    table = Table(title=title, show_lines=False)
    for h in ["scenario", "policy", *([] if roles is None else ["role"]), "n"] + [h for _, h in HEADLINE]:
        table.add_column(h, justify="left" if h in ("scenario", "policy", "role") else "right",
                         no_wrap=h in ("scenario", "policy", "role"))
    rows = table_rows(summary, policies, scenarios, sep="\n", roles=roles)
    for i, r in enumerate(rows):
        last_of_scenario = i + 1 == len(rows) or rows[i + 1][0] != r[0]
        table.add_row(*([r[0] if i == 0 or rows[i - 1][0] != r[0] else ""] + r[1:]), end_section=last_of_scenario)
    Console(width=max(160, shutil.get_terminal_size().columns)).print(table)


# -- solve time (policies that report it: baselines.NonlinearMPC) -----------------------------------
def solve_time_rows(episodes: list[Episode]) -> list[dict[str, Any]]:
    """Per (policy, scenario) whose episodes carry ``policy_stats["solve_times"]``: the pooled solve
    time per control step (mean, p99, max, in ms) against ``dt``, the fraction of steps over ``dt``,
    ``realtime`` (p99 < dt) and the fallback count."""
    groups: dict[tuple[str, str], list[Episode]] = {}
    for ep in episodes:
        if ep.policy_stats and "solve_times" in ep.policy_stats:
            groups.setdefault((ep.policy, ep.scenario), []).append(ep)
    rows = []
    for (pol, scen), eps in groups.items():
        # A row's solves after its episode ended (the batch runs until every episode has) are not counted.
        times = np.concatenate([ep.policy_stats["solve_times"][: ep.u.shape[0]] for ep in eps])
        times = times[np.isfinite(times)]
        dt = float(eps[0].policy_stats["dt"])
        fallbacks = sum(int(np.sum(np.asarray(ep.policy_stats.get("outcomes", []))[: ep.u.shape[0]] > 0)) for ep in eps)
        ok = times.size > 0
        rows.append({
            "policy": pol, "scenario": scen, "n_solves": int(times.size), "dt_ms": 1e3 * dt,
            "mean_ms": 1e3 * float(times.mean()) if ok else math.nan,
            "p99_ms": 1e3 * float(np.quantile(times, 0.99)) if ok else math.nan,
            "max_ms": 1e3 * float(times.max()) if ok else math.nan,
            "over_dt": float(np.mean(times > dt)) if ok else math.nan,
            "realtime": bool(ok and np.quantile(times, 0.99) < dt), "fallbacks": fallbacks,
        })
    return rows


def solve_time_markdown(rows: list[dict[str, Any]]) -> str:
    head = ["scenario", "policy", "solves", "mean [ms]", "p99 [ms]", "max [ms]", "dt [ms]", "steps > dt", "real time (p99 < dt)", "fallbacks"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['policy']} | {r['n_solves']} | {fmt(r['mean_ms'])} | {fmt(r['p99_ms'])} | "
                     f"{fmt(r['max_ms'])} | {fmt(r['dt_ms'])} | {_pct(r['over_dt']) if r['n_solves'] else '-'} | "
                     f"{'yes' if r['realtime'] else 'NO'} | {r['fallbacks']} |")
    return "\n".join(lines)


def seeds_note(scenarios, n_seeds: int | None) -> str:
    """How many seeds each scenario ran, in words: ``"1 seed for the deterministic scenario (paper_rl),
    3 for the others"``, ``"3 seeds per scenario"``."""
    def seeds(counts: list[int]) -> str:
        counts = sorted(set(counts))
        return "/".join(map(str, counts)) + (" seed" if counts == [1] else " seeds")

    det = [s for s in scenarios if s.deterministic]
    other = [len(s.seeds_for(n_seeds)) for s in scenarios if not s.deterministic]
    if not det or not other:
        return f"{seeds(other or [1])} per scenario" + (" (deterministic)" if not other else "")
    what = "scenario" if len(det) == 1 else "scenarios"
    rest = seeds(other).removesuffix(" seeds").removesuffix(" seed")
    return f"1 seed for the deterministic {what} ({', '.join(s.name for s in det)}), {rest} for the others"


def seeds_description(scenarios, n_seeds: int | None) -> str:
    """``"seeds 0-2 (paper: 0)"``: the seeds every scenario ran, the deterministic ones apart."""
    def rng(seeds):
        seeds = list(seeds)
        return str(seeds[0]) if len(seeds) == 1 else (
            f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) else ",".join(map(str, seeds)))

    groups: dict[str, list[str]] = {}
    for s in scenarios:
        groups.setdefault(rng(s.seeds_for(n_seeds)), []).append(s.name)
    main_key = max(groups, key=lambda k: len(groups[k]))
    rest = [f"{', '.join(v)}: {k}" for k, v in groups.items() if k != main_key]
    return f"seeds {main_key}" + (f" ({'; '.join(rest)})" if rest else "")



# -- output files ------------------------------------------------------------------------------------
def jsonable(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else None
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return jsonable(v.item())
    return v


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """``rows`` as CSV; the columns are every key, in first-seen order (rows may lack some: empty)."""
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)



def command_line(argv: list[str] | None) -> str:
    """``python -m train.compare`` and the arguments as run (``None``: ``sys.argv[1:]``)."""
    return _command_line(argv, "python -m train.compare")


def docs_command(argv: list[str] | None) -> str:
    """The command as run, without ``--out DIR`` (where a rerun writes does not matter)."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    if "--out" in args:
        i = args.index("--out")
        del args[i : i + 2]
    return command_line(args)


def scenarios_markdown() -> str:
    """The suite as a markdown table (name, split, family, env, keyword arguments, seeds, in --quick)."""
    lines = [(f"Suite {SUITE_VERSION}, fingerprint `{suite_fingerprint()}`; every scenario runs 10 s. Split: `train` "
              "(training and tuning may use it) or `held-out` (evaluation only; the training and tuning commands "
              "refuse it without `--allow-held-out`)."), "",
             "| scenario | split | family | description | env | kwargs | seeds | quick |", "|---|---|---|---|---|---|---|---|"]
    for s in SUITE.values():
        kw = ", ".join(f"{k}={v!r}" for k, v in s.kwargs.items()) or "-"
        seeds = f"{s.seeds[0]}" if s.deterministic else f"{s.seeds[0]}..{s.seeds[-1]}"
        desc = s.description.replace("|", "\\|")
        lines.append(f"| {s.name} | {s.split} | {s.family} | {desc} | {s.env_id} | `{kw}` | {seeds} | "
                     f"{'yes' if s.name in QUICK else ''} |")
    return "\n".join(lines)


def _in_repo(source: str, repo: Path) -> str:
    """``source`` relative to ``repo`` where it is inside it (``models/NAME``), else as it is."""
    try:
        return Path(source).resolve().relative_to(repo.resolve()).as_posix() if source and Path(source).is_absolute() else source
    except ValueError:
        return source


def update_docs(title: str, table_md: str, command: str, seeds_note: str, seconds: float, figures: list[Path],
                verdict_md: str = "", results: dict | None = None, *, repo: Path = REPO,
                doc_figures: tuple[str, ...] = DOCS_FIGURES) -> None:
    """``docs/results/compare_quick.md`` (verdict and table), ``docs/results/compare_quick.json`` (every
    episode's metrics and the summary, which tests/test_reproducible.py recomputes), ``docs/figures/compare_*.png``,
    and the marked blocks of ``docs/comparison.md`` and ``README.md`` (``compare-verdict``,
    ``compare-table``, ``compare-scenarios``), where present.

    Nothing machine-dependent goes into the docs except the one wall-time figure of this run; the
    rest is a function of the code, the models and the command.
    """
    (repo / "docs/results").mkdir(parents=True, exist_ok=True)
    (repo / "docs/figures").mkdir(parents=True, exist_ok=True)
    regen = f"Regenerate (verdict, tables, figures and these blocks) with:\n\n```bash\n{command}\n```"
    block = f"{title}. {regen}\n\n{table_md}"
    verdict_block = f"{regen}\n\n{verdict_md}" if verdict_md else ""
    (repo / "docs/results/compare_quick.md").write_text(
        f"# Comparison ({seeds_note})\n\nWall time of this run: {seconds:.0f} s.\n\n## Verdict\n\n{verdict_block}\n\n"
        f"## Full table\n\n{block}\n")
    if results is not None:
        keep = {k: results[k] for k in ("command", "suite", "policies", "metrics", "episodes", "summary", "verdict")
                if k in results}
        keep["machine"] = machine()  # (tests/test_reproducible.py: bitwise on this one, the contract elsewhere)
        if "policies" in keep:  # (model folders named from the checkout, not by this machine's path to it)
            keep["policies"] = [{**p, "source": _in_repo(p.get("source", ""), repo)} for p in keep["policies"]]
        (repo / "docs/results/compare_quick.json").write_text(json.dumps(jsonable(keep), indent=0, sort_keys=True) + "\n")
    for f in figures:
        if f.stem in doc_figures:
            shutil.copyfile(f, repo / "docs/figures" / f"compare_{f.name}")
    for doc in (repo / "docs/comparison.md", repo / "README.md"):
        replace_between(doc, "compare-table", block)
        if verdict_block:
            replace_between(doc, "compare-verdict", verdict_block)
        replace_between(doc, "compare-scenarios", scenarios_markdown())


