"""Reproduce Section V of the paper: Figures 1-5 and a settling/chattering table over dt.

    python -m baselines.reproduce_paper            # figures at dt = 1e-3, table at dt in {1e-4, 1e-3, 5e-3, 1e-2}
    python -m baselines.reproduce_paper --quick    # table without dt = 1e-4

Writes ``docs/figures/paper_fig{1..5}.png`` (x_i against x_i_ref, and the errors, for the corrected
and the literal law), ``docs/figures/paper_controls.png``, ``docs/results/paper_table.md`` and
``.csv``. The plant is the env's exact zero-order-hold kernel; the expert sees only observations.
"""

from __future__ import annotations

import argparse
import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chained_env import EnvParams
from chained_env.metrics import default_band, in_band, settling_time, summarize
from chained_env.rollout import run_episodes
from chained_env.vector_env import ChainedTrackingVectorEnv

from .fixed_time import FixedTimeExpert
from .progress import progress

LAWS = {"corrected": {}, "literal": {"paper_literal": True}}
DTS = (1e-4, 1e-3, 5e-3, 1e-2)


@dataclass
class Run:
    law: str
    dt: float
    t: np.ndarray
    x: np.ndarray
    x_ref: np.ndarray
    e: np.ndarray
    u: np.ndarray
    terminated: bool
    reason: str | None
    expert: FixedTimeExpert


def simulate(law: str, dt: float) -> Run:
    """Run the paper scenario (``ChainedTrackingPaper-v0`` at ``dt``) with the corrected or literal law."""
    env = ChainedTrackingVectorEnv(1, preset="paper", autoreset_mode="Disabled", dt=dt)
    expert = FixedTimeExpert.for_env(env, **LAWS[law])
    ep = run_episodes(expert, env, seed=0, record=("t", "x", "x_ref", "e", "u")).episode(0)
    return Run(law, dt, ep["t"], ep["x"], ep["x_ref"], ep["e"], ep["u"], ep["terminated"], ep["termination_reason"], expert)


def table_row(run: Run) -> dict:
    """Settling times of Sigma1 and Sigma2 (default band), residual chattering after T, peak |u|."""
    eps = default_band(run.dt)
    ex = run.expert
    m = summarize(run.t, run.e, run.u, u_max=ex.u_max, dt=run.dt, T=ex.T, terminated=run.terminated)
    sigma2 = math.inf if run.terminated else settling_time(run.t, in_band(run.e[:, 2:], eps[2:]))
    # A last exit at the final samples is no settling: the error still leaves the band at the end.
    horizon = run.t[0] + EnvParams.paper().horizon
    settle1 = m.settling_time_sigma1 if m.settling_time_sigma1 < horizon - 2 * run.dt else math.inf
    sigma2 = sigma2 if sigma2 < horizon - 2 * run.dt else math.inf
    late = run.t >= ex.T
    amp = np.max(np.abs(run.e[late]), axis=0) if late.any() and not run.terminated else np.full(4, np.nan)
    return {
        "law": run.law,
        "dt": run.dt,
        "diverged": run.reason or "",
        "Ts_sigma1": settle1,
        "Ts_sigma2": sigma2,
        "amp_e1": amp[0],
        "amp_e2": amp[1],
        "amp_e3": amp[2],
        "amp_e4": amp[3],
        "chatter_u1": m.chatter_u1 if not run.terminated else math.nan,
        "chatter_u2": m.chatter_u2 if not run.terminated else math.nan,
        "peak_u1": m.peak_u1,
        "peak_u2": m.peak_u2,
    }


def _fmt(v) -> str:
    if isinstance(v, str):
        return v or "-"
    if isinstance(v, float) and math.isnan(v):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return f"{v:.3g}"


def write_table(rows: list[dict], out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "paper_table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    heads = ["law", "dt (s)", "diverged", "Σ1 settled (s)", "Σ2 settled (s)", "max|e1| after T", "max|e2| after T",
             "max|e3| after T", "max|e4| after T", "chatter u1", "chatter u2", "peak |u1|", "peak |u2|"]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(v) for v in r.values()) + " |")
    ts, t = FixedTimeExpert().Ts, FixedTimeExpert().T
    md = (
        f"Paper scenario (Section V), Ts = {ts:.3f} s, T = {t:.3f} s; bands from `chained_env.metrics.default_band(dt)`.\n"
        "Chatter: mean |Δu| per step after T. Regenerate: `python -m baselines.reproduce_paper`.\n\n" + "\n".join(lines) + "\n"
    )
    (out / "paper_table.md").write_text(md)
    return md


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_figures(runs: dict[str, Run], out: Path) -> list[Path]:
    """Figures 1-5 of the paper (x1..x4 against the reference, errors), corrected beside literal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    ts, t_bound = runs["corrected"].expert.Ts, runs["corrected"].expert.T
    for i in range(4):
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.4), sharey=False)
        for ax, (law, run) in zip(axes, runs.items()):
            ax.plot(run.t, run.x_ref[:, i], "k--", lw=1.2, label=f"x{i + 1}_ref")
            ax.plot(run.t, run.x[:, i], lw=1.2, label=f"x{i + 1}")
            ax.axvline(ts, color="grey", lw=0.8, ls=":")
            ax.axvline(t_bound, color="grey", lw=0.8, ls="-.")
            end = " (diverged)" if run.terminated else ""
            ax.set_title(f"{law} law{end}, dt = {run.dt:g} s")
            ax.set_xlabel("t (s)")
            ax.legend(loc="best", fontsize=8)
        fig.suptitle(f"Fig. {i + 1}: x{i + 1} and x{i + 1}_ref  (dotted: Ts = {ts:.2f} s, dash-dot: T = {t_bound:.2f} s)")
        paths.append(_save(fig, out / f"paper_fig{i + 1}.png"))
    fig, axes = plt.subplots(2, 2, figsize=(10, 6))
    for i, ax in enumerate(axes.flat):
        for law, run in runs.items():
            ax.plot(run.t, run.e[:, i], lw=1.0, label=law + (" (diverged)" if run.terminated else ""))
        ax.axvline(ts, color="grey", lw=0.8, ls=":")
        ax.axvline(t_bound, color="grey", lw=0.8, ls="-.")
        ax.set_ylabel(f"e{i + 1}")
        ax.set_xlabel("t (s)")
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.legend(fontsize=8)
    fig.suptitle("Fig. 5: tracking errors (symlog scale)")
    paths.append(_save(fig, out / "paper_fig5.png"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for j, ax in enumerate(axes):
        for law, run in runs.items():
            ax.step(run.t[:-1], run.u[:, j], where="post", lw=0.6, label=law)  # u[k] held over [t_k, t_k+1]
        ax.set_yscale("symlog", linthresh=10)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"u{j + 1}")
        ax.legend(fontsize=8)
    fig.suptitle("Controls (symlog): the explicit law's chattering and its peak at t = 0")
    paths.append(_save(fig, out / "paper_controls.png"))
    return paths


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="skip dt = 1e-4 in the table")
    ap.add_argument("--figures", type=Path, default=Path("docs/figures"), help="output folder for PNGs")
    ap.add_argument("--results", type=Path, default=Path("docs/results"), help="output folder for the table")
    args = ap.parse_args(argv)
    dt_fig = EnvParams.paper().dt
    runs = {law: simulate(law, dt_fig) for law in LAWS}
    for p in plot_figures(runs, args.figures):
        print("wrote", p)
    cases = [(dt, law) for dt in (DTS[1:] if args.quick else DTS) for law in LAWS]
    rows = [table_row(runs[law] if dt == dt_fig else simulate(law, dt)) for dt, law in progress(cases, "dt table", "run", label=lambda c: f"{c[1]} dt={c[0]:g}")]
    print(write_table(rows, args.results))


if __name__ == "__main__":
    main()
