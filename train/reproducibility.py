"""The reproducibility contract: what a rerun of a published comparison must give, here and elsewhere.

1. **Bitwise, within one machine and software stack** (the same CPU model and the same Python,
   numpy, numba, llvmlite and torch): the same command writes the same files, bit for bit, and
   the executors agree bit for bit (numba = numpy, scalar env = vector env, lockstep = one policy
   at a time). The suite's cross-path tests check this on every CPU they run on.
2. **Within tolerances, across CPUs** (other SIMD kernels in numpy's ufuncs, another CPU model for
   numba's code generation): every published number reproduces within :data:`TOLERANCES`, by the
   class of the policy that produced it (:func:`policy_class`):

   - ``model``: the experts, classical controllers and MPC. Each episode's every metric to a
     relative 1e-6, success and termination flags equal. The laws use no SIMD-dispatched
     transcendental except through the disturbance tables' ``sin``/``cos`` (AVX-512's SVML gives
     other last bits there: 8e-11 relative on an IAE, as reported from an AVX-512 machine).
   - ``learned``: learned policies, direct and residual. Their closed loop amplifies a last-bit
     difference in ``tanh``/``exp`` (numpy's AVX2 and AVX-512 kernels differ from its baseline
     ones) into percent-level changes of single episodes (a residual that hands over to the expert
     at Ts much less, one that stays active as much as a direct policy), so an episode is not
     covered. Each published mean (a policy's mean over its evaluation seeds, a seed group's mean
     over training seeds, its IQM) reproduces within the per-metric tolerance of
     :data:`TOLERANCES` ``["learned"]``, and a rate (success, termination) within
     :func:`rate_slack` episodes. Bootstrap interval bounds move with the data: twice the tolerance.

The tolerances come from measurement: ``python -m train.reproducibility measure`` runs the quick
comparison under simulated CPUs (numpy's dispatch limited to its baseline with
``NPY_DISABLE_CPU_FEATURES``; numba compiling for ``NUMBA_CPU_NAME=generic`` on an empty cache)
and writes each class's largest deviation from the committed numbers per metric next to its
tolerance (``docs/results/reproducibility.md``); each tolerance is at least twice the largest
deviation measured. ``python -m train.reproducibility check RUN_DIR`` checks a run of
``python -m train.compare --quick --out RUN_DIR`` against ``docs/results/compare_quick.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chained_env.metrics import METRICS

from .cli import versions

REPO = Path(__file__).resolve().parent.parent
COMMITTED = REPO / "docs/results/compare_quick.json"
MEASURED_JSON = REPO / "docs/results/reproducibility.json"
MEASURED_MD = REPO / "docs/results/reproducibility.md"

CLASSES = ("model", "learned")
RATES = ("success", "terminated")  # 0/1 per episode: compared as counts of episodes
TIMES = ("settling_time", "settling_time_sigma1", "first_entry_time")
EPISODE_S = 10.0  # every scenario of the suite runs 10 s (chained_env.scenarios)


@dataclass(frozen=True)
class Tolerance:
    """``|got - want| <= abs + rel * |want|``; infinities must be equal, NaN only against NaN."""

    rel: float
    abs: float = 0.0

    def holds(self, got: float, want: float, scale: float = 1.0) -> bool:
        got, want = float(got), float(want)
        if math.isnan(got) or math.isnan(want):
            return math.isnan(got) and math.isnan(want)
        if math.isinf(got) or math.isinf(want):
            return got == want
        return abs(got - want) <= scale * (self.abs + self.rel * abs(want))


_MODEL = Tolerance(rel=1e-6, abs=1e-12)

#: Per class and metric. ``learned`` applies to published means (see the module docstring); its
#: times (:data:`TIMES`) are crossing times of a chattering signal through a band's edge, which jump
#: by seconds on a last-bit difference (measured: 0.06 -> 9.95 s in one episode), so they may also
#: move as far as :func:`rate_slack` episodes jumping across the whole episode could move them.
TOLERANCES: dict[str, dict[str, Tolerance | None]] = {
    "model": {m: _MODEL for m in METRICS},
    "learned": {
        "duration": Tolerance(0.02), "settling_time": Tolerance(0.1), "settling_time_sigma1": Tolerance(0.1),
        "first_entry_time": Tolerance(0.1),
        "iae": Tolerance(0.05), "ise": Tolerance(0.1), "itae": Tolerance(0.1),
        "rms_after_T": Tolerance(0.25), "rms_after_T_e1": Tolerance(1.0), "rms_after_T_e2": Tolerance(1.0),
        "rms_after_T_e3": Tolerance(1.0), "rms_after_T_e4": Tolerance(1.0),
        "effort_l1_u1": Tolerance(0.05), "effort_l1_u2": Tolerance(0.05),
        "effort_l2_u1": Tolerance(0.15), "effort_l2_u2": Tolerance(0.05),
        "peak_u1": Tolerance(0.1), "peak_u2": Tolerance(0.1),
        "chatter_u1": Tolerance(0.5), "chatter_u2": Tolerance(0.3),
        "tv_rate_u1": Tolerance(0.25), "tv_rate_u2": Tolerance(0.25),
        "saturation_ratio": Tolerance(0.5, 0.01), "episode_return": Tolerance(0.05),
        "success": None, "terminated": None,  # rates: rate_slack
    },
}


def rate_slack(n_episodes: int) -> int:
    """How many of ``n_episodes`` a learned policy's rate (success, termination) may count otherwise:
    one, or a tenth of them if more."""
    return max(1, math.ceil(0.1 * n_episodes))


def policy_class(role: str, name: str = "") -> str:
    """The contract's class of a compare role (:func:`train.report.policy_role`) and policy name: the
    learned policies, and NMPC (``nmpc*``: its solver's floating-point kernels are CasADi's, not
    this project's fixed-order arithmetic), are ``learned``; the other controllers ``model``."""
    return "learned" if role.startswith("learned") or role == "optimal control" or name.startswith("nmpc") else "model"


def _num(v) -> float:
    if v == "inf":
        return math.inf
    if v == "-inf":
        return -math.inf
    return math.nan if v is None else float(v)


def roles_of(results: dict) -> dict[str, str]:
    """``policy name -> role`` of a results file (``results.json``, ``compare_quick.json``), seed
    groups' members included."""
    roles = {p["name"]: p["role"] for p in results["policies"]}
    for p in results["policies"]:
        for m in p.get("members") or ():
            roles[m] = p["role"]
    return roles


def check_episode(cls: str, got: dict, want: dict, where: str) -> list[str]:
    """Violations of one episode's metrics (``model`` class)."""
    out = []
    for m, tol in TOLERANCES[cls].items():
        if m not in want or m not in got:
            continue
        g, w = got[m], want[m]
        if m in RATES:
            if bool(g) != bool(w):
                out.append(f"{where} {m}: {g} != {w}")
        elif tol is not None and not tol.holds(_num(g), _num(w)):
            out.append(f"{where} {m}: {_num(g)!r} vs {_num(w)!r} (tolerance rel {tol.rel:g}, abs {tol.abs:g})")
    return out


def check_summary_row(got: dict, want: dict, n_episodes: int, where: str) -> list[str]:
    """Violations of one published row (mean, IQM and 95% CI of one metric) of a learned policy."""
    m = want["metric"]
    out = []
    if m in RATES:
        slack = rate_slack(n_episodes) / max(n_episodes, 1) + 1e-12
        for f in ("mean", "iqm"):
            if abs(_num(got[f]) - _num(want[f])) > slack:
                out.append(f"{where} {m} {f}: {_num(got[f]):.4g} vs {_num(want[f]):.4g} (more than "
                           f"{rate_slack(n_episodes)} of {n_episodes} episodes)")
        return out
    tol = TOLERANCES["learned"].get(m)
    if tol is None:
        return out
    for f, scale in (("mean", 1.0), ("iqm", 1.0), ("ci_lo", 2.0), ("ci_hi", 2.0)):
        t = Tolerance(scale * tol.rel, scale * tol.abs)
        if m in TIMES:  # a jumping episode moves a mean by EPISODE_S / n at most, an interval's bound by EPISODE_S
            t = Tolerance(t.rel, t.abs + rate_slack(n_episodes) * EPISODE_S / (max(n_episodes, 1) if scale == 1.0 else 1))
        if f in want and not t.holds(_num(got[f]), _num(want[f])):
            out.append(f"{where} {m} {f}: {_num(got[f])!r} vs {_num(want[f])!r} (tolerance rel {t.rel:g}, abs {t.abs:g})")
    return out


def check_means(cls: str, got: dict, want: dict, n_episodes: int, where: str) -> list[str]:
    """Violations of one policy's means over ``n_episodes`` episodes (``{metric: mean}``, as in a model
    folder's ``eval.json`` ``"test"`` and the README's table of :mod:`train.policies`)."""
    out = []
    for m in METRICS:
        if m not in want or m not in got:
            continue
        if cls == "model":
            tol = _MODEL
        elif m in RATES:
            tol = Tolerance(0.0, rate_slack(n_episodes) / max(n_episodes, 1) + 1e-12)
        else:
            tol = TOLERANCES["learned"].get(m)
            if tol is not None and m in TIMES:
                tol = Tolerance(tol.rel, tol.abs + rate_slack(n_episodes) * EPISODE_S / max(n_episodes, 1))
        if tol is not None and not tol.holds(_num(got[m]), _num(want[m])):
            out.append(f"{where} {m}: {_num(got[m])!r} vs {_num(want[m])!r} (tolerance rel {tol.rel:g}, abs {tol.abs:g})")
    return out


def _episodes_per_row(results: dict) -> dict[tuple[str, str], int]:
    roles = roles_of(results)
    groups = {p["name"]: p["members"] for p in results["policies"] if p.get("members")}
    n: dict[tuple[str, str], int] = {}
    for r in results["episodes"]:
        n[(r["policy"], r["scenario"])] = n.get((r["policy"], r["scenario"]), 0) + 1
    for g, members in groups.items():
        for (p, s), k in list(n.items()):
            if p in members:
                n[(g, s)] = n.get((g, s), 0) + k
    return {k: v for k, v in n.items() if k[0] in roles}


def check(got: dict, want: dict, *, policies: set[str] | None = None) -> list[str]:
    """Violations of the contract by the results ``got`` against the committed ``want`` (both in
    the format of compare's ``results.json``), over what both hold (``policies``: only those)."""
    roles = roles_of(want)
    out = []
    committed = {(r["policy"], r["scenario"], r["seed"]): r for r in want["episodes"]}
    for r in got["episodes"]:
        key = (r["policy"], r["scenario"], r["seed"])
        cls = policy_class(roles.get(r["policy"], r.get("role", "")), r["policy"])
        if key not in committed or cls == "learned" or (policies is not None and r["policy"] not in policies):
            continue
        out += check_episode(cls, r, committed[key], f"{key}")
    n_eps = _episodes_per_row(want)
    rows = {(r["policy"], r["scenario"], r["metric"]): r for r in want["summary"]}
    for r in got["summary"]:
        key = (r["policy"], r["scenario"], r["metric"])
        if key not in rows or policy_class(roles.get(r["policy"], ""), r["policy"]) != "learned":
            continue
        if policies is not None and r["policy"] not in policies:
            continue
        out += check_summary_row(r, rows[key], n_eps.get(key[:2], 1), f"{key[:2]}")
    return out


def _umath():
    """numpy's ufunc module, which holds its CPU dispatch tables (``numpy._core`` from numpy 2, ``numpy.core`` before)."""
    core = getattr(np, "_core", None) or np.core
    return core._multiarray_umath


def machine() -> dict[str, object]:
    """What the contract's first level calls one machine and software stack: the CPU numba compiles
    for, the SIMD kernels numpy dispatches, and the versions that enter the numbers."""
    umath = _umath()
    out: dict[str, object] = {"machine": platform.machine(),
                              "numpy_simd": sorted(f for f in umath.__cpu_dispatch__ if umath.__cpu_features__.get(f))}
    try:
        import llvmlite
        import llvmlite.binding
        import numba
    except ImportError:  # pragma: no cover - numba is optional
        pass
    else:
        out |= {"numba_cpu": numba.config.CPU_NAME or llvmlite.binding.get_host_cpu_name(),
                "numba": numba.__version__, "llvmlite": llvmlite.__version__}
    v = versions()
    return out | {k: v[k] for k in ("python", "numpy", "torch") if k in v}


# -- measurement ---------------------------------------------------------------------------------

def simulated_cpus() -> dict[str, dict[str, str]]:
    """The other CPUs this machine can pretend to be: name -> environment variables.

    ``numpy-baseline``: numpy's dispatched SIMD kernels off (only its build's baseline, as on an
    older CPU; the AVX-512 ones included, as the contract's AVX-512 case); ``numba-generic``: numba
    compiling for a generic x86-64 (no AVX, no FMA) on an empty cache."""
    return {
        "numpy-baseline": {"NPY_DISABLE_CPU_FEATURES": " ".join(dispatched_cpu_features())},
        "numba-generic": {"NUMBA_CPU_NAME": "generic", "NUMBA_CACHE_DIR": "<empty>", "CHAINED_ENV_BACKEND": "numba"},
    }


def dispatched_cpu_features() -> list[str]:
    """numpy's dispatch targets that ``NPY_DISABLE_CPU_FEATURES`` may turn off in this build (its
    dispatch list minus its baseline; turning off a baseline feature is an import error)."""
    umath = _umath()
    baseline = set(umath.__cpu_baseline__)
    return [f for f in umath.__cpu_dispatch__ if f not in baseline]


def env_for(variant: dict[str, str], cache_dir: str) -> dict[str, str]:
    """The process environment of a simulated CPU (``<empty>`` replaced by ``cache_dir``)."""
    env = dict(os.environ)
    env.update({k: (cache_dir if v == "<empty>" else v) for k, v in variant.items()})
    return env


def deviations(got: dict, want: dict) -> dict[str, dict[str, float]]:
    """The largest relative deviation per class and metric: episodes for ``model``,
    published means for ``learned`` (rates: the largest number of episodes that differ)."""
    roles = roles_of(want)
    out: dict[str, dict[str, float]] = {c: {} for c in CLASSES}
    committed = {(r["policy"], r["scenario"], r["seed"]): r for r in want["episodes"]}
    for r in got["episodes"]:
        cls = policy_class(roles.get(r["policy"], ""), r["policy"])
        w = committed.get((r["policy"], r["scenario"], r["seed"]))
        if w is None or cls == "learned":
            continue
        for m in METRICS:
            out[cls][m] = max(out[cls].get(m, 0.0), _rel(r[m], w[m], m in RATES))
    n_eps = _episodes_per_row(want)
    rows = {(r["policy"], r["scenario"], r["metric"]): r for r in want["summary"]}
    for r in got["summary"]:
        key = (r["policy"], r["scenario"], r["metric"])
        if key in rows and policy_class(roles.get(r["policy"], ""), r["policy"]) == "learned":
            m = r["metric"]
            if m in RATES:
                d = abs(_num(r["mean"]) - _num(rows[key]["mean"])) * n_eps.get(key[:2], 1)
            else:
                d = _rel(r["mean"], rows[key]["mean"], False)
            out["learned"][m] = max(out["learned"].get(m, 0.0), d)
    return out


def _rel(g, w, flag: bool) -> float:
    if flag:
        return float(bool(g) != bool(w))
    g, w = _num(g), _num(w)
    if g == w or (math.isnan(g) and math.isnan(w)):
        return 0.0
    if not (math.isfinite(g) and math.isfinite(w)):
        return math.inf
    return abs(g - w) / max(abs(w), 1e-300)


#: The README's table of the shipped models on the test seeds (``python -m train.policies``), whose
#: committed rows are each model folder's ``eval.json`` ``"test"``.
TABLE_SEEDS = tuple(range(1000, 1020))
_TABLE_CODE = ("import json, sys; from train.policies import main; "
               "json.dump(main(sys.argv[2:]), open(sys.argv[1], 'w'), default=str)")


def model_folders() -> list[Path]:
    """The shipped model folders (``models/*/config.json``)."""
    return sorted(p.parent for p in (REPO / "models").glob("*/config.json"))


def check_policy_table(table: dict[str, dict], *, deviations_out: dict | None = None) -> list[str]:
    """Violations of the contract by a fresh table of :mod:`train.policies` (``{folder: means}``)
    against each model folder's committed ``eval.json`` ``"test"`` (same seeds only);
    ``deviations_out`` collects the largest deviation per class and metric."""
    out = []
    for name, got in table.items():
        folder = Path(name) if Path(name).is_absolute() else REPO / name
        try:
            want = json.loads((folder / "eval.json").read_text())["test"]
            mode = json.loads((folder / "config.json").read_text()).get("mode", "direct")
        except (OSError, KeyError, ValueError):
            continue
        if list(want.get("seeds", ())) != list(TABLE_SEEDS):
            continue
        n = int(want.get("n_episodes", len(TABLE_SEEDS)))
        out += check_means("learned", got, want, n, folder.name)
        if deviations_out is not None:
            d = deviations_out.setdefault(f"learned {mode}", {})
            for m in METRICS:
                if m in got and m in want:
                    v = abs(_num(got[m]) - _num(want[m])) * n if m in RATES else _rel(got[m], want[m], False)
                    d[m] = max(d.get(m, 0.0), v)
    return out


def measure(out_dir: Path, quick_args: list[str]) -> dict:
    """Run ``train.compare --quick`` and the models' test-seed table as they are and on each
    simulated CPU; each one's deviations from the committed numbers and its violations."""
    want = json.loads(COMMITTED.read_text())
    result: dict = {"command": "python -m train.reproducibility measure --update-docs",
                    "committed": str(COMMITTED.relative_to(REPO)), "machine": machine(), "variants": {}}
    variants = {"as-is": {}} | simulated_cpus()
    for name, variant in variants.items():
        with tempfile.TemporaryDirectory() as cache:
            run = out_dir / name
            cmd = [sys.executable, "-m", "train.compare", "--quick", "--out", str(run), *quick_args]
            print(f"[{name}] {' '.join(f'{k}={v}' for k, v in variant.items())} {' '.join(cmd[1:])}", flush=True)
            subprocess.run(cmd, env=env_for(variant, cache), check=True, cwd=REPO, stdout=subprocess.DEVNULL)
            table_path = out_dir / f"{name}_policies.json"
            cmd = [sys.executable, "-c", _TABLE_CODE, str(table_path), *map(str, model_folders()),
                   "--seeds", *map(str, TABLE_SEEDS)]
            print(f"[{name}] python -m train.policies models/* --seeds {TABLE_SEEDS[0]}..{TABLE_SEEDS[-1]}", flush=True)
            subprocess.run(cmd, env=env_for(variant, cache), check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        got = json.loads((run / "results.json").read_text())
        table_dev: dict = {}
        table_bad = check_policy_table(json.loads(table_path.read_text()), deviations_out=table_dev)
        result["variants"][name] = {"env": variant, "deviations": deviations(got, want), "violations": check(got, want),
                                    "table_deviations": table_dev, "table_violations": table_bad}
    return result


def measured_markdown(result: dict) -> str:
    """The measurement as a table: per class and metric, the tolerance and each variant's deviation."""
    names = list(result["variants"])
    lines = ["Regenerate with:", "", "```bash", result["command"], "```", "",
             ("Largest deviation from `docs/results/compare_quick.json` on simulated CPUs, against the "
              "contract's tolerance (relative; rates: episodes that differ; `model`: per "
              "episode, `learned`: per published mean; `+ jumps`: plus what one episode in ten (at least one) "
              "jumping across the 10 s episode moves a mean). `-` = not covered."), "",
             "| class | metric | tolerance | " + " | ".join(names) + " |",
             "|---|---|---|" + "---|" * len(names)]
    for cls in CLASSES:
        for m in METRICS:
            tol = TOLERANCES[cls].get(m)
            if m in RATES:
                t = "equal" if cls != "learned" else "1 episode or 10%"
            else:
                t = "-" if tol is None else f"{tol.rel:g}" + (" + jumps" if cls == "learned" and m in TIMES else "")
            cells = [f"{result['variants'][v]['deviations'][cls].get(m, 0.0):.2g}" for v in names]
            lines.append(f"| {cls} | {m} | {t} | " + " | ".join(cells) + " |")
    kinds = sorted({k for v in names for k in result["variants"][v].get("table_deviations", {})})
    if kinds:
        lines += ["", ("The shipped models' table on the test seeds (`python -m train.policies models/* --seeds "
                       f"$(seq {TABLE_SEEDS[0]} {TABLE_SEEDS[-1]})`, the README's), against each `eval.json` \"test\": "
                       "the largest deviation of a model's mean."), "",
                  "| models | metric | tolerance | " + " | ".join(names) + " |", "|---|---|---|" + "---|" * len(names)]
        for kind in kinds:
            for m in METRICS:
                tol = TOLERANCES["learned"].get(m)
                t = "1 episode or 10%" if m in RATES else "-" if tol is None else f"{tol.rel:g}" + (" + jumps" if m in TIMES else "")
                cells = [f"{result['variants'][v].get('table_deviations', {}).get(kind, {}).get(m, 0.0):.2g}" for v in names]
                lines.append(f"| {kind} | {m} | {t} | " + " | ".join(cells) + " |")
    for v in names:
        bad = result["variants"][v]["violations"] + result["variants"][v].get("table_violations", [])
        lines.append("")
        lines.append(f"{v}: {len(bad)} violation(s) of the contract" + (":" if bad else "."))
        lines += [f"- {x}" for x in bad[:20]]
    return "\n".join(lines) + "\n"


def tolerance_note() -> str:
    """One sentence for published tables: how far a learned row reproduces across CPUs."""
    d = TOLERANCES["learned"]
    return (f"Learned rows reproduce on other CPUs within the contract of docs/reproducibility.md "
            f"(for example IAE {d['iae'].rel:.0%}, RMS e {d['rms_after_T'].rel:.0%}, chatter u2 "
            f"{d['chatter_u2'].rel:.0%}, success within one episode or 10%); the controllers' to 1e-6")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.reproducibility", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help="check a quick run's results.json against the committed numbers")
    c.add_argument("run", type=Path, help="a run folder of `python -m train.compare --quick --out RUN` (or its results.json)")
    c.add_argument("--against", type=Path, default=COMMITTED, help="the committed results (default: %(default)s)")
    m = sub.add_parser("measure", help="run the quick comparison on simulated CPUs and write the deviations")
    m.add_argument("--out", type=Path, default=None, help="where the runs go (default: a temporary folder)")
    m.add_argument("--update-docs", action="store_true", help=f"write {MEASURED_JSON.name} and {MEASURED_MD.name}")
    args = p.parse_args(argv)
    if args.cmd == "check":
        path = args.run / "results.json" if args.run.is_dir() else args.run
        bad = check(json.loads(path.read_text()), json.loads(args.against.read_text()))
        for line in bad:
            print(line)
        print(f"{len(bad)} violation(s) of the reproducibility contract" if bad else
              "within the reproducibility contract")
        return 1 if bad else 0
    with tempfile.TemporaryDirectory() as tmp:
        result = measure(args.out or Path(tmp), [])
    text = measured_markdown(result)
    print(text)
    if args.update_docs:
        MEASURED_JSON.write_text(json.dumps(result, indent=1, default=str) + "\n")
        MEASURED_MD.write_text(text)
    return 1 if any(v["violations"] or v["table_violations"] for v in result["variants"].values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
