"""Small shared helpers for the tests (batched closed-loop rollouts on the native vector env)."""

from __future__ import annotations

import numpy as np

from chained_env.metrics import in_band, settling_time
from chained_env.vector_env import ChainedTrackingVectorEnv


def batched_rollout(policy, n: int, seed: int = 0, options: dict | None = None, preset: str = "default", **kwargs):
    """Run ``n`` envs to the end of their episodes (no autoreset) with a batched policy.

    :return: dict with ``t (n_steps+1,)``, ``e (n, n_steps+1, 4)``, ``u (n, n_steps, 2)``,
        ``rewards (n, n_steps)``, ``terminated (n,)``, ``reason (n,)`` (arrays after termination
        are padded with NaN).
    """
    env = ChainedTrackingVectorEnv(n, preset=preset, autoreset_mode="Disabled", **kwargs)
    obs, info = env.reset(seed=seed, options=options)
    steps = env.n_steps
    e = np.full((n, steps + 1, 4), np.nan)
    u = np.full((n, steps, 2), np.nan)
    rew = np.zeros((n, steps))
    e[:, 0] = info["e"]
    alive = np.ones(n, dtype=bool)
    terminated = np.zeros(n, dtype=bool)
    reason = np.full(n, None, dtype=object)
    state, start = None, np.ones(n, dtype=bool)
    for k in range(steps):
        action, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
        start = np.zeros(n, dtype=bool)
        obs, r, term, trunc, info = env.step(action)
        e[alive, k + 1] = info["e"][alive]
        u[alive, k] = info["u"][alive]
        rew[alive, k] = r[alive]
        new_term = alive & term
        terminated |= new_term
        reason[new_term] = info["termination_reason"][new_term]
        alive &= ~(term | trunc)
        if not alive.any():
            break
    t = np.arange(steps + 1) * env.dt
    return {"t": t, "e": e, "u": u, "rewards": rew, "terminated": terminated, "reason": reason, "env": env}


def settle_time(t: np.ndarray, e: np.ndarray, eps) -> np.ndarray:
    """Per run ``e[i] (steps+1, k)``: :func:`chained_env.metrics.settling_time` in the band ``eps``."""
    return np.array([settling_time(t, in_band(ei, eps)) for ei in e])
