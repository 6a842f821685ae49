"""One documented gain search for every classical controller: Optuna, one budget, the training split's seeds.

    python -m baselines.tune --controller pd --trials 60          # one controller
    python -m baselines.tune --controller all --trials 60         # pd, backstepping, smc, terminal_smc

Each controller of :data:`SPACES` (``pd``, ``backstepping``, ``smc``, ``terminal_smc``:
:mod:`baselines.classical`) is tuned the same way:

- **episodes**: the ``nominal`` scenario of :mod:`chained_env.scenarios` (the training
  distribution of ``ChainedTracking-v0``) on its own seeds 0..9, the evaluation seeds of the
  training split. Never the test seeds 1000..1019 that ``python -m train.policies`` reports on.
- **objective** (minimised): ``PENALTY * (1 - success rate) + PENALTY * termination rate + mean
  episode cost``, the cost being ``-return``. One more success in 10 episodes is worth ``PENALTY
  / 10 = 1000``, more than any cost difference seen (costs are about 30-700): success first, then
  cost; a terminated episode (error box left, non-finite state) is penalised on top of its failed
  success.
- **search**: Optuna's TPE sampler (seed 0, its default 10 random start-up trials), the same
  number of trials for every controller (default 60), over the log-uniform ranges of
  :data:`SPACES` (the gains, the boundary layers, the Sigma2 start ``t_switch`` in ``[0, Ts]``;
  the declared disturbance bounds and ``u_max`` are the env's, not searched). The textbook gains
  (each class's defaults) are enqueued as the first trial, so the search reports where it starts.
- **storage**: one SQLite file per controller under ``runs/tune/`` (``--storage``): an interrupted
  search resumes with the trials it has (``--trials`` is the total asked, finished trials count).
- **split**: ``--scenario`` picks another scenario of the suite's train split (its own seeds); a
  held-out one (:data:`chained_env.scenarios.HELD_OUT`) is refused unless ``--allow-held-out``.

The results go to ``baselines/data/tuned.json`` (package data; ``--out``): per controller, the
tuned parameters, the command, the budget, the wall time, the objective's parts of the textbook
and the tuned gains, and the best trials. :func:`tuned_params` reads them: ``make_controller("pd")``
(``train.registry``) builds the tuned controllers, ``pd_textbook`` etc. the textbook ones.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from chained_env.metrics import summarize
from chained_env.rollout import run_episodes
from chained_env.scenarios import SUITE, check_split

from .classical import (
    PAPER_TS,
    BacksteppingController,
    PDController,
    SlidingModeController,
    TerminalSlidingModeController,
)
from .fixed_time import PAPER_GAINS, settling_times

__all__ = ["CLASSES", "PENALTY", "SPACES", "evaluate", "objective", "search", "tuned_params"]

#: The controllers tuned here and their classes.
CLASSES = {"pd": PDController, "backstepping": BacksteppingController, "smc": SlidingModeController,
           "terminal_smc": TerminalSlidingModeController}
#: The search space per controller: ``name -> (kind, low, high)``; ``kind`` is ``"log"``
#: (log-uniform), ``"float"`` (uniform) or ``"choice"`` (``low`` is the list of choices).
SPACES: dict[str, dict[str, tuple]] = {
    "pd": {"kp1": ("log", 1.0, 1e4), "kd1": ("log", 0.5, 300.0), "kp2": ("log", 1.0, 1e5),
           "kd2": ("log", 0.5, 1000.0), "t_switch": ("float", 0.0, PAPER_TS)},
    "backstepping": {"c1": ("log", 0.5, 200.0), "c2": ("log", 0.5, 200.0), "c3": ("log", 0.5, 200.0),
                     "c4": ("log", 0.5, 200.0), "x2_min_ratio": ("float", 0.1, 1.0),
                     "t_switch": ("float", 0.0, PAPER_TS)},
    "smc": {"lambda1": ("log", 0.5, 100.0), "lambda2": ("log", 0.5, 100.0), "eta1": ("log", 0.1, 200.0),
            "eta2": ("log", 0.1, 200.0), "phi1": ("log", 1e-4, 10.0), "phi2": ("log", 1e-4, 100.0),
            "t_switch": ("float", 0.0, PAPER_TS)},
    "terminal_smc": {"gamma1": ("log", 0.5, 100.0), "gamma2": ("log", 0.5, 100.0), "eta1": ("log", 0.1, 200.0),
                     "eta2": ("log", 0.1, 200.0), "phi1": ("log", 1e-4, 10.0), "phi2": ("log", 1e-4, 100.0),
                     "pq": ("choice", ["5/3", "7/5", "9/7", "9/5"], None), "t_switch": ("float", 0.0, PAPER_TS)},
}
#: The textbook gains as a first trial (each class's defaults; a sign layer ``phi = 0`` is outside
#: the log range, so the textbook SMCs enter as ``phi = 1e-4``, the range's floor).
TEXTBOOK = {
    "pd": {"kp1": 100.0, "kd1": 20.0, "kp2": 900.0, "kd2": 60.0, "t_switch": PAPER_TS},
    "backstepping": {"c1": 10.0, "c2": 10.0, "c3": 20.0, "c4": 20.0, "x2_min_ratio": 0.5, "t_switch": PAPER_TS},
    "smc": {"lambda1": 5.0, "lambda2": 5.0, "eta1": 20.0, "eta2": 20.0, "phi1": 1e-4, "phi2": 1e-4, "t_switch": PAPER_TS},
    "terminal_smc": {"gamma1": 5.0, "gamma2": 5.0, "eta1": 20.0, "eta2": 20.0, "phi1": 1e-4, "phi2": 1e-4,
                     "pq": "5/3", "t_switch": PAPER_TS},
}
#: The objective's weight of a failed or terminated episode's share (module docstring).
PENALTY = 1e4
#: The scenario and seeds of the search: the training split's evaluation seeds.
SCENARIO = "nominal"
SEEDS = tuple(SUITE[SCENARIO].seeds)
DEFAULT_OUT = Path(__file__).resolve().parent / "data" / "tuned.json"
SCHEMA = "chained-env/tuned/v1"


def controller_kwargs(name: str, params: dict[str, Any]) -> dict[str, Any]:
    """The class keywords of a point of :data:`SPACES` (``pq = "p/q"`` becomes ``p`` and ``q``)."""
    kw = dict(params)
    if "pq" in kw:
        p, q = (int(v) for v in str(kw.pop("pq")).split("/"))
        kw.update(p=p, q=q)
    return kw


def evaluate(name: str, kwargs: dict[str, Any], env=None, seeds=SEEDS, scenario: str = SCENARIO) -> dict[str, float]:
    """Success rate, termination rate and mean cost (``-return``) of controller ``name`` with class
    keywords ``kwargs`` (on top of the env's declared facts) on ``scenario``'s ``seeds``, one batch.

    :param env: the scenario's vector env of ``len(seeds)`` envs to reuse (``None``: built and closed here).
    """
    sc = SUITE[scenario]
    own = env is None
    if own:
        env = sc.make_vec(len(seeds))
    try:
        policy = CLASSES[name].for_env(env, **kwargs)
        run = run_episodes(policy, env, [int(s) for s in seeds], record=("t", "e", "u", "rewards"))
        base = env.unwrapped
        p, bounds = base.params, tuple(base.disturbance_bounds)
        T = settling_times(**PAPER_GAINS)[1]
        success, terminated, cost = [], [], []
        for i in range(len(seeds)):
            ep = run.episode(i)
            m = summarize(ep["t"], ep["e"], ep["u"], u_max=p.u_max, dt=p.dt, T=T, rewards=ep["rewards"],
                          disturbance_bounds=bounds, terminated=ep["terminated"], horizon=p.horizon, e_max=p.e_max)
            success.append(bool(m.success))
            terminated.append(bool(ep["terminated"]))
            ret = float(np.sum(ep["rewards"]))
            cost.append(-ret if math.isfinite(ret) else 1e6)
    finally:
        if own:
            env.close()
    return {"success": float(np.mean(success)), "terminated": float(np.mean(terminated)), "cost": float(np.mean(cost))}


def objective(result: dict[str, float]) -> float:
    """The minimised value of an :func:`evaluate` result (module docstring)."""
    return PENALTY * (1.0 - result["success"]) + PENALTY * result["terminated"] + result["cost"]


def _suggest(trial, space: dict[str, tuple]) -> dict[str, Any]:
    out = {}
    for key, (kind, lo, hi) in space.items():
        if kind == "log":
            out[key] = trial.suggest_float(key, lo, hi, log=True)
        elif kind == "float":
            out[key] = trial.suggest_float(key, lo, hi)
        else:
            out[key] = trial.suggest_categorical(key, lo)
    return out


def search(name: str, trials: int, storage: str | None = None, seeds=None, sampler_seed: int = 0,
           progress: bool = True, scenario: str = SCENARIO) -> dict[str, Any]:
    """Run (or resume) the search of controller ``name`` up to ``trials`` finished trials on
    ``scenario``'s ``seeds`` (``None``: all its seeds); return its entry of ``tuned.json`` (without
    the command). The split is not checked here: :func:`main` does."""
    import optuna  # the `search` extra

    if name not in SPACES:
        raise ValueError(f"unknown controller {name!r}; tuned here: {', '.join(SPACES)}")
    if trials < 1:
        raise ValueError(f"`trials` must be >= 1, got {trials}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name=f"tune-{name}", storage=storage, direction="minimize",
                                sampler=optuna.samplers.TPESampler(seed=sampler_seed), load_if_exists=True)
    space = SPACES[name]
    sc = SUITE[scenario]
    seeds = tuple(sc.seeds) if seeds is None else tuple(seeds)
    env = sc.make_vec(len(seeds))
    t0 = time.perf_counter()
    try:
        def run(trial):
            params = _suggest(trial, space)
            res = evaluate(name, controller_kwargs(name, params), env, seeds, scenario)
            for k, v in res.items():
                trial.set_user_attr(k, v)
            return objective(res)

        done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
        if not study.trials:
            study.enqueue_trial(TEXTBOOK[name])
        left = trials - len(done)
        if left > 0:
            study.optimize(run, n_trials=left, callbacks=[_progress(name, trials)] if progress else [])
        textbook = evaluate(name, {}, env, seeds, scenario)
    finally:
        env.close()
    complete = sorted((t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE), key=lambda t: t.value)
    best = complete[0]
    top = [{"number": t.number, "value": t.value, "params": t.params,
            **{k: t.user_attrs.get(k) for k in ("success", "terminated", "cost")}} for t in complete[:5]]
    return {
        "class": f"baselines.classical.{CLASSES[name].__name__}",
        "params": controller_kwargs(name, best.params),
        "trials": len(complete),
        "budget": trials,
        "sampler": f"optuna TPESampler(seed={sampler_seed}), textbook gains enqueued as trial 0",
        "search_space": {k: list(v) for k, v in space.items()},
        "scenario": scenario,
        "seeds": [int(s) for s in seeds],
        "objective": f"{PENALTY:g} * (1 - success) + {PENALTY:g} * terminated + mean cost (-return), minimised",
        "best": {"value": best.value, **{k: best.user_attrs.get(k) for k in ("success", "terminated", "cost")}},
        "textbook": {"value": objective(textbook), **textbook},
        "best_trials": top,
        "wall_s": round(time.perf_counter() - t0, 1),
        "optuna": optuna.__version__,
    }


def _progress(name: str, total: int):
    def report(study, trial):
        if trial.value is not None:
            print(f"{name}: trial {trial.number + 1}/{total} value {trial.value:.1f} (best {study.best_value:.1f})",
                  file=sys.stderr, flush=True)
    return report


def _read(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {"schema": SCHEMA, "controllers": {}}


def tuned_params(name: str) -> dict[str, Any]:
    """The shipped tuned keywords of controller ``name`` (``baselines/data/tuned.json``); ``{}`` if it has none."""
    try:
        text = resources.files("baselines").joinpath("data/tuned.json").read_text()
    except (FileNotFoundError, OSError):
        return {}
    return dict(json.loads(text).get("controllers", {}).get(name, {}).get("params", {}))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m baselines.tune", description=__doc__.split("\n")[0])
    parser.add_argument("--controller", required=True, help=f"one of {', '.join(SPACES)}, or all")
    parser.add_argument("--trials", type=int, default=60, help="finished trials per controller (the budget)")
    parser.add_argument("--storage", default="runs/tune",
                        help="a folder (one sqlite file per controller), an Optuna storage URL, or '' (in memory)")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="the tuned.json to update")
    parser.add_argument("--seeds", type=int, default=None, help="only the first N of the scenario's seeds (smoke runs)")
    parser.add_argument("--scenario", default=SCENARIO, help="the suite scenario whose seeds score a trial (train split)")
    parser.add_argument("--allow-held-out", action="store_true", help="let --scenario be a held-out scenario")
    args = parser.parse_args(argv)
    names = list(SPACES) if args.controller == "all" else [args.controller]
    bad = [n for n in names if n not in SPACES]
    if bad:
        parser.error(f"unknown controller {bad[0]!r}; tuned here: {', '.join(SPACES)}, all")
    try:
        check_split([args.scenario], allow_held_out=args.allow_held_out, command="python -m baselines.tune")
    except ValueError as exc:
        parser.error(str(exc))
    all_seeds = tuple(SUITE[args.scenario].seeds)
    seeds = all_seeds if args.seeds is None else all_seeds[: args.seeds]
    out = Path(args.out)
    for name in names:
        storage = args.storage or None
        if storage and "://" not in storage:
            Path(storage).mkdir(parents=True, exist_ok=True)
            storage = f"sqlite:///{Path(storage) / f'{name}.db'}"
        entry = search(name, args.trials, storage, seeds, scenario=args.scenario)
        entry["command"] = f"python -m baselines.tune --controller {name} --trials {args.trials}" + (
            f" --seeds {args.seeds}" if args.seeds is not None else "") + (
            f" --scenario {args.scenario}" if args.scenario != SCENARIO else "") + (
            " --allow-held-out" if args.allow_held_out else "")
        data = _read(out)
        data.setdefault("controllers", {})[name] = entry
        data["schema"] = SCHEMA
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
        b, tb = entry["best"], entry["textbook"]
        print(f"{name}: tuned success {b['success']:.0%}, terminated {b['terminated']:.0%}, cost {b['cost']:.1f} "
              f"(textbook {tb['success']:.0%}, {tb['terminated']:.0%}, {tb['cost']:.1f}); {entry['trials']} trials, "
              f"{entry['wall_s']:.0f} s -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
