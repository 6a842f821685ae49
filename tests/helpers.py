"""Small shared helpers for the tests (batched closed-loop rollouts on the native vector env)."""

from __future__ import annotations

import numpy as np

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
    """Last exit time from the band ``|e_i| <= eps_i`` (all i), per run; ``inf`` if outside at the end."""
    inside = np.all(np.abs(e) <= np.asarray(eps), axis=-1)  # (n, steps+1)
    out = ~inside
    last_out = np.where(out.any(axis=-1), out.shape[-1] - 1 - np.argmax(out[..., ::-1], axis=-1), -1)
    ts = np.where(last_out < 0, 0.0, t[np.minimum(last_out + 1, len(t) - 1)])
    return np.where(out[..., -1], np.inf, ts)
