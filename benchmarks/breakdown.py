"""Where a vector-env step's time goes: ``python -m benchmarks.breakdown [--n 4096] [--steps 300]``.

Steps ``ChainedTracking-v0`` as a vector env of ``n`` envs with pre-sampled random actions (as
``benchmarks.run`` does) and times, inside the same steps, the parts of ``TrackingCore``: the
compiled kernel (``_run_kernel``), the resets of the envs that ended (``reset_rows``), the returned
outputs (``_outputs``, of which ``termination_reason``: ``_reason_array``) and the vector env's
info masks (``_with_masks``); "rest" is the step's time minus those. Medians over ``--repeats`` runs
of ``--steps`` steps, in us per step. The timers add about 1 us per part and step.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time

import gymnasium as gym

import chained_env  # noqa: F401  (registers the env ids)
from chained_env.core import TrackingCore
from chained_env.vector_env import ChainedTrackingVectorEnv

PARTS = (
    (TrackingCore, "_run_kernel", "kernel"),
    (TrackingCore, "reset_rows", "resets"),
    (TrackingCore, "_outputs", "outputs"),
    (TrackingCore, "_reason_array", "termination_reason"),
    (ChainedTrackingVectorEnv, "_with_masks", "info masks"),
)


def breakdown(n: int = 4096, steps: int = 300, repeats: int = 3) -> dict[str, float]:
    """Median us per step of each part (see the module docstring), ``total`` and ``rest``."""
    acc: dict[str, float] = collections.defaultdict(float)
    originals = []
    for cls, name, label in PARTS:
        f = getattr(cls, name)
        originals.append((cls, name, f))

        def timed(*a, _f=f, _label=label, **k):
            t = time.perf_counter()
            try:
                return _f(*a, **k)
            finally:
                acc[_label] += time.perf_counter() - t

        setattr(cls, name, timed)
    try:
        env = gym.make_vec("ChainedTracking-v0", num_envs=n, vectorization_mode="vector_entry_point")
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(steps)]
        env.reset(seed=0)
        for a in actions[:20]:  # (compiles or loads the kernels)
            env.step(a)
        runs: dict[str, list[float]] = collections.defaultdict(list)
        for _ in range(repeats):
            env.reset(seed=0)
            acc.clear()
            t = time.perf_counter()
            for a in actions:
                env.step(a)
            total = time.perf_counter() - t
            for label, v in acc.items():
                runs[label].append(v / steps * 1e6)
            runs["total"].append(total / steps * 1e6)
            own = acc["kernel"] + acc["resets"] + acc["outputs"] + acc["info masks"]  # (outputs include the reason)
            runs["rest"].append((total - own) / steps * 1e6)
        env.close()
    finally:
        for cls, name, f in originals:
            setattr(cls, name, f)
    return {k: statistics.median(v) for k, v in runs.items()}


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4096, help="envs")
    ap.add_argument("--steps", type=int, default=300, help="steps per repeat")
    ap.add_argument("--repeats", type=int, default=3, help="repeats (medians are printed)")
    args = ap.parse_args(argv)
    res = breakdown(args.n, args.steps, args.repeats)
    order = ["total", "kernel", "resets", "outputs", "termination_reason", "info masks", "rest"]
    for k in order:
        if k in res:
            print(f"{k:>20}: {res[k]:7.1f} us per step" + ("  (part of outputs)" if k == "termination_reason" else ""))
    return res


if __name__ == "__main__":
    main()
