"""Measure how often an expert would saturate on ``ChainedTracking-v0``: the basis of its ``u_max``.

    python -m baselines.rl_defaults                       # 2000 episodes, explicit expert
    python -m baselines.rl_defaults --policy implicit --episodes 500

Runs the RL id with its own start and disturbance distributions but unbounded actions
(``u_max = 1e7``, ``e_max = 1e4``), records each episode's peak requested ``|u1|``, ``|u2|``, and
prints the fraction of episodes whose peak exceeds each candidate bound, next to the env's default.
"""

from __future__ import annotations

import argparse

import numpy as np

from chained_env import EnvParams
from chained_env.rollout import run_episodes
from chained_env.vector_env import ChainedTrackingVectorEnv

from .fixed_time import FixedTimeExpert

CANDIDATES = (50, 100, 200, 500, 1000, 2000, 2500, 3000, 5000)


def _policy(name: str, env):
    if name == "fixed_time":
        return FixedTimeExpert.for_env(env)
    if name == "implicit":
        from .implicit import ImplicitFixedTimeExpert

        return ImplicitFixedTimeExpert.for_env(env)
    raise ValueError(f"`--policy` must be 'fixed_time' or 'implicit', got {name!r}")


def peak_controls(policy_name: str = "fixed_time", episodes: int = 2000, seed: int = 0, **env_kwargs) -> np.ndarray:
    """Peak requested ``|u|`` per episode, shape ``(episodes, 2)``, with actions left unbounded."""
    env = ChainedTrackingVectorEnv(episodes, autoreset_mode="Disabled", **{"u_max": 1e7, "e_max": 1e4, **env_kwargs})
    run = run_episodes(_policy(policy_name, env), env, seed=seed, record=("u",))
    return np.nanmax(np.abs(run.u), axis=1)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="fixed_time", choices=["fixed_time", "implicit"])
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    peak = peak_controls(args.policy, args.episodes, args.seed)
    default = EnvParams().u_max
    print(f"{args.policy}: {args.episodes} episodes of ChainedTracking-v0 (default u_max = {default})")
    print(f"peak |u1| quantiles 50/95/99%: {np.quantile(peak[:, 0], [0.5, 0.95, 0.99]).round(1).tolist()}")
    print(f"peak |u2| quantiles 50/95/99%: {np.quantile(peak[:, 1], [0.5, 0.95, 0.99]).round(1).tolist()}")
    print("bound   exceeded-by-u1   exceeded-by-u2")
    for b in CANDIDATES:
        print(f"{b:6g}   {np.mean(peak[:, 0] > b):13.1%}   {np.mean(peak[:, 1] > b):13.1%}")
    both = np.mean((peak[:, 0] > default[0]) | (peak[:, 1] > default[1]))
    print(f"episodes that saturate at the default u_max: {both:.1%}")


if __name__ == "__main__":
    main()
