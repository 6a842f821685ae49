"""Measurements behind :class:`baselines.NonlinearMPC`'s defaults, and its comparison with the experts.

    python -m train.nmpc_report --part tune        # horizon, weights, disturbance mode, solver (docs/nmpc.md)
    python -m train.nmpc_report --part solvers     # fatrop, sqp_qrqp, ipopt in lockstep on the same loops
    python -m train.nmpc_report --part compare     # implicit, fixed_time, nmpc variants on several scenarios
    python -m train.nmpc_report --update-docs      # both, then rewrite the marked blocks of docs/nmpc.md and README.md

Each configuration is rolled out with :func:`train.evaluate.rollout` on the scenario's first
``--seeds`` seeds (one batch on the native vector env, as ``train.compare`` does); solve times are
the wall clock of each solver call (``NonlinearMPC.episode_stats``), pooled over the episodes'
control periods. The machine is shared and noisy: ``--repeats`` reruns the timing of the default
configuration and quotes the median with the spread.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from chained_env.scenarios import SUITE

from .cli import replace_between
from .compare_report import REPO, _pct, fmt, solve_time_rows
from .evaluate import aggregate, benchmark_T, rollout
from .report import Progress

#: The scenarios of the comparison table: the training distribution, the paper's x0 on RL settings,
#: large errors, disturbances beyond the bound and of another shape, another reference, saturation,
#: and a slow control period.
COMPARE_SCENARIOS = ("nominal", "paper_rl", "e0_large", "dist_x2", "square", "ref_circle", "saturation", "dt_5e-2")
COMPARE_POLICIES = ("implicit", "fixed_time", "nmpc", "nmpc_nominal", "nmpc_long")
TUNE_SCENARIOS = ("nominal", "e0_large")

#: (label, NonlinearMPC keywords) of the tuning sweep (the default first).
TUNE_CONFIGS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default (N=10, r=1e-4, estimate, fatrop)", {}),
    ("N=2", {"horizon": 2}),
    ("N=5", {"horizon": 5}),
    ("N=20", {"horizon": 20}),
    ("N=40", {"horizon": 40}),
    ("r=1e-6", {"r": 1e-6}),
    ("r=1e-2", {"r": 1e-2}),
    ("r=1", {"r": 1.0}),
    ("r_rate=1e-3", {"r_rate": 1e-3}),
    ("q_terminal=10", {"q_terminal": 10.0}),
    ("nominal (d_hat = 0)", {"disturbance": "nominal"}),
    ("solver sqp_qrqp", {"solver": "sqp_qrqp"}),
    ("solver sqp_qrqp, N=40", {"solver": "sqp_qrqp", "horizon": 40}),
    ("solver ipopt", {"solver": "ipopt"}),
)
METRIC_COLS = (("success", "success"), ("settling_time", "settle [s]"), ("ise", "ISE"), ("iae", "IAE"),
               ("rms_after_T", "RMS e, t>=T"), ("chatter_u1", "chatter u1"), ("chatter_u2", "chatter u2"),
               ("saturation_ratio", "saturated"))


def _nmpc_maker(kwargs: dict[str, Any]):
    from baselines.nmpc import NonlinearMPC

    return lambda env: NonlinearMPC.for_env(env, **kwargs)


def _named_maker(name: str):
    from .registry import CONTROLLERS
    from .registry import controller_class as _controller_class

    cls = _controller_class(name)
    return lambda env: cls.for_env(env, **CONTROLLERS[name][2])


def _run(label: str, make, scenario: str, seeds: int, T: float):
    scen = SUITE[scenario]
    t0 = time.perf_counter()
    eps = rollout(make, scen, scen.seeds_for(seeds), label, T)
    return eps, time.perf_counter() - t0


def _rows(episodes) -> tuple[dict, dict]:
    means = {(r["policy"], r["scenario"], r["metric"]): r for r in aggregate(episodes, 200)}
    solve = {(r["policy"], r["scenario"]): r for r in solve_time_rows(episodes)}
    return means, solve


def _metric_cell(r: dict | None) -> str:
    if r is None:
        return "-"
    if r["n_censored"] and r["n_censored"] == r["n"]:
        return "never"
    return _pct(r["mean"]) if r["metric"] in ("success", "saturation_ratio") else fmt(r["mean"])


def _solve_cells(s: dict | None) -> list[str]:
    if s is None:
        return ["-", "-", "-", "-", "-"]
    verdict = "yes" if s["realtime"] else f"NO ({_pct(s['over_dt'])} > dt)"
    return [f"{fmt(s['mean_ms'])} / {fmt(s['p99_ms'])} / {fmt(s['max_ms'])}", fmt(s["dt_ms"]), verdict,
            str(s["fallbacks"]), ""]


def table(episodes, labels: list[str], scenarios: list[str]) -> str:
    """Markdown: one row per (scenario, policy), the metric means and the solve time."""
    means, solve = _rows(episodes)
    head = ["scenario", "policy", "n"] + [h for _, h in METRIC_COLS] + [
        "solve mean / p99 / max [ms]", "dt [ms]", "real time (p99 < dt)", "fallbacks"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for s in scenarios:
        for p in labels:
            if (p, s, "success") not in means:
                continue
            cells = [s, p, str(means[(p, s, "success")]["n"])] + [_metric_cell(means.get((p, s, m))) for m, _ in METRIC_COLS]
            cells += _solve_cells(solve.get((p, s)))[:4]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def part_tune(seeds: int, repeats: int, T: float, bar) -> tuple[str, dict]:
    episodes, record = [], {}
    for label, kw in TUNE_CONFIGS:
        for scen in TUNE_SCENARIOS:
            bar.set_postfix_str(f"{label} / {scen}")
            eps, wall = _run(label, _nmpc_maker(kw), scen, seeds, T)
            episodes += eps
            record[f"{label}/{scen}"] = wall
            bar.update()
    # The timing of the default configuration, repeated (the machine is shared).
    reps = []
    for k in range(repeats):
        bar.set_postfix_str(f"timing repeat {k + 1}")
        eps, _ = _run("default", _nmpc_maker({}), "nominal", seeds, T)
        r = solve_time_rows(eps)[0]
        reps.append((r["mean_ms"], r["p99_ms"], r["max_ms"]))
        bar.update()
    reps = np.array(reps)
    med, lo, hi = np.median(reps, axis=0), reps.min(axis=0), reps.max(axis=0)
    timing = (f"Default configuration on `nominal`, {repeats} repeats of {seeds} episodes: solve time per control "
              f"step, median [min, max] over the repeats: mean {fmt(med[0])} [{fmt(lo[0])}, {fmt(hi[0])}] ms, "
              f"p99 {fmt(med[1])} [{fmt(lo[1])}, {fmt(hi[1])}] ms, max {fmt(med[2])} [{fmt(lo[2])}, {fmt(hi[2])}] ms "
              f"(dt = 10 ms).")
    labels = [label for label, _ in TUNE_CONFIGS]
    md = table(episodes, labels, list(TUNE_SCENARIOS)) + "\n\n" + timing
    record["timing_repeats_ms"] = reps.tolist()
    return md, record


def part_solvers(seeds: int, T: float, bar) -> tuple[str, dict]:
    """The solvers in lockstep on the same closed loops (so the shared machine's load hits them alike).

    For each horizon, one batch of ``3 * 2 * seeds`` rows: each solver (its own ``NonlinearMPC``)
    runs ``seeds`` initial errors from ``nominal``'s range (|e0| in [0.01, 0.5]) and ``seeds`` from
    ``e0_large``'s ([1, 10]), paper reference and disturbance, dt = 1e-2, u_max = (50, 2500), 6 s;
    every control period calls the solvers one after the other (``baselines.dt_map.RowStack``).
    """
    from baselines.dt_map import RowStack, random_initial_errors
    from baselines.dt_map import rollout as map_rollout
    from baselines.nmpc import SOLVERS, NonlinearMPC
    from chained_env.disturbances import paper_disturbance
    from chained_env.references import PaperReference

    ref = PaperReference()
    rng = np.random.default_rng(0)
    e0 = np.concatenate([random_initial_errors(rng, seeds, 0.01, 0.5), random_initial_errors(rng, seeds, 1.0, 10.0)])
    groups = ("|e0| in [0.01, 0.5]", "|e0| in [1, 10]")
    head = ["horizon N", "solver", "initial errors", "solve mean / p50 / p99 / max [ms]", "steps > dt", "failures",
            "settled by T", "max |e_i| / band after T"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    record = {}
    band = np.array([1e-2, 5e-2, 5e-2, 0.1])
    for N in (10, 40):
        bar.set_postfix_str(f"solvers, N={N}")
        pols = [NonlinearMPC(solver=name, horizon=N, dt=1e-2, u_max=(50.0, 2500.0), reference=ref) for name in SOLVERS]
        k = e0.shape[0]
        r = map_rollout(RowStack(pols, rows_each=k), np.tile(e0, (len(pols), 1)), 1e-2, 6.0, paper_disturbance(), ref,
                        u_max=(50.0, 2500.0), t_res=T)
        for j, (name, pol) in enumerate(zip(SOLVERS, pols)):
            times = np.stack(pol.solve_times)  # (steps, k)
            codes = np.stack(pol.outcomes)
            for g, label in enumerate(groups):
                cols = slice(g * seeds, (g + 1) * seeds)
                rows = slice(j * k + g * seeds, j * k + (g + 1) * seeds)
                tt = times[:, cols].ravel()
                tt = tt[np.isfinite(tt)]
                q = 1e3 * np.array([tt.mean(), np.median(tt), np.quantile(tt, 0.99), tt.max()])
                fails = int(np.sum(codes[:, cols] > 0))
                settled = float(np.mean(r.t_settle[rows] <= T))
                worst = float(np.max(r.residual[rows] / band))
                lines.append(f"| {N} | {name} | {label} | {' / '.join(fmt(v) for v in q)} | {_pct(float(np.mean(tt > 0.01)))} | "
                             f"{fails} | {_pct(settled)} | {fmt(worst)} |")
                record[f"N={N}/{name}/{label}"] = {"ms": q.tolist(), "failures": fails, "settled": settled}
        bar.update()
    return "\n".join(lines), record


def part_compare(seeds: int, T: float, bar) -> tuple[str, dict]:
    episodes, record = [], {}
    for name in COMPARE_POLICIES:
        make = _named_maker(name)
        for scen in COMPARE_SCENARIOS:
            bar.set_postfix_str(f"{name} / {scen}")
            eps, wall = _run(name, make, scen, seeds, T)
            episodes += eps
            record[f"{name}/{scen}"] = wall
            bar.update()
    return table(episodes, list(COMPARE_POLICIES), list(COMPARE_SCENARIOS)), record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.nmpc_report", description=__doc__.split("\n")[0])
    parser.add_argument("--part", choices=("tune", "solvers", "compare", "all"), default="all")
    parser.add_argument("--seeds", type=int, default=3, help="episodes per scenario (its first N seeds)")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats of the default configuration")
    parser.add_argument("--update-docs", action="store_true", help="rewrite the marked blocks of docs/nmpc.md and README.md")
    parser.add_argument("--out", default="runs/nmpc_report", help="folder for the markdown and JSON results")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.repeats < 1:
        parser.error(f"--seeds and --repeats must be >= 1, got {args.seeds} and {args.repeats}")
    T = benchmark_T()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    parts = ("tune", "solvers", "compare") if args.part == "all" else (args.part,)
    total = (len(TUNE_CONFIGS) * len(TUNE_SCENARIOS) + args.repeats if "tune" in parts else 0) + (
        len(COMPARE_POLICIES) * len(COMPARE_SCENARIOS) if "compare" in parts else 0) + (2 if "solvers" in parts else 0)
    cmd = "python -m train.nmpc_report " + " ".join(sys.argv[1:] if argv is None else argv)
    results: dict[str, Any] = {"command": cmd}
    with Progress(total, "nmpc", unit="run") as bar:  # (a bar on a terminal; plain lines into a file or a pipe)
        for part in parts:
            t0 = time.perf_counter()
            if part == "tune":
                md, rec = part_tune(args.seeds, args.repeats, T, bar)
            elif part == "solvers":
                md, rec = part_solvers(args.seeds, T, bar)
            else:
                md, rec = part_compare(args.seeds, T, bar)
            wall = time.perf_counter() - t0
            block = (f"{args.seeds} seed(s) per scenario, means; wall time {wall:.0f} s on this (shared, 2-core) machine. "
                     f"Regenerate with:\n\n```bash\n{cmd}\n```\n\n{md}")
            (out / f"nmpc_{part}.md").write_text(block + "\n")
            results[part] = {"timings_s": rec, "wall_s": wall}
            print(block)
            if args.update_docs:
                replace_between(REPO / "docs/nmpc.md", f"nmpc-{part}", block)
                if part == "compare":
                    replace_between(REPO / "README.md", "nmpc-compare", block)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=lambda v: None if isinstance(v, float) and math.isnan(v) else str(v)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
