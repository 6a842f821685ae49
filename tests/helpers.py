"""Small shared helpers for the tests (batched closed-loop rollouts on the native vector env)."""

from __future__ import annotations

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
