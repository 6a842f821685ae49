"""Learning curves of the shipped models, next to the expert, from their ``evaluations.csv``.

    python -m train.plot_curves                      # every models/*/evaluations.csv
    python -m train.plot_curves --models models/sac_residual_s0 --out docs/figures/learning_curves.png

One panel per control metric (success rate, ISE, settling time, steady-state chattering of u2),
against training steps; the dashed line of the same colour is the run's expert on the same
evaluation seeds (``eval.json``).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

from train import durable

__all__ = ["Args", "plot_curves"]

PANELS = (
    ("success", "success rate (eval seeds)", False),
    ("ise", "ISE = int |e|^2 dt", True),
    ("settling_time", "settling time, s (median; 10 = never)", False),
    ("chatter_u2", "chattering of u2 after T (mean |du2|/step)", True),
    ("episode_return", "episode return", False),
)
NEVER = 10.0  # the horizon of ChainedTracking-v0: an unsettled run is drawn there


@dataclass(frozen=True)
class Args:
    models: tuple[str, ...] = ()
    """Model folders with evaluations.csv; empty: every folder under models/."""
    out: str = "docs/figures/learning_curves.png"
    """Output PNG."""


def _read(path: Path) -> dict[str, list[float]]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) for r in rows] for k in rows[0]} if rows else {}


def plot_curves(folders, out: str | Path) -> Path:
    """Draw the curves of ``folders`` (each with ``evaluations.csv`` and ``eval.json``) into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(3.8 * len(PANELS), 3.4), constrained_layout=True)
    experts: dict[tuple, str] = {}
    for i, folder in enumerate(folders):
        folder = Path(folder)
        curve = _read(folder / "evaluations.csv")
        if not curve:
            continue
        expert = json.loads((folder / "eval.json").read_text())["expert"]
        values = tuple(min(float(expert[k]), NEVER) if k == "settling_time" else float(expert[k]) for k, _, _ in PANELS)
        # Runs with another reward (e.g. --w-rate) give the expert another return: one line each.
        label = expert["name"] if not experts else f"{expert['name']}, reward of {folder.name}"
        experts.setdefault(tuple(float(f"{v:.4g}") for v in values), label)
        for ax, (key, title, log) in zip(axes, PANELS):
            y = [min(v, NEVER) for v in curve[key]] if key == "settling_time" else curve[key]
            ax.plot(curve["timesteps"], y, "o-", color=f"C{i}", ms=3, label=folder.name)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("env steps")
            ax.set_xscale("log")
            if log:
                ax.set_yscale("log")
    for j, (values, name) in enumerate(experts.items()):
        for ax, v in zip(axes, values):
            ax.axhline(
                v, color="k", ls="--" if j == 0 else ":", lw=1, label=f"expert ({name})" if ax is axes[0] else None
            )
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=7, loc="center right")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> Path:
    from train.train import parse_args

    args = parse_args(argv, Args)
    folders = args.models or tuple(sorted(str(p.parent) for p in Path("models").glob("*/evaluations.csv")
                                          if not durable.is_temporary(p.parent)))
    if not folders:
        raise ValueError("no evaluations.csv found: give --models or train first")
    out = plot_curves(folders, args.out)
    print(f"[plot] {len(folders)} run(s) -> {out}")
    return out


if __name__ == "__main__":
    main()
