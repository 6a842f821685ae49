"""Measure the targets of the implicit expert (issue 3) and write them as a Markdown table.

``python -m baselines.bench_implicit [--quick] [--out docs/results/implicit_targets.md]``
``python -m baselines.bench_implicit --speed [--repeats 9] [--threads 1]``: the speed of the implicit
expert only (closed loop with the vector env at N = 4096 against CartPole's vector env, same run,
medians of interleaved repeats; ``predict`` alone; the compiled law alone on the closed loop's own
batches; the scalar ``predict``), printed, nothing written. ``--threads``: the expert's ``threads``
option (default: numba's threads on large batches; 1 for the like-for-like comparison with
CartPole's one-thread numpy step).

Prints each target, the measured value and pass/fail, and writes the same table. Runs use the
paper's gains, reference and disturbance amplitudes; controls are unsaturated (``u_max`` = 1e300)
except in the last section, which runs ``ChainedTracking-v0`` itself (``u_max = (50, 2500)``).
Bands: ``|e1| < 1e-2``, ``|e2| < 5e-2`` (Sigma1), ``|e3| < 5e-2``, ``|e4| < 0.1`` (Sigma2); "settled
before Ts" means inside from some sample ``<= Ts`` to the end of the 10 s horizon. The random runs
draw ``|e0|`` log-uniformly in [1e-2, 1e3] (direction uniform on the sphere) and the disturbance
phases uniformly. Divergence: a non-finite state, or a final error above ``10 max(1, |e0|_inf)``.
The full run takes a few minutes on one core (``--quick``: under a minute, fewer random runs).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import dataclass

import numpy as np

from chained_env.disturbances import paper_disturbance, random_phase_disturbance
from chained_env.dynamics import zoh_step
from chained_env.env import observe
from chained_env.references import PaperReference

from .dt_map import UNSATURATED, random_initial_errors, rollout
from .fixed_time import FixedTimeExpert
from .implicit import ImplicitFixedTimeExpert

__all__ = ["Target", "main", "measure_targets", "vector_rate"]

PAPER_X0 = np.array([10.0, 1.0, 3.0, 1.0])
HORIZON = 10.0


@dataclass
class Target:
    """One line of the table: what is required, what was measured, whether it holds."""

    name: str
    required: str
    measured: str
    passed: bool | None  # None: reported, no pass/fail


def _paper_e0(ref) -> np.ndarray:
    return (PAPER_X0 - ref.state(0.0))[None]


#: Keywords of every implicit expert of the issue-3 rows (``--expert-kwargs``; the defaults when empty).
EXPERT_KWARGS: dict = {}


def _implicit(dt, ref, **kw):
    return ImplicitFixedTimeExpert(dt=dt, u_max=UNSATURATED, reference=ref, **{**EXPERT_KWARGS, **kw})


def _fmt(v) -> str:
    return np.array2string(np.asarray(v), precision=3, separator=", ", floatmode="maxprec")


def _cost_per_env_step(n: int, steps: int, seed: int = 0) -> dict[str, float]:
    """Cost (µs per env-step) of ``control`` in a closed loop of ``n`` envs at ``dt = 1e-2``.

    Both the process CPU time (the cost itself: numpy's element-wise loops are single-threaded)
    and the wall-clock time (inflated when other processes share the cores) are returned, as the
    mean over the episode and the median over the steps after ``Ts`` (both solves active).
    """
    ref = PaperReference()
    dt = 1e-2
    rng = np.random.default_rng(seed)
    e0 = random_initial_errors(rng, n, 1e-2, 1e3)
    dist = random_phase_disturbance().realize(rng, (n,))
    pol = _implicit(dt, ref)
    lo, hi = np.full(9, -np.inf), np.full(9, np.inf)
    x = ref.state(0.0) + e0
    state = None
    wall, cpu = [], []
    for k in range(steps):
        t = k * dt
        xr = ref.state(t)
        obs = observe(x - xr, xr[None], ref.control(t)[None], np.full(n, t), lo, hi).astype(np.float64)
        w0, c0 = time.perf_counter(), time.process_time()
        u, state = pol.control(obs, state, None)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        x = zoh_step(x, u, np.full(n, t), dt, dist)
    k_late = int(np.ceil(pol.Ts / dt)) + 1
    out = {}
    for name, v in (("cpu", cpu), ("wall", wall)):
        v = np.array(v) * 1e6 / n
        out[f"{name}_mean"] = float(v.mean())
        out[f"{name}_late"] = float(np.median(v[k_late:])) if v.size > k_late else float("nan")
    return out


def _rl_default_report(n: int, seed: int = 0) -> list[Target]:
    """``ChainedTracking-v0`` itself (vector env, u_max = (50, 2500)): peak |u| and saturation."""
    from chained_env.vector_env import ChainedTrackingVectorEnv

    out = []
    variants = {
        "explicit (FixedTimeExpert)": lambda env: FixedTimeExpert.for_env(env),
        "implicit (default: first_stage='cancel')": lambda env: ImplicitFixedTimeExpert.for_env(env),
        "implicit, first_stage='closed'": lambda env: ImplicitFixedTimeExpert.for_env(env, first_stage="closed"),
        "implicit, first_stage='literal' (the paper's, default before issue 13)": lambda env: ImplicitFixedTimeExpert.for_env(
            env, first_stage="literal"),
    }
    for name, make in variants.items():
        env = ChainedTrackingVectorEnv(n, autoreset_mode="Disabled")
        pol = make(env)
        obs, info = env.reset(seed=seed)
        umax = np.asarray(env.u_max, dtype=np.float64)
        peak = np.zeros((n, 2))
        e_hist = [info["e"]]
        alive = np.ones(n, dtype=bool)
        terminated = np.zeros(n, dtype=bool)
        state, start = None, np.ones(n, dtype=bool)
        for _ in range(env.n_steps):
            action, state = pol.predict(obs, state=state, episode_start=start)
            start = np.zeros(n, dtype=bool)
            obs, _, term, trunc, info = env.step(action)
            peak = np.where(alive[:, None], np.maximum(peak, np.abs(info["u"])), peak)
            e_hist.append(np.where(alive[:, None], info["e"], np.inf))
            terminated |= alive & term
            alive &= ~(term | trunc)
            if not alive.any():
                break
        env.close()
        e_hist = np.stack(e_hist)
        t = np.arange(len(e_hist)) * env.dt
        inside = np.all(np.abs(e_hist) < np.array([1e-2, 5e-2, 5e-2, 0.1]), axis=-1)
        out_idx = np.where(~inside, np.arange(len(t))[:, None], -1).max(axis=0)
        settled = (~terminated) & inside[-1] & (t[np.minimum(out_idx + 1, len(t) - 1)] <= 2.0 * pol.Ts)
        sat = peak >= umax * (1 - 1e-9)
        pct = np.percentile(peak[:, 1], [50, 90, 99, 100])
        out.append(
            Target(
                f"ChainedTracking-v0, {n} episodes, {name}",
                "report peak |u2| and saturation",
                f"peak |u2| p50/p90/p99/max = {_fmt(pct.round(0))}; episodes saturating u2 (2500): "
                f"{sat[:, 1].mean():.1%}, u1 (50): {sat[:, 0].mean():.1%}; terminated: {terminated.sum()}; "
                f"settled within T: {settled.mean():.1%}",
                None,
            )
        )
    return out


def measure_targets(quick: bool = False, seed: int = 0, progress: bool = True) -> list[Target]:
    """Run every measurement of the issue's target list and return the table rows."""
    ref = PaperReference()
    e0p = _paper_e0(ref)
    pol0 = _implicit(1e-2, ref)
    Ts, T = pol0.Ts, pol0.T
    n_random = 64 if quick else 500
    rows: list[Target] = []

    def log(msg):
        if progress:
            print(f"  .. {msg}", flush=True)

    # 1. Paper scenario at RL periods.
    log("paper scenario at dt = 1e-2 .. 1e-1")
    paper = {}
    for dt in (1e-2, 2e-2, 5e-2, 1e-1):
        paper[dt] = rollout(_implicit(dt, ref), e0p, dt, HORIZON, paper_disturbance(), ref, t_res=T)
    bad = {dt: (bool(r.diverged[0]), bool(r.any_nan[0])) for dt, r in paper.items()}
    ex_div = {
        dt: bool(rollout(FixedTimeExpert(u_max=UNSATURATED), e0p, dt, HORIZON, paper_disturbance(), ref).diverged[0])
        for dt in paper
    }
    rows.append(
        Target(
            "paper scenario, dt in {1e-2, 2e-2, 5e-2, 1e-1}: divergence / NaN",
            "0 / 0",
            ", ".join(f"dt={dt:g}: {int(d)}/{int(n)}" for dt, (d, n) in bad.items())
            + " (explicit law diverged: "
            + ", ".join(f"{dt:g}: {'yes' if v else 'no'}" for dt, v in ex_div.items())
            + ")",
            not any(d or n for d, n in bad.values()),
        )
    )

    # 2. Random initial errors.
    rng = np.random.default_rng(seed)
    e0r = random_initial_errors(rng, n_random, 1e-2, 1e3)
    dist_r = random_phase_disturbance().realize(rng, (n_random,))
    rand = {}
    for dt in (1e-2, 5e-2):
        log(f"{n_random} random initial errors at dt = {dt:g}")
        rand[dt] = rollout(_implicit(dt, ref), e0r, dt, HORIZON, dist_r, ref, t_res=T)
    for dt, r in rand.items():
        rows.append(
            Target(
                f"{n_random} random |e0| in [1e-2, 1e3], dt={dt:g}: divergence / NaN",
                "0 / 0" + ("" if n_random >= 500 else " over >= 500 runs (--quick: not checked)"),
                f"{int(r.diverged.sum())} / {int(r.any_nan.sum())}",
                bool(not r.diverged.any() and not r.any_nan.any()) if n_random >= 500 else None,
            )
        )

    # 3. Sigma1 before Ts, up to dt = 5e-2.
    ts1 = [paper[dt].t_settle1[0] for dt in (1e-2, 2e-2, 5e-2)] + [rand[dt].t_settle1.max() for dt in rand]
    worst = max(ts1)
    rows.append(
        Target(
            "Sigma1 settled before Ts in all runs above with dt <= 5e-2",
            f"latest settling <= Ts = {Ts:.3f} s",
            f"latest Sigma1 settling {worst:.3f} s (paper: "
            + ", ".join(f"{paper[dt].t_settle1[0]:.2f}" for dt in (1e-2, 2e-2, 5e-2))
            + f"; random: {rand[1e-2].t_settle1.max():.2f}, {rand[5e-2].t_settle1.max():.2f})",
            bool(worst <= Ts),
        )
    )

    # 4. Sigma2 before T at dt = 1e-2.
    p2 = paper[1e-2].t_settle2[0]
    frac = float(np.mean(rand[1e-2].t_settle2 <= T))
    rows.append(
        Target(
            "dt=1e-2: Sigma2 settled before T (paper scenario; random runs)",
            f"paper <= T = {T:.3f} s; >= 99% of random runs",
            f"paper {p2:.3f} s; random {frac:.1%} (latest {rand[1e-2].t_settle2.max():.3f} s)",
            bool(p2 <= T and frac >= 0.99),
        )
    )

    # 5. Chattering at dt = 1e-3.
    log("chattering at dt = 1e-3 (paper scenario, explicit and implicit)")
    dt = 1e-3
    ex3 = rollout(FixedTimeExpert(u_max=UNSATURATED), e0p, dt, HORIZON, paper_disturbance(), ref, t_res=T)
    im3 = rollout(_implicit(dt, ref), e0p, dt, HORIZON, paper_disturbance(), ref, t_res=T)
    ratio = im3.chatter[0] / ex3.chatter[0]
    rows.append(
        Target(
            "dt=1e-3: chattering index (mean |du| per step after T), implicit / explicit, per input",
            "<= 1% for u1 and u2",
            f"u1: {im3.chatter[0, 0]:.3g} / {ex3.chatter[0, 0]:.3g} = {ratio[0]:.2%}; "
            f"u2: {im3.chatter[0, 1]:.3g} / {ex3.chatter[0, 1]:.3g} = {ratio[1]:.2%}",
            bool(np.all(ratio <= 0.01)),
        )
    )

    # 6. Residual at dt = 1e-2.
    ex2 = rollout(FixedTimeExpert(u_max=UNSATURATED), e0p, 1e-2, HORIZON, paper_disturbance(), ref, t_res=T)
    gain = ex2.residual[0] / paper[1e-2].residual[0]
    rows.append(
        Target(
            "dt=1e-2: residual max |e_i| over [T, 10 s], explicit / implicit (paper scenario)",
            ">= 30x for e1..e4",
            f"explicit {_fmt(ex2.residual[0])}, implicit {_fmt(paper[1e-2].residual[0])}: ratio {_fmt(gain.round(1))}",
            bool(np.all(gain >= 30)),
        )
    )
    noest = rollout(_implicit(1e-2, ref, estimate=False), e0p, 1e-2, HORIZON, paper_disturbance(), ref, t_res=T)
    rows.append(
        Target(
            "dt=1e-2, estimate=False: residual ratio explicit / implicit",
            "report",
            f"implicit {_fmt(noest.residual[0])}: ratio {_fmt((ex2.residual[0] / noest.residual[0]).round(1))}",
            None,
        )
    )

    # Long horizon (IMPLICIT.md: the disturbance in zeta4 coordinates grows with x2_ref).
    t_long = 30.0 if quick else 100.0
    log(f"paper scenario over {t_long:g} s at dt = 1e-2")
    long = rollout(_implicit(1e-2, ref), e0p, 1e-2, t_long, paper_disturbance(), ref, t_res=T)
    rows.append(
        Target(
            f"dt=1e-2, paper scenario over {t_long:g} s: residual max |e_i| over [T, {t_long:g} s]",
            "report (bands 1e-2, 5e-2, 5e-2, 0.1)",
            f"{_fmt(long.residual[0])}; all bands held from {long.t_settle[0]:.2f} s to {t_long:g} s"
            if np.isfinite(long.t_settle[0])
            else f"{_fmt(long.residual[0])}; bands not held to {t_long:g} s",
            None,
        )
    )

    # 7. Sigma2 residual at dt = 5e-2 against the physical floor.
    floor = 10.0 * 5e-2
    rows.append(
        Target(
            "dt=5e-2: Sigma2 residual max(|e3|, |e4|) over [T, 10 s] vs the floor d2max dt",
            f"report (floor {floor:g})",
            f"paper: |e3| {paper[5e-2].residual[0, 2]:.3g}, |e4| {paper[5e-2].residual[0, 3]:.3g}; random (worst): "
            f"|e3| {rand[5e-2].residual[:, 2].max():.3g}, |e4| {rand[5e-2].residual[:, 3].max():.3g}",
            None,
        )
    )

    # 8. Cost.
    log("batched cost at N = 4096")
    c = _cost_per_env_step(4096, 300 if quick else 1000, seed)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows.append(
        Target(
            "batched cost of control(), N = 4096, dt = 1e-2 closed loop (CPU time)",
            "<= 1 µs per env-step",
            f"CPU {c['cpu_mean']:.2f} µs mean over the episode, {c['cpu_late']:.2f} µs median after Ts; "
            f"wall clock {c['wall_mean']:.2f} / {c['wall_late']:.2f} µs (numpy {np.__version__}, "
            f"{platform.machine()}, load average {load:.1f} on {os.cpu_count()} cores)",
            bool(c["cpu_mean"] <= 1.0 and c["cpu_late"] <= 1.0),
        )
    )

    # 9. The RL default env.
    log("ChainedTracking-v0 (u_max = (50, 2500))")
    rows += _rl_default_report(100 if quick else 1000, seed)

    # 10. Issue 13: in-bound disturbances and measurement noise on ChainedTracking-v0.
    log("ChainedTracking-v0: in-bound worst cases, random in-bound disturbances, obs_noise")
    rows += _inbound_and_noise_report(50 if quick else 200, seed)
    return rows


#: The suite's ``obs_noise`` (std of the noise on the observed e1..e4).
SUITE_NOISE = (1e-3, 5e-3, 5e-3, 1e-2)


def _noise_success(n: int, seed: int, **kw) -> tuple[float, float, np.ndarray]:
    """Default expert on ChainedTracking-v0 with the suite's obs_noise: (success, terminated, max |e| after T)."""
    from chained_env.metrics import summarize
    from chained_env.rollout import run_episodes
    from chained_env.vector_env import ChainedTrackingVectorEnv

    env = ChainedTrackingVectorEnv(n, autoreset_mode="Disabled", obs_noise=SUITE_NOISE)
    pol = ImplicitFixedTimeExpert.for_env(env, **kw)
    run = run_episodes(pol, env, seed=list(range(seed, seed + n)), record=("t", "e", "u"))
    p = env.params
    ok = [summarize(*(run.episode(i)[k] for k in ("t", "e", "u")), u_max=p.u_max, dt=p.dt, T=pol.T,
                    terminated=run.terminated[i]).success for i in range(n)]
    late = run.t >= pol.T - 1e-9
    peak = np.nanmax(np.where(late[..., None], np.abs(run.e), np.nan), axis=(0, 1))
    env.close()
    return float(np.mean(ok)), float(np.mean(run.terminated)), peak


def _inbound_and_noise_report(n: int, seed: int = 0) -> list[Target]:
    from .worst_case import report

    out = []
    for label, kw in (("default", {}), ("first_stage='literal'", {"first_stage": "literal"})):
        r = report(lambda env, kw=kw: ImplicitFixedTimeExpert.for_env(env, **kw), n_random=n, seed=seed)
        wc, rnd = r["worst cases v1"], r[f"{n} random in-bound"]
        smooth = [v for k, v in r.items() if k.endswith("(no jumps)")]
        jumps = [v for k, v in r.items() if k.endswith("(with jumps)")]
        term = max(wc["terminated"], rnd["terminated"])
        ok_smooth = min(v["success"] for v in smooth)
        out.append(Target(
            f"ChainedTracking-v0, implicit ({label}): shipped worst cases v1 ({wc['episodes']} episodes) and {n} random "
            "in-bound disturbances",
            "0 terminations; >= 95% settled by T without jumps (steps, bang-bang: e4 moves by up to 2 d2max dt = 0.2, "
            "twice its band, in one period)",
            f"terminated: worst cases {wc['terminated']:.1%}, random {rnd['terminated']:.1%}; settled by T: worst cases "
            f"{wc['success']:.1%}, random {rnd['success']:.1%}; without jumps {ok_smooth:.1%}; with jumps "
            f"{min(v['success'] for v in jumps):.1%} (max |e|/eps after T {max(v['peak_ratio_max'] for v in jumps):.2f}, floor 2); "
            f"steps saturated {max(wc['saturation'], rnd['saturation']):.2%}",
            bool(term == 0 and ok_smooth >= 0.95) if label == "default" else None,
        ))
    for label, kw in (("default (Kalman observer)", {}), ("observer='one_step'", {"observer": "one_step"})):
        ok, term, peak = _noise_success(n, seed + 1000, **kw)
        out.append(Target(
            f"ChainedTracking-v0 with the suite's obs_noise {SUITE_NOISE}, {n} episodes, implicit {label}",
            ">= 90% settled by T, in the bands to the end (true error)",
            f"settled {ok:.1%}, terminated {term:.1%}; max |e_i| after T {_fmt(peak)} (bands 0.01, 0.05, 0.05, 0.1)",
            bool(ok >= 0.9) if label.startswith("default") else None,
        ))
    return out


# -- speed (issue 16) ----------------------------------------------------------------------------------------
def vector_rate(env, actions) -> float:
    """Env-steps per second of ``env`` (a vector env) stepped with ``actions``."""
    env.reset(seed=0)
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    return len(actions) * env.num_envs / (time.perf_counter() - t)


def _closed_loop_rate(env, policy, steps: int, warmup: int) -> float:
    """Env-steps per second of ``policy.predict`` + ``env.step``, timed after ``warmup`` untimed steps
    (past Ts: both subsystems solve), as ``benchmarks/run.py`` times its closed loops."""
    obs, _ = env.reset(seed=0)
    state, start = None, np.ones(env.num_envs, dtype=bool)
    for k in range(warmup + steps):
        if k == warmup:
            t = time.perf_counter()
        a, state = policy.predict(obs, state, start, True)
        obs, _, term, trunc, _ = env.step(a)
        start = term | trunc
    return steps * env.num_envs / (time.perf_counter() - t)


def _scalar_predict_us(policy, observations, calls: int) -> float:
    """Median µs per ``predict`` call of one env's observations (memory carried, as in a rollout)."""
    per = []
    state, start = None, np.ones(1, dtype=bool)
    for k in range(calls):
        obs = observations[k % len(observations)]
        t = time.perf_counter()
        _, state = policy.predict(obs, state=state, episode_start=start)
        per.append(time.perf_counter() - t)
        start = np.zeros(1, dtype=bool)
    return float(np.median(per) * 1e6)


def _kernel_us(policy, batches) -> float:
    """µs per call of the compiled law alone (:func:`baselines.implicit._run_rows`: no Python around
    it, the periods made beforehand) on ``batches``, ``(obs, memory, episode_start)`` recorded in a
    closed loop; NaN without the numba backend."""
    from . import implicit as imp

    if policy.backend != "numba":
        return float("nan")
    n, width = batches[0][0].shape[0], len(policy.memory_fields)
    K = policy._kalman if policy._kalman is not None else imp._NO_GAINS
    out = (np.empty((n, 2)), np.empty((n, width)), np.empty((n, 2)))
    calls = [(policy._constant_vector, K, (o, policy._periods(o), imp._FRESH_ROW if m is None else np.ascontiguousarray(m),
                                           np.ones(n, dtype=bool) if m is None else st), out) for o, m, st in batches]
    t = time.perf_counter()
    for args in calls:
        imp._run_rows(policy.threads, args)
    return (time.perf_counter() - t) / len(calls) * 1e6


def measure_speed(n: int = 4096, repeats: int = 9, steps: int = 60, warmup: int = 300, progress: bool = True,
                  threads: int | None = None) -> dict:
    """The implicit expert's speed, interleaved with its peers in one process (the machine may be shared:
    only the same-run ratios mean anything). Returns the per-repeat values and their medians:

    - ``ratio``: implicit expert + ``ChainedTrackingVectorEnv`` closed loop (``predict`` + ``step``, N = n)
      over ``CartPoleVectorEnv``'s random-action step rate (N = n), per repeat;
    - ``ratio_fixed_time``: the same with :class:`FixedTimeExpert`;
    - ``predict_us``: the implicit expert's ``predict`` alone on the batch (µs per call, past Ts);
    - ``kernel_us``: its compiled law alone on the closed loop's own batches past Ts (µs per call);
    - ``scalar_us``: the implicit expert's ``predict`` on one ``ChainedTracking-v0`` observation (median µs per call).
    """
    import gymnasium as gym

    from chained_env.vector_env import ChainedTrackingVectorEnv

    ours = ChainedTrackingVectorEnv(n)
    peer = gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
    peer.action_space.seed(0)
    a_peer = [peer.action_space.sample() for _ in range(steps)]
    implicit = ImplicitFixedTimeExpert.for_env(ours, threads=threads)
    explicit = FixedTimeExpert.for_env(ours)
    one = gym.make("ChainedTracking-v0")
    scalar = ImplicitFixedTimeExpert.for_env(one)
    obs, _ = one.reset(seed=0)
    traj, state, start, done = [], None, np.ones(1, dtype=bool), False
    while not done:  # one episode's observations (the compiled code is warm afterwards)
        traj.append(obs)
        a, state = scalar.predict(obs, state=state, episode_start=start)
        start = np.zeros(1, dtype=bool)
        obs, _, term, trunc, _ = one.step(a)
        done = term or trunc
    _closed_loop_rate(ours, implicit, 2, 2)  # compile or load everything before timing
    _closed_loop_rate(ours, explicit, 2, 2)
    obs_late, _ = ours.reset(seed=0)
    for _ in range(warmup):
        obs_late = ours.step(explicit.predict(obs_late)[0])[0]
    batches, (o, _) = [], ours.reset(seed=0)  # the implicit closed loop's own batches past Ts
    mem, start = None, np.ones(n, dtype=bool)
    for k in range(warmup + steps):
        if k >= warmup:
            batches.append((o.copy(), None if mem is None else mem.copy(), start.copy()))
        a, mem = implicit.predict(o, mem, start, True)
        o, _, term, trunc, _ = ours.step(a)
        start = term | trunc
    out = {k: [] for k in ("cartpole", "implicit", "fixed_time", "ratio", "ratio_fixed_time", "predict_us", "kernel_us",
                           "scalar_us")}
    for r in range(repeats):
        cp = vector_rate(peer, a_peer)
        im = _closed_loop_rate(ours, implicit, steps, warmup)
        ex = _closed_loop_rate(ours, explicit, steps, warmup)
        cp2 = vector_rate(peer, a_peer)  # CartPole before and after: the ratio's reference is their mean
        ref = 0.5 * (cp + cp2)
        t = time.perf_counter()
        for _ in range(steps):
            implicit.predict(obs_late, None, np.ones(n, dtype=bool), True)
        out["predict_us"].append((time.perf_counter() - t) / steps * 1e6)
        out["kernel_us"].append(_kernel_us(implicit, batches))
        out["scalar_us"].append(_scalar_predict_us(scalar, traj, 2000))
        out["cartpole"].append(ref)
        out["implicit"].append(im)
        out["fixed_time"].append(ex)
        out["ratio"].append(im / ref)
        out["ratio_fixed_time"].append(ex / ref)
        if progress:
            print(f"  .. repeat {r + 1}/{repeats}: implicit closed loop / CartPole = {im / ref:.3f}, "
                  f"scalar predict {out['scalar_us'][-1]:.1f} µs", flush=True)
    ours.close()
    peer.close()
    one.close()
    out["median"] = {k: float(np.median(v)) for k, v in out.items() if isinstance(v, list)}
    out["n"], out["repeats"], out["threads"] = n, repeats, threads
    return out


def speed_report(res: dict) -> str:
    """Medians with the spread (min-max over the repeats), one line per quantity."""
    def line(key, label, fmt):
        v = np.asarray(res[key])
        return f"{label}: median {fmt.format(np.median(v))} (min {fmt.format(v.min())}, max {fmt.format(v.max())})"

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return "\n".join([
        (f"N = {res['n']}, {res['repeats']} interleaved repeats, threads={res.get('threads')}, "
         f"load average {load:.1f} on {os.cpu_count()} cores"),
        line("ratio", "implicit + vector env closed loop / CartPoleVectorEnv random", "{:.3f}x"),
        line("ratio_fixed_time", "FixedTimeExpert + vector env closed loop / CartPoleVectorEnv random", "{:.3f}x"),
        line("cartpole", "CartPoleVectorEnv random actions (env-steps/s)", "{:.3g}"),
        line("implicit", "implicit closed loop (env-steps/s)", "{:.3g}"),
        line("predict_us", f"implicit predict alone, N = {res['n']} (µs per call)", "{:.0f}"),
        line("kernel_us", f"implicit compiled law alone on the closed loop's batches, N = {res['n']} (µs per call)", "{:.0f}"),
        line("scalar_us", "implicit predict, one env (µs per call)", "{:.1f}"),
    ])


def to_markdown(rows: list[Target], command: str) -> str:
    """The table as Markdown, with the command that produced it."""
    lines = [
        "# Implicit expert: measured targets",
        "",
        f"Produced by `{command}` (see `baselines/bench_implicit.py` for the definitions).",
        "",
        "| Target | Required | Measured | Pass |",
        "|---|---|---|---|",
    ]

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    for r in rows:
        mark = "-" if r.passed is None else ("yes" if r.passed else "**no**")
        lines.append(f"| {cell(r.name)} | {cell(r.required)} | {cell(r.measured)} | {mark} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m baselines.bench_implicit", description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer random runs and shorter timing (not a full check)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random initial errors and phases")
    parser.add_argument("--out", default=os.path.join("docs", "results", "implicit_targets.md"), help="Markdown output")
    parser.add_argument("--expert-kwargs", default="{}",
                        help="JSON keywords of the implicit expert in the unsaturated rows, e.g. '{\"first_stage\": \"closed\"}'")
    parser.add_argument("--speed", action="store_true", help="only the speed measurements (printed)")
    parser.add_argument("--repeats", type=int, default=9, help="--speed: interleaved repeats")
    parser.add_argument("--threads", type=int, default=None, help="--speed: the implicit expert's `threads` (default: numba's)")
    args = parser.parse_args(argv)
    t0 = time.time()
    if args.speed:
        print(speed_report(measure_speed(repeats=args.repeats, threads=args.threads)))
        return 0
    import json

    EXPERT_KWARGS.clear()
    EXPERT_KWARGS.update(json.loads(args.expert_kwargs))
    rows = measure_targets(quick=args.quick, seed=args.seed)
    for r in rows:
        mark = "  -  " if r.passed is None else ("PASS " if r.passed else "FAIL ")
        print(f"{mark} {r.name}\n        required: {r.required}\n        measured: {r.measured}")
    command = "python -m baselines.bench_implicit" + (" --quick" if args.quick else "") + (
        f" --expert-kwargs '{args.expert_kwargs}'" if EXPERT_KWARGS else "")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(to_markdown(rows, command))
    print(f"wrote {args.out} ({time.time() - t0:.0f} s)")
    return 0 if all(r.passed is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
