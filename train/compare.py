"""Compare policies on the versioned scenario suite: metrics with bootstrap CIs, tables and figures.

    python -m train.compare --quick                       # the README's main command (chained-compare --quick)
    python -m train.compare --scenarios paper nominal --policies fixed_time implicit pd zero --seeds 5
    python -m train.compare --policies implicit models/sac_residual_s0 path/to/model.zip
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

The terminal opens with the Verdict (:mod:`train.verdict`): per scenario, the implicit expert
against each learned policy on success, IAE, RMS after T, chattering after T and peak |u|, labelled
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
"""

from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import datetime as _dt
import functools
import importlib
import inspect
import itertools
import json
import math
import shlex
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from chained_env.metrics import DT_BASE, EPS_BASE, METRICS
from chained_env.scenarios import QUICK, SUITE, SUITE_VERSION, get_scenarios, suite_fingerprint

from .evaluate import Episode, aggregate, benchmark_T, rollout, rollout_group
from .report import compute_verdicts, policy_role, styles, terminal_report
from .verdict import verdict_markdown

REPO = Path(__file__).resolve().parent.parent
DOCS_FIGURES = ("errors_paper", "controls_paper", "paths_ref_circle", "bars_success", "bars_settling_time", "bars_rms_after_T")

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
BAR_METRICS = ("success", "settling_time", "rms_after_T", "iae", "peak_u1", "chatter_u2", "episode_return")


@dataclass(frozen=True)
class Args:
    quick: bool = False
    """The quick subset of the suite (chained_env.scenarios.QUICK) with 3 seeds: a few minutes on 2 cores."""
    scenarios: tuple[str, ...] = ()
    """Scenario names (default: all of the suite, or the quick subset with --quick)."""
    policies: tuple[str, ...] = ()
    """Policy names or model paths (default: the experts and every model folder under models/)."""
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
    """Processes evaluating scenarios (all policies of one in lockstep) in parallel; 0: min(2, CPU count). Results do not depend on it."""
    list: bool = False
    """Print the scenarios and policy names, then exit."""
    full: bool = False
    """Also print the full table (every policy, scenario and headline metric with its CI); it is always in table.md."""


# -- command line from the dataclass (field docstrings are the help) ---------------------------------
def _field_docs(cls) -> dict[str, str]:
    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {
        node.target.id: str(nxt.value.value)
        for node, nxt in itertools.pairwise(body)
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
    }


def parse_args(argv: list[str] | None = None) -> Args:
    """``Args`` from the command line: ``--field-name value``, lists as ``--field a b``, ``--flag``/``--no-flag``."""
    parser = argparse.ArgumentParser(
        prog="python -m train.compare", description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    docs = _field_docs(Args)
    for f in dataclasses.fields(Args):
        kw: dict[str, Any] = {"default": f.default, "help": docs.get(f.name, "").replace("%", "%%"), "dest": f.name}
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        elif f.type in ("tuple[str, ...]",):
            parser.add_argument(flag, nargs="+", metavar="NAME", **kw)
        else:
            parser.add_argument(flag, type={"int": int, "str": str}[f.type], **kw)
    ns = vars(parser.parse_args(argv))
    return Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in ns.items()})


# -- policies ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PolicySpec:
    """A policy to evaluate: ``make(env)`` builds it for a (vector) env; ``source`` says where from."""

    name: str
    description: str
    make: Callable[[Any], Any]
    source: str
    key: str = ""
    """What named it on the command line (a worker process resolves it again from this)."""


#: Built-in controllers: name -> (module, class, keyword overrides, description).
CONTROLLERS: dict[str, tuple[str, str, dict[str, Any], str]] = {
    "fixed_time": ("baselines.fixed_time", "FixedTimeExpert", {}, "the paper's law, corrected, explicit (sampled)"),
    "fixed_time_literal": ("baselines.fixed_time", "FixedTimeExpert", {"paper_literal": True}, "the law as printed, defects included"),
    "implicit": ("baselines.implicit", "ImplicitFixedTimeExpert", {},
                 "the law discretised implicitly; first stage cancels d_hat; one-step d estimate, Kalman observer under declared noise"),
    "implicit_literal": ("baselines.implicit", "ImplicitFixedTimeExpert", {"first_stage": "literal", "observer": "one_step"},
                         "implicit with the paper's literal first stage and the one-step estimate (the default before issue 13)"),
    "implicit_no_estimate": ("baselines.implicit", "ImplicitFixedTimeExpert", {"estimate": False}, "implicit, without the d estimate"),
    "pd": ("baselines.classical", "PDController", {}, "two-stage PD"),
    "backstepping": ("baselines.classical", "BacksteppingController", {}, "smooth backstepping"),
    "smc": ("baselines.classical", "SlidingModeController", {}, "first-order sliding mode"),
    "terminal_smc": ("baselines.classical", "TerminalSlidingModeController", {}, "nonsingular terminal sliding mode"),
    # Nonlinear MPC (CasADi, the `mpc` extra): slow (a solve per env and step), so not in the defaults.
    "nmpc": ("baselines.nmpc", "NonlinearMPC", {}, "nonlinear MPC (CasADi), with the implicit expert's d estimate"),
    "nmpc_nominal": ("baselines.nmpc", "NonlinearMPC", {"disturbance": "nominal"}, "nonlinear MPC, nominal prediction (d = 0)"),
    "nmpc_long": ("baselines.nmpc", "NonlinearMPC", {"horizon": 40, "max_iter": 200}, "nonlinear MPC, horizon 40 periods"),
    "nmpc_ipopt": ("baselines.nmpc", "NonlinearMPC", {"solver": "ipopt"}, "nonlinear MPC solved by IPOPT"),
}
EXPERTS = ("fixed_time", "implicit")


class ZeroPolicy:
    """``u = 0``: the open-loop floor."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        return np.zeros(obs.shape[:-1] + (2,)), state


class RandomPolicy:
    """Uniform actions in [-1, 1]^2 from its own generator (seeded: reruns are identical)."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        return self.rng.uniform(-1.0, 1.0, size=obs.shape[:-1] + (2,)), state


def _controller_class(name: str):
    module, cls, _, _ = CONTROLLERS[name]
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError):
        return None


def available_policies() -> dict[str, str]:
    """Names usable in ``--policies`` (besides model paths) with their descriptions."""
    out = {name: desc for name, (_, _, _, desc) in CONTROLLERS.items() if _controller_class(name) is not None}
    out["zero"] = "u = 0 (the open-loop floor)"
    out["random"] = "uniform actions in [-1, 1]^2 (seeded)"
    return out


def _model_dirs(root: Path) -> list[Path]:
    """Model folders under ``root``: those with a ``config.json`` and the model file it names."""
    found = []
    for cfg in sorted(root.glob("*/config.json")):
        try:
            model_file = json.loads(cfg.read_text()).get("model_file", "model.zip")
        except (OSError, json.JSONDecodeError):
            continue
        if (cfg.parent / model_file).is_file():
            found.append(cfg.parent)
    return found


def shipped_models() -> list[Path]:
    """Every model folder under ``./models`` and the repository's ``models/``."""
    roots = dict.fromkeys(p.resolve() for p in (Path.cwd() / "models", REPO / "models") if p.is_dir())
    return [d for root in roots for d in _model_dirs(root)]


def default_policies() -> list[str]:
    names = [n for n in EXPERTS if n in available_policies()]
    return names + [str(p) for p in shipped_models()]


class _DirectZipPolicy:
    """A bare SB3 zip as a direct policy on the raw observation (VecNormalize stats if beside it).

    Its actions are taken in units of ``u_max_train`` (the RL default's) and re-expressed in the
    evaluated env's, so a scenario with other bounds saturates the same physical control.
    """

    def __init__(self, model, vecnormalize, u_max_train, u_max_env):
        from train.inference import numpy_actor

        self.model, self.vecnormalize = model, vecnormalize
        self._actor = numpy_actor(model)  # float64 numpy actions (train.inference); None: model.predict
        self.ratio = np.asarray(u_max_train, dtype=np.float64) / np.asarray(u_max_env, dtype=np.float64)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=np.float32)
        if self.vecnormalize is not None:
            obs = self.vecnormalize.normalize_obs(obs)
        if self._actor is not None and deterministic:
            a = self._actor(obs)
        else:
            a, _ = self.model.predict(obs, deterministic=deterministic)
        a = np.asarray(a, dtype=np.float64).reshape(np.shape(observation)[:-1] + (2,))
        return np.clip(np.clip(a, -1.0, 1.0) * self.ratio, -1.0, 1.0), state


#: Saved attributes that only one algorithm has, in the order they are tested.
_ALGO_KEYS = (("top_quantiles_to_drop_per_net", "tqc"), ("target_entropy", "sac"), ("policy_delay", "td3"),
              ("clip_range", "ppo"), ("normalize_advantage", "a2c"))


def _zip_algo(path: Path) -> str:
    """The SB3 algorithm of a saved zip: its policy class's module (``stable_baselines3.<algo>.policies``)
    or, for the shared ``common`` policies (PPO, A2C), an attribute only that algorithm saves."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        data = json.loads(z.read("data"))
    parts = data.get("policy_class", {}).get("__module__", "").split(".")
    if len(parts) >= 2 and parts[0] in ("stable_baselines3", "sb3_contrib") and parts[1] != "common":
        return parts[1]
    for key, algo in _ALGO_KEYS:
        if key in data:
            return algo
    raise ValueError(f"{path}: cannot tell which SB3 algorithm saved it")


def _load_zip(path: Path, env, device: str):
    import pickle

    import stable_baselines3 as sb3

    from chained_env import EnvParams

    algo = _zip_algo(path)
    if algo == "tqc":
        from sb3_contrib import TQC as cls
    else:
        classes = {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO, "a2c": sb3.A2C, "ddpg": sb3.DDPG}
        if algo not in classes:
            raise ValueError(f"{path}: unsupported SB3 algorithm {algo!r}")
        cls = classes[algo]
    model = cls.load(path, device=device)
    vecnorm = None
    stats = path.parent / "vecnormalize.pkl"
    if stats.is_file():
        with open(stats, "rb") as f:
            vecnorm = pickle.load(f)
        vecnorm.training = False
    return _DirectZipPolicy(model, vecnorm, EnvParams().u_max, env.unwrapped.params.u_max)


def _model_spec(path: Path, device: str, taken: set[str]) -> PolicySpec:
    folder = path if path.is_dir() else path.parent
    cfg_file = folder / "config.json"
    name = folder.name if path.is_dir() or (path.suffix == ".zip" and cfg_file.is_file()) else path.stem
    base, k = name, 2
    while name in taken:
        name, k = f"{base}_{k}", k + 1
    if cfg_file.is_file():
        try:  # (a folder is checked against the config schema before anything is unpickled)
            from train.policies import check_model_folder, load_policy
        except ImportError:
            check_model_folder = load_policy = None
        cfg = check_model_folder(folder) if check_model_folder is not None else json.loads(cfg_file.read_text())
        desc = f"{cfg.get('algo', '?')} {cfg.get('mode', '?')} model ({folder})"
        if load_policy is not None:
            return PolicySpec(name, desc, lambda env: load_policy(folder, env, device=device), str(folder))
        if cfg.get("mode", "direct") != "direct":
            raise ValueError(f"{folder}: a {cfg.get('mode')!r} model needs train.policies.load_policy, which is missing")
        zip_path = folder / cfg.get("model_file", "model.zip")
        return PolicySpec(name, desc, lambda env: _load_zip(zip_path, env, device), str(zip_path))
    if path.suffix != ".zip" or not path.is_file():
        raise ValueError(f"{path}: not a model folder (no config.json) nor a .zip file")
    _check_zip(path)
    return PolicySpec(name, f"SB3 zip, direct ({path})", lambda env: _load_zip(path, env, device), str(path))


def _check_zip(path: Path) -> None:
    """A bare ``.zip`` must be an SB3 save (``ValueError`` otherwise). It is a pickle, as is a
    ``vecnormalize.pkl`` beside it: load only files you trust."""
    import zipfile

    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a zip archive (an SB3 model is saved as one by model.save)")
    with zipfile.ZipFile(path) as z:
        if "data" not in z.namelist():
            raise ValueError(f"{path}: a zip archive but not an SB3 save (it has no 'data' entry)")
    try:
        _zip_algo(path)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: its SB3 'data' entry is not valid JSON ({exc})") from None


def _ignore_env(cls):
    return lambda env: cls()


def resolve_policies(names, device: str = "cpu") -> list[PolicySpec]:
    """Policies by name or path; an unknown one raises ``ValueError`` listing the valid names."""
    avail = available_policies()
    specs: list[PolicySpec] = []
    taken: set[str] = set()
    for raw in dict.fromkeys(names):
        if raw in avail:
            if raw == "zero":
                make = _ignore_env(ZeroPolicy)
            elif raw == "random":
                make = _ignore_env(RandomPolicy)
            else:
                make = functools.partial(_controller_class(raw).for_env, **CONTROLLERS[raw][2])
            specs.append(PolicySpec(raw, avail[raw], make, "builtin"))
        elif raw in CONTROLLERS:
            raise ValueError(f"policy {raw!r} needs {CONTROLLERS[raw][0]}, which is not available here")
        elif Path(raw).exists():
            specs.append(_model_spec(Path(raw), device, taken))
        else:
            raise ValueError(
                f"unknown policy {raw!r}; valid names: {', '.join(avail)}, or the path of a model folder "
                f"(with config.json) or an SB3 .zip"
            )
        specs[-1] = dataclasses.replace(specs[-1], key=raw)
        taken.add(specs[-1].name)
    return specs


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


# -- figures -----------------------------------------------------------------------------------------
def _colors(policies: list[str]) -> dict[str, Any]:
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab10")
    return {p: cmap(i % 10) for i, p in enumerate(policies)}


def _first_episodes(episodes: list[Episode], scenario: str, policies: list[str]) -> list[Episode]:
    first: dict[str, Episode] = {}
    for ep in episodes:
        if ep.scenario == scenario and ep.policy not in first:
            first[ep.policy] = ep
    return [first[p] for p in policies if p in first]


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` thinned for drawing: above ``max_points`` samples, each bin keeps its min and max
    (in time order), so chattering keeps its envelope and a 10,000-step episode draws as fast as a
    1,000-step one."""
    n = y.shape[0]
    if n <= max_points:
        return t, y
    k = math.ceil(n / (max_points // 2))
    m = (n // k) * k
    tb, yb = t[:m].reshape(-1, k), y[:m].reshape(-1, k)
    lo, hi = np.argmin(yb, axis=1), np.argmax(yb, axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    rows = np.arange(tb.shape[0])
    tt = np.stack([tb[rows, first], tb[rows, second]], axis=1).reshape(-1)
    yy = np.stack([yb[rows, first], yb[rows, second]], axis=1).reshape(-1)
    return np.concatenate([tt, t[m:]]), np.concatenate([yy, y[m:]])


def write_figures(episodes, summary, policies, scenarios, out: Path, T: float, roles: dict[str, str] | None = None,
                  seeds_desc: str = "") -> list[Path]:
    """The PNG figures (see the module docstring); returns their paths.

    Experts are black (the reference ``implicit`` solid, on top), classical controllers grey and
    dotted, learned policies in a 10-colour palette (solid: residual, dash-dot: direct); each
    legend names the role and sits outside the axes; every figure has a caption line with the
    scenario(s) and seeds.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from chained_env.metrics import default_band

    roles = roles or {p: "classical" for p in policies}
    sty = styles(policies, roles)
    written = []

    def line_kw(p):
        st = sty[p]
        return {"color": st["color"], "ls": st["ls"], "lw": st["lw"], "zorder": st["zorder"], "label": st["label"]}

    def legend(fig, ax):
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="center left", bbox_to_anchor=(0.745, 0.5), fontsize=7, frameon=False)

    def caption(fig, text):
        fig.text(0.01, 0.005, text, fontsize=7, color="0.25", ha="left", va="bottom")

    def save(fig, name):
        path = out / f"{name}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)

    for s in scenarios:
        eps = _first_episodes(episodes, s, policies)
        if not eps:
            continue
        scen = SUITE[s]
        seed_note = f"scenario {s} (suite {SUITE_VERSION}), seed {eps[0].seed} (first of {seeds_desc or 'its seeds'})"
        dt = eps[0].t[1] - eps[0].t[0] if eps[0].t.size > 1 else DT_BASE
        band = default_band(float(dt))
        fig, axes = plt.subplots(4, 1, figsize=(10.5, 8), sharex=True)
        for i, ax in enumerate(axes):
            for ep in eps:
                ax.semilogy(*_envelope(ep.t, np.maximum(np.abs(ep.e[:, i]), 1e-9)), **line_kw(ep.policy))
            ax.axhline(band[i], color="k", ls="--", lw=0.6, alpha=0.6)
            ax.axvline(T, color="gray", ls=":", lw=0.8)
            ax.set_ylabel(f"|e{i + 1}|")
        axes[0].set_title(f"{s}: {scen.description}\n(dashed: success band; dotted: T = {T:.2f} s)", fontsize=9)
        legend(fig, axes[0])
        axes[-1].set_xlabel("t [s]")
        fig.subplots_adjust(left=0.08, right=0.75, top=0.93, bottom=0.09, hspace=0.12)
        caption(fig, seed_note)
        save(fig, f"errors_{s}")

        fig, axes = plt.subplots(2, 1, figsize=(10.5, 5), sharex=True)
        for j, ax in enumerate(axes):
            for ep in eps:
                tu, uu = _envelope(ep.t[:-1], ep.u[:, j])
                ax.step(tu, uu, where="post", **line_kw(ep.policy))
            ax.set_yscale("symlog", linthresh=1.0)
            ax.set_ylabel(f"u{j + 1}")
        axes[0].set_title(f"{s}: controls", fontsize=9)
        legend(fig, axes[0])
        axes[-1].set_xlabel("t [s]")
        fig.subplots_adjust(left=0.08, right=0.75, top=0.92, bottom=0.14, hspace=0.12)
        caption(fig, seed_note)
        save(fig, f"controls_{s}")

        fig, ax = plt.subplots(figsize=(9.5, 5))
        ref = eps[0].x_ref
        ax.plot(ref[:, 0], ref[:, 2], color="0.6", ls="--", lw=2.5, label="reference", zorder=1)
        for ep in eps:
            step = max(1, ep.x.shape[0] // 2000)
            ax.plot(ep.x[::step, 0], ep.x[::step, 2], **line_kw(ep.policy))
            ax.plot(ep.x[0, 0], ep.x[0, 2], "o", color=sty[ep.policy]["color"], ms=3)
        # Frame the reference (with a margin): a diverged path must not shrink it to a dot.
        lo, hi = ref[:, [0, 2]].min(axis=0), ref[:, [0, 2]].max(axis=0)
        pad = 0.2 * (hi - lo) + 1.0
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        ax.set_xlabel("x1")
        ax.set_ylabel("x3")
        ax.set_title(f"{s}: plane path (x1, x3)", fontsize=9)
        legend(fig, ax)
        fig.subplots_adjust(left=0.08, right=0.72, top=0.93, bottom=0.14)
        caption(fig, seed_note)
        save(fig, f"paths_{s}")

    idx = _index(summary)
    width = 0.8 / max(1, len(policies))
    x = np.arange(len(scenarios))
    for metric in BAR_METRICS:
        fig, ax = plt.subplots(figsize=(max(10, 0.9 * len(scenarios) + 6), 4.2))
        means_all = []
        for k, p in enumerate(policies):
            rows = [idx.get((p, s, metric)) for s in scenarios]
            m = np.array([r["mean"] if r else np.nan for r in rows])
            lo = np.array([r["ci_lo"] if r else np.nan for r in rows])
            hi = np.array([r["ci_hi"] if r else np.nan for r in rows])
            err = np.vstack([np.maximum(m - lo, 0), np.maximum(hi - m, 0)])
            st = sty[p]
            xs = x + (k - (len(policies) - 1) / 2) * width
            second_expert = roles.get(p) == "expert" and st["ls"] != "-"
            ax.bar(xs, m, width, yerr=err, capsize=2, color="white" if second_expert else st["color"],
                   label=st["label"], edgecolor="black" if roles.get(p) == "expert" else st["color"], linewidth=1.0,
                   hatch="xxx" if second_expert else None)
            zero = np.isfinite(m) & (m == 0)
            # A 0 bar has no height: mark it, so it reads as 0, not as a missing bar.
            ax.plot(xs[zero], np.zeros(int(zero.sum())), marker="_", ls="none", ms=max(4, 300 * width / max(1, len(scenarios)) ** 0.5),
                    mew=2.5, color="black" if second_expert else st["color"], zorder=6, clip_on=False)
            means_all.append(m)
        vals = np.concatenate(means_all)
        vals = vals[np.isfinite(vals)]
        if vals.size and np.all(vals > 0) and vals.max() / vals.min() > 100:
            ax.set_yscale("log")
        elif vals.size and np.all(vals >= 0):
            top = float(vals.max()) if vals.max() > 0 else 1.0
            ax.set_ylim(-0.03 * top, None)
        if metric == "success":
            ax.set_ylim(-0.04, 1.08)
        ax.set_xticks(x, scenarios, rotation=30, ha="right", fontsize=8)
        desc, better = METRICS[metric]
        ax.set_title(f"{metric}: {desc}\n({better} is better; mean and 95% bootstrap CI over seeds; "
                     f"a bar at 0 is drawn as a short dash)", fontsize=9)
        legend(fig, ax)
        fig.subplots_adjust(left=0.07, right=0.73, top=0.86, bottom=0.27)
        caption(fig, f"suite {SUITE_VERSION}, {seeds_desc}; the reference expert solid black, other experts hatched")
        save(fig, f"bars_{metric}")
    return written


# -- output files ------------------------------------------------------------------------------------
def _jsonable(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else None
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    return v


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for pkg in ("numpy", "gymnasium", "stable-baselines3", "torch", "chained-env"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def command_line(argv: list[str] | None) -> str:
    return "python -m train.compare " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))


def docs_command(argv: list[str] | None) -> str:
    """The command as run, without ``--out DIR`` (where a rerun writes does not matter)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "--out" in args:
        i = args.index("--out")
        del args[i : i + 2]
    return command_line(args)


def scenarios_markdown() -> str:
    """The suite as a markdown table (name, family, env, keyword arguments, seeds, in --quick)."""
    lines = [f"Suite {SUITE_VERSION}, fingerprint `{suite_fingerprint()}`; every scenario runs 10 s.", "",
             "| scenario | family | description | env | kwargs | seeds | quick |", "|---|---|---|---|---|---|---|"]
    for s in SUITE.values():
        kw = ", ".join(f"{k}={v!r}" for k, v in s.kwargs.items()) or "-"
        seeds = f"{s.seeds[0]}" if s.deterministic else f"{s.seeds[0]}..{s.seeds[-1]}"
        desc = s.description.replace("|", "\\|")
        lines.append(f"| {s.name} | {s.family} | {desc} | {s.env_id} | `{kw}` | {seeds} | {'yes' if s.name in QUICK else ''} |")
    return "\n".join(lines)


def replace_between(path: Path, tag: str, body: str) -> bool:
    """Replace the text between ``<!-- tag:begin -->`` and ``<!-- tag:end -->`` in ``path``; False if absent."""
    if not path.is_file():
        return False
    text = path.read_text()
    begin, end = f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"
    if begin not in text or end not in text:
        return False
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{begin}\n{body}\n{end}{tail}")
    return True


def update_docs(title: str, table_md: str, command: str, seeds_note: str, seconds: float, figures: list[Path],
                verdict_md: str = "", results: dict | None = None) -> None:
    """``docs/results/compare_quick.md`` (verdict and table), ``docs/results/compare_quick.json`` (every
    episode's metrics and the summary, which tests/test_reproducible.py recomputes), ``docs/figures/compare_*.png``,
    and the marked blocks of ``docs/comparison.md`` and ``README.md`` (``compare-verdict``,
    ``compare-table``, ``compare-scenarios``), where present.

    Nothing machine-dependent goes into the docs except the one wall-time figure of this run; the
    rest is a function of the code, the models and the command.
    """
    (REPO / "docs/results").mkdir(parents=True, exist_ok=True)
    (REPO / "docs/figures").mkdir(parents=True, exist_ok=True)
    regen = f"Regenerate (verdict, tables, figures and these blocks) with:\n\n```bash\n{command}\n```"
    block = f"{title}. {regen}\n\n{table_md}"
    verdict_block = f"{regen}\n\n{verdict_md}" if verdict_md else ""
    (REPO / "docs/results/compare_quick.md").write_text(
        f"# Comparison ({seeds_note})\n\nWall time of this run: {seconds:.0f} s.\n\n## Verdict\n\n{verdict_block}\n\n"
        f"## Full table\n\n{block}\n")
    if results is not None:
        keep = {k: results[k] for k in ("command", "suite", "policies", "metrics", "episodes", "summary", "verdict")
                if k in results}
        (REPO / "docs/results/compare_quick.json").write_text(json.dumps(_jsonable(keep), indent=0, sort_keys=True) + "\n")
    for f in figures:
        if f.stem in DOCS_FIGURES:
            shutil.copyfile(f, REPO / "docs/figures" / f"compare_{f.name}")
    for doc in (REPO / "docs/comparison.md", REPO / "README.md"):
        replace_between(doc, "compare-table", block)
        if verdict_block:
            replace_between(doc, "compare-verdict", verdict_block)
        replace_between(doc, "compare-scenarios", scenarios_markdown())


# -- evaluation --------------------------------------------------------------------------------------
def _set_torch_threads(n: int) -> None:
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(n)


@functools.cache
def _worker_spec(key: str, device: str, torch_threads: int) -> PolicySpec:
    _set_torch_threads(torch_threads)
    return resolve_policies([key], device)[0]


def _evaluate_pair(key: str, name: str, device: str, torch_threads: int, scenario: str, seeds, T: float):
    """Worker: resolve the policy again from its command-line key (once per process) and roll it on one scenario."""
    spec = _worker_spec(key, device, torch_threads)
    t0 = time.perf_counter()
    episodes = rollout(spec.make, SUITE[scenario], seeds, name, T)
    return episodes, time.perf_counter() - t0


def _evaluate_scenario(keys: tuple[str, ...], names: tuple[str, ...], device: str, torch_threads: int, scenario: str,
                       seeds, T: float):
    """Worker: every policy on one scenario in lockstep (:func:`train.evaluate.rollout_group`)."""
    specs = [_worker_spec(k, device, torch_threads) for k in keys]
    t0 = time.perf_counter()
    episodes = rollout_group([s.make for s in specs], SUITE[scenario], seeds, list(names), T)
    return episodes, time.perf_counter() - t0


def evaluate_all(policies: list[PolicySpec], scenarios: list, n_seeds: int | None, T: float, args: Args):
    """Every (policy, scenario) pair, with progress; in ``args.workers`` processes if > 1.

    All policies of one scenario run in lockstep on one vector env (``train.evaluate.rollout_group``:
    one env step per control period for all of them, and one call of the implicit expert's law for
    itself and every residual on it); each episode equals its separate rollout bitwise. Scenarios are
    the units of work, the longest first, so the episodes (returned in (policy, scenario) order) do
    not depend on the number of workers. ``timings`` has one entry per scenario.
    """
    import os

    from .report import Progress

    workers = min(2, os.cpu_count() or 1) if args.workers == 0 else args.workers
    workers = max(1, min(workers, len(scenarios)))
    order = sorted(range(len(scenarios)), key=lambda j: -_scenario_cost(scenarios[j], n_seeds))
    per_scenario: dict[int, list[list[Episode]]] = {}
    timings: dict[str, float] = {}
    keys = tuple(p.key for p in policies)
    names = tuple(p.name for p in policies)
    bar = Progress(len(scenarios), "compare", unit="scenario")
    with bar:
        if workers == 1:
            if any(p.source != "builtin" for p in policies):
                _set_torch_threads(args.torch_threads)
            for j in order:
                scen = scenarios[j]
                t0 = time.perf_counter()
                per_scenario[j] = rollout_group([p.make for p in policies], scen, scen.seeds_for(n_seeds), list(names), T)
                timings[scen.name] = time.perf_counter() - t0
                bar.update(scen.name)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            # spawn, not fork: torch and BLAS threads do not survive a fork reliably.
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {
                    pool.submit(_evaluate_scenario, keys, names, args.device, args.torch_threads, scenarios[j].name,
                                scenarios[j].seeds_for(n_seeds), T): j
                    for j in order
                }
                for fut in as_completed(futures):
                    j = futures[fut]
                    per_scenario[j], seconds = fut.result()
                    timings[scenarios[j].name] = seconds
                    bar.update(scenarios[j].name)
    episodes = [ep for i in range(len(policies)) for j in range(len(scenarios)) for ep in per_scenario[j][i]]
    return episodes, timings


def _scenario_cost(scen, n_seeds: int | None) -> float:
    """Steps x seeds of a scenario (its horizon over its dt): to start the longest first."""
    kw = dict(scen.kwargs)
    dt = float(kw.get("dt", 1e-3 if "Paper" in scen.env_id else 1e-2))
    return len(scen.seeds_for(n_seeds)) * 10.0 / dt


# -- main --------------------------------------------------------------------------------------------
def roles_of(policies: list[PolicySpec]) -> dict[str, str]:
    """Every policy's role (``train.report.policy_role``): expert, classical, learned direct or residual."""
    return {p.name: policy_role(p.name, p.source, p.key, EXPERTS) for p in policies}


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


@dataclass(frozen=True)
class Plan:
    """What a run evaluates, resolved and validated from :class:`Args`."""

    scenarios: list
    policies: list[PolicySpec]
    n_seeds: int | None


def plan(args: Args) -> Plan:
    """Resolve the scenario and policy names; ``ValueError`` (listing the valid ones) for unknown names."""
    if args.seeds < 0:
        raise ValueError(f"`seeds` must be >= 0, got {args.seeds}")
    if args.bootstrap < 1:
        raise ValueError(f"`bootstrap` must be >= 1, got {args.bootstrap}")
    if args.torch_threads < 1 or args.workers < 0:
        raise ValueError(f"`torch_threads` must be >= 1 and `workers` >= 0, got {args.torch_threads} and {args.workers}")
    scenarios = get_scenarios(args.scenarios or (QUICK if args.quick else None))
    policies = resolve_policies(args.policies or default_policies(), args.device)
    if not policies:
        raise ValueError("no policies to compare")
    return Plan(scenarios, policies, args.seeds or (3 if args.quick else None))


def run(args: Args, argv: list[str] | None = None, the_plan: Plan | None = None) -> Path:
    """Evaluate, print the table and write every output; returns the output folder."""
    the_plan = plan(args) if the_plan is None else the_plan
    scenarios, policies, n_seeds = the_plan.scenarios, the_plan.policies, the_plan.n_seeds
    out = Path(args.out) if args.out else Path("runs/compare") / _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    T = benchmark_T()
    start = time.perf_counter()
    episodes, timings = evaluate_all(policies, scenarios, n_seeds, T, args)
    eval_time = time.perf_counter() - start

    pnames, snames = [p.name for p in policies], [s.name for s in scenarios]
    roles = roles_of(policies)
    summary = aggregate(episodes, args.bootstrap)
    rows = [{**ep.row(), "role": roles[ep.policy], "u_max1": ep.u_max[0], "u_max2": ep.u_max[1]} for ep in episodes]
    _write_csv(out / "episodes.csv", rows)
    _write_csv(out / "summary.csv", [{**r, "role": roles[r["policy"]]} for r in summary])
    counts = sorted({len(s.seeds_for(n_seeds)) for s in scenarios})
    seeds_note = f"{'/'.join(map(str, counts))} seed(s) per scenario"
    title = (f"chained-env comparison, suite {SUITE_VERSION}: mean [95% bootstrap CI], {seeds_note}; "
             f"an unsettled episode counts as settling at the horizon; T = {T:.2f} s")
    ref, pairs = compute_verdicts(episodes, pnames, roles, snames, args.bootstrap)
    seeds_desc = seeds_description(scenarios, n_seeds)
    for line in terminal_report(title, ref, pairs, summary, pnames, roles, snames, seeds_desc):
        print(line)
    table_md = markdown_table(summary, pnames, snames, roles)
    verdict_md = verdict_markdown(pairs, ref) if ref is not None else "No expert among the policies: no verdict."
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

    figures = write_figures(episodes, summary, pnames, snames, out, T, roles, seeds_desc) if args.figures else []
    total = time.perf_counter() - start
    timings.update(evaluation=eval_time, total=total)
    results = {
        "command": command_line(argv),
        "args": dataclasses.asdict(args),
        "suite": {"version": SUITE_VERSION, "fingerprint": suite_fingerprint(),
                  "scenarios": [s.to_dict() for s in scenarios]},
        "policies": [{"name": p.name, "role": roles[p.name], "description": p.description, "source": p.source}
                     for p in policies],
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
                    verdict_md=verdict_md, results=results)
    print()
    print(f"Written to {out}/:")
    print(f"  table.md (the full table: every policy and headline metric with its 95% CI{'' if args.full else '; or --full'}),")
    print(f"  verdict.md (the verdict with its intervals), episodes.csv, summary.csv, results.json, {len(figures)} figures")
    print(f"Took {total:.1f} s wall ({timings['evaluation']:.1f} s evaluating the policies)")
    return out


def list_all() -> None:
    print(f"Scenarios (suite {SUITE_VERSION}, fingerprint {suite_fingerprint()}; * = in --quick):")
    for s in SUITE.values():
        print(f"  {'*' if s.name in QUICK else ' '} {s.name:18s} [{s.family}] {s.description}")
    print("Policies:")
    for name, desc in available_policies().items():
        print(f"    {name:20s} {desc}")
    models = shipped_models()
    print("Shipped models: " + (", ".join(str(m) for m in models) if models else "none under models/"))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.list:
        list_all()
        return 0
    try:
        the_plan = plan(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run(args, argv, the_plan)
    return 0


if __name__ == "__main__":
    sys.exit(main())
