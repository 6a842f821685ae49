"""Seed-level statistics of a group of trained models: one number per training seed, then IQM,
bootstrap CI and spread across seeds (as rliable recommends), from each folder's ``eval.json``.

    python -m train.seed_table models/sac_residual_v3_s*          # the "test" rows (--write-eval)
    python -m train.seed_table models/sac_residual_v3_s* --metrics success ise rms_after_T

Each seed's number is its mean over the test episodes (``eval.json["test"]``, written by
``python -m train.policies ... --write-eval``); the across-seed interval is
:func:`train.evaluate.bootstrap_ci` of the seeds' numbers (percentile bootstrap of the mean,
fixed generator), the IQM :func:`train.evaluate.iqm`. With 5 seeds the IQM is the mean of the
middle 3 (by rank) and the CI is wide: it says what 5 seeds can say.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_METRICS = ("success", "terminated", "ise", "iae", "rms_after_T", "settling_time", "intervention_rate",
                   "handover_rate")


def seed_rows(folders: list[str], key: str = "test") -> list[dict[str, Any]]:
    """One row per model folder: its seed and ``eval.json[key]``'s metrics."""
    rows = []
    for f in folders:
        ev = json.loads(Path(f, "eval.json").read_text())
        if key not in ev:
            raise ValueError(f"{f}/eval.json has no {key!r} entry; run python -m train.policies {f} --write-eval")
        cfg = json.loads(Path(f, "config.json").read_text())
        rows.append({"model": Path(f).name, "seed": cfg.get("seed"), **ev[key]})
    return rows


def seed_stats(rows: list[dict[str, Any]], metrics=DEFAULT_METRICS) -> dict[str, dict[str, float]]:
    """Per metric across seeds: ``iqm``, ``mean``, ``ci_lo``/``ci_hi`` (95% bootstrap of the mean),
    ``median``, ``min``, ``max``, ``n``."""
    from train.evaluate import bootstrap_ci, iqm

    out = {}
    for m in metrics:
        x = np.array([r[m] for r in rows if m in r], dtype=float)
        if x.size == 0:
            continue
        lo, hi = bootstrap_ci(x)
        out[m] = {"iqm": iqm(x), "mean": float(x.mean()), "ci_lo": lo, "ci_hi": hi, "median": float(np.median(x)),
                  "min": float(x.min()), "max": float(x.max()), "n": int(x.size)}
    return out


def markdown(rows: list[dict[str, Any]], stats: dict[str, dict[str, float]]) -> str:
    ms = list(stats)
    lines = ["| seed | model | " + " | ".join(ms) + " |", "|---|---|" + "---|" * len(ms)]
    for r in sorted(rows, key=lambda r: (r["seed"] is None, r["seed"])):
        lines.append(f"| {r['seed']} | {r['model']} | " + " | ".join(f"{r[m]:.4g}" for m in ms) + " |")
    lines.append("| **IQM** | across seeds | " + " | ".join(f"**{stats[m]['iqm']:.4g}**" for m in ms) + " |")
    lines.append("| 95% CI | bootstrap of the mean | " + " | ".join(
        f"{stats[m]['ci_lo']:.4g} - {stats[m]['ci_hi']:.4g}" for m in ms) + " |")
    lines.append("| spread | min - max | " + " | ".join(f"{stats[m]['min']:.4g} - {stats[m]['max']:.4g}" for m in ms)
                 + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    p = argparse.ArgumentParser(prog="python -m train.seed_table", description=__doc__.split("\n")[0])
    p.add_argument("folders", nargs="+", help="model folders of one configuration, one per training seed")
    p.add_argument("--metrics", nargs="+", default=list(DEFAULT_METRICS))
    p.add_argument("--key", default="test", help="eval.json entry (test: the held-out test seeds)")
    p.add_argument("--json", default="", help="also write the rows and statistics here")
    a = p.parse_args(argv)
    rows = seed_rows(a.folders, a.key)
    stats = seed_stats(rows, a.metrics)
    seeds = rows[0].get("seeds")
    print(f"{len(rows)} training seeds; per seed: mean over {len(seeds) if seeds else '?'} test episodes "
          f"(seeds {seeds[0]}..{seeds[-1]})\n" if seeds else f"{len(rows)} training seeds\n")
    print(markdown(rows, stats))
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "stats": stats}, indent=2, default=float) + "\n")
    return stats


if __name__ == "__main__":
    main()
