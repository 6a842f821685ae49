"""Training throughput: env steps per wall second of SB3 training configurations, interleaved.

    python -m train.throughput                                    # legacy vs default residual SAC
    python -m train.throughput --configs train/hyperparams/sac_residual_legacy.yml \
        train/hyperparams/sac_residual.yml --steps 2000 16000 --repeats 3

Each configuration is built exactly as :mod:`train.train` builds it (same wrappers, vector env,
hyperparameters; ``learning_starts`` lowered to ``--learning-starts`` so the timed window is all
training), then the configurations run one after another, ``--repeats`` rounds, so a load change on
this shared machine hits all of them alike. Timed: env steps from the first gradient update to the
end of ``learn`` (env + expert + updates, no evaluation). Prints median and min-max per configuration
and the ratio of medians.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def measure(hyperparams: str, steps: int, *, seed: int = 0, learning_starts: int = 256) -> dict:
    """Steps/s of one training run of ``hyperparams`` (residual SAC/TD3/TQC) over ``steps`` env steps."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    from train.policies import _algo_class
    from train.train import Args, load_hyperparams, make_env, make_native_vec_env, use_native

    torch.set_num_threads(1)
    algo = Path(hyperparams).name.split("_")[0]
    args = Args(algo=algo, mode="residual", seed=seed, hyperparams=hyperparams, progress_bar=False, verbose=0)
    kwargs, entry = load_hyperparams(args)
    n_envs = int(entry.get("n_envs", 1))
    native = use_native(args, n_envs)
    venv = make_native_vec_env(args, n_envs) if native else DummyVecEnv([make_env(args, seed + i) for i in range(n_envs)])
    kwargs = {**kwargs, "learning_starts": learning_starts}
    model = _algo_class(algo)(entry.get("policy", "MlpPolicy"), venv, seed=seed, device="cpu", verbose=0, **kwargs)

    class Clock(BaseCallback):
        t0 = None
        n0 = 0

        def _on_step(self) -> bool:
            if self.t0 is None and self.num_timesteps >= learning_starts:
                self.t0, self.n0 = time.perf_counter(), self.num_timesteps
            return True

    clock = Clock()
    model.learn(steps + learning_starts, callback=clock)
    wall = time.perf_counter() - clock.t0
    venv.close()
    return {
        "config": hyperparams,
        "n_envs": n_envs,
        "vec_env": "native" if native else "dummy",
        "net_arch": kwargs.get("policy_kwargs", {}).get("net_arch"),
        "gradient_steps": kwargs.get("gradient_steps"),
        "train_freq": kwargs.get("train_freq"),
        "steps": int(model.num_timesteps - clock.n0),
        "wall_s": wall,
        "steps_per_s": (model.num_timesteps - clock.n0) / wall,
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--configs",
        nargs="+",
        default=["train/hyperparams/sac_residual_legacy.yml", "train/hyperparams/sac_residual.yml"],
        help="rl-zoo3 YAMLs (residual mode), first = reference",
    )
    p.add_argument("--steps", type=int, nargs="+", default=[2000, 16000], help="timed env steps per run, one per config")
    p.add_argument("--repeats", type=int, default=3, help="interleaved rounds")
    p.add_argument("--learning-starts", type=int, default=256)
    p.add_argument("--out", default="", help="write the runs as JSON here")
    a = p.parse_args(argv)
    if len(a.steps) not in (1, len(a.configs)):
        raise ValueError(f"`--steps` takes one number or one per config ({len(a.configs)}), got {a.steps}")
    if a.repeats < 1:
        raise ValueError(f"`--repeats` must be >= 1, got {a.repeats}")
    steps = a.steps * len(a.configs) if len(a.steps) == 1 else a.steps
    runs = []
    for r in range(a.repeats):
        for cfg, n in zip(a.configs, steps, strict=True):
            row = measure(cfg, n, seed=r, learning_starts=a.learning_starts)
            row["repeat"] = r
            runs.append(row)
            print(f"[throughput] round {r}: {cfg}: {row['steps_per_s']:.1f} steps/s ({row['steps']} steps)", flush=True)
    med0 = None
    print("\n| config | envs | vec env | net | grad steps / env step | steps/s median | min - max |")
    print("|---|---|---|---|---|---|---|")
    for cfg in a.configs:
        v = np.array([r["steps_per_s"] for r in runs if r["config"] == cfg])
        r0 = next(r for r in runs if r["config"] == cfg)
        med = float(np.median(v))
        med0 = med if med0 is None else med0
        utd = r0["gradient_steps"] / (r0["train_freq"] * r0["n_envs"])
        print(
            f"| {cfg} | {r0['n_envs']} | {r0['vec_env']} | {r0['net_arch']} | {utd:g} | {med:.1f} "
            f"({med / med0:.1f}x) | {v.min():.1f} - {v.max():.1f} |"
        )
    if a.out:
        Path(a.out).write_text(json.dumps(runs, indent=2) + "\n")
    return runs


if __name__ == "__main__":
    main()
