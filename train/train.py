"""Train an SB3 agent on the chained-form tracking env, directly or as a residual on an expert.

    python -m train.train --algo sac --mode residual --seed 0
    python -m train.train --algo sac --mode direct --seed 0 --total-timesteps 100000
    python -m train.train --algo ppo --mode direct --bc-dataset chained/implicit-v0   # BC warm start (a Minari dataset)
    python -m train.train --help

With more than one env (the residual SAC default: 8) the envs run as one batched
``ChainedTrackingVectorEnv`` under ``VectorResidualAction`` (the expert called once per vector step
on the whole batch) and ``VectorMultiScaleObservation``: :func:`make_native_vec_env`
(``--vec-env dummy``: SB3's ``DummyVecEnv`` of :func:`make_env` envs).

Reads top to bottom, CleanRL style: one dataclass :class:`Args` (every field documented and
settable as ``--field-name``), the whole wrapper stack in :func:`make_env`, algorithm
hyperparameters from the rl-zoo3 YAML in ``train/hyperparams/`` (the same file
``python -m rl_zoo3.train -conf`` reads, so both paths train the same agent), and a run folder
``runs/<run_name>/`` with TensorBoard logs and checkpoints. The trained policy goes to
``--save-dir`` (default ``models/<run_name>``): ``model.zip`` (the best evaluation checkpoint),
``vecnormalize.pkl`` (with ``--normalize``), ``config.json`` (schema in :mod:`train.policies`),
``eval.json`` and ``evaluations.csv`` (the learning curve with the control metrics, and the
expert's on the same seeds).

Nothing is lost (:mod:`train.durable`): an existing ``--save-dir`` is refused (exit status 2, the
folder untouched) unless ``--overwrite`` is given; the folder is assembled under a hidden sibling
``.<name>.partial-<pid>`` and renamed into place when complete (with ``--overwrite`` the old one is
swapped out by that rename), so a killed run leaves no model folder, or the old one, never half of
one. While it trains, the best model and the learning curve live in ``runs/<run_name>/best/``, and
every ``--checkpoint-freq`` steps a complete resume state is committed under
``runs/<run_name>/checkpoints/`` (the model with its optimisers, the replay buffer, the envs with
their VecNormalize statistics and generators, the global generators, the evaluation history).
The same command with ``--resume`` continues the stopped run from its last checkpoint.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import shlex
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chained_env.scenarios import check_split
from train import cli, durable
from train.cli import versions

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    """SB3 algorithm: sac, td3, ppo, or tqc (sb3-contrib)."""
    mode: str = "residual"
    """direct (the agent's action is the normalised control) or residual (u = u_base + scale * a)."""
    seed: int = 0
    """Seed of torch, numpy and the training envs (env i gets seed + i)."""
    total_timesteps: int = 0
    """Env steps to train; 0: the YAML's n_timesteps."""
    env_id: str = "ChainedTracking-v0"
    """Gymnasium id (registered by chained_env)."""
    dt: float = 0.01
    """Control period in s (the env's default is 0.01)."""
    w_rate: float = 0.0
    """Weight of the action-rate penalty in the reward (EnvParams.w_rate); > 0 asks for less chattering."""
    n_envs: int = 0
    """Parallel training envs; 0: the YAML's n_envs (default 1)."""
    vec_env: str = "auto"
    """native (one batched ChainedTrackingVectorEnv, the expert batched inside VectorResidualAction), dummy (SB3's DummyVecEnv of wrapped envs), or auto (native when n_envs > 1 and action_power is 1)."""
    env_backend: str = "numpy"
    """Backend of the native vector env (auto, numba, numpy). numpy: no per-process compile of the fused kernel (about a minute on a loaded machine), and at 8 envs about 1 ms per vector step, against 10-40 ms per SAC gradient step."""
    action_power: float = 1.0
    """Direct mode: env action = sig(a)^action_power (PowerAction); 3 gives fine control near 0."""
    obs_wrapper: str = "multiscale"
    """Agent observation: raw (the env's 9 numbers) or multiscale (tanh(e/s) features, MultiScaleObservation)."""
    normalize: str = "auto"
    """VecNormalize the observations: on, off, or auto (as the YAML's normalize entry); statistics saved as vecnormalize.pkl."""
    base_policy: str = "auto"
    """Residual base controller: implicit, fixed_time, or auto (implicit when available)."""
    residual_scale: tuple[float, float] = (20.0, 20.0)
    """Residual authority in physical units per input (u1, u2)."""
    residual_t_off: str = "Ts"
    """Residual active only while t < t_off: a time in s, Ts or T of the base expert, or none (always on)."""
    residual_t_fade: float = 0.0
    """Linear fade-out of the residual after t_off, in s."""
    append_base_action: bool = True
    """Append the base's normalised action to the agent's observation (residual mode)."""
    residual_init_scale: float = 0.01
    """Residual mode: multiply the actor's last layer by this at start, so the residual starts near 0."""
    hyperparams: str = ""
    """rl-zoo3 YAML with the algorithm's hyperparameters; empty: train/hyperparams/<algo>[_residual].yml."""
    bc_dataset: str = ""
    """Minari dataset id (python -m train.datasets) for a behaviour-cloning warm start of the actor; empty: none."""
    bc_epochs: int = 20
    """Behaviour-cloning epochs over the dataset."""
    eval_freq: int = 10_000
    """Evaluate the control metrics every this many env steps and at the end (0: only at the end)."""
    eval_seeds: tuple[int, ...] = (100, 101, 102, 103, 104)
    """Reset seeds of the evaluation episodes (disjoint from the final test seeds)."""
    checkpoint_freq: int = 50_000
    """Save a checkpoint every this many env steps under runs/<run_name>/checkpoints."""
    max_wall_minutes: float = 0.0
    """Stop training after this wall time (0: no limit); the steps actually done are recorded."""
    save_dir: str = ""
    """Where the policy is saved; empty: models/<run_name>."""
    run_dir: str = "runs"
    """Parent folder of TensorBoard logs and checkpoints."""
    progress_bar: bool = True
    """SB3's progress bar (tqdm + rich)."""
    torch_threads: int = 1
    """torch.set_num_threads (the machine is shared)."""
    device: str = "cpu"
    """torch device."""
    verbose: int = 1
    """SB3 verbosity."""
    overwrite: bool = False
    """Replace an existing --save-dir (only when the new folder is complete); without it an existing folder is refused and left as it was."""
    resume: bool = False
    """Continue the stopped run of this --save-dir (or of these algo/mode/seed, without --save-dir) from its last checkpoint under --run-dir; none: start from scratch."""
    allow_held_out: bool = False
    """Train on an env that is a held-out scenario of the suite (chained_env.scenarios.HELD_OUT: e.g. --dt 0.02 is dt_2e-2); without it such an env is refused."""


# -- command line from the dataclass (field docstrings are the help: train.cli) ---------------------
def parse_args(argv: list[str] | None = None, cls=Args) -> Args:
    """``Args`` (or another dataclass ``cls``) from the command line (:func:`train.cli.parse_args`)."""
    return cli.parse_args(argv, cls)


def check_args(args: Args) -> None:
    """Reject inconsistent settings with the rule and the values."""
    if args.algo not in ("sac", "td3", "ppo", "tqc"):
        raise ValueError(f"`algo` must be sac, td3, ppo or tqc, got {args.algo!r}")
    if args.mode not in ("direct", "residual"):
        raise ValueError(f"`mode` must be direct or residual, got {args.mode!r}")
    if args.obs_wrapper not in ("raw", "multiscale"):
        raise ValueError(f"`obs_wrapper` must be raw or multiscale, got {args.obs_wrapper!r}")
    if args.base_policy not in ("auto", "implicit", "fixed_time"):
        raise ValueError(f"`base_policy` must be auto, implicit or fixed_time, got {args.base_policy!r}")
    if args.env_backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"`env_backend` must be auto, numba or numpy, got {args.env_backend!r}")
    if args.vec_env not in ("auto", "native", "dummy"):
        raise ValueError(f"`vec_env` must be auto, native or dummy, got {args.vec_env!r}")
    if args.vec_env == "native" and args.action_power != 1.0:
        raise ValueError(
            f"`vec_env` native has no PowerAction; use vec_env dummy with action_power={args.action_power}"
        )
    if args.normalize not in ("auto", "on", "off"):
        raise ValueError(f"`normalize` must be auto, on or off, got {args.normalize!r}")
    if args.bc_dataset and args.mode != "direct":
        raise ValueError(
            f"the BC warm start is for direct mode (a residual starts at the expert already), got mode={args.mode!r}"
        )
    if args.action_power != 1.0 and args.mode != "direct":
        raise ValueError(
            f"`action_power` is for direct mode, got mode={args.mode!r} and action_power={args.action_power}"
        )
    if args.eval_freq < 0:
        raise ValueError(f"`eval_freq` must be >= 0 (0: evaluate only at the end), got {args.eval_freq}")
    if args.total_timesteps < 0 or args.n_envs < 0:
        raise ValueError(f"`total_timesteps` and `n_envs` must be >= 0, got {args.total_timesteps} and {args.n_envs}")
    check_split(env_id=args.env_id, env_kwargs=env_kwargs(args), allow_held_out=args.allow_held_out,
                command="python -m train.train")


# -- hyperparameters (rl-zoo3 YAML) ------------------------------------------------------------------
#: Keys of an rl-zoo3 entry that configure the env or the run, not the algorithm.
ZOO_ONLY_KEYS = (
    "n_timesteps",
    "n_envs",
    "policy",
    "env_wrapper",
    "normalize",
    "env_kwargs",
    "callback",
    "vec_env_wrapper",
    "frame_stack",
    "normalize_kwargs",
    "noise_type",
    "noise_std",
)


def load_hyperparams(args: Args) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(algo_kwargs, zoo_entry)`` from the YAML (the entry of ``args.env_id``)."""
    import yaml

    path = (
        Path(args.hyperparams)
        if args.hyperparams
        else HYPERPARAMS_DIR / (f"{args.algo}_residual.yml" if args.mode == "residual" else f"{args.algo}.yml")
    )
    entries = yaml.safe_load(path.read_text())
    if args.env_id not in entries:
        raise ValueError(f"{path}: no entry for env {args.env_id!r}; entries: {sorted(entries)}")
    entry = dict(entries[args.env_id])
    kwargs = {k: v for k, v in entry.items() if k not in ZOO_ONLY_KEYS}
    if isinstance(kwargs.get("policy_kwargs"), str):
        from torch import nn

        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"dict": dict, "nn": nn})
    for k in ("train_freq",):
        if isinstance(kwargs.get(k), list):
            kwargs[k] = tuple(kwargs[k])
    if entry.get("noise_type") is not None:  # as rl-zoo3 builds it
        from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

        if entry["noise_type"] not in ("normal", "ornstein-uhlenbeck"):
            raise ValueError(f"{path}: noise_type must be normal or ornstein-uhlenbeck, got {entry['noise_type']!r}")
        cls = NormalActionNoise if entry["noise_type"] == "normal" else OrnsteinUhlenbeckActionNoise
        kwargs["action_noise"] = cls(np.zeros(2), float(entry["noise_std"]) * np.ones(2))
    return kwargs, {**entry, "_path": str(path)}


def use_normalize(args: Args, zoo_entry: dict[str, Any]) -> bool:
    """``--normalize on|off``, or with ``auto`` whether the YAML asks for VecNormalize."""
    if args.normalize != "auto":
        return args.normalize == "on"
    return bool(zoo_entry.get("normalize", False))


# -- the env ----------------------------------------------------------------------------------------
def env_kwargs(args: Args) -> dict[str, Any]:
    """The EnvParams overrides of this run (recorded in config.json)."""
    kw: dict[str, Any] = {}
    if args.dt != 0.01:
        kw["dt"] = args.dt
    if args.w_rate:
        kw["w_rate"] = args.w_rate
    return kw


def t_off_value(args: Args, base) -> float | None:
    """``residual_t_off`` as a time in s (``None``: always on)."""
    from train.policies import expert_times

    if args.residual_t_off.lower() == "none":
        return None
    if args.residual_t_off in ("Ts", "T"):
        ts, T = expert_times(base)
        return ts if args.residual_t_off == "Ts" else T
    return float(args.residual_t_off)


def residual_kwargs(args: Args, base) -> dict[str, Any]:
    """The residual wrapper's settings from ``args`` (the scalar and the vector wrapper take the same)."""
    return {"scale": args.residual_scale, "append_base_action": args.append_base_action,
            "t_off": t_off_value(args, base), "t_fade": args.residual_t_fade}


def base_name(args: Args) -> str:
    from train.policies import default_base_policy

    return default_base_policy() if args.base_policy == "auto" else args.base_policy


def make_env(args: Args, seed: int):
    """One training env, the whole wrapper stack in view (SB3's Monitor outermost)."""
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    import chained_env  # noqa: F401  (registers the ids)
    from chained_env.wrappers import MultiScaleObservation, PowerAction, ResidualAction
    from train.policies import make_base_policy

    def thunk():
        env = gym.make(args.env_id, **env_kwargs(args))
        if args.mode == "residual":
            base = make_base_policy(base_name(args), env)
            env = ResidualAction(env, base, **residual_kwargs(args, base))
        if args.action_power != 1.0:
            env = PowerAction(env, args.action_power)
        if args.obs_wrapper == "multiscale":
            env = MultiScaleObservation(env)
        env = Monitor(env)
        env.reset(seed=seed)
        env.action_space.seed(seed)
        return env

    return thunk


def use_native(args: Args, n_envs: int) -> bool:
    """Whether this run trains on the native batched vector env (``--vec-env``)."""
    if args.vec_env == "auto":
        return n_envs > 1 and args.action_power == 1.0
    return args.vec_env == "native"


def make_native_vec_env(args: Args, n_envs: int):
    """The training envs as one batched :class:`chained_env.ChainedTrackingVectorEnv` (``SameStep``
    autoreset) under the batched wrappers, as an SB3 ``VecEnv`` with episode statistics.

    Env ``i`` is seeded ``args.seed + i`` and follows, for the same actions, the trajectory of
    :func:`make_env`'s env ``i`` (``tests/test_train_fast.py`` checks it): only the cost differs (one
    numpy batch and one batched expert call per vector step instead of ``n_envs`` Python envs).
    """
    from stable_baselines3.common.vec_env import VecMonitor

    import chained_env  # noqa: F401
    from chained_env.sb3 import GymnasiumVecEnvToSB3
    from chained_env.vector_env import ChainedTrackingVectorEnv
    from chained_env.wrappers import VectorMultiScaleObservation, VectorResidualAction
    from train.policies import make_base_policy

    venv = ChainedTrackingVectorEnv(n_envs, autoreset_mode="SameStep", backend=args.env_backend, **env_kwargs(args))
    if args.mode == "residual":
        base = make_base_policy(base_name(args), venv)
        venv = VectorResidualAction(venv, base, **residual_kwargs(args, base))
    if args.obs_wrapper == "multiscale":
        venv = VectorMultiScaleObservation(venv)
    sb3_env = GymnasiumVecEnvToSB3(venv)
    sb3_env.seed(args.seed)
    sb3_env.action_space.seed(args.seed)
    return VecMonitor(sb3_env)


def model_config(args: Args, run_name: str, u_max, obs_high, normalize: bool) -> dict[str, Any]:
    """The ``config.json`` of :mod:`train.policies` (without the timing fields)."""
    from chained_env.wrappers import MULTISCALE_SCALES
    from train.policies import BASE_DEFAULTS, SCHEMA

    residual = None
    if args.mode == "residual":
        import gymnasium as gym

        from train.policies import make_base_policy

        env = gym.make(args.env_id, **env_kwargs(args))
        residual = {
            "base_policy": base_name(args),
            "base_kwargs": {},
            "base_defaults": BASE_DEFAULTS,
            "scale": list(args.residual_scale),
            "t_off": t_off_value(args, make_base_policy(base_name(args), env)),
            "t_fade": args.residual_t_fade,
            "append_base_action": args.append_base_action,
        }
    return {
        "schema": SCHEMA,
        "name": run_name,
        "env_id": args.env_id,
        "env_kwargs": env_kwargs(args),
        "algo": args.algo,
        "mode": args.mode,
        "model_file": "model.zip",
        "u_max": [float(v) for v in u_max],
        "obs_high": [float(v) for v in obs_high],
        "observation": {
            "wrapper": args.obs_wrapper,
            "scales": list(MULTISCALE_SCALES) if args.obs_wrapper == "multiscale" else [],
        },
        "action": {"power": args.action_power},
        "normalize": {"obs": normalize, "file": "vecnormalize.pkl" if normalize else None},
        "residual": residual,
        "args": dataclasses.asdict(args),
    }


# -- near-zero residual at start, behaviour cloning --------------------------------------------------
def shrink_last_layer(model, factor: float) -> None:
    """Scale the actor's output layer by ``factor`` (biases to 0): the policy starts near a = 0."""
    import torch

    with torch.no_grad():
        if hasattr(model, "actor") and hasattr(model.actor, "mu"):  # SAC, TQC, TD3
            mu = model.actor.mu
            layers = [
                m for m in (mu if isinstance(mu, torch.nn.Sequential) else [mu]) if isinstance(m, torch.nn.Linear)
            ]
            layers[-1].weight.mul_(factor)
            layers[-1].bias.zero_()
            if hasattr(model, "actor_target"):
                model.actor_target.load_state_dict(model.actor.state_dict())
        elif hasattr(model.policy, "action_net"):  # PPO
            model.policy.action_net.weight.mul_(factor)
            model.policy.action_net.bias.zero_()


def agent_features(args: Args, obs_high, venv=None):
    """``raw observations (N, 9) -> agent observations`` for direct mode (BC data), as make_env's wrappers
    and VecNormalize compute them. With VecNormalize, its statistics are first fitted on the data."""
    from chained_env.wrappers import multiscale_features

    def features(obs):
        x = (
            multiscale_features(obs, np.asarray(obs_high))
            if args.obs_wrapper == "multiscale"
            else obs.astype(np.float32)
        )
        if venv is not None and hasattr(venv, "obs_rms"):
            venv.obs_rms.update(x)
            x = venv.normalize_obs(x)
        return x

    return features


# -- evaluation callback -----------------------------------------------------------------------------
def make_eval_callback(args: Args, config: dict, save_dir: Path, expert_summary: dict, start_time: float,
                       state: dict | None = None):
    """The evaluation callback; it writes the best model and ``evaluations.csv`` into ``save_dir``
    (:func:`main`: the run's ``best/`` folder). ``state``: a checkpoint's ``state.json`` (its rows,
    best score and last evaluation step are taken over: a resumed run)."""
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback

    from train.policies import LoadedPolicy, aggregate, evaluate_control, make_base_policy

    class ControlEvalCallback(BaseCallback):
        """Every ``eval_freq`` steps: control metrics on the eval seeds, next to the expert's.

        Logs ``eval/*`` and ``expert/*`` to TensorBoard, appends a row to ``evaluations.csv`` and keeps
        the best model (highest success rate, then lowest ISE) as ``model.zip``.
        """

        KEYS = (
            "success",
            "ise",
            "settling_time",
            "chatter_u1",
            "chatter_u2",
            "effort_l2_u1",
            "effort_l2_u2",
            "peak_u2",
            "rms_after_T",
            "episode_return",
        )

        def __init__(self):
            super().__init__()
            self.best: tuple[float, float] | None = None
            self.last_eval = -1
            self.rows: list[dict] = []
            if state is not None:
                self.best = tuple(state["best"]) if state["best"] is not None else None
                self.last_eval = int(state["last_eval"])
                self.rows = [dict(r) for r in state["rows"]]
            env = gym.make(args.env_id, **env_kwargs(args))
            self.base = make_base_policy(config["residual"]["base_policy"], env) if config["residual"] else None
            self.wall_stop = args.max_wall_minutes * 60.0 if args.max_wall_minutes > 0 else None

        def evaluate(self):
            vn = self.model.get_vec_normalize_env()
            pol = LoadedPolicy(self.model, config, self.base, vn)
            summary = aggregate(evaluate_control(pol, args.eval_seeds, args.env_id, env_kwargs(args)))
            row = {
                "timesteps": self.num_timesteps,
                "wall_s": time.time() - start_time,
                **{k: summary[k] for k in self.KEYS},
            }
            self.rows.append(row)
            for k in self.KEYS:
                self.logger.record(f"eval/{k}", summary[k])
                self.logger.record(f"expert/{k}", expert_summary[k])
            header = not (save_dir / "evaluations.csv").exists()
            with open(save_dir / "evaluations.csv", "a") as f:
                if header:
                    f.write(",".join(row) + "\n")
                f.write(",".join(f"{v:.6g}" for v in row.values()) + "\n")
            score = (summary["success"], -summary["ise"])
            if self.best is None or score > self.best:
                self.best = score
                self.model.save(save_dir / "model.zip")
                if vn is not None:
                    vn.save(str(save_dir / "vecnormalize.pkl"))
            if self.verbose or args.verbose:
                print(
                    f"[eval] t={self.num_timesteps} success={summary['success']:.2f} ise={summary['ise']:.4g} "
                    f"chatter_u2={summary['chatter_u2']:.4g} | expert success={expert_summary['success']:.2f} "
                    f"ise={expert_summary['ise']:.4g} chatter_u2={expert_summary['chatter_u2']:.4g}",
                    flush=True,
                )
            self.last_eval = self.num_timesteps

        def _on_step(self) -> bool:
            durable.fault_point("step")
            if args.eval_freq > 0 and self.num_timesteps - max(self.last_eval, 0) >= args.eval_freq:
                self.evaluate()
            if self.wall_stop is not None and time.time() - start_time > self.wall_stop:
                print(f"[train] wall-time budget of {args.max_wall_minutes} min reached at {self.num_timesteps} steps")
                return False
            return True

        def _on_training_end(self) -> None:
            if self.last_eval != self.num_timesteps:
                self.evaluate()

    return ControlEvalCallback()


# -- checkpoints that a run resumes from --------------------------------------------------------------
#: Arguments a resumed run may change (the rest must be the stopped run's: :func:`check_resumable`).
RESUME_MAY_DIFFER = ("resume", "overwrite", "progress_bar", "verbose", "max_wall_minutes", "hyperparams",
                     "torch_threads", "device", "save_dir", "run_dir")


def dump_vec_env(venv, path: Path) -> None:
    """Pickle an SB3 vec env with its wrappers (VecNormalize's statistics, the envs' states and
    generators, the experts' memory) so that :func:`load_vec_env` continues it step for step.

    SB3's wrappers keep ``class_attributes`` (unpicklable) and ``VecNormalize`` drops its inner env
    when pickled, so each wrapper layer is stored as its class and ``__dict__`` without the inner env.
    """
    import cloudpickle
    from stable_baselines3.common.vec_env import VecEnvWrapper

    layers = []
    while isinstance(venv, VecEnvWrapper):
        layers.append((type(venv), {k: v for k, v in venv.__dict__.items() if k not in ("venv", "class_attributes")}))
        venv = venv.venv
    with open(path, "wb") as f:
        cloudpickle.dump((layers, venv), f)


def load_vec_env(path: Path):
    """The vec env :func:`dump_vec_env` wrote (a pickle: only a run's own checkpoint)."""
    import inspect

    env_layers, env = durable.load_pickle(path)
    for cls, state in reversed(env_layers):
        w = cls.__new__(cls)
        w.__dict__.update(state)
        w.venv = env
        w.class_attributes = dict(inspect.getmembers(cls))
        env = w
    return env


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The run's last complete resume state: ``checkpoints/resume_final`` (training finished, the
    model folder not yet published) or the ``checkpoints/resume_<n>_steps`` with the largest ``n``."""
    ck = Path(run_dir) / "checkpoints"
    if (ck / "resume_final" / "state.json").is_file():
        return ck / "resume_final"
    states = [(int(p.name.split("_")[1]), p) for p in ck.glob("resume_*_steps") if (p / "state.json").is_file()]
    return max(states)[1] if states else None


def check_resumable(record: dict, args: Args, algo_kwargs: dict[str, Any]) -> None:
    """Refuse to resume a run with other settings than it was started with (the fields of
    :data:`RESUME_MAY_DIFFER` excepted), naming the differences."""
    now = json.loads(json.dumps(dataclasses.asdict(args)))
    diff = [f"{k}={record['args'].get(k)!r} (this command: {v!r})" for k, v in now.items()
            if k not in RESUME_MAY_DIFFER and record["args"].get(k, v) != v]
    if record.get("hyperparams") != algo_kwargs_jsonable(algo_kwargs):
        diff.append(f"hyperparameters {record.get('hyperparams')} (this command: {algo_kwargs_jsonable(algo_kwargs)})")
    if diff:
        raise ValueError(f"--resume: the stopped run {record['run_dir']} was started with " + "; ".join(diff)
                         + ": resume it with its own command (config: resume.json there), or start a new run")


def make_checkpoint_callback(args: Args, run_dir: Path, best_dir: Path, eval_cb, extra: dict[str, Any],
                             start_time: float, restore: dict | None = None):
    """Every ``checkpoint_freq`` env steps, at the start of a rollout (after the previous update,
    before the next env step; for PPO the rollout buffer is empty there), commit a resume state
    under ``run_dir/checkpoints``: ``model_<n>_steps.zip`` (SB3's save: parameters and optimisers),
    ``model_vecnormalize_<n>_steps.pkl``, ``model_replay_buffer_<n>_steps.pkl`` (off-policy) and the
    folder ``resume_<n>_steps/`` (``venv.pkl``, ``state.pkl``: generators and action noise,
    ``state.json``: steps, evaluation rows, best so far, ``best/``: the best model so far), renamed
    into place last. ``restore``: a loaded ``state.pkl``, applied when training starts."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    ck = Path(run_dir) / "checkpoints"
    freq = args.checkpoint_freq

    class ResumeCheckpoint(BaseCallback):
        def __init__(self):
            super().__init__()
            self.restore = restore
            self.next_at = freq
            self.last_saved = None

        def _on_training_start(self) -> None:
            n = self.model.num_timesteps
            self.next_at = (n // freq + 1) * freq if freq > 0 else None
            if self.restore is not None:  # the generators as they were at the checkpoint
                durable.set_rng_state(self.restore["rng"])
                self.model.action_space.np_random.bit_generator.state = self.restore["action_space"]
                self.model.action_noise = self.restore["action_noise"]
                self.restore = None

        def _on_rollout_start(self) -> None:
            if self.next_at is not None and self.model.num_timesteps >= self.next_at:
                self.save()
                self.next_at = (self.model.num_timesteps // freq + 1) * freq

        def _on_step(self) -> bool:
            return True

        def save(self) -> None:
            n = self.model.num_timesteps
            ck.mkdir(parents=True, exist_ok=True)
            self.model.save(ck / f"model_{n}_steps.zip")
            vn = self.model.get_vec_normalize_env()
            if vn is not None:
                vn.save(str(ck / f"model_vecnormalize_{n}_steps.pkl"))
            off_policy = isinstance(self.model, OffPolicyAlgorithm)
            if off_policy:
                self.model.save_replay_buffer(ck / f"model_replay_buffer_{n}_steps.pkl")
            durable.fault_point("checkpoint_write")
            tmp = ck / f".resume_{n}_steps.partial"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            dump_vec_env(self.model.get_env(), tmp / "venv.pkl")
            durable.dump_pickle(tmp / "state.pkl", {
                "rng": durable.rng_state(),
                "action_space": self.model.action_space.np_random.bit_generator.state,
                "action_noise": self.model.action_noise,
            })
            durable.copy_tree(best_dir, tmp / "best")
            durable.write_json(tmp / "state.json", {
                "timesteps": n, "finished": False, "wall_s": time.time() - start_time,
                "model": f"model_{n}_steps.zip",
                "replay_buffer": f"model_replay_buffer_{n}_steps.pkl" if off_policy else None,
                **eval_state(eval_cb), **extra,
            })
            durable.commit_dir(tmp, ck / f"resume_{n}_steps")
            for old in ck.glob("resume_*_steps"):  # only the last state is kept whole (buffers are large)
                if old.name != f"resume_{n}_steps":
                    shutil.rmtree(old, ignore_errors=True)
            for old in ck.glob("model_replay_buffer_*_steps.pkl"):
                if old.name != f"model_replay_buffer_{n}_steps.pkl":
                    old.unlink(missing_ok=True)
            self.last_saved = n
            durable.fault_point("checkpoint")

    return ResumeCheckpoint()


def eval_state(eval_cb) -> dict[str, Any]:
    """The evaluation callback's history (rows, best score, last evaluation step) as JSON."""
    return {"rows": eval_cb.rows, "best": list(eval_cb.best) if eval_cb.best is not None else None,
            "last_eval": eval_cb.last_eval}


# -- main ---------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None, *, extra_files: dict[str, str] | None = None) -> Path:
    """Train and save the model folder (returned). ``extra_files``: ``name -> text`` written into the
    folder before it is published (``train.sweep``: the trial's YAML)."""
    args = parse_args(argv)
    check_args(args)
    if args.save_dir and not args.resume:  # refused before anything is done (or torch imported)
        durable.refuse_existing(args.save_dir, args.overwrite)
    import gymnasium as gym
    import torch
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import chained_env  # noqa: F401
    from train.policies import _algo_class, aggregate, evaluate_control, make_base_policy

    torch.set_num_threads(args.torch_threads)
    set_random_seed(args.seed)
    algo_kwargs, zoo_entry = load_hyperparams(args)
    total = args.total_timesteps or int(float(zoo_entry["n_timesteps"]))
    n_envs = args.n_envs or int(zoo_entry.get("n_envs", 1))
    command = " ".join(["python -m train.train", *map(shlex.quote, sys.argv[1:] if argv is None else argv)])
    run_root = Path(args.run_dir)
    prefix = f"{args.env_id}__{args.algo}__{args.mode}__s{args.seed}__"
    wanted = Path(args.save_dir) if args.save_dir else None

    # -- which run: a stopped one (--resume) or a new one ------------------------------------------------
    record = None
    if args.resume:
        found, others = durable.find_stopped_run(run_root, wanted, "train.train", prefix)
        if found is not None:
            record = durable.read_record(found)
            check_resumable(record, args, algo_kwargs)
            if record.get("pid") != os.getpid() and durable.pid_alive(int(record.get("pid", -1))) and \
                    record.get("host") == socket.gethostname():
                raise RuntimeError(f"--resume: the run {found} is still running (pid {record['pid']})")
            for o in others:
                print(f"[train] --resume: an older stopped run of the same folder is left alone: {o}", flush=True)
        elif wanted is not None and wanted.exists():
            done, _ = durable.find_stopped_run(run_root, wanted, "train.train", prefix, status="done")
            if done is not None:
                print(f"[train] --resume: {wanted} is complete (run {done}): nothing to resume", flush=True)
                return wanted
    if record is not None:
        run_name, save_dir, run_dir = record["run_name"], Path(record["save_dir"]), Path(found)
    else:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_name = f"{prefix}{stamp}"
        k = 1
        while (run_root / run_name).exists():  # two runs started in the same second keep their own folders
            k += 1
            run_name = f"{prefix}{stamp}-{k}"
        save_dir = wanted or Path("models") / run_name
        run_dir = run_root / run_name
        if args.resume:
            print(f"[train] --resume: no stopped run of {save_dir} under {run_root}: starting from scratch", flush=True)
    durable.refuse_existing(save_dir, args.overwrite)  # before any work; the folder is left as it was
    durable.remove_stale_partials(save_dir)
    ckpt = latest_checkpoint(run_dir) if record is not None else None
    state = json.loads((ckpt / "state.json").read_text()) if ckpt is not None else None
    finished = bool(state and state["finished"])
    best_dir = run_dir / "best"
    if record is not None and ckpt is None:
        print(f"[train] --resume: {run_dir} has no checkpoint yet: training again from step 0", flush=True)
        for stale in (best_dir, run_dir / "checkpoints"):
            shutil.rmtree(stale, ignore_errors=True)
    if record is None:
        record = {"kind": "train.train", "run_name": run_name, "run_dir": str(run_dir), "save_dir": str(save_dir),
                  "save_dir_given": wanted is not None, "command": command, "args": dataclasses.asdict(args),
                  "hyperparams": algo_kwargs_jsonable(algo_kwargs), "created": _dt.datetime.now().isoformat(),
                  "resumes": []}
    else:
        record["resumes"].append({"command": command, "at": _dt.datetime.now().isoformat(timespec="seconds"),
                                  "from_timesteps": state["timesteps"] if state else 0})
        print(f"[train] --resume: {run_dir} from {ckpt.name if ckpt else 'step 0'}", flush=True)
    record.update(status="training", pid=os.getpid(), host=socket.gethostname())
    durable.write_record(run_dir, record)
    for tmp in (run_dir / "checkpoints").glob(".resume_*"):  # a checkpoint a kill interrupted
        shutil.rmtree(tmp, ignore_errors=True)
    if ckpt is not None:  # the best model and learning curve as they were at the checkpoint
        shutil.rmtree(best_dir, ignore_errors=True)
        durable.copy_tree(ckpt / "best", best_dir)
    best_dir.mkdir(parents=True, exist_ok=True)

    native = use_native(args, n_envs)
    normalize = use_normalize(args, zoo_entry)
    venv = None
    if ckpt is not None and not finished:
        venv = load_vec_env(ckpt / "venv.pkl")
    elif not finished:
        venv = make_native_vec_env(args, n_envs) if native else DummyVecEnv([make_env(args, args.seed + i) for i in range(n_envs)])
        if normalize:
            venv = VecNormalize(venv, norm_obs=True, norm_reward=False, gamma=algo_kwargs.get("gamma", 0.99))
    probe = gym.make(args.env_id, **env_kwargs(args))
    u_max, obs_high = probe.unwrapped.u_max, probe.unwrapped.observation_space.high
    config = model_config(args, save_dir.name, u_max, obs_high, normalize)
    print(
        f"[train] {run_name}: {total} steps, {n_envs} env(s) ({'native vector env' if native else 'DummyVecEnv'}), "
        f"hyperparams {zoo_entry['_path']}",
        flush=True,
    )

    # The expert's metrics on the eval seeds, for the learning curves' reference line.
    expert_name = base_name(args)
    if state is not None:
        expert_summary, bc_info = state["expert_summary"], state["bc_info"]
    else:
        expert = make_base_policy(expert_name, probe)
        expert_summary = aggregate(evaluate_control(expert, args.eval_seeds, args.env_id, env_kwargs(args)))
        bc_info = {}

    model = restore = None
    if ckpt is not None and not finished:
        model = _algo_class(args.algo).load(ckpt.parent / state["model"], env=None, device=args.device)
        model.set_env(venv, force_reset=False)
        if isinstance(model, OffPolicyAlgorithm):
            model.load_replay_buffer(ckpt.parent / state["replay_buffer"])
        restore = durable.load_pickle(ckpt / "state.pkl")
    elif not finished:
        model = _algo_class(args.algo)(
            zoo_entry.get("policy", "MlpPolicy"),
            venv,
            seed=args.seed,
            device=args.device,
            tensorboard_log=str(run_dir / "tb"),
            verbose=args.verbose,
            **algo_kwargs,
        )
        if args.mode == "residual" and args.residual_init_scale != 1.0:
            shrink_last_layer(model, args.residual_init_scale)
        if args.bc_dataset:
            from train.export_expert import behaviour_clone

            bc_info = behaviour_clone(
                model,
                args.bc_dataset,
                agent_features(args, obs_high, venv if normalize else None),
                epochs=args.bc_epochs,
                seed=args.seed,
                action_power=args.action_power,
            )
            print(f"[train] behaviour cloning: {bc_info}", flush=True)

    start = time.time() - (state["wall_s"] if state else 0.0)
    eval_cb = make_eval_callback(args, config, best_dir, expert_summary, start, state=state)
    extra = {"expert_summary": expert_summary, "bc_info": bc_info}
    if not finished:
        ckpt_cb = make_checkpoint_callback(args, run_dir, best_dir, eval_cb, extra, start, restore)
        resumed = ckpt is not None
        model.learn(total - model.num_timesteps if resumed else total, callback=CallbackList([eval_cb, ckpt_cb]),
                    tb_log_name="tb", reset_num_timesteps=not resumed, progress_bar=args.progress_bar)
        steps = int(model.num_timesteps)
        venv.close()
        # training is over: a kill from here on resumes straight to the saving below
        tmp = run_dir / "checkpoints" / ".resume_final.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        durable.copy_tree(best_dir, tmp / "best")
        durable.write_json(tmp / "state.json", {"timesteps": steps, "finished": True, "wall_s": time.time() - start,
                                                **eval_state(eval_cb), **extra})
        durable.commit_dir(tmp, run_dir / "checkpoints" / "resume_final")
        wall = time.time() - start
    else:
        steps, wall = int(state["timesteps"]), float(state["wall_s"])
        print(f"[train] --resume: training had finished ({steps} steps); saving the model folder", flush=True)
    rows = eval_cb.rows

    config.update(
        command=record["command"],
        seed=args.seed,
        total_timesteps=steps,
        requested_timesteps=total,
        n_envs=n_envs,
        vec_env="native" if native else "dummy",
        wall_time_s=round(wall, 1),
        steps_per_s=round(steps / max(wall, 1e-9), 1),
        versions=versions(),
        hyperparams=algo_kwargs_jsonable(algo_kwargs),
        hyperparams_file=os.path.relpath(zoo_entry["_path"]),
        run_dir=str(run_dir),
        bc=bc_info or None,
        selected="best evaluation checkpoint (success rate, then ISE) on eval_seeds",
        created=_dt.datetime.now().isoformat(timespec="seconds"),
    )
    if record["resumes"]:
        config["resumed"] = record["resumes"]
    # the model folder, assembled under a hidden name and renamed into place complete
    partial = durable.partial_path(save_dir)
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    for name in ("model.zip", "vecnormalize.pkl", "evaluations.csv"):
        if (best_dir / name).is_file():
            shutil.copy2(best_dir / name, partial / name)
    durable.fault_point("final_save")
    (partial / "eval.json").write_text(
        json.dumps(
            {
                "eval_seeds": list(args.eval_seeds),
                "expert": {"name": expert_name, **expert_summary},
                "best": max(rows, key=lambda r: (r["success"], -r["ise"])) if rows else None,
                "curve": rows,
            },
            indent=2,
            default=float,
        )
        + "\n"
    )
    for name, text in (extra_files or {}).items():
        (partial / name).write_text(text)
    (partial / "config.json").write_text(json.dumps(config, indent=2) + "\n")  # last: what makes it a model folder
    durable.publish(partial, save_dir, overwrite=args.overwrite)
    record["status"] = "done"
    durable.write_record(run_dir, record)
    for buf in (run_dir / "checkpoints").glob("model_replay_buffer_*_steps.pkl"):  # only needed to resume
        buf.unlink(missing_ok=True)
    print(f"[train] done in {wall:.0f} s; saved to {save_dir}", flush=True)
    return save_dir


def algo_kwargs_jsonable(kwargs: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(kwargs, default=str))


if __name__ == "__main__":
    durable.exit_on_refusal(main)
