"""Seed sweeps and hyperparameter searches as one Optuna study shared by many worker processes.

    # a search: run the same command in as many shells (or machines sharing the file) as you like
    python -m train.sweep --study residual --storage runs/sweep.journal --n-trials 4
    # a seed sweep of the default configuration: each trial trains one seed into <prefix>_s<seed>
    python -m train.sweep --study residual-seeds --storage runs/seeds.journal --seeds 0 1 2 3 4 \
        --save-prefix models/sac_residual_v3 --total-timesteps 100000 --n-trials 5
    # results
    python -m train.sweep --study residual --storage runs/sweep.journal --report --export train/sweeps/residual

Storage: a file path is an Optuna ``JournalStorage`` over a ``JournalFileBackend`` (an append-only
log with file locks: any number of processes on machines that share the file system join the
same study); a URL (``postgresql://USER:PASSWORD@HOST:5432/optuna``, ``sqlite:///sweep.db``) is an
RDB storage, for machines that share only a database. Each worker loads the study by name
(``load_if_exists``), asks the sampler for a trial, trains, and reports; the storage hands every
worker different trials.

Objectives. ``residual``: the residual SAC configuration of ``train/hyperparams/sac_residual.yml``
with the sampled learning rate, gradient steps per env step, network width, batch size and
residual authority, trained ``--total-timesteps`` steps; the value (minimised) is
``ISE / ISE_expert + 10 * max(0, success_expert - success)`` of the best evaluation checkpoint on
the evaluation seeds 100-104 only (the test seeds 1000-1019 are never seen). ``residual-seeds``: the
same configuration with fixed parameters, one training seed per trial (a grid over ``--seeds``), the
model kept under ``<save-prefix>_s<seed>``. ``synthetic``: a cheap closed-form function of the same
search space (no training), for tests of the worker machinery.

Stopping and resuming. The storage keeps the study: a stopped sweep is the same command with
``--resume``. The worker then says which trials are finished and skips them (it runs only what is
left of ``--n-trials`` for the whole study), marks the trials that a killed worker of this machine
left ``RUNNING`` as failed and queues their parameters again (under the killed trial's number, so
that its model folder is the same), and trains every trial with ``train.train --resume``: a trial's
training continues from its last checkpoint, and a trial whose model folder was published before
the kill only reads it. Model folders are never replaced without ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

from train import durable
from train.train import main as train_main

#: Objective names (``--study``) and what they train.
OBJECTIVES = ("residual", "residual-seeds", "synthetic")
DEFAULT_YAML = Path(__file__).resolve().parent / "hyperparams" / "sac_residual.yml"


def make_storage(storage: str):
    """``storage`` as an Optuna storage: a URL (``scheme://...``) as an RDB storage, a file path as a
    ``JournalStorage`` over ``JournalFileBackend`` (created with its parent folder)."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    if not isinstance(storage, str) or not storage:
        raise ValueError(f"`storage` must be a file path or a database URL, got {storage!r}")
    if "://" in storage:
        return optuna.storages.RDBStorage(storage)
    path = Path(storage)
    path.parent.mkdir(parents=True, exist_ok=True)
    return JournalStorage(JournalFileBackend(str(path)))


def sample_params(trial) -> dict[str, Any]:
    """The residual search space (hyperparameters of the default configuration)."""
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 2e-3, log=True),
        "gradient_steps": trial.suggest_categorical("gradient_steps", [1, 2, 4, 8]),
        "net_width": trial.suggest_categorical("net_width", [64, 128, 256]),
        "batch_size": trial.suggest_categorical("batch_size", [128, 256, 512]),
        "residual_scale": trial.suggest_categorical("residual_scale", [10.0, 20.0, 40.0]),
    }


def write_yaml(params: dict[str, Any], path: Path, base: Path = DEFAULT_YAML) -> Path:
    """``base`` with ``params`` (sample_params keys) applied, written to ``path``."""
    import yaml

    entries = yaml.safe_load(base.read_text())
    entry = entries["ChainedTracking-v0"]
    for k in ("learning_rate", "gradient_steps", "batch_size"):
        if k in params:
            entry[k] = params[k]
    if "net_width" in params:
        w = int(params["net_width"])
        entry["policy_kwargs"] = f"dict(net_arch=[{w}, {w}])"
    path.write_text(yaml.safe_dump(entries, sort_keys=False))
    return path


def synthetic_value(params: dict[str, Any]) -> float:
    """A closed-form stand-in for a training run (minimum at lr 5e-4, 4 gradient steps, width 128)."""
    import math

    return (
        (math.log10(params["learning_rate"] / 5e-4)) ** 2
        + 0.1 * abs(math.log2(params["gradient_steps"] / 4))
        + 0.1 * abs(math.log2(params["net_width"] / 128))
        + 0.01 * abs(math.log2(params["batch_size"] / 256))
        + 0.01 * abs(math.log2(params["residual_scale"] / 20))
    )


def score(best: dict, expert: dict) -> float:
    """The value a trial minimises: ISE relative to the expert's plus 10 per unit of success lost."""
    return float(best["ise"] / max(expert["ise"], 1e-12) + 10.0 * max(0.0, expert["success"] - best["success"]))


def train_trial(params: dict[str, Any], *, seed: int, total_timesteps: int, save_dir: Path, eval_freq: int,
                max_wall_minutes: float, resume: bool = False, overwrite: bool = False,
                allow_held_out: bool = False) -> dict[str, Any]:
    """Train the residual configuration with ``params``; ``{value, success, ise, expert_*, ...}``.
    ``resume``/``overwrite``/``allow_held_out``: ``train.train``'s ``--resume``/``--overwrite``/
    ``--allow-held-out`` (a trial's env that is a held-out scenario is refused without it); the
    trial's YAML goes into the model folder as ``hyperparams.yml`` before the folder is published."""
    with tempfile.TemporaryDirectory() as tmp:
        yml = write_yaml(params, Path(tmp) / "sac_residual_trial.yml")
        scale = params.get("residual_scale", 20.0)
        argv = [
            "--algo", "sac", "--mode", "residual", "--seed", str(seed),
            "--total-timesteps", str(total_timesteps), "--eval-freq", str(eval_freq),
            "--residual-scale", str(scale), str(scale),
            "--max-wall-minutes", str(max_wall_minutes),
            "--save-dir", str(save_dir), "--no-progress-bar", "--verbose", "0",
        ]
        if params:
            argv += ["--hyperparams", str(yml)]
        argv += ["--resume"] * resume + ["--overwrite"] * overwrite + ["--allow-held-out"] * allow_held_out
        # keep the trial's YAML in the model folder (the temporary one is gone)
        out = train_main(argv, extra_files={"hyperparams.yml": yml.read_text()} if params else None)
    ev = json.loads((out / "eval.json").read_text())
    cfg = json.loads((out / "config.json").read_text())
    return {
        "value": score(ev["best"], ev["expert"]),
        "success": ev["best"]["success"],
        "ise": ev["best"]["ise"],
        "expert_success": ev["expert"]["success"],
        "expert_ise": ev["expert"]["ise"],
        "best_timesteps": ev["best"]["timesteps"],
        "timesteps": cfg["total_timesteps"],
        "steps_per_s": cfg.get("steps_per_s"),
        "save_dir": str(out),
    }


def run_worker(a: argparse.Namespace) -> int:
    """One worker: join (or create) the study and run ``a.n_trials`` trials. Returns trials run."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = make_storage(a.storage)
    if a.study == "residual-seeds":
        sampler = optuna.samplers.GridSampler({"seed": list(a.seeds)}, seed=0)
    else:
        sampler = optuna.samplers.TPESampler(seed=None if a.sampler_seed < 0 else a.sampler_seed + os.getpid(),
                                             n_startup_trials=a.n_startup_trials)
    study = optuna.create_study(study_name=a.study_name or a.study, storage=storage, sampler=sampler,
                                direction="minimize", load_if_exists=True)
    worker = f"{socket.gethostname()}:{os.getpid()}"
    todo = a.n_trials
    if a.resume:
        todo = resume_study(study, a.n_trials)

    def objective(trial):
        trial.set_user_attr("worker", worker)
        t0 = time.time()
        if a.study == "synthetic":
            params = sample_params(trial)
            durable.fault_point("trial")  # (tests: a worker killed inside a trial)
            time.sleep(a.synthetic_sleep)
            out = {"value": synthetic_value(params)}
        elif a.study == "residual-seeds":
            seed = trial.suggest_categorical("seed", list(a.seeds))
            save = Path(f"{a.save_prefix}_s{seed}")
            out = train_trial({}, seed=seed, total_timesteps=a.total_timesteps, save_dir=save,
                              eval_freq=a.eval_freq, max_wall_minutes=a.max_wall_minutes, resume=a.resume,
                              overwrite=a.overwrite, allow_held_out=a.allow_held_out)
        else:
            params = sample_params(trial)
            number = trial.user_attrs.get("resumes_trial", trial.number)  # a queued retry: the killed trial's folder
            save = Path(a.save_prefix or f"runs/sweeps/{study.study_name}") / f"trial_{number:03d}"
            out = train_trial(params, seed=a.train_seed, total_timesteps=a.total_timesteps, save_dir=save,
                              eval_freq=a.eval_freq, max_wall_minutes=a.max_wall_minutes, resume=a.resume,
                              overwrite=a.overwrite, allow_held_out=a.allow_held_out)
        for k, v in out.items():
            if k != "value":
                trial.set_user_attr(k, v)
        trial.set_user_attr("wall_s", round(time.time() - t0, 1))
        print(f"[sweep] {worker} trial {trial.number}: value {out['value']:.4g} {trial.params}", flush=True)
        return out["value"]

    n = 0
    for _ in range(todo):
        if a.study == "residual-seeds":
            done = {t.params.get("seed") for t in study.get_trials(deepcopy=False)
                    if t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.RUNNING)}
            if set(a.seeds) <= done:
                break
        study.optimize(objective, n_trials=1)
        n += 1
    return n


def resume_study(study, n_trials: int, log=print) -> int:
    """``--resume``: report the finished trials (skipped), mark the trials that a killed worker of this
    machine left ``RUNNING`` as failed and queue their parameters again (user attribute
    ``resumes_trial``: the killed trial's number); returns how many trials are left of ``n_trials``."""
    import optuna

    state = optuna.trial.TrialState
    trials = study.get_trials(deepcopy=False)
    done = [t for t in trials if t.state == state.COMPLETE]
    host = socket.gethostname()
    for t in trials:
        w_host, _, pid = str(t.user_attrs.get("worker", "")).rpartition(":")
        if t.state != state.RUNNING or w_host != host or not pid.isdigit() or durable.pid_alive(int(pid)):
            continue
        study._storage.set_trial_state_values(t._trial_id, state.FAIL)
        attrs = {"resumes_trial": t.user_attrs.get("resumes_trial", t.number)}
        study.enqueue_trial(t.params, user_attrs=attrs, skip_if_exists=False)
        log(f"[sweep] --resume: trial {t.number} of the stopped worker {t.user_attrs['worker']} marked failed and "
            f"queued again with its parameters {t.params} (its training resumes from its last checkpoint)", flush=True)
    left = max(0, n_trials - len(done))
    log(f"[sweep] --resume: {len(done)} finished trial(s) skipped ({', '.join(str(t.number) for t in done) or 'none'}); "
        f"{left} left of --n-trials {n_trials}", flush=True)
    return left


def trials_table(study) -> list[dict[str, Any]]:
    """The study's trials as rows (number, state, value, params, user attributes)."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        rows.append({"number": t.number, "state": t.state.name, "value": t.value, **t.params, **t.user_attrs,
                     "datetime_start": str(t.datetime_start), "datetime_complete": str(t.datetime_complete)})
    return rows


def report(a: argparse.Namespace) -> dict[str, Any]:
    import optuna

    study = optuna.load_study(study_name=a.study_name or a.study, storage=make_storage(a.storage))
    rows = trials_table(study)
    complete = [r for r in rows if r["state"] == "COMPLETE"]
    workers = sorted({r.get("worker", "?") for r in rows})
    print(f"study {study.study_name}: {len(rows)} trials ({len(complete)} complete) from {len(workers)} worker(s)")
    keys = [k for k in ("value", "success", "ise", "expert_ise", "learning_rate", "gradient_steps", "net_width",
                        "batch_size", "residual_scale", "seed", "timesteps", "steps_per_s", "worker") if
            any(k in r for r in rows)]
    print("| trial | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for r in sorted(complete, key=lambda r: r["value"]):
        cells = [f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        print(f"| {r['number']} | " + " | ".join(cells) + " |")
    best = {"number": study.best_trial.number, "value": study.best_value, "params": study.best_params,
            "user_attrs": study.best_trial.user_attrs} if complete else None
    if best:
        print(f"best: trial {best['number']} value {best['value']:.4g} params {best['params']}")
    if a.export:
        out = Path(a.export)
        out.mkdir(parents=True, exist_ok=True)
        (out / "trials.json").write_text(json.dumps(rows, indent=2, default=str) + "\n")
        (out / "best.json").write_text(json.dumps({"study": study.study_name, "best": best}, indent=2,
                                                  default=str) + "\n")
        if best and a.study == "residual":
            write_yaml(best["params"], out / "sac_residual_best.yml")
        print(f"exported to {out}")
    return {"rows": rows, "best": best, "workers": workers}


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--study", default="residual", help=f"objective: one of {', '.join(OBJECTIVES)}")
    p.add_argument("--study-name", default="", help="Optuna study name (default: the --study value)")
    p.add_argument("--storage", default="runs/sweep.journal", help="journal file path, or an RDB URL")
    p.add_argument("--n-trials", type=int, default=4, help="trials this worker runs")
    p.add_argument("--total-timesteps", type=int, default=15000, help="env steps per trial")
    p.add_argument("--eval-freq", type=int, default=5000, help="evaluate on the eval seeds every this many steps")
    p.add_argument("--max-wall-minutes", type=float, default=0.0, help="wall-time cap per trial (0: none)")
    p.add_argument("--train-seed", type=int, default=0, help="training seed of every search trial")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="residual-seeds: the seeds")
    p.add_argument("--save-prefix", default="", help="models of the trials: <prefix>_s<seed> (seeds) or "
                   "<prefix>/trial_NNN (search; default runs/sweeps/<study>)")
    p.add_argument("--sampler-seed", type=int, default=0, help="TPE seed (+ the worker's pid); -1: random")
    p.add_argument("--n-startup-trials", type=int, default=4, help="TPE random trials before modelling")
    p.add_argument("--synthetic-sleep", type=float, default=0.0, help="synthetic: seconds per trial")
    p.add_argument("--report", action="store_true", help="print the study's trials instead of running any")
    p.add_argument("--export", default="", help="with --report: write trials.json, best.json (and the best YAML) here")
    p.add_argument("--resume", action="store_true", help="continue a stopped sweep: skip the finished trials (run what "
                   "is left of --n-trials), queue again the trials a killed worker of this machine left running, "
                   "and resume each trial's training from its checkpoint (train.train --resume)")
    p.add_argument("--overwrite", action="store_true", help="let trials replace existing model folders (train.train --overwrite)")
    p.add_argument("--allow-held-out", action="store_true",
                   help="let trials train on a held-out scenario's env (train.train --allow-held-out)")
    a = p.parse_args(argv)
    if a.study not in OBJECTIVES:
        raise ValueError(f"`--study` must be one of {OBJECTIVES}, got {a.study!r}")
    if a.n_trials < 0 or a.total_timesteps <= 0 or a.eval_freq < 0:
        raise ValueError(
            f"`--n-trials` must be >= 0, `--total-timesteps` > 0 and `--eval-freq` >= 0, got "
            f"{a.n_trials}, {a.total_timesteps}, {a.eval_freq}"
        )
    if a.study == "residual-seeds" and not a.save_prefix and not a.report:
        raise ValueError("`--save-prefix` is required with --study residual-seeds (models go to <prefix>_s<seed>)")
    return a


def main(argv: list[str] | None = None):
    a = parse(argv)
    return report(a) if a.report else run_worker(a)


if __name__ == "__main__":
    durable.exit_on_refusal(main)
