"""Compare policies on the versioned scenario suite: metrics with bootstrap CIs, tables and figures.

    python -m train.compare --quick                       # the README's main command (chained-compare --quick)
    python -m train.compare --scenarios paper nominal --policies fixed_time implicit pd zero --seeds 5
    python -m train.compare --policies implicit models/sac_residual_s0 path/to/model.zip
    python -m train.compare --policies implicit group:sac_residual   # a seed group: one row, CIs over training seeds
    python -m train.compare --list                        # scenarios and policy names
    python -m train.compare --help

Policies: the controllers of :mod:`baselines` by name (``fixed_time`` = the paper's law corrected,
``fixed_time_literal``, ``implicit``, ``implicit_literal``, ``implicit_no_estimate``, ``pd``, ``backstepping``, ``smc``,
``terminal_smc``), ``zero`` and ``random``, and trained SB3 models: a model folder
(``models/<name>/`` with ``config.json``, direct or residual, loaded by
:func:`train.policies.load_policy`) or a bare ``.zip`` (a direct policy on the raw observation,
with a ``vecnormalize.pkl`` beside it if there is one). Default: the experts (``fixed_time``,
``implicit``) and every model folder under ``models/`` (the shipped policies). A folder whose
``config.json`` or files do not match the schema, or a ``.zip`` that is not an SB3 save, is refused
with a ``ValueError``; SB3 zips and ``vecnormalize.pkl`` are pickles: load only files you trust.

A *seed group* is one policy trained with several seeds, compared as one row: ``group:NAME`` (the
model folders ``models/NAME_s<k>``), ``group:GLOB`` or a quoted glob matching two or more model
folders (``'models/sac_residual_s*'``); ``--seed-groups`` groups the folders ``<base>_s<k>`` among
the policies given. Its members run as policies of their own (in the same lockstep); each metric is
averaged over a member's episodes first, then IQM, mean and a 95% bootstrap CI are taken across
the training seeds, with their spread (:func:`train.evaluate.aggregate_seed_groups`); the verdict
resamples training seeds and evaluation seeds together, the expert paired on the evaluation seeds
(:func:`train.verdict.paired_bootstrap_groups`).

The terminal opens with the leaderboard (:mod:`train.score`: one normalised score per policy and
split of the suite, 0 = the zero action, 100 = the implicit expert, IQM with a stratified-bootstrap
CI; ``leaderboard.json``), then the Verdict (:mod:`train.verdict`): per scenario, the implicit expert
against every other policy (learned, classical, MPC, the other experts, each with its role) on success, IAE, RMS after T, chattering after T and peak |u|, labelled
from a paired bootstrap over the seeds, and a paragraph of plain words; then the success rate of
every policy (with its role, :func:`train.report.policy_role`) per scenario; ``--full`` adds the
full table. All policies of a scenario run in lockstep on one vector env
(:func:`train.evaluate.rollout_group`, bitwise equal to one :func:`train.evaluate.rollout` per
policy). The output folder (``--out``, default ``runs/compare/<time>``)
receives ``verdict.md``, ``episodes.csv`` (one row per episode), ``summary.csv`` (mean, 95% bootstrap CI, IQM per
policy, scenario and metric), ``results.json`` (all of it plus the suite, the arguments, versions
and timings), ``table.md`` and PNG figures: ``errors_<scenario>.png`` (|e_i| over time, policies
overlaid, first seed), ``controls_<scenario>.png``, ``paths_<scenario>.png`` (the (x1, x3) plane
against the reference) and ``bars_<metric>.png`` (per-scenario means with CIs).
``--update-docs`` also refreshes ``docs/results/compare_quick.md`` and ``.json``, ``docs/figures/compare_*.png`` and
the marked blocks (``compare-verdict``, ``compare-table``, ``compare-scenarios``) of README.md and docs/comparison.md.

Layout: this module is the command line (:class:`Args`, :func:`plan`, :func:`run`, :func:`main`);
the policies come from :func:`train.policies.resolve_policies` (on :mod:`train.registry`), the
running from :mod:`train.compare_run` (on :mod:`train.evaluate`), the tables, files and docs from
:mod:`train.compare_report`, the figures from :mod:`train.compare_figures`, the verdict from
:mod:`train.verdict` and the terminal report from :mod:`train.report`. The names this module
exported before the split are still importable from it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import sys
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

from chained_env.jit import compile_notice, mark_compiled
from chained_env.metrics import DT_BASE, EPS_BASE, METRICS
from chained_env.scenarios import QUICK, SUITE, SUITE_VERSION, get_scenarios, suite_fingerprint

from . import cli
from .reproducibility import tolerance_note
from .cli import replace_between, versions
from .compare_figures import (
    BAR_METRICS,
    _envelope,
    _first_episodes,
    scenario_figures,
    submit_bar_figures,
    write_figures,
)
from .compare_report import (
    DOCS_FIGURES,
    HEADLINE,
    REPO,
    _index,
    _pct,
    cell,
    command_line,
    docs_command,
    fmt,
    jsonable,
    markdown_table,
    print_table,
    scenarios_markdown,
    seeds_description,
    seeds_note as seeds_note_of,
    solve_time_markdown,
    solve_time_rows,
    table_rows,
    update_docs,
    write_csv,
)
from .compare_run import (
    ENGINES,
    _scenario_cost,
    _worker_spec,
    evaluate_all,
    flat_policies,
    n_workers,
    stop_pool,
    worker_pool,
)
from .evaluate import Episode, aggregate, aggregate_seed_groups, benchmark_T, rollout, rollout_group
from .policies import (
    PolicySpec,
    _DirectZipPolicy,
    _model_dirs,
    _model_spec,
    available_policies,
    default_policies,
    group_seeds,
    load_zip,
    resolve_policies,
    shipped_models,
)
from .registry import CONTROLLERS, EXPERTS, RandomPolicy, ZeroPolicy, controller_class, zip_algo
from .report import compute_verdicts, policy_role, styles, terminal_report
from .score import leaderboard, leaderboard_lines, leaderboard_markdown
from .verdict import verdict_markdown

# The names of this module before the split (tests, docs and other modules import them from here).
_controller_class = controller_class
_zip_algo = zip_algo
_jsonable = jsonable
_write_csv = write_csv
_load_zip = load_zip
__all__ = [
    "BAR_METRICS", "CONTROLLERS", "DOCS_FIGURES", "EXPERTS", "HEADLINE", "REPO", "Args", "Episode", "Interrupted", "Plan",
    "PolicySpec", "RandomPolicy", "ZeroPolicy", "aggregate", "available_policies", "benchmark_T", "cell",
    "command_line", "default_policies", "docs_command", "fmt", "list_all", "main", "markdown_table", "parse_args",
    "plan", "print_table", "replace_between", "resolve_policies", "roles_of", "rollout", "rollout_group", "run",
    "scenarios_markdown", "seeds_description", "shipped_models", "solve_time_markdown", "solve_time_rows",
    "styles", "table_rows", "update_docs", "versions", "write_figures",
]
_UNUSED_REEXPORTS = (_envelope, _first_episodes, _index, _pct, _scenario_cost, _worker_spec, _DirectZipPolicy, _model_dirs,
                     _model_spec, DT_BASE)


@dataclass(frozen=True)
class Args:
    quick: bool = False
    """The quick subset of the suite (chained_env.scenarios.QUICK: one scenario per family, the paper's case as
    paper_rl at dt = 1e-2) with 3 seeds: about half a minute to a minute on 2 cores."""
    scenarios: tuple[str, ...] = ()
    """Scenario names (default: all of the suite, or the quick subset with --quick)."""
    policies: tuple[str, ...] = ()
    """Policy names or model paths (default: the experts and every model folder under models/, each family of
    training seeds <base>_s<k> as one row; with --quick only the five-seed families sac_residual_v3 and dagger_direct)."""
    seeds: int = 0
    """Episodes per scenario: its first N seeds (0: 3 with --quick, else all 10; deterministic scenarios run 1)."""
    out: str = ""
    """Output folder (default: runs/compare/<date-time>)."""
    figures: bool = True
    """Write the PNG figures (--no-figures to skip them)."""
    update_docs: bool = False
    """Also write docs/results/compare_quick.md, docs/figures/compare_*.png and the marked blocks of docs/comparison.md."""
    bootstrap: int = 2000
    """Bootstrap resamples for the 95% CIs (fixed generator: same episodes, same intervals)."""
    device: str = "cpu"
    """Torch device of SB3 models."""
    torch_threads: int = 1
    """Torch CPU threads per process (a batch of a few observations per step runs fastest on one)."""
    workers: int = 0
    """Processes evaluating scenarios (all policies of one in lockstep) in parallel; 0: min(2, CPU count). Results do not depend on it.
    With --engine dask and no --scheduler: the local cluster's worker processes."""
    engine: str = "local"
    """Where the work units run: local (a pool of this machine's processes) or dask (Dask distributed: a local
    cluster of --workers processes, or the cluster of --scheduler). Results do not depend on it."""
    scheduler: str = ""
    """With --engine dask: a running Dask scheduler's address (tcp://host:8786) to run on many machines, each
    worker with this package installed (the same versions: the reproducibility contract); empty: a local cluster."""
    list: bool = False
    """Print the scenarios and policy names, then exit."""
    full: bool = False
    """Also print the full table (every policy, scenario and headline metric with its CI); it is always in table.md."""
    seed_groups: bool = False
    """Compare the model folders <base>_s<k> given (two or more with one base) as one policy each: a seed group
    (always on for the default policies, i.e. without --policies)."""



def parse_args(argv: list[str] | None = None) -> Args:
    """``Args`` from the command line: ``--field-name value``, lists as ``--field a b``, ``--flag``/``--no-flag``."""
    return cli.parse_args(argv, Args, prog="python -m train.compare", description=__doc__.split("\n")[0])


# -- main --------------------------------------------------------------------------------------------
def roles_of(policies: list[PolicySpec]) -> dict[str, str]:
    """Every policy's role (``train.report.policy_role``): expert, optimal control (NMPC), classical,
    learned direct or residual (a seed group and each of its members: the members' role)."""
    return {p.name: policy_role(p.name, p.source, p.key, EXPERTS) for p in [*policies, *flat_policies(policies)]}


def seed_groups_of(policies: list[PolicySpec]) -> dict[str, list[str]]:
    """``{seed group: [member names]}`` of the policies that are seed groups."""
    return {p.name: [m.name for m in p.members] for p in policies if p.members}


@dataclass(frozen=True)
class Plan:
    """What a run evaluates, resolved and validated from :class:`Args`."""

    scenarios: list
    policies: list[PolicySpec]
    n_seeds: int | None


def summary_in_order(parts: dict[int, tuple[list, list]], names: list[str], group_names: list[str]) -> list[dict]:
    """The rows of :func:`train.evaluate.aggregate` and then :func:`~train.evaluate.aggregate_seed_groups`
    over every scenario's episodes (in the run's order: policy by policy, scenario by scenario), from
    ``parts[j] = (aggregate, aggregate_seed_groups)`` of scenario ``j``'s episodes alone. Each row is a
    function of one (policy, scenario)'s episodes, its bootstrap of a fixed seed: the same rows."""
    def ordered(k: int, keys: list[str]) -> list[dict]:
        by: dict[tuple[str, int], list[dict]] = {}
        for j in sorted(parts):
            for r in parts[j][k]:
                by.setdefault((r["policy"], j), []).append(r)
        return [r for name in keys for j in sorted(parts) for r in by.get((name, j), [])]

    return ordered(0, names) + ordered(1, group_names)


def plan(args: Args) -> Plan:
    """Resolve the scenario and policy names; ``ValueError`` (listing the valid ones) for unknown names."""
    if args.seeds < 0:
        raise ValueError(f"`seeds` must be >= 0, got {args.seeds}")
    if args.bootstrap < 1:
        raise ValueError(f"`bootstrap` must be >= 1, got {args.bootstrap}")
    check_engine(args)
    if args.torch_threads < 1 or args.workers < 0:
        raise ValueError(f"`torch_threads` must be >= 1 and `workers` >= 0, got {args.torch_threads} and {args.workers}")
    scenarios = get_scenarios(args.scenarios or (QUICK if args.quick else None))
    names = args.policies or default_policies(quick=args.quick)
    grouped = args.seed_groups or not args.policies  # (the default policies: each family's seeds as one row)
    policies = resolve_policies(group_seeds(names) if grouped else names, args.device)
    if not policies:
        raise ValueError("no policies to compare")
    return Plan(scenarios, policies, args.seeds or (3 if args.quick else None))


def run(args: Args, argv: list[str] | None = None, the_plan: Plan | None = None, pool=None) -> Path:
    """Evaluate, print the table and write every output; returns the output folder.

    :param pool: a :func:`train.compare_run.worker_pool` of ``n_workers(args)`` processes, already
        started (:func:`main` starts it before resolving the plan, so that the workers' start-up
        overlaps it; :func:`early_workers`); ``None``: one is started here. Its processes are ended
        (:func:`train.compare_run.stop_pool`) once the bar charts are drawn: they have nothing left to do."""
    the_plan = plan(args) if the_plan is None else the_plan
    out = Path(args.out) if args.out else Path("runs/compare") / _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _run(args, argv, the_plan, pool, out)
    except KeyboardInterrupt:
        raise Interrupted(out) from None


class Interrupted(KeyboardInterrupt):
    """A Ctrl-C during :func:`run`, with the output folder it was writing (``out``)."""

    def __init__(self, out: Path):
        super().__init__(str(out))
        self.out = out


def interrupted_line(out: Path | None) -> str:
    """The one line :func:`main` prints on Ctrl-C: what the interrupted run had written."""
    if out is None or not out.is_dir():
        return "train.compare: interrupted (Ctrl-C) before any output was written"
    files = sorted(p.name for p in out.iterdir() if p.is_file())
    if not files:
        return f"train.compare: interrupted (Ctrl-C); nothing written ({out}/ is empty)"
    done = "results.json" in files
    shown = ", ".join(files[:6]) + (f" and {len(files) - 6} more" if len(files) > 6 else "")
    return (f"train.compare: interrupted (Ctrl-C); written to {out}/: {shown}"
            + ("" if done else " (incomplete: no results.json)"))


def _run(args: Args, argv: list[str] | None, the_plan: Plan, pool, out: Path) -> Path:
    """:func:`run`'s work, into the folder ``out`` (created)."""
    scenarios, policies, n_seeds = the_plan.scenarios, the_plan.policies, the_plan.n_seeds
    T = benchmark_T()
    pnames, snames = [p.name for p in policies], [s.name for s in scenarios]
    roles = roles_of(policies)
    groups = seed_groups_of(policies)
    group_of = {m: g for g, members in groups.items() for m in members}
    seeds_desc = seeds_description(scenarios, n_seeds)
    first_member = {members[0]: g for g, members in groups.items()}
    scenario_figs: dict[int, list[Path] | Future] = {}  # (a future: drawn by a worker)
    drawing = [0.0]
    n_proc = n_workers(args, len(scenarios), len(flat_policies(policies)))
    given = pool is not None and n_proc > 1

    def draw(j: int, per_policy: list[list[Episode]]) -> None:
        """A scenario's figures, as soon as its episodes are in (a seed group drawn as its first
        member): with workers, sent to them (queued behind the rollouts: whichever worker is free
        first draws them, so no figure is left for the end of the run; the same pixels, a figure
        does not depend on what was drawn before it), else drawn here."""
        if not args.figures:
            return
        t0 = time.perf_counter()
        eps = [dataclasses.replace(ep, policy=first_member[ep.policy]) if ep.policy in first_member else ep
               for eps in per_policy for ep in eps]
        eps = _first_episodes(eps, snames[j], pnames)  # (all that the figures draw: less to send)
        if workers is not None:
            scenario_figs[j] = workers.submit(scenario_figures, eps, snames[j], pnames, out, T, roles, seeds_desc)
        else:
            scenario_figs[j] = scenario_figures(eps, snames[j], pnames, out, T, roles, seeds_desc)
        drawing[0] += time.perf_counter() - t0

    parts: dict[int, tuple[list, list]] = {}

    def scenario_done(j: int, per_policy: list[list[Episode]]) -> None:
        """A scenario's rows of the summary and its figures, while the workers run the rest."""
        eps = [ep for policy_eps in per_policy for ep in policy_eps]
        parts[j] = (aggregate(eps, args.bootstrap), aggregate_seed_groups(eps, groups, args.bootstrap) if groups else [])
        draw(j, per_policy)

    if pool is not None and not given:  # (a pool this run does not need: its processes may go)
        pool.shutdown(wait=False)
    with contextlib.nullcontext(pool) if given else worker_pool(n_proc, figures=args.figures, engine=args.engine,
                                                                 scheduler=args.scheduler) as workers:
        # the workers evaluate, then draw the bar charts while this process writes the tables (and then draws its share)
        start = time.perf_counter()
        episodes, timings = evaluate_all(policies, scenarios, n_seeds, T, args, on_scenario=scenario_done, pool=workers)
        eval_time = time.perf_counter() - start

        # = aggregate(episodes) + aggregate_seed_groups(episodes, groups) (one row per seed group:
        # per-training-seed means, then across seeds), from the per-scenario parts
        summary = summary_in_order(parts, [p.name for p in flat_policies(policies)], list(groups))
        collect_bars = (submit_bar_figures(summary, pnames, snames, out, roles, seeds_desc, pool=workers, workers=n_proc,
                                           here=True) if args.figures else list)
        written = _write_tables(args, out, scenarios, episodes, summary, n_seeds, T, pnames, snames, roles, groups,
                                group_of, seeds_desc)
        t0 = time.perf_counter()
        bars = collect_bars()
        for j, figs in list(scenario_figs.items()):
            if not isinstance(figs, list):  # (a future: drawn by a worker)
                scenario_figs[j] = figs.result()
        drawing[0] += time.perf_counter() - t0
        # Its processes have done all their work: ended now, not waited for through their
        # interpreter's exit (numba, LLVM and Matplotlib unloading: about a second).
        stop_pool(workers)
    title, table_md, verdict_md, seeds_note, ref, pairs, rows, solve_rows = written

    figures = [f for j in range(len(scenarios)) for f in scenario_figs.get(j, [])] + bars
    total = time.perf_counter() - start
    timings.update(evaluation=eval_time, total=total, figures=drawing[0])
    results = {
        "command": command_line(argv),
        "args": dataclasses.asdict(args),
        "suite": {"version": SUITE_VERSION, "fingerprint": suite_fingerprint(),
                  "scenarios": [s.to_dict() for s in scenarios]},
        "policies": [{"name": p.name, "role": roles[p.name], "description": p.description, "source": p.source,
                      **({"members": [m.name for m in p.members]} if p.members else {})} for p in policies],
        "verdict": {"reference": ref, "pairs": [v.to_dict() for v in pairs]},
        "metrics": {"T": T, "band_at_dt_base": list(EPS_BASE), "dt_base": DT_BASE,
                    "definitions": {k: {"description": d, "better": b} for k, (d, b) in METRICS.items()}},
        "episodes": rows,
        "summary": summary,
        "solve_time": solve_rows,
        "figures": [f.name for f in figures],
        "timings_s": timings,
        "versions": versions(),
    }
    (out / "results.json").write_text(json.dumps(_jsonable(results), indent=1))
    if args.update_docs:
        update_docs(title, table_md, docs_command(argv), seeds_note, total, figures,
                    verdict_md=verdict_md, results=results, repo=REPO, doc_figures=DOCS_FIGURES)
    print()
    print(f"Written to {out}/:")
    print(f"  table.md (the full table: every policy and headline metric with its 95% CI{'' if args.full else '; or --full'}),")
    print("  verdict.md (the leaderboard, then the verdict with its intervals), leaderboard.json,")
    print(f"  episodes.csv, summary.csv, results.json, {len(figures)} figures")
    print(f"Took {total:.1f} s wall ({timings['evaluation']:.1f} s evaluating the policies)")
    return out


def _write_tables(args, out, scenarios, episodes, summary, n_seeds, T, pnames, snames, roles, groups, group_of,
                  seeds_desc):
    """The CSV files, the verdict, the terminal report, ``table.md`` and ``verdict.md`` of :func:`run`
    (while the workers draw the bar charts); returns what ``results.json`` and the docs need."""
    rows = [{**ep.row(), "role": roles[ep.policy], "u_max1": ep.u_max[0], "u_max2": ep.u_max[1],
             **({"group": group_of.get(ep.policy, "")} if groups else {})} for ep in episodes]
    _write_csv(out / "episodes.csv", rows)
    _write_csv(out / "summary.csv", [{**r, "role": roles[r["policy"]]} for r in summary])
    seeds_note = seeds_note_of(scenarios, n_seeds)  # ("1 seed for the deterministic scenario (paper_rl), 3 for the others")
    title = (f"chained-env comparison, suite {SUITE_VERSION}: mean [95% bootstrap CI], {seeds_note}; "
             f"an unsettled episode counts as settling at the horizon; T = {T:.2f} s")
    if groups:
        title += ("; a seed group's row: the mean over its training seeds of their per-seed means, CI over "
                  "training seeds, n = training seeds")
    if "learned direct" in roles.values():
        title += ". " + tolerance_note()
    ref, pairs = compute_verdicts(episodes, pnames, roles, snames, args.bootstrap, groups=groups)
    board = leaderboard(episodes, pnames, roles, snames, groups, reps=args.bootstrap, T=T)  # (rolls missing anchors)
    (out / "leaderboard.json").write_text(json.dumps(_jsonable([r.to_dict() for r in board]), indent=1) + "\n")
    for line in terminal_report(title, ref, pairs, summary, pnames, roles, snames, seeds_desc,
                                board=leaderboard_lines(board)):
        print(line)
    table_md = markdown_table(summary, pnames, snames, roles)
    verdict_md = verdict_markdown(pairs, ref) if ref is not None else "No expert among the policies: no verdict."
    verdict_md = f"**Leaderboard**\n\n{leaderboard_markdown(board)}\n\n**Per scenario**\n\n{verdict_md}"
    solve_rows = solve_time_rows(episodes)
    solve_md = f"\n\n## Solve time per control step\n\n{solve_time_markdown(solve_rows)}\n" if solve_rows else ""
    if solve_rows:
        print()
        print(solve_time_markdown(solve_rows))
    (out / "table.md").write_text(f"# {title}\n\n{table_md}\n{solve_md}")
    (out / "verdict.md").write_text(f"# Verdict ({seeds_desc})\n\n{verdict_md}\n")
    if args.full:
        print()
        print_table(summary, pnames, snames, title, roles)
    return title, table_md, verdict_md, seeds_note, ref, pairs, rows, solve_rows


def list_all() -> None:
    print(f"Scenarios (suite {SUITE_VERSION}, fingerprint {suite_fingerprint()}; * = in --quick; split: train or "
          "held-out, which training and tuning refuse without --allow-held-out):")
    for s in SUITE.values():
        print(f"  {'*' if s.name in QUICK else ' '} {s.name:18s} {s.split:8s} [{s.family}] {s.description}")
    print("Policies:")
    for name, desc in available_policies().items():
        print(f"    {name:20s} {desc}")
    models = shipped_models()
    print("Shipped models: " + (", ".join(str(m) for m in models) if models else "none under models/"))


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit code (2: a bad argument; 130: interrupted by Ctrl-C, one line
    on stderr saying what was written, no traceback)."""
    args = parse_args(argv)
    if args.list:
        list_all()
        return 0
    try:
        return _main(args, argv)
    except KeyboardInterrupt as err:
        print(interrupted_line(getattr(err, "out", None)), file=sys.stderr, flush=True)
        return 130


def _main(args: Args, argv: list[str] | None) -> int:
    try:
        early = early_workers(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    compile_notice()  # (the workers compile: say it here, once, before they start)
    # The worker processes start first: their start-up (imports, Matplotlib's fonts) overlaps
    # resolving the plan here (the policies' model folders are read in both).
    with worker_pool(early, figures=args.figures, engine=args.engine, scheduler=args.scheduler) as pool:
        try:
            the_plan = plan(args)
        except ValueError as err:
            if pool is not None:  # (waited for, not terminated: a worker may be writing Matplotlib's font cache)
                pool.shutdown(wait=True, cancel_futures=True)
            print(f"error: {err}", file=sys.stderr)
            return 2
        run(args, argv, the_plan, pool=pool)
    mark_compiled()
    return 0


def check_engine(args: Args) -> None:
    """``--engine`` and ``--scheduler`` (a ``ValueError`` naming the allowed values)."""
    if args.engine not in ENGINES:
        raise ValueError(f"`engine` must be one of {ENGINES}, got {args.engine!r}")
    if args.scheduler and args.engine != "dask":
        raise ValueError(f"`scheduler` needs --engine dask, got --engine {args.engine}")


def early_workers(args: Args) -> int:
    """The worker processes :func:`main` starts before resolving the plan: :func:`n_workers`
    capped by the work there will be as far as it is known without reading a model, the scenarios
    (an unknown name raises ``ValueError`` here) times the policy names given (each is at least one
    policy; the default policies are many). Never more than :func:`run` then uses. Checks
    ``--engine`` first (:func:`check_engine`)."""
    check_engine(args)
    scenarios = get_scenarios(args.scenarios or (QUICK if args.quick else None))
    return n_workers(args, len(scenarios), len(args.policies) or None)


if __name__ == "__main__":
    sys.exit(main())
