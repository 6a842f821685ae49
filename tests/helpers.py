"""Small shared helpers for the tests (batched closed-loop rollouts on the native vector env)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from chained_env.metrics import in_band, settling_time
from chained_env.rollout import run_episodes
from chained_env.vector_env import ChainedTrackingVectorEnv


def batched_rollout(policy, n: int, seed: int = 0, options: dict | None = None, preset: str = "default", **kwargs):
    """Run ``n`` envs of ``preset`` (plus env ``kwargs``) to the end of their episodes with a batched policy.

    :return: dict with ``t (n_steps+1,)``, ``e (n, n_steps+1, 4)``, ``u (n, n_steps, 2)``,
        ``rewards (n, n_steps)``, ``terminated (n,)``, ``reason (n,)`` (NaN after an episode's end).
    """
    env = ChainedTrackingVectorEnv(n, preset=preset, autoreset_mode="Disabled", **kwargs)
    run = run_episodes(policy, env, seed=seed, options=options, record=("e", "u", "rewards"))
    t = np.arange(env.n_steps + 1) * env.dt
    return {"t": t, "e": run.e, "u": run.u, "rewards": run.rewards, "terminated": run.terminated,
            "reason": run.termination_reason, "env": env}


def assert_batched_equals_row_by_row(cls, steps: int, check_states: bool = False, **kwargs):
    """A batched policy ``cls.for_env(env, **kwargs)`` on 3 envs gives, for ``steps`` steps, each row's
    action (and, with ``check_states``, its memory) as the same policy predicting that row alone.
    Returns ``(policy, env, obs, state)`` after the last step, the env still open."""
    env = gym.make_vec("ChainedTracking-v0", num_envs=3, vectorization_mode="vector_entry_point", autoreset_mode="Disabled")
    pol = cls.for_env(env, **kwargs)
    obs, _ = env.reset(seed=5)
    state, start = None, np.ones(3, dtype=bool)
    rows = [None] * 3
    for _ in range(steps):
        a, state = pol.predict(obs, state, start)
        for i in range(3):
            ai, rows[i] = pol.predict(obs[i : i + 1], rows[i], start[i : i + 1])
            assert np.array_equal(ai[0], a[i])
            if check_states:
                assert np.array_equal(rows[i][0], state[i])
        start = np.zeros(3, dtype=bool)
        obs, *_ = env.step(a)
    return pol, env, obs, state


def settle_time(t: np.ndarray, e: np.ndarray, eps) -> np.ndarray:
    """Per run ``e[i] (steps+1, k)``: :func:`chained_env.metrics.settling_time` in the band ``eps``."""
    return np.array([settling_time(t, in_band(ei, eps)) for ei in e])


def run_python(code: str, cwd=None, env: dict | None = None, timeout: float = 600) -> str:
    """``code`` run in a fresh Python process (what it imports then depends on nothing run before,
    e.g. whether ``torch._dynamo`` or numba's cache was loaded); its stdout, after checking that it
    exited with 0 (else the tail of its stderr). ``env`` adds to the environment."""
    import os
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, cwd=cwd,
                         timeout=timeout, env=None if env is None else {**os.environ, **env})
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout
