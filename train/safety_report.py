"""Residual policies with and without the safety net against the expert alone, on every scenario.

    python -m train.safety_report --seeds 2000:2020 [--scenarios nominal e0_large ...] [--models models/sac_residual_s0 ...]

For each scenario of the suite (:data:`chained_env.scenarios.SUITE`) and the out-of-training
scenarios below (:data:`EXTRA`), rolls the default implicit expert, each residual model's own base
expert (its pinned ``base_kwargs``), and each residual model with the net (``load_policy``'s
default) and without (``safety=None``) on the same held-out seeds; prints a markdown table of
success rate, terminations and the net's two shares (interventions: the steps where it overrode the
policy; hand-over: the steps in the residual's designed hand-over to its expert, from ``t_off``,
not counted as interventions; :mod:`baselines.safety`), and checks the target: with the net,
no residual has a lower success rate or more terminations than either expert. ``--out`` writes the
rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from baselines.progress import progress
from chained_env.scenarios import SUITE, Scenario

from .evaluate import rollout
from .policies import base_kwargs_of, load_policy, make_base_policy

#: Starts and references outside the training distribution (|e0| in [0.01, 0.5], the paper's reference).
EXTRA = {
    s.name: s
    for s in (
        Scenario("e0_out_0.5_2", "random initial error, |e0| in [0.5, 2] (just outside training)", {"e0_norm": (0.5, 2.0)}),
        Scenario("e0_out_1_10", "random initial error, |e0| in [1, 10]", {"e0_norm": (1.0, 10.0)}),
        Scenario("custom_ref_large", "bounded-speed reference, |e0| in [1, 5]", {"reference": "bounded", "e0_norm": (1.0, 5.0)}),
        Scenario("custom_ref_nominal", "bounded-speed reference, |e0| in [0.01, 0.5]", {"reference": "bounded"}),
    )
}

DEFAULT_MODELS = ("models/sac_residual_s0", "models/sac_residual_s1", "models/sac_residual_always_s0", "models/sac_residual_rate_s0")


def _seeds(text: str) -> list[int]:
    if ":" in text:
        a, b = text.split(":")
        return list(range(int(a), int(b)))
    return [int(v) for v in text.split(",")]


def evaluate(make, scenario: Scenario, seeds) -> dict:
    """Success rate, terminations and (for a policy with a net) the intervention and hand-over rates of one run."""
    holder = {}

    def build(env):
        holder["p"] = make(env)
        return holder["p"]

    t0 = time.perf_counter()
    eps = rollout(build, scenario, scenario.seeds if scenario.deterministic else seeds)
    net = getattr(holder["p"], "safety", None)
    return {
        "success": float(np.mean([e.metrics.success for e in eps])),
        "terminated": int(sum(bool(e.terminated) for e in eps)),
        "ise_median": float(np.median([e.metrics.ise for e in eps])),
        "n": len(eps),
        "intervention_rate": None if net is None else net.intervention_rate,
        "handover_rate": None if net is None else net.handover_rate,
        "seconds": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="2000:2020", help="held-out seeds: a:b (range) or a,b,c")
    parser.add_argument("--scenarios", nargs="*", default=None, help="default: the whole suite and the extras")
    parser.add_argument("--models", nargs="*", default=list(DEFAULT_MODELS))
    parser.add_argument("--no-off", action="store_true", help="skip the residuals without the net")
    parser.add_argument("--out", default=None, help="write the rows as JSON here (after every run)")
    parser.add_argument("--resume", action="store_true", help="keep the rows already in --out, run only the others")
    parser.add_argument("--from-json", default=None, help="only print the report of rows written by --out")
    args = parser.parse_args(argv)
    if args.from_json:
        data = json.loads(Path(args.from_json).read_text())
        rows = data["rows"]
        done = {(r["scenario"], r["policy"]) for r in rows}
        names = list(dict.fromkeys(r["scenario"] for r in rows))
        models = [m for m in args.models if any(p == f"{Path(m).name} +net" for _, p in done)]
        bases = list(dict.fromkeys(r["policy"][5:] for r in rows if r["policy"].startswith("base ")))
        complete = [n for n in names if all((n, p) in done for p in ["implicit", *(f"base {b}" for b in bases),
                                                                      *(f"{Path(m).name} +net" for m in models)])]
        print(report(rows, complete, models, bases, len(data["seeds"])))
        return 0
    seeds = _seeds(args.seeds)
    every = {**SUITE, **EXTRA}
    # Default order: the out-of-training extras, then the suite with its long (small-dt) episodes last.
    slow = ("dt_2e-3", "paper")
    names = args.scenarios or [*EXTRA, *(n for n in SUITE if n not in slow), *slow]
    bad = [n for n in names if n not in every]
    if bad:
        raise SystemExit(f"unknown scenarios {bad}; valid: {sorted(every)}")
    configs = {m: json.loads(Path(m, "config.json").read_text()) for m in args.models}
    bases = {}
    for m, cfg in configs.items():
        if cfg["mode"] != "residual":
            raise SystemExit(f"{m} is not a residual model")
        kw = base_kwargs_of(cfg["residual"])
        bases.setdefault(json.dumps(kw, sort_keys=True), (cfg["residual"]["base_policy"], kw))
    rows = []
    jobs = []
    for sc in names:
        jobs.append((sc, "implicit", lambda env: make_base_policy("implicit", env)))
        for key, (bname, kw) in bases.items():
            jobs.append((sc, f"base {key}", lambda env, b=bname, k=kw: make_base_policy(b, env, **k)))
        for m in args.models:
            jobs.append((sc, f"{Path(m).name} +net", lambda env, m=m: load_policy(m, env)))
            if not args.no_off:
                jobs.append((sc, f"{Path(m).name} off", lambda env, m=m: load_policy(m, env, safety=None)))
    if args.resume and args.out and Path(args.out).exists():
        rows = json.loads(Path(args.out).read_text())["rows"]
        done = {(r["scenario"], r["policy"]) for r in rows}
        jobs = [j for j in jobs if (j[0], j[1]) not in done]
    for sc, label, make in progress(jobs, "safety", "run", label=lambda job: f"{job[0]} {job[1]}"):  # (a pipe: plain lines)
        rows.append({"scenario": sc, "policy": label, **evaluate(make, every[sc], seeds)})
        if args.out:  # checkpoint after every run
            Path(args.out).write_text(json.dumps({"seeds": seeds, "rows": rows}, indent=1) + "\n")
    print(report(rows, names, args.models, list(bases), len(seeds)))
    return 0 if all(r["ok"] for r in check(rows, names, args.models, list(bases))) else 1


def check(rows, names, models, bases):
    """Per (scenario, model): whether the net's success >= each expert's and terminations <= each expert's."""
    idx = {(r["scenario"], r["policy"]): r for r in rows}
    out = []
    for sc in names:
        experts = [idx[(sc, "implicit")]] + [idx[(sc, f"base {b}")] for b in bases]
        for m in models:
            r = idx[(sc, f"{Path(m).name} +net")]
            ok = all(r["success"] >= x["success"] - 1e-12 and r["terminated"] <= x["terminated"] for x in experts)
            out.append({"scenario": sc, "model": Path(m).name, "ok": ok})
    return out


def report(rows, names, models, bases, n_seeds) -> str:
    idx = {(r["scenario"], r["policy"]): r for r in rows}
    labels = ["implicit"] + [f"base {b}" for b in bases]
    cols = ["implicit"] + [f"base{i}" for i in range(len(bases))]
    for m in models:
        cols += [f"{Path(m).name} +net", f"{Path(m).name} off"]
        labels += [f"{Path(m).name} +net", f"{Path(m).name} off"]
    lines = [(f"{n_seeds} held-out seeds per scenario; cells: success rate / terminations (interventions, "
              "designed hand-over: shares of the steps)"), ""]
    for i, b in enumerate(bases):
        lines.append(f"base{i} = the residuals' own base expert, implicit with {b}")
    lines += ["", "| scenario | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for sc in names:
        cells = []
        for lab in labels:
            r = idx.get((sc, lab))
            if r is None:
                cells.append("-")
                continue
            c = f"{r['success']:.0%} / {r['terminated']}"
            if r["intervention_rate"] is not None:
                hand = r.get("handover_rate")  # rows written before the split have none
                c += f" ({r['intervention_rate']:.0%}" + ("" if hand is None else f", {hand:.0%}") + ")"
            cells.append(c)
        lines.append(f"| {sc} | " + " | ".join(cells) + " |")
    fails = [c for c in check(rows, names, models, bases) if not c["ok"]]
    lines += ["", "target (net >= every expert in success, <= in terminations): "
              + ("met on every scenario" if not fails else "MISSED on " + ", ".join(f["scenario"] + "/" + f["model"] for f in fails))]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
