"""Expert rollouts as a dataset, and behaviour cloning of an SB3 actor from it.

    python -m train.export_expert --policy implicit --episodes 20 --seed 0 --dataset-id chained/implicit-v0
    python -m train.train --algo sac --mode direct --bc-dataset chained/implicit-v0

Datasets are Minari datasets (:mod:`train.datasets`, the ``datasets`` extra; ``python -m
train.datasets`` takes any policy the comparison takes; this entry point is the same for the
experts). :func:`behaviour_clone` reads one through :func:`train.datasets.load_transitions`: an
id of a local dataset (``MINARI_DATASETS_PATH``), a dataset folder or a ``MinariDataset``. The
former ``.npz`` format is no longer read (a ``.npz`` path raises a ``ValueError`` saying how to
write the Minari dataset). :func:`export_expert` returns the rollouts as in-memory arrays,
laid out like SB3's / imitation's transitions:

    observations       (N, 9) float32   the env's raw observation before the step
    actions            (N, 2) float64   the expert's normalised action (u / u_max, in [-1, 1])
    rewards            (N,)   float64
    next_observations  (N, 9) float32
    episode_starts     (N,)   bool      true at the first step of each episode
    terminated, truncated (N,) bool
    metadata           ()     str       JSON: env_id, env_kwargs, policy, seeds, dt, u_max, obs_names

Episode ``i`` is reset with ``seed + i``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .datasets import load_transitions, write_dataset

__all__ = ["Args", "behaviour_clone", "export_expert"]


@dataclass(frozen=True)
class Args:
    policy: str = "implicit"
    """Expert: implicit or fixed_time (train.policies.BASE_POLICIES)."""
    episodes: int = 20
    """Number of episodes (episode i is reset with seed + i)."""
    seed: int = 0
    """Seed of the first episode."""
    env_id: str = "ChainedTracking-v0"
    """Gymnasium id."""
    dt: float = 0.01
    """Control period in s."""
    dataset_id: str = "chained/implicit-v0"
    """Minari dataset id of the output (a local dataset: MINARI_DATASETS_PATH, default ~/.minari/datasets)."""
    force: bool = False
    """Replace a local dataset of the same id."""


def export_expert(
    policy: str, episodes: int, seed: int, env_id: str = "ChainedTracking-v0", env_kwargs: dict | None = None
) -> dict[str, np.ndarray]:
    """Roll the expert ``policy`` (by name) and return the dataset arrays (see the module docstring)."""
    import gymnasium as gym

    import chained_env
    from train.policies import make_base_policy

    env_kwargs = dict(env_kwargs or {})
    env = gym.make(env_id, **env_kwargs)
    expert = make_base_policy(policy, env)
    cols: dict[str, list] = {
        k: []
        for k in (
            "observations",
            "actions",
            "rewards",
            "next_observations",
            "episode_starts",
            "terminated",
            "truncated",
        )
    }
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        state, start, done = None, True, False
        while not done:
            a, state = expert.predict(obs, state, np.array([start]), True)
            nxt, r, term, trunc, _ = env.step(a)
            for k, v in zip(cols, (obs, a, r, nxt, start, term, trunc)):
                cols[k].append(v)
            obs, start, done = nxt, False, term or trunc
    p = env.unwrapped.params
    meta = {
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "policy": policy,
        "seeds": [seed + i for i in range(episodes)],
        "dt": p.dt,
        "u_max": list(p.u_max),
        "obs_names": list(chained_env.OBS_NAMES),
    }
    env.close()
    out = {k: np.asarray(v) for k, v in cols.items()}
    out["observations"] = out["observations"].astype(np.float32)
    out["next_observations"] = out["next_observations"].astype(np.float32)
    out["actions"] = out["actions"].astype(np.float64)
    out["metadata"] = np.array(json.dumps(meta))
    return out


def behaviour_clone(
    model,
    dataset: str | Path,
    features,
    epochs: int = 20,
    seed: int = 0,
    lr: float = 1e-3,
    batch_size: int = 256,
    action_power: float = 1.0,
) -> dict[str, Any]:
    """Warm-start an SB3 actor: minimise the MSE between its deterministic action and the expert's,
    each input weighted by the inverse variance of the expert's action.

    :param model: an SB3 SAC / TD3 / TQC (``model.actor``) or PPO (``model.policy``) model.
    :param dataset: a Minari dataset: the id of a local one (``python -m train.datasets``), its folder, or a
        ``minari.MinariDataset`` (:func:`train.datasets.load_transitions`; a ``.npz`` path raises ``ValueError``).
    :param features: ``raw observations (N, 9) -> agent observations`` (the training wrappers' transform).
    :param action_power: the agent's action map ``sig(a)^p`` (PowerAction): targets are ``sig(a_env)^(1/p)``.
    :returns: first and last batch loss, and the number of samples.
    """
    import torch

    data = load_transitions(dataset)
    x = np.asarray(features(data["observations"]), dtype=np.float32)
    y = np.clip(data["actions"], -1.0, 1.0)
    y = np.sign(y) * np.abs(y) ** (1.0 / action_power)
    policy = model.policy
    actor = getattr(policy, "actor", None)
    opt = torch.optim.Adam((actor if actor is not None else policy).parameters(), lr=lr)
    # Per-input weights 1/var: with u_max = (50, 2500), the expert's a2 is ~1e-3 and would not count.
    w = torch.as_tensor(1.0 / np.maximum(y.var(axis=0), 1e-12), dtype=torch.float32)
    xt, yt = torch.as_tensor(x), torch.as_tensor(y, dtype=torch.float32)
    rng = np.random.default_rng(seed)
    policy.set_training_mode(True)
    losses = []
    for _ in range(epochs):
        perm = rng.permutation(len(xt))
        for i in range(0, len(perm), batch_size):
            idx = torch.as_tensor(perm[i : i + batch_size])
            if actor is not None:
                pred = actor(xt[idx], deterministic=True)
            else:  # PPO: the Gaussian's mean, clipped as SB3 clips its actions
                pred = torch.clamp(policy.get_distribution(xt[idx]).distribution.mean, -1.0, 1.0)
            loss = torch.mean(w * (pred - yt[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
    policy.set_training_mode(False)
    if hasattr(model, "actor_target"):
        model.actor_target.load_state_dict(model.actor.state_dict())
    return {"bc_loss_first": losses[0], "bc_loss_last": losses[-1], "bc_samples": len(xt), "bc_epochs": epochs}


def main(argv: list[str] | None = None):
    """Write the expert's rollouts as a local Minari dataset (:func:`train.datasets.write_dataset`)."""
    from train.train import parse_args

    args = parse_args(argv, Args)
    if args.episodes < 1:
        raise ValueError(f"`episodes` must be >= 1, got {args.episodes}")
    kwargs = {} if args.dt == 0.01 else {"dt": args.dt}
    ds = write_dataset(args.policy, args.episodes, args.dataset_id, args.seed, args.env_id, kwargs, force=args.force)
    print(f"[export] {ds.total_steps} transitions, {args.episodes} episodes of {args.policy} -> Minari dataset "
          f"{args.dataset_id!r}")
    return args.dataset_id


if __name__ == "__main__":
    main()
