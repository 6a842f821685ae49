"""Precision from scratch (issue 14, item 5): a *direct* policy imitating the implicit expert (DAgger).

The shipped from-scratch RL policies (``ppo_direct_s0``, ``sac_direct_s0``) never meet the bands
(0/20). This module trains a direct policy by **behaviour cloning with DAgger** from
:class:`baselines.implicit.ImplicitFixedTimeExpert` and ships it as an SB3 TD3 model, so that
``train.policies.load_policy`` and plain SB3 load it. At run time there is **no expert**: the
network alone maps features of the observation stream to the control.

Why memory. The expert is not a function of the 9-dim observation: it subtracts a one-step
disturbance estimate, the previous period's mean disturbance read from the measured velocities,
``m1 = (x2_k - x2_{k-1} - u1_{k-1} dt)/dt`` (and ``m2`` from ``x4``, ``u2``), with ``d2_hat = 2 m2_k
- m2_{k-1}``. Without it (``estimate=False``) the expert itself succeeds on 0/20 test seeds
(ISE 66.6 instead of 2.1): the disturbance phases are random, so no memoryless function of the
observation can cancel the disturbance. An honest direct policy computes the same estimate from
*its own* observations and *its own* previous (applied) action: :func:`disturbance_estimate` and
:func:`advance_memory` below, a fixed (not learned) preprocessing in the policy, whose memory
travels through ``predict``'s ``state`` and ``episode_start`` exactly as the expert's does. The
memory row has the expert's layout (:data:`baselines.implicit.MEMORY_FIELDS`), which is what lets
DAgger label the states the *learner* visits with the expert's action *given the learner's
history* (the expert's own memory would record the expert's action, not the one applied).

Features (:func:`features`): ``tanh(e_i / s)`` for the finer scales ``(1e-3, 1e-2, 0.1, 1, 10)`` and
for ``zeta4 = e4 x2_ref`` (the expert's Sigma2 coordinate), the reference components and ``t`` over
their bounds, the phase ``t >= Ts`` (the fixed switching time of the paper's formula, a constant),
and the estimate ``d_hat / d_max``. The action is ``sign(a)|a|^p`` in units of ``u_max`` (``p = 3``:
resolves the small controls near the band), and the loss is the MSE in ``a``.

Training (:func:`train`): iteration 0 rolls the expert; iteration ``i`` rolls the learner, the
expert's action applied instead with probability ``beta_i = beta0 ** i`` per step, and labels
every visited state. The aggregated data set is refit (warm start). After every iteration the
learner alone is evaluated on the evaluation seeds (100-119 by default; the test seeds 1000-1019
are never used in training or selection), and the best iteration (success, then ISE) is shipped.

    python -m train.imitation --seed 0 --save-dir models/dagger_direct_s0

writes ``config.json`` (schema ``chained-env/model/v1`` plus an ``imitation`` block, with
``"loader": "imitation"``), ``model.zip`` (TD3), ``evaluations.csv`` (the learning curve),
``eval.json`` and the model card ``README.md``.

Nothing is lost (:mod:`train.durable`, as for ``train.train``): an existing ``--save-dir`` is refused
unless ``--overwrite`` is given, the folder is written under ``.<name>.partial-<pid>`` and renamed
into place complete, and after every DAgger iteration the whole loop state (the network, the
aggregated data set, the generators, the curve and the best iteration so far) is committed under
``runs/imitation__<name>__s<seed>__<stamp>/checkpoints``; the same command with ``--resume``
continues from the last completed iteration.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import shlex
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chained_env.scenarios import check_split
from train import durable

__all__ = [
    "FEATURE_SCALES",
    "FeatureSpec",
    "ImitationPolicy",
    "TrainConfig",
    "advance_memory",
    "card",
    "collect",
    "dataset_samples",
    "disturbance_estimate",
    "features",
    "feature_names",
    "load_imitation_policy",
    "make_model",
    "train",
]

#: The tanh scales of the error features: one decade finer than the env's reward scales at the bottom.
FEATURE_SCALES = (1e-3, 1e-2, 1e-1, 1.0, 10.0)
#: Memory row layout (the expert's :data:`baselines.implicit.MEMORY_FIELDS`).
MEMORY_WIDTH = 6


# -- the policy's own memory: the one-step disturbance estimate -----------------------------------------
def disturbance_estimate(obs: np.ndarray, mem: np.ndarray, dt: float, d1max: float, d2max: float):
    """``(d1_hat, d2_hat, m2)`` from the observation (float64 ``(N, 9)``) and the memory row.

    The previous period's mean disturbance, read from the measured velocities and the control
    applied over it, clipped to the declared bounds; ``d2_hat`` extrapolates it linearly. The same
    arithmetic as the implicit expert's one-step estimate, on the *observed* reference speed and
    slope (float32) where the expert reads its reference in float64: ``tests/test_imitation.py``
    checks the rows against the expert's memory to 1e-4.
    """
    x2 = obs[:, 1] + obs[:, 4]
    x4 = obs[:, 3] + obs[:, 5]
    seen = mem[:, 0]
    m1 = np.clip((x2 - mem[:, 1] - mem[:, 3] * dt) / dt, -d1max, d1max)
    m2 = np.clip((x4 - mem[:, 2] - mem[:, 4] * dt) / dt, -d2max, d2max)
    m1 = np.where(seen >= 1, m1, 0.0)
    m2 = np.where(seen >= 1, m2, 0.0)
    d2 = np.where(seen >= 2, np.clip(2.0 * m2 - mem[:, 5], -d2max, d2max), m2)
    return m1, d2, m2


def advance_memory(mem: np.ndarray, obs: np.ndarray, applied_u: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """The next memory row: samples seen (capped at 2), this step's plant ``x2``, ``x4``, the
    physical control applied over the step, and this step's mean ``m2``."""
    x2 = obs[:, 1] + obs[:, 4]
    x4 = obs[:, 3] + obs[:, 5]
    return np.stack([np.minimum(mem[:, 0] + 1.0, 2.0), x2, x4, applied_u[:, 0], applied_u[:, 1], m2], axis=-1)


# -- features ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FeatureSpec:
    """What the network sees and how its output becomes a control (stored in ``config.json``).

    :param scales: tanh scales of the error features (and of ``zeta4 = e4 x2_ref``).
    :param obs_high: the training env's observation bounds (reference and time scaling).
    :param dt: the training env's control period (the estimate uses the acting env's own ``dt``).
    :param d_max: declared disturbance bounds (the estimate's clip and scaling).
    :param Ts: the phase feature's switching time (the paper's formula: 2.5298 s).
    :param u_max: the training env's physical bound: the action unit.
    :param power: env action ``= sign(a) |a|^power``.
    """

    scales: tuple[float, ...] = FEATURE_SCALES
    obs_high: tuple[float, ...] = ()
    dt: float = 0.01
    d_max: tuple[float, float] = (1.0, 10.0)
    Ts: float = 2.5298221281347035
    u_max: tuple[float, float] = (50.0, 2500.0)
    power: float = 3.0
    zeta_features: bool = True
    phase_feature: bool = True

    def __post_init__(self):
        if not (self.scales and all(isinstance(s, (int, float)) and s > 0 for s in self.scales)):
            raise ValueError(f"`scales` must be positive numbers, got {self.scales!r}")
        if len(self.obs_high) != 9:
            raise ValueError(f"`obs_high` must be the 9 observation bounds, got {self.obs_high!r}")
        if not (isinstance(self.power, (int, float)) and self.power >= 1):
            raise ValueError(f"`power` must be a number >= 1, got {self.power!r}")

    @classmethod
    def for_env(cls, env: Any, **kwargs: Any) -> FeatureSpec:
        from baselines.policy import env_facts

        base = env.unwrapped if hasattr(env, "unwrapped") else env
        high = getattr(base, "single_observation_space", None) or base.observation_space
        facts = env_facts(env)
        return cls(obs_high=tuple(float(h) for h in high.high), dt=facts.dt, d_max=tuple(facts.disturbance_bounds),
                   u_max=tuple(float(u) for u in facts.u_max), **kwargs)

    @classmethod
    def from_dict(cls, d: dict) -> FeatureSpec:
        d = dict(d)
        for k in ("scales", "obs_high", "d_max", "u_max"):
            d[k] = tuple(d[k])
        return cls(**d)

    @property
    def dim(self) -> int:
        return len(feature_names(self))


def feature_names(spec: FeatureSpec) -> list[str]:
    """The network's input columns, in order."""
    names = [f"tanh({e} / {s:g})" for e in ("e1", "e2", "e3", "e4") for s in spec.scales]
    if spec.zeta_features:
        names += [f"tanh(e4 x2_ref / {s:g})" for s in spec.scales]
    names += [f"{r} / {spec.obs_high[k + 4]:.4g}" for k, r in enumerate(("x2_ref", "x4_ref", "u1_ref", "u2_ref", "t"))]
    if spec.phase_feature:
        names.append(f"t >= Ts ({spec.Ts:.4f} s)")
    names += [f"d1_hat / {spec.d_max[0]:g}", f"d2_hat / {spec.d_max[1]:g}"]
    return names


def _snap(t: np.ndarray, dt: float) -> np.ndarray:
    k = np.rint(t / dt)
    return np.where(np.abs(t / dt - k) < 0.1, k * dt, t)


def features(obs: np.ndarray, d1_hat: np.ndarray, d2_hat: np.ndarray, spec: FeatureSpec, dt: float | None = None) -> np.ndarray:
    """The network's input ``(N, spec.dim)`` (float32) from float64 observations and the estimate."""
    s = np.asarray(spec.scales, dtype=np.float64)
    e = obs[:, :4]
    cols = [np.tanh(e[:, :, None] / s).reshape(len(obs), -1)]
    if spec.zeta_features:
        cols.append(np.tanh((obs[:, 3] * obs[:, 4])[:, None] / s))
    cols.append(obs[:, 4:9] / np.asarray(spec.obs_high[4:9]))
    if spec.phase_feature:
        cols.append((_snap(obs[:, 8], spec.dt if dt is None else dt) >= spec.Ts).astype(np.float64)[:, None])
    cols.append(np.stack([d1_hat / spec.d_max[0], d2_hat / spec.d_max[1]], axis=-1))
    return np.concatenate(cols, axis=1).astype(np.float32)


def action_to_control(a: np.ndarray, spec: FeatureSpec) -> np.ndarray:
    """Physical control ``u = u_max sign(a)|a|^p`` of the network's output ``a`` in [-1, 1]."""
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    return np.sign(a) * np.abs(a) ** spec.power * np.asarray(spec.u_max)


def control_to_target(u: np.ndarray, spec: FeatureSpec, limit: float = 0.999) -> np.ndarray:
    """The network's target ``a`` of a physical control (inverse of :func:`action_to_control`)."""
    v = np.clip(u / np.asarray(spec.u_max), -1.0, 1.0)
    return np.clip(np.sign(v) * np.abs(v) ** (1.0 / spec.power), -limit, limit)


# -- the policy -------------------------------------------------------------------------------------------
class ImitationPolicy:
    """A direct policy: ``predict(obs, state, episode_start)`` -> normalised env actions, ``state``
    the policy's own memory (the one-step estimate's row, :data:`MEMORY_WIDTH` columns).

    :param model: the SB3 TD3 model whose actor maps :func:`features` to ``a``.
    :param spec: the features and action map it was trained with.
    :param u_max_env, dt_env: the acting env's bound and period (the memory records the control the
        env applies; the estimate divides by its period).
    :param inference: ``"float64"`` (the actor's weights in float64 numpy, default) or ``"sb3"``.
    """

    mode = "direct"
    safety = None
    base_policy = None

    def __init__(self, model, spec: FeatureSpec, u_max_env=None, dt_env: float | None = None,
                 inference: str = "float64", name: str = "imitation", config: dict | None = None):
        if inference not in ("float64", "sb3"):
            raise ValueError(f"`inference` must be 'float64' or 'sb3', got {inference!r}")
        self.model, self.spec, self.name, self.config = model, spec, name, config or {}
        self.u_max = np.asarray(spec.u_max if u_max_env is None else u_max_env, dtype=np.float64)
        self.dt = float(spec.dt if dt_env is None else dt_env)
        self.inference = inference
        self._actor = None
        if inference == "float64":
            from train.inference import numpy_actor

            self._actor = numpy_actor(model)

    def initial_state(self, n: int) -> np.ndarray:
        return np.zeros((n, MEMORY_WIDTH))

    def act(self, x: np.ndarray) -> np.ndarray:
        """The network's output ``a`` ``(N, 2)`` for features ``x``."""
        if self._actor is not None:
            return np.asarray(self._actor(x), dtype=np.float64).reshape(-1, 2)
        a, _ = self.model.predict(x, deterministic=True)
        return np.asarray(a, dtype=np.float64).reshape(-1, 2)

    def step_features(self, obs: np.ndarray, state, episode_start):
        """``(features, m2, memory)`` of a float64 batch: the estimate from the memory, then the features."""
        n = obs.shape[0]
        mem = self.initial_state(n) if state is None else np.asarray(state, dtype=np.float64)
        if mem.shape != (n, MEMORY_WIDTH):
            raise ValueError(f"`state` must be None or the array this policy returned, shape ({n}, {MEMORY_WIDTH}), got {mem.shape}")
        if episode_start is not None:
            mem = np.where(np.broadcast_to(np.asarray(episode_start, bool), (n,))[:, None], 0.0, mem)
        d1, d2, m2 = disturbance_estimate(obs, mem, self.dt, *self.spec.d_max)
        return features(obs, d1, d2, self.spec, self.dt), m2, mem

    def family_key(self) -> str | None:
        """What makes policies of this class one family that :meth:`predict_many` runs in one call
        (every setting but the network's weights); ``None``: not stackable (no float64 actor)."""
        if self._actor is None or not hasattr(self._actor, "signature"):
            return None
        return repr((type(self).__qualname__, self.spec, self.u_max.tolist(), self.dt, self._actor.signature()))

    @staticmethod
    def predict_many(members: list[ImitationPolicy], actor, obs: np.ndarray, states: list, episode_start: np.ndarray):
        """:meth:`predict` of a family (same :meth:`family_key`) on their stacked rows in one call:
        ``obs (k n, 9)``, member ``j`` on rows ``[j n, (j + 1) n)`` with its memory ``states[j]``
        (``None``: fresh), ``actor`` their :func:`train.inference.stack_actors`. Returns
        ``(actions (k n, 2), [memory of member j])``; every row gets the bits of its member's own
        call (the estimate, features and action map are row-wise)."""
        k = len(members)
        n = obs.shape[0] // k
        first = members[0]
        mem = None
        if any(s is not None for s in states):
            mem = np.concatenate([first.initial_state(n) if s is None else np.asarray(s, dtype=np.float64) for s in states])
        stacked = copy.copy(first)
        stacked._actor = actor
        act, new = stacked.predict(obs, mem, episode_start)
        return act, [new[j * n : (j + 1) * n] for j in range(k)]

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        x, m2, mem = self.step_features(obs, state, episode_start)
        u = action_to_control(self.act(x), self.spec)
        applied = np.clip(u, -self.u_max, self.u_max)
        act = applied / self.u_max
        new = advance_memory(mem, obs, applied, m2)
        return (act[0] if single else act), new


def make_model(spec: FeatureSpec, net_arch=(256, 256), seed: int = 0, activation: str = "relu"):
    """A TD3 model (deterministic tanh actor) on the feature space, to be trained by :func:`fit`."""
    import gymnasium as gym
    from stable_baselines3 import TD3
    from torch import nn

    class SpaceEnv(gym.Env):
        def __init__(self):
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (spec.dim,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(spec.dim, np.float32), {}

        def step(self, action):
            return np.zeros(spec.dim, np.float32), 0.0, False, True, {}

    act = {"relu": nn.ReLU, "tanh": nn.Tanh}[activation]
    return TD3("MlpPolicy", SpaceEnv(), buffer_size=1, learning_starts=0, seed=seed, device="cpu",
               policy_kwargs={"net_arch": {"pi": list(net_arch), "qf": [8]}, "activation_fn": act})


def fit(model, X: np.ndarray, Y: np.ndarray, steps: int, batch: int, lr: float, rng: np.random.Generator,
        weights: np.ndarray | None = None, progress=None) -> float:
    """``steps`` Adam steps of the actor on the MSE between its output and ``Y`` (mean loss of the last 10%)."""
    import torch

    actor = model.actor
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1), eta_min=lr * 0.05)
    Xt, Yt = torch.from_numpy(X), torch.from_numpy(Y.astype(np.float32))
    Wt = None if weights is None else torch.from_numpy(weights.astype(np.float32))
    losses = []
    actor.train()
    for k in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(X), size=batch))
        pred = actor(Xt[idx])
        err = (pred - Yt[idx]) ** 2
        loss = (err.sum(1) * Wt[idx]).mean() if Wt is not None else err.sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if k >= 0.9 * steps:
            losses.append(float(loss.detach()))
        if progress is not None:
            progress(k)
    actor.eval()
    model.actor_target.load_state_dict(actor.state_dict())
    return float(np.mean(losses)) if losses else math.nan


# -- data: DAgger rollouts ----------------------------------------------------------------------------
def collect(policy: ImitationPolicy, expert, seeds, beta: float, rng: np.random.Generator,
            env_kwargs: dict | None = None, e0_norm: tuple[float, float] | None = None):
    """Roll ``len(seeds)`` episodes, the learner acting (the expert's action applied instead with
    probability ``beta`` per env and step); label every visited state with the expert's control
    given the learner's memory. Returns ``(X, U_expert, stats)``."""
    from chained_env import ChainedTrackingVectorEnv

    kw = dict(env_kwargs or {})
    if e0_norm is not None:
        kw["e0_norm"] = tuple(e0_norm)
    venv = ChainedTrackingVectorEnv(len(seeds), autoreset_mode="Disabled", **kw)
    obs, _ = venv.reset(seed=[int(s) for s in seeds])
    n = len(seeds)
    mem = policy.initial_state(n)
    alive = np.ones(n, bool)
    Xs, Us = [], []
    used_expert = 0
    u_max = np.asarray(venv.u_max, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*step\(\) called after the episode ended")
        for _ in range(venv.n_steps):
            o = np.asarray(obs, dtype=np.float64)
            x, m2, mem = policy.step_features(o, mem, None)
            u_exp, _ = expert.control(o, state=mem, episode_start=None)
            Xs.append(x[alive])
            Us.append(u_exp[alive])
            if beta >= 1.0:
                u = u_exp
            else:
                u = action_to_control(policy.act(x), policy.spec)
                if beta > 0:
                    pick = rng.random(n) < beta
                    used_expert += int(pick[alive].sum())
                    u = np.where(pick[:, None], u_exp, u)
            applied = np.clip(u, -u_max, u_max)
            mem = advance_memory(mem, o, applied, m2)
            obs, _, term, trunc, _ = venv.step(applied / u_max)
            alive &= ~(term | trunc)
            if not alive.any():
                break
    venv.close()
    X, U = np.concatenate(Xs), np.concatenate(Us)
    return X, U, {"samples": len(X), "expert_fraction": used_expert / max(len(X), 1) if beta < 1 else 1.0}


def dataset_samples(dataset, spec: FeatureSpec, dt: float | None = None):
    """DAgger's ``(X, U_expert, stats)`` from a Minari dataset (:mod:`train.datasets`: an id, a folder or
    a ``MinariDataset``) instead of rolling the expert: every step's features with the policy's own
    disturbance-estimate memory rebuilt from the episode's observations and applied actions (as
    :meth:`ImitationPolicy.predict` would have built it), labelled with the dataset's control
    ``u = a * u_max`` (``u_max`` of the dataset's metadata, else ``spec``'s). A ``.npz`` path raises
    ``ValueError`` (the former format)."""
    from train.datasets import load_transitions

    data = load_transitions(dataset)
    meta = data["metadata"]
    u_max = np.asarray(meta.get("u_max", spec.u_max), dtype=np.float64)
    dt = float(meta.get("dt", spec.dt) if dt is None else dt)
    obs = data["observations"].astype(np.float64)
    applied = np.clip(data["actions"], -1.0, 1.0) * u_max
    starts = np.flatnonzero(data["episode_starts"])
    ends = np.append(starts[1:], len(obs))
    policy = ImitationPolicy(None, spec, u_max_env=u_max, dt_env=dt, inference="sb3")
    Xs = []
    for a, b in zip(starts, ends):
        mem = policy.initial_state(1)
        for k in range(a, b):
            x, m2, mem = policy.step_features(obs[k : k + 1], mem, None)
            Xs.append(x)
            mem = advance_memory(mem, obs[k : k + 1], applied[k : k + 1], m2)
    X = np.concatenate(Xs).astype(np.float32)
    return X, applied, {"samples": len(X), "episodes": len(starts), "expert_fraction": 1.0,
                        "dataset_policy": meta.get("policy", "?")}


# -- training ---------------------------------------------------------------------------------------------
@dataclass
class TrainConfig:
    """Everything that defines a run (stored under ``config.json``'s ``args``)."""

    seed: int = 0
    iterations: int = 8
    envs_per_iteration: int = 128
    beta0: float = 0.5
    grad_steps: int = 3000
    final_grad_steps: int = 6000
    batch: int = 1024
    lr: float = 1e-3
    net_arch: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    power: float = 3.0
    scales: tuple[float, ...] = FEATURE_SCALES
    zeta_features: bool = True
    phase_feature: bool = True
    e0_norm_wide: float = 0.0
    teacher_kwargs: dict = field(default_factory=dict)
    env_kwargs: dict = field(default_factory=dict)
    max_samples: int = 1_500_000
    dataset: str = ""
    """A Minari dataset (train.datasets) whose episodes replace iteration 0's expert rollouts (DAgger's
    first labels; :func:`dataset_samples`); empty: roll the teacher."""
    eval_seeds: tuple[int, ...] = tuple(range(100, 120))
    save_dir: str = ""
    max_wall_minutes: float = 30.0
    progress_bar: bool = True
    torch_threads: int = 1
    extra: dict = field(default_factory=dict)
    overwrite: bool = False
    resume: bool = False
    run_dir: str = "runs"


#: The metrics of each learning-curve row (train.train's evaluations.csv columns).
CURVE_METRICS = ("success", "ise", "settling_time", "chatter_u1", "chatter_u2", "effort_l2_u1", "effort_l2_u2",
                 "peak_u2", "rms_after_T", "episode_return")


def _train_seeds(seed: int, iteration: int, n: int) -> list[int]:
    """Reset seeds of training rollouts: 10^6 + ..., disjoint from eval (100-199) and test (1000-1999)."""
    return [1_000_000 + 100_000 * seed + 1_000 * iteration + i for i in range(n)]


def _evaluate(policy, seeds, env_kwargs: dict | None = None) -> dict:
    from train.policies import aggregate, evaluate_control

    rows = evaluate_control(policy, seeds, env_kwargs=env_kwargs or None)
    return aggregate(rows)


def train(cfg: TrainConfig, log=print) -> dict:
    """Run DAgger (see the module docstring); returns the record (also written under ``save_dir``:
    an existing folder is refused unless ``cfg.overwrite``; ``cfg.resume``: continue the stopped run
    of ``save_dir`` after its last completed iteration)."""
    run_dir, run, ckpt = _start_run(cfg, log)  # refuses an existing save_dir first (without overwrite)
    import gymnasium as gym
    import torch

    import chained_env  # noqa: F401
    from baselines.implicit import ImplicitFixedTimeExpert

    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    start = time.time() - (ckpt["wall_s"] if ckpt else 0.0)
    env = gym.make("ChainedTracking-v0", **cfg.env_kwargs)
    spec = FeatureSpec.for_env(env, scales=tuple(cfg.scales), power=cfg.power, zeta_features=cfg.zeta_features,
                               phase_feature=cfg.phase_feature)
    expert = ImplicitFixedTimeExpert.for_env(env, **cfg.teacher_kwargs)  # the teacher (labels)
    spec = FeatureSpec(**{**asdict(spec), "Ts": float(expert.Ts)})
    model = make_model(spec, cfg.net_arch, cfg.seed, cfg.activation)
    policy = ImitationPolicy(model, spec, inference="sb3", name=Path(cfg.save_dir).name or "imitation")
    X_all = np.zeros((0, spec.dim), np.float32)
    Y_all = np.zeros((0, 2), np.float32)
    curve, best, best_state = [], None, None
    ekw = cfg.env_kwargs
    if ckpt is not None:
        teacher_eval, expert_eval = ckpt["teacher_eval"], ckpt["expert_eval"]
    else:
        teacher_eval = {"name": f"teacher: implicit {cfg.teacher_kwargs or '(default)'}", **_evaluate(expert, cfg.eval_seeds, ekw)}
        expert_eval = ({"name": "implicit (default)", **_evaluate(ImplicitFixedTimeExpert.for_env(env), cfg.eval_seeds, ekw)}
                       if cfg.teacher_kwargs else {**teacher_eval, "name": "implicit (default)"})
    log(f"teacher {cfg.teacher_kwargs or 'default'} on eval seeds: success {teacher_eval['success']:.0%}, "
        f"ISE {teacher_eval['ise']:.3g}; default expert: {expert_eval['success']:.0%}, ISE {expert_eval['ise']:.3g}")
    grad_total = 0
    env_steps = 0
    first = 0
    if ckpt is not None:  # the loop as it was after the checkpoint's iteration
        model.actor.load_state_dict(ckpt["actor"])
        model.actor_target.load_state_dict(ckpt["actor_target"])
        X_all, Y_all, curve, best_state = ckpt["X_all"], ckpt["Y_all"], ckpt["curve"], ckpt["best_state"]
        best = (tuple(ckpt["best_key"]), ckpt["best_row"])
        grad_total, env_steps, first = ckpt["grad_steps"], ckpt["env_steps"], ckpt["iteration"] + 1
        rng.bit_generator.state = ckpt["rng"]
        durable.set_rng_state(ckpt["global_rng"])
        log(f"resumed after iteration {ckpt['iteration']} ({env_steps} labelled steps)")
    for it in range(first, cfg.iterations + 1):
        if time.time() - start > 60 * cfg.max_wall_minutes:
            log(f"wall-time limit reached before iteration {it}")
            break
        beta = 1.0 if it == 0 else cfg.beta0 ** it
        policy._actor = None  # act through torch while training
        seeds = _train_seeds(cfg.seed, it, cfg.envs_per_iteration)
        if it == 0 and cfg.dataset:  # the first labels from a dataset (its actions are the labels)
            X, U, st = dataset_samples(cfg.dataset, spec)
        else:
            X, U, st = collect(policy, expert, seeds, beta, rng, env_kwargs=ekw)
        if cfg.e0_norm_wide > 0:  # a share of wider starts (curriculum lever)
            Xw, Uw, _ = collect(policy, expert, [s + 500 for s in seeds[: cfg.envs_per_iteration // 4]], beta, rng,
                                env_kwargs=ekw, e0_norm=(0.01, cfg.e0_norm_wide))
            X, U = np.concatenate([X, Xw]), np.concatenate([U, Uw])
        env_steps += len(X)
        X_all = np.concatenate([X_all, X])
        Y_all = np.concatenate([Y_all, control_to_target(U, spec).astype(np.float32)])
        if len(X_all) > cfg.max_samples:
            keep = rng.choice(len(X_all), cfg.max_samples, replace=False)
            X_all, Y_all = X_all[keep], Y_all[keep]
        steps = cfg.final_grad_steps if it == cfg.iterations else cfg.grad_steps
        lr = cfg.lr if it < cfg.iterations else cfg.lr * 0.3
        loss = fit(model, X_all, Y_all, steps, cfg.batch, lr, rng)
        grad_total += steps
        from train.inference import numpy_actor

        policy._actor = numpy_actor(model)
        ev = _evaluate(policy, cfg.eval_seeds, ekw)
        # (the columns of train.train's evaluations.csv first, so train.plot_curves reads it; then DAgger's own)
        row = {"timesteps": env_steps, "wall_s": round(time.time() - start, 1),
               **{k: ev[k] for k in CURVE_METRICS}, "terminated": ev["terminated"],
               "iteration": it, "beta": beta, "env_steps": env_steps, "dataset": len(X_all), "grad_steps": grad_total,
               "train_loss": loss}
        curve.append(row)
        log(f"it {it}: beta {beta:.3f} data {len(X_all)} loss {loss:.3g} | eval success {ev['success']:.0%} "
            f"ISE {ev['ise']:.3g} RMS>T {ev['rms_after_T']:.2g} term {ev['terminated']:.0%} ({row['wall_s']:.0f} s)")
        key = (ev["success"], -ev["ise"] if np.isfinite(ev["ise"]) else -np.inf)
        if best is None or key > best[0]:
            best = (key, row)
            best_state = {k: v.detach().clone() for k, v in model.actor.state_dict().items()}
        if run_dir is not None:
            _checkpoint(run_dir, {
                "iteration": it, "actor": model.actor.state_dict(), "actor_target": model.actor_target.state_dict(),
                "X_all": X_all, "Y_all": Y_all, "curve": curve, "best_key": best[0], "best_row": best[1],
                "best_state": best_state, "grad_steps": grad_total, "env_steps": env_steps,
                "rng": rng.bit_generator.state, "global_rng": durable.rng_state(), "wall_s": time.time() - start,
                "teacher_eval": teacher_eval, "expert_eval": expert_eval})
    model.actor.load_state_dict(best_state)
    model.actor_target.load_state_dict(best_state)
    record = {"curve": curve, "best": best[1], "expert_eval": expert_eval, "teacher_eval": teacher_eval, "spec": spec, "model": model,
              "wall_time_s": time.time() - start, "env_steps": env_steps, "grad_steps": grad_total}
    if cfg.save_dir:
        if run["resumes"]:
            record["resumed"] = run["resumes"]
        save(record, cfg, command=run["command"])
        run["status"] = "done"
        durable.write_record(run_dir, run)
        shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)  # (only needed to resume; the data set is large)
    return record


#: TrainConfig fields a resumed run may change (the others must be the stopped run's).
RESUME_MAY_DIFFER = ("overwrite", "resume", "run_dir", "max_wall_minutes", "progress_bar", "torch_threads", "save_dir")


def _jsonable(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg), default=list))


def _start_run(cfg: TrainConfig, log) -> tuple[Path | None, dict | None, dict | None]:
    """``(run folder, run record, last checkpoint's state or None)`` of a run that saves to
    ``cfg.save_dir`` (``(None, None, None)`` without one): the stopped run with ``cfg.resume``, else a
    new one. Refuses an existing ``save_dir`` without ``cfg.overwrite`` before anything is done."""
    if not cfg.save_dir:
        if cfg.resume:
            raise ValueError("--resume needs the --save-dir of the stopped run")
        return None, None, None
    save_dir = Path(cfg.save_dir)
    command = shlex.join(["python", "-m", "train.imitation", *sys.argv[1:]])
    found = None
    if cfg.resume:
        found, _ = durable.find_stopped_run(cfg.run_dir, save_dir, "train.imitation")
        if found is None and save_dir.exists() and durable.find_stopped_run(cfg.run_dir, save_dir, "train.imitation",
                                                                            status="done")[0] is not None:
            raise durable.FolderExistsError(f"{save_dir} is complete: nothing to resume (pass --overwrite without "
                                            "--resume to train it again)")
        if found is None:
            log(f"--resume: no stopped run of {save_dir} under {cfg.run_dir}: starting from scratch")
    durable.refuse_existing(save_dir, cfg.overwrite)
    durable.remove_stale_partials(save_dir, log)
    if found is not None:
        run = durable.read_record(found)
        now = _jsonable(cfg)
        diff = [f"{k}={run['args'].get(k)!r} (this command: {v!r})" for k, v in now.items()
                if k not in RESUME_MAY_DIFFER and run["args"].get(k, v) != v]
        if diff:
            raise ValueError(f"--resume: the stopped run {found} was started with " + "; ".join(diff))
        states = sorted((int(p.name.split("_")[1]), p) for p in (found / "checkpoints").glob("iter_*")
                        if (p / "state.pkl").is_file())
        ckpt = durable.load_pickle(states[-1][1] / "state.pkl") if states else None
        run["resumes"].append({"command": command, "at": time.strftime("%Y-%m-%dT%H:%M:%S"),
                               "after_iteration": ckpt["iteration"] if ckpt else None})
        log(f"--resume: {found}, " + (f"after iteration {ckpt['iteration']}" if ckpt else "no iteration completed: from the start"))
        run_dir = found
    else:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = Path(cfg.run_dir) / f"imitation__{save_dir.name}__s{cfg.seed}__{stamp}"
        k = 1
        while run_dir.exists():  # two runs started in the same second keep their own folders
            k += 1
            run_dir = Path(cfg.run_dir) / f"imitation__{save_dir.name}__s{cfg.seed}__{stamp}-{k}"
        run = {"kind": "train.imitation", "run_name": run_dir.name, "run_dir": str(run_dir), "save_dir": str(save_dir),
               "save_dir_given": True, "command": command, "args": _jsonable(cfg),
               "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "resumes": []}
        ckpt = None
    run.update(status="training", pid=os.getpid())
    durable.write_record(run_dir, run)
    return run_dir, run, ckpt


def _checkpoint(run_dir: Path, state: dict) -> None:
    """Commit the loop state after a DAgger iteration (``checkpoints/iter_<k>/state.pkl``; older ones removed)."""
    ck = Path(run_dir) / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    name = f"iter_{state['iteration']}"
    tmp = ck / f".{name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    durable.dump_pickle(tmp / "state.pkl", state)
    durable.commit_dir(tmp, ck / name)
    for old in ck.glob("iter_*"):
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    durable.fault_point("iteration")


def _versions() -> dict:
    import gymnasium
    import stable_baselines3
    import torch

    return {"python": sys.version.split()[0], "numpy": np.__version__, "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__, "gymnasium": gymnasium.__version__}


def save(record: dict, cfg: TrainConfig, command: str | None = None) -> Path:
    """Write the model folder: ``model.zip``, ``config.json``, ``evaluations.csv``, ``eval.json``, ``README.md``.

    The files go to ``.<name>.partial-<pid>`` beside it, renamed to ``cfg.save_dir`` when complete
    (:func:`train.durable.publish`; an existing folder is refused unless ``cfg.overwrite``, and then
    replaced by that rename)."""
    from train.policies import SCHEMA

    final = Path(cfg.save_dir)
    durable.refuse_existing(final, cfg.overwrite)
    folder = durable.partial_path(final)
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    spec: FeatureSpec = record["spec"]
    record["model"].save(folder / "model.zip")
    durable.fault_point("final_save")
    args = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()}
    args["save_dir"] = str(final)
    config = {
        "schema": SCHEMA, "name": final.name, "env_id": "ChainedTracking-v0", "env_kwargs": dict(cfg.env_kwargs), "algo": "td3",
        "mode": "direct", "model_file": "model.zip", "u_max": list(spec.u_max), "obs_high": list(spec.obs_high),
        "observation": {"wrapper": "raw", "scales": []},
        "action": {"power": spec.power},
        "normalize": {"obs": False, "file": None}, "residual": None,
        "loader": "imitation",
        "imitation": {"method": "DAgger from the implicit expert (behaviour cloning, learner-visited states)",
                      "teacher": "implicit", "teacher_kwargs": dict(cfg.teacher_kwargs),
                      "features": feature_names(spec), "spec": {k: (list(v) if isinstance(v, tuple) else v)
                                                                for k, v in asdict(spec).items()},
                      "memory": "one-step disturbance estimate (baselines.implicit.MEMORY_FIELDS layout)"},
        "args": args,
        "command": command or shlex.join(["python", "-m", "train.imitation", *sys.argv[1:]]),
        "seed": cfg.seed, "total_timesteps": record["env_steps"], "grad_steps": record["grad_steps"],
        "wall_time_s": round(record["wall_time_s"], 1), "versions": _versions(),
        "selected": "best DAgger iteration on eval_seeds (success rate, then ISE)",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    if record.get("resumed"):
        config["resumed"] = record["resumed"]
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    with open(folder / "evaluations.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(record["curve"][0]))
        w.writeheader()
        w.writerows(record["curve"])
    ev = {"eval_seeds": list(cfg.eval_seeds), "expert": record["expert_eval"], "teacher": record["teacher_eval"],
          "best": record["best"], "curve": record["curve"]}  # (no "test": a replaced folder's belonged to its model)
    (folder / "eval.json").write_text(json.dumps(ev, indent=2, default=float) + "\n")
    (folder / "README.md").write_text(card(folder, name=final.name))
    return durable.publish(folder, final, overwrite=cfg.overwrite)


# -- loading ----------------------------------------------------------------------------------------------
def load_imitation_policy(path, env: Any = None, device: str = "cpu", inference: str = "float64", model: Any = None,
                          **_: Any) -> ImitationPolicy:
    """A model folder written by :func:`save` as an :class:`ImitationPolicy` acting in ``env``
    (``None``: the training env). ``train.policies.load_policy`` dispatches here for
    ``"loader": "imitation"``; ``model``: the folder's TD3 model already loaded (``None``: load it).
    The zip is a pickle: load only folders you trust."""
    from baselines.policy import env_facts
    from train.registry import load_sb3

    path = Path(path)
    config = json.loads((path / "config.json").read_text())
    spec = FeatureSpec.from_dict(config["imitation"]["spec"])
    if model is None:
        model = load_sb3("td3", path / config["model_file"], device)
    if env is None:
        u_max, dt = spec.u_max, spec.dt
    else:
        facts = env_facts(env)
        u_max, dt = facts.u_max, facts.dt
    return ImitationPolicy(model, spec, u_max, dt, inference=inference, name=config["name"], config=config)


# -- the model card ---------------------------------------------------------------------------------------
def card(folder, name: str | None = None) -> str:
    """The model card of an imitation model folder (from ``config.json`` and ``eval.json``);
    ``name``: the folder's name under ``models/`` (default its own; :func:`save` writes the card
    while the folder still has its temporary name)."""
    folder = Path(folder)
    cfg = json.loads((folder / "config.json").read_text())
    ev = json.loads((folder / "eval.json").read_text()) if (folder / "eval.json").is_file() else {}
    rel = f"models/{name or folder.name}"
    im = cfg["imitation"]
    a = cfg.get("args", {})
    out = [
        f"# {cfg['name']}", "",
        "<!-- generated by `python -m train.model_card models/*` from config.json and eval.json: do not edit -->", "",
        ("A **direct** policy (no expert at run time) trained by **DAgger** from the implicit fixed-time expert "
         f"(teacher options {im.get('teacher_kwargs') or 'default'}; `train.imitation`): a TD3 actor (deterministic MLP) trained by supervised learning on the expert's "
         "controls at the states the learner visits. The network alone maps its features to the control; "
         "the features include the policy's own one-step disturbance estimate, computed from its observations "
         "and its previous applied action (memory through `predict`'s `state`)."), "",
        f"- env: `{cfg['env_id']}` (dt = {im['spec']['dt']} s, u_max = {tuple(cfg['u_max'])})",
        "- role in `python -m train.compare`: learned direct",
        (f"- training: the teacher's rollouts then {a.get('iterations', '?')} DAgger iterations, "
         f"{a.get('envs_per_iteration', '?')} episodes each, "
         f"{cfg.get('total_timesteps', '?')} labelled env steps, {cfg.get('grad_steps', '?')} gradient steps, seed "
         f"{cfg.get('seed', '?')}, {cfg.get('wall_time_s', float('nan')) / 60:.1f} min wall"),
        f"- network: MLP {a.get('net_arch')} ({a.get('activation')}), tanh output, env action = sign(a)|a|^{im['spec']['power']:g}",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in cfg.get("versions", {}).items()), "",
        "## Training command", "", "```bash", cfg.get("command", "?"), "```", "",
        "## Features", "",
        f"{len(im['features'])} input features, in order: " + ", ".join(f"`{f}`" for f in im["features"]) + ".", "",
        "## Load it", "",
        "```python", "import gymnasium as gym", "import chained_env", "from train.policies import load_policy", "",
        f"env = gym.make({cfg['env_id']!r})",
        f"policy = load_policy({rel!r}, env)        # a train.imitation.ImitationPolicy",
        "obs, _ = env.reset(seed=1000)",
        "state, start, done = None, True, False",
        "while not done:  # state: the policy's own disturbance-estimate memory",
        "    action, state = policy.predict(obs, state, episode_start=start, deterministic=True)",
        "    obs, reward, terminated, truncated, info = env.step(action)",
        "    start, done = False, terminated or truncated",
        "```", "",
        (f"The network itself is a plain SB3 model (`TD3.load({rel + '/model.zip'!r})`); its input is "
         "`train.imitation.features(...)`, not the env's observation: SB3's `Unexpected observation shape (9,) "
         f"for Box environment, please use ({len(im['features'])},)` means the raw observation went in. "
         f"`python -m train.policies show {rel}` prints what this folder expects."), "",
        f"In a comparison: `python -m train.compare --policies implicit {rel}`.", "",
    ]
    best = ev.get("best")
    if best:
        out += ["## Selection", "", (f"Shipped: DAgger iteration {best['iteration']} (the best on the evaluation seeds "
                f"{ev.get('eval_seeds', [None])[0]}-{ev.get('eval_seeds', [None])[-1]}: success {best['success']:.0%}, "
                f"ISE {best['ise']:.3g}; expert there: {ev['expert']['success']:.0%}, ISE {ev['expert']['ise']:.3g})."), ""]
    test = ev.get("test")
    if test:
        from train.model_card import _TEST_COLS

        seeds = test.get("seeds", [])
        out += ["## Test results", "",
                (f"`{test.get('env_id', cfg['env_id'])}`, {len(seeds)} test seeds ({seeds[0]}-{seeds[-1]}), deterministic; "
                 "mean over episodes, median settling time. Regenerate with "
                 f"`python -m train.policies implicit {rel} --seeds $(seq 1000 1019) --write-eval`."), "",
                "| " + " | ".join(h for _, h, _ in _TEST_COLS) + " |", "|" + "---|" * len(_TEST_COLS),
                "| " + " | ".join(f.format(test[k]) if k in test else "-" for k, _, f in _TEST_COLS) + " |", ""]
    return "\n".join(out)


# -- command line -----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["report"]:
        r = argparse.ArgumentParser(prog="python -m train.imitation report", description="seed-level IQM and CIs, learning curves")
        r.add_argument("folders", nargs="+")
        r.add_argument("--md", default=None)
        r.add_argument("--png", default=None)
        ra = r.parse_args(argv[1:])
        md = seed_report(ra.folders, ra.md, ra.png)
        print(md)
        return {"report": md}
    if argv[:1] == ["teachers"]:
        r = argparse.ArgumentParser(prog="python -m train.imitation teachers",
                                    description="the implicit expert's variants (teachers, and without memory) on some seeds")
        r.add_argument("--seeds", type=int, nargs="+", default=list(range(100, 120)))
        ra = r.parse_args(argv[1:])
        md = teachers_table(ra.seeds)
        print(md)
        return {"teachers": md}
    p = argparse.ArgumentParser(prog="python -m train.imitation", description="DAgger from the implicit expert: a direct policy")
    d = TrainConfig()
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--iterations", type=int, default=d.iterations, help="DAgger iterations after the expert's (0)")
    p.add_argument("--envs-per-iteration", type=int, default=d.envs_per_iteration, help="episodes rolled per iteration")
    p.add_argument("--beta0", type=float, default=d.beta0, help="expert mixing beta_i = beta0^i")
    p.add_argument("--grad-steps", type=int, default=d.grad_steps)
    p.add_argument("--final-grad-steps", type=int, default=d.final_grad_steps)
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--net-arch", type=int, nargs="+", default=list(d.net_arch))
    p.add_argument("--activation", choices=("relu", "tanh"), default=d.activation)
    p.add_argument("--power", type=float, default=d.power)
    p.add_argument("--scales", type=float, nargs="+", default=list(d.scales))
    p.add_argument("--no-zeta-features", action="store_true")
    p.add_argument("--no-phase-feature", action="store_true")
    p.add_argument("--e0-norm-wide", type=float, default=0.0, help="> 0: a quarter more episodes with |e0| up to this")
    p.add_argument("--teacher-kwargs", default="{}",
                   help='ImplicitFixedTimeExpert keywords of the teacher, JSON (e.g. \'{"first_stage": "closed"}\')')
    p.add_argument("--max-samples", type=int, default=d.max_samples)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=list(d.eval_seeds))
    p.add_argument("--save-dir", default="")
    p.add_argument("--dataset", default=d.dataset,
                   help="a Minari dataset (id or folder, python -m train.datasets) whose episodes give iteration 0's "
                        "labels instead of the teacher's rollouts")
    p.add_argument("--max-wall-minutes", type=float, default=d.max_wall_minutes)
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --save-dir (only when the new folder is complete); without it an existing folder is refused")
    p.add_argument("--resume", action="store_true",
                   help="continue the stopped run of --save-dir from its last completed DAgger iteration (none: start from scratch)")
    p.add_argument("--run-dir", default=d.run_dir, help="parent folder of the run's checkpoints (runs/imitation__<name>__s<seed>__<stamp>)")
    p.add_argument("--allow-held-out", action="store_true",
                   help="collect on an env that is a held-out scenario of the suite (chained_env.scenarios.HELD_OUT); "
                        "without it such an env is refused")
    a = p.parse_args(argv)
    starts = [{}] + ([{"e0_norm": (0.01, a.e0_norm_wide)}] if a.e0_norm_wide > 0 else [])
    for extra in starts:  # the envs it collects on: the training env, and its wider starts
        check_split(env_id="ChainedTracking-v0", env_kwargs={**d.env_kwargs, **extra}, allow_held_out=a.allow_held_out,
                    command="python -m train.imitation")
    cfg = TrainConfig(seed=a.seed, iterations=a.iterations, envs_per_iteration=a.envs_per_iteration, beta0=a.beta0,
                      grad_steps=a.grad_steps, final_grad_steps=a.final_grad_steps, batch=a.batch, lr=a.lr,
                      net_arch=tuple(a.net_arch), activation=a.activation, power=a.power, scales=tuple(a.scales),
                      zeta_features=not a.no_zeta_features, phase_feature=not a.no_phase_feature,
                      e0_norm_wide=a.e0_norm_wide, teacher_kwargs=json.loads(a.teacher_kwargs), max_samples=a.max_samples, eval_seeds=tuple(a.eval_seeds),
                      save_dir=a.save_dir, max_wall_minutes=a.max_wall_minutes, overwrite=a.overwrite, resume=a.resume,
                      run_dir=a.run_dir, dataset=a.dataset)
    rec = train(cfg)
    return {"best": rec["best"], "curve": rec["curve"]}



# -- seed-level results and learning curves ---------------------------------------------------------------
def seed_report(folders, out_md: str | None = None, out_png: str | None = None, metrics=("success", "ise", "rms_after_T")) -> str:
    """IQM and 95% bootstrap CI across training seeds of each metric of the models' ``eval.json``
    ``"test"`` (written by ``python -m train.policies ... --write-eval``), the expert's beside them;
    optionally the learning curves (success and ISE on the evaluation seeds per DAgger iteration)."""
    from train.evaluate import bootstrap_ci, iqm

    folders = [Path(f) for f in folders]
    evs = [json.loads((f / "eval.json").read_text()) for f in folders]
    missing = [str(f) for f, e in zip(folders, evs) if "test" not in e]
    if missing:
        raise ValueError(f"no test results in {missing}: run python -m train.policies ... --write-eval first")
    lines = ["| metric | per seed | mean | IQM | 95% bootstrap CI (mean over seeds) | min | max |", "|---|---|---|---|---|---|---|"]
    for m in metrics:
        v = np.array([e["test"][m] for e in evs], dtype=np.float64)
        lo, hi = bootstrap_ci(v)
        fmt = "{:.0%}" if m == "success" else "{:.3g}"
        lines.append(f"| {m} | " + ", ".join(fmt.format(x) for x in v) + f" | {fmt.format(v.mean())} | {fmt.format(iqm(v))} | "
                     f"[{fmt.format(lo)}, {fmt.format(hi)}] | {fmt.format(v.min())} | {fmt.format(v.max())} |")
    md = "\n".join(lines)
    if out_md:
        Path(out_md).write_text(md + "\n")
    if out_png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
        for f, e in zip(folders, evs):
            c = e["curve"]
            x = [r["env_steps"] for r in c]
            axes[0].plot(x, [100 * r["success"] for r in c], "o-", label=f.name)
            axes[1].semilogy(x, [r["ise"] for r in c], "o-", label=f.name)
            axes[2].semilogy(x, [r["rms_after_T"] for r in c], "o-", label=f.name)
        ex, te = evs[0]["expert"], evs[0].get("teacher", evs[0]["expert"])
        for ax, k in zip(axes, ("success", "ise", "rms_after_T")):
            scale = 100 if k == "success" else 1
            ax.axhline(scale * ex[k], color="k", ls="--", lw=1, label="implicit expert (default)")
            if te.get("ise") != ex.get("ise"):
                ax.axhline(scale * te[k], color="0.5", ls=":", lw=1.5, label="teacher")
            ax.set_xlabel("labelled env steps")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("success on eval seeds [%]")
        axes[0].set_ylim(-5, 105)
        axes[1].set_ylabel("ISE (eval seeds)")
        axes[2].set_ylabel("RMS error after T (eval seeds)")
        axes[2].legend(fontsize=7)
        fig.suptitle(f"DAgger learning curves, evaluation seeds {evs[0]['eval_seeds'][0]}-{evs[0]['eval_seeds'][-1]}")
        fig.tight_layout()
        fig.savefig(out_png, dpi=110)
        plt.close(fig)
    return md


#: The implicit expert's variants :func:`teachers_table` compares (keywords of ImplicitFixedTimeExpert).
TEACHERS = ({}, {"estimate": False}, {"first_stage": "closed"}, {"extrapolate_d2": False})


def teachers_table(seeds) -> str:
    """Success, ISE and RMS after T of the implicit expert's variants on ``ChainedTracking-v0`` seeds:
    the default, without memory (``estimate=False``: what a memoryless policy of the observation
    could at best copy), and the candidate teachers."""
    import gymnasium as gym

    import chained_env  # noqa: F401
    from baselines.implicit import ImplicitFixedTimeExpert

    env = gym.make("ChainedTracking-v0")
    lines = ["| implicit expert keywords | success | ISE | RMS after T | peak u2 | TV rate u2 [1/s] |", "|---|---|---|---|---|---|"]
    for kw in TEACHERS:
        a = _evaluate(ImplicitFixedTimeExpert.for_env(env, **kw), seeds)
        lines.append(f"| {json.dumps(kw) if kw else '(default)'} | {a['success']:.0%} | {a['ise']:.3g} | {a['rms_after_T']:.2g} | "
                     f"{a['peak_u2']:.3g} | {a['tv_rate_u2']:.3g} |")
    return "\n".join(lines)


if __name__ == "__main__":
    durable.exit_on_refusal(main)
