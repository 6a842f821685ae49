"""Reference trajectories of the experts, for checking a rewrite of the laws bit for bit.

``python -m tests.expert_trajectories write OUT.npz`` records the actions (and memories) of the
implicit and explicit experts in closed loop: the scalar env (several seeds, full episodes), the
vector env (N = 64, NextStep autoreset, full episodes), the paper scenario (``ChainedTrackingPaper-v0``
and the unsaturated ``dt_map`` rollout at two periods, with and without the reference object), the
env with the suite's observation noise (Kalman observer), and ``control`` on random observation
batches (large values, both sides of ``Ts``). ``python -m tests.expert_trajectories compare A.npz B.npz``
checks that every array is bitwise equal. Issue 16 saved one from main before the experts were
rewritten on records and compiled whole (the arrays are machine-specific: libm's last bits).
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import chained_env  # noqa: F401  (registers the ids)
from baselines import FixedTimeExpert, ImplicitFixedTimeExpert
from chained_env.vector_env import ChainedTrackingVectorEnv

NOISE = (1e-3, 5e-3, 5e-3, 1e-2)

IMPLICIT = {
    "implicit_default": {},
    "implicit_literal": {"first_stage": "literal"},
    "implicit_closed": {"first_stage": "closed"},
    "implicit_legacy": {"first_stage": "literal", "observer": "one_step"},
    "implicit_no_estimate": {"estimate": False},
    "implicit_no_extrap": {"extrapolate_d2": False},
    "implicit_not_sat_aware": {"saturation_aware": False},
    "implicit_u2first": {"u2_first": 0.5, "first_stage": "cancel"},
    "implicit_no_ref": {"reference": None},
}
EXPLICIT = {
    "fixed_time": {},
    "fixed_time_literal": {"paper_literal": True},
    "fixed_time_zeta4": {"exact_zeta4": True},
    "fixed_time_k2": {"k2_scales_with_speed": False},
}


def _make(cls, env, kw, backend):
    return cls.for_env(env, backend=backend, **kw)


def _variants(noisy):
    """``(expert class, name, keywords)`` of every expert variant run (the explicit law without noise only)."""
    variants = [(ImplicitFixedTimeExpert, k, v) for k, v in IMPLICIT.items()]
    if not noisy:
        variants += [(FixedTimeExpert, k, v) for k, v in EXPLICIT.items()]
    return variants


def _scalar_runs(out, backend, seeds=(0, 1, 2)):
    for noisy in (False, True):
        env_kw = {"obs_noise": NOISE} if noisy else {}
        for cls, name, kw in _variants(noisy):
            env = gym.make("ChainedTracking-v0", **env_kw)
            pol = _make(cls, env, kw, backend)
            for seed in seeds:
                obs, _ = env.reset(seed=seed)
                state, start, acts, mems = None, np.ones(1, dtype=bool), [], []
                done = False
                while not done:
                    a, state = pol.predict(obs, state=state, episode_start=start)
                    start = np.zeros(1, dtype=bool)
                    acts.append(a)
                    if state is not None:
                        mems.append(np.asarray(state).copy())
                    obs, _, term, trunc, _ = env.step(a)
                    done = term or trunc
                key = f"scalar/{'noisy/' if noisy else ''}{name}/seed{seed}"
                out[key + "/actions"] = np.array(acts)
                if mems:
                    out[key + "/memory"] = np.array(mems)
            env.close()


def _vector_runs(out, backend, n=64, steps=1000):
    for noisy in (False, True):
        env_kw = {"obs_noise": NOISE} if noisy else {}
        for cls, name, kw in _variants(noisy):
            env = ChainedTrackingVectorEnv(n, **env_kw)
            pol = _make(cls, env, kw, backend)
            obs, _ = env.reset(seed=100)
            state, start, acts, mems = None, np.ones(n, dtype=bool), [], []
            for _ in range(steps):
                a, state = pol.predict(obs, state=state, episode_start=start)
                acts.append(a)
                if state is not None:
                    mems.append(np.asarray(state).copy())
                obs, _, term, trunc, _ = env.step(a)
                start = term | trunc
            key = f"vector/{'noisy/' if noisy else ''}{name}"
            out[key + "/actions"] = np.array(acts)
            if mems:
                out[key + "/memory"] = np.array(mems)
            env.close()


def _paper_runs(out, backend):
    from baselines.dt_map import UNSATURATED, rollout
    from chained_env.disturbances import paper_disturbance
    from chained_env.references import PaperReference

    env = gym.make("ChainedTrackingPaper-v0")
    for cls, name, kw in [(ImplicitFixedTimeExpert, "implicit_default", {}),
                          (ImplicitFixedTimeExpert, "implicit_literal", {"first_stage": "literal"}),
                          (FixedTimeExpert, "fixed_time", {})]:
        pol = _make(cls, env, kw, backend)
        obs, _ = env.reset(seed=0)
        state, start, acts, done = None, np.ones(1, dtype=bool), [], False
        while not done:
            a, state = pol.predict(obs, state=state, episode_start=start)
            start = np.zeros(1, dtype=bool)
            acts.append(a)
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
        out[f"paper_env/{name}/actions"] = np.array(acts)
    env.close()
    ref = PaperReference()
    e0 = (np.array([10.0, 1.0, 3.0, 1.0]) - ref.state(0.0))[None]
    for dt in (1e-2, 5e-2):
        for name, kw in (("implicit", {"reference": ref}), ("implicit_no_ref", {"reference": None}),
                         ("implicit_closed", {"reference": ref, "first_stage": "closed"})):
            pol = ImplicitFixedTimeExpert(dt=dt, u_max=UNSATURATED, backend=backend, **kw)
            r = rollout(pol, e0, dt, 10.0, paper_disturbance(), ref, record=True)
            out[f"paper_rollout/{name}/dt{dt:g}/u"] = r.u
            out[f"paper_rollout/{name}/dt{dt:g}/e"] = r.e
        r = rollout(FixedTimeExpert(u_max=UNSATURATED, backend=backend), e0, dt, 10.0, paper_disturbance(), ref, record=True)
        out[f"paper_rollout/fixed_time/dt{dt:g}/u"] = r.u


def _random_obs(rng, n):
    scale = 10.0 ** rng.uniform(-6, 3, (n, 1))
    obs = np.zeros((n, 9))
    obs[:, :4] = rng.standard_normal((n, 4)) * scale
    obs[:, 4] = rng.uniform(0.5, 30.0, n)
    obs[:, 5] = rng.uniform(-3, 3, n)
    obs[:, 6] = rng.uniform(-2, 2, n)
    obs[:, 7] = rng.uniform(-2, 2, n)
    obs[:, 8] = rng.choice([0.0, 0.01, 1.0, 2.52, 2.54, 3.0, 7.123, 9.99], n)
    return obs


def _random_control(out, backend):
    from chained_env.references import PaperReference

    rng = np.random.default_rng(7)
    ref = PaperReference()
    for name, kw in {**IMPLICIT, "implicit_kalman": {"observer": "kalman", "obs_noise": NOISE}}.items():
        kw = {"reference": ref, **kw}
        pol = ImplicitFixedTimeExpert(dt=1e-2, u_max=(50.0, 2500.0), backend=backend, **kw)
        state = None
        for k in range(6):
            obs = _random_obs(rng, 257)
            with np.errstate(all="ignore"):
                u, state = pol.control(obs, state, rng.random(257) < 0.1 if k else None)
            out[f"random/{name}/{k}/u"] = u
            if state is not None:
                out[f"random/{name}/{k}/state"] = state
    for name, kw in EXPLICIT.items():
        pol = FixedTimeExpert(u_max=(50.0, 2500.0), backend=backend, **kw)
        obs = _random_obs(rng, 1000)
        with np.errstate(all="ignore"):
            out[f"random/{name}/u"] = pol.control(obs)[0]
            out[f"random/{name}/a"] = pol.predict(obs)[0]


def record(backend: str = "auto", quick: bool = False) -> dict[str, np.ndarray]:
    """Every reference array, keyed by scenario."""
    out: dict[str, np.ndarray] = {}
    _random_control(out, backend)
    _paper_runs(out, backend)
    _vector_runs(out, backend, steps=300 if quick else 1000)
    _scalar_runs(out, backend, seeds=(0,) if quick else (0, 1, 2))
    return out


def same_bits(a, b) -> bool:
    """Equal shapes, values, signs of zero, NaN where NaN."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    return bool(np.all(((a == b) & (np.signbit(a) == np.signbit(b))) | (np.isnan(a) & np.isnan(b))))


def compare(a: dict, b: dict) -> list[str]:
    """Keys whose arrays differ (or exist in one only)."""
    bad = sorted(set(a) ^ set(b))
    bad += [k for k in sorted(set(a) & set(b)) if not same_bits(a[k], b[k])]
    return bad


def main(argv: list[str]) -> int:
    if argv[:1] == ["write"]:
        backend = argv[2] if len(argv) > 2 else "auto"
        np.savez_compressed(argv[1], **record(backend))
        print(f"wrote {argv[1]}")
        return 0
    if argv[:1] == ["compare"]:
        a, b = (dict(np.load(p)) for p in argv[1:3])
        bad = compare(a, b)
        print(f"{len(a)} arrays, {len(bad)} differ" + ("".join(f"\n  {k}" for k in bad[:40])))
        return 1 if bad else 0
    print(__doc__)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
