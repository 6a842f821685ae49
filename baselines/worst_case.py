"""Worst-case disturbances inside the declared bounds: a search, and the scenarios it saves.

``python -m baselines.worst_case [--policy implicit] [--policy-kwargs JSON] [--env-kwargs JSON] [--trials 96]
[--popsize 16] [--seeds 2] [--families constant step sines bang_bang drift] [--sampler cmaes|de] [--save PATH]
[--quick] [--report N]``

For each family of :class:`chained_env.disturbances.InBoundDisturbance` (constants, steps at any
time, sums of a low- and a high-frequency sine with any phases, bang-bang switching, slowly
drifting biases; every member stays inside ``|d1| <= d1max``, ``|d2| <= d2max`` by construction),
an optimiser from a maintained library searches the family's parameters in ``[0, 1]^10`` (five per
channel) for the disturbance that hurts ``--policy`` most on ``ChainedTracking-v0`` (defaults, its
random initial errors of the seeds ``--seed ..``): Optuna's CMA-ES sampler (``--sampler cmaes``,
default) or scipy's differential evolution (``--sampler de``). Each generation (``--popsize``
candidates times ``--seeds`` episodes) runs as one batch on the native vector env. The cost of a
candidate is its worst episode's (:func:`episode_cost`): **termination first, then failure to
settle, then the peak error after T** relative to the band,

    J = 1000 terminated + 100 (1 - success) + min(max_{t >= T} max_i |e_i| / eps_i, 99)

(``eps`` the default band, :func:`chained_env.metrics.default_band`). It prints the worst cases
and, with ``--save``, writes them as versioned scenario data (JSON: the parameters, the policy, the
costs, the command) — the package ships ``chained_env/data/worst_cases_v1.json``, which the suite
family "in-bound worst case" replays (:mod:`chained_env.scenarios`). ``--report N`` skips the
search and scores the policy on the shipped worst cases and on ``N`` random in-bound disturbances.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from chained_env.disturbances import INBOUND_FAMILIES, INBOUND_PARAMS, InBoundDisturbance, family_selector

__all__ = ["Candidate", "episode_cost", "evaluate_params", "main", "report", "search_family"]

#: The declared bounds of ChainedTracking-v0's disturbance (the search stays inside them).
DMAX = (1.0, 10.0)
#: Free parameters per family and channel (the rest of the six are unused; see InBoundDisturbance).
FREE = {"constant": 1, "step": 3, "sines": 5, "bang_bang": 3, "drift": 3}


@dataclass
class Candidate:
    """One disturbance found by the search: its parameters ``(2, 6)``, cost and episode outcome."""

    family: str
    params: np.ndarray
    cost: float
    terminated: bool
    success: bool
    peak_ratio: float

    def to_dict(self) -> dict[str, Any]:
        return {"family": self.family, "params": np.round(self.params, 12).tolist(), "cost": self.cost,
                "terminated": self.terminated, "success": self.success, "peak_ratio_after_T": self.peak_ratio}


def episode_cost(terminated: np.ndarray, success: np.ndarray, peak_ratio: np.ndarray) -> np.ndarray:
    """``1000 terminated + 100 (1 - success) + min(peak_ratio, 99)``: lexicographic in that order."""
    return 1000.0 * terminated + 100.0 * (1.0 - success) + np.minimum(np.nan_to_num(peak_ratio, nan=99.0), 99.0)


def _unit_to_params(family: str, x: np.ndarray) -> np.ndarray:
    """``x (m, 2 * FREE[family])`` in [0, 1] -> InBoundDisturbance parameters ``(m, 2, 6)``."""
    k = FREE[family]
    m = x.shape[0]
    u = np.full((m, 2, INBOUND_PARAMS), 0.5)
    u[:, :, 0] = family_selector(family)
    u[:, :, 1 : 1 + k] = np.clip(x.reshape(m, 2, k), 0.0, 1.0)
    return u


def evaluate_params(make_policy, params: np.ndarray, seeds, env_kwargs: dict | None = None) -> dict[str, np.ndarray]:
    """Run every ``params[i] (2, 6)`` with every seed in one vector env; per-candidate worst episode.

    :param make_policy: ``f(env) -> policy``.
    :param params: ``(m, 2, 6)``.
    :param seeds: reset seeds (the random initial errors), each run with every candidate.
    :returns: ``cost, terminated, success, peak_ratio, saturation`` of each candidate's worst episode, ``(m,)``.
    """
    from chained_env import ChainedTrackingVectorEnv
    from chained_env.metrics import default_band
    from chained_env.rollout import run_episodes

    from .fixed_time import settling_times

    seeds = [int(s) for s in seeds]
    m, ns = params.shape[0], len(seeds)
    batch = np.repeat(params, ns, axis=0)  # candidate-major: row = i * ns + j
    n = m * ns
    dist = InBoundDisturbance(batch, DMAX, None, (n,))
    env = ChainedTrackingVectorEnv(n, autoreset_mode="Disabled", disturbance=dist, **dict(env_kwargs or {}))
    policy = make_policy(env)
    T = getattr(policy, "T", 2.0 * settling_times(20.0, 10.0, 20.0, 10.0)[0])
    run = run_episodes(policy, env, seed=seeds * m, record=("t", "e", "u"))
    p = env.params
    eps = default_band(p.dt, env.disturbance_bounds)
    env.close()
    t, e, u = run.t, run.e, run.u
    late = t >= T - 1e-9
    with np.errstate(invalid="ignore"):
        ratio = np.max(np.abs(e) / eps, axis=-1)  # (n, steps+1)
        inside = ratio <= 1.0
    peak = np.where(late, np.nan_to_num(ratio, nan=np.inf), 0.0).max(axis=1)
    # settled by T and inside to the end: inside at every sample from T on (NaN padding = ended early).
    settled = np.all(np.where(late & ~np.isnan(t), inside, True), axis=1) & ~run.terminated
    sat = np.nanmean(np.any(np.abs(u) >= np.asarray(p.u_max) * (1 - 1e-9), axis=-1), axis=1)
    cost = episode_cost(run.terminated, settled, peak)
    worst = cost.reshape(m, ns).argmax(axis=1)
    pick = np.arange(m) * ns + worst
    return {"cost": cost[pick], "terminated": run.terminated[pick], "success": settled[pick], "peak_ratio": peak[pick],
            "saturation": sat.reshape(m, ns).mean(axis=1), "all_cost": cost, "all_peak": peak, "all_saturation": sat, "all_terminated": run.terminated,
            "all_success": settled}


def search_family(family: str, make_policy, *, trials: int, popsize: int, seeds, sampler: str = "cmaes",
                  seed: int = 0, env_kwargs: dict | None = None, progress: bool = True) -> list[Candidate]:
    """Search ``family`` for its worst members; returns every evaluated candidate, worst first."""
    if family not in FREE:
        raise ValueError(f"`family` must be one of {INBOUND_FAMILIES}, got {family!r}")
    if sampler not in ("cmaes", "de"):
        raise ValueError(f"`sampler` must be 'cmaes' or 'de', got {sampler!r}")
    dim = 2 * FREE[family]
    found: list[Candidate] = []

    def run_batch(x: np.ndarray) -> np.ndarray:
        params = _unit_to_params(family, x)
        r = evaluate_params(make_policy, params, seeds, env_kwargs)
        for i in range(len(x)):
            found.append(Candidate(family, params[i], float(r["cost"][i]), bool(r["terminated"][i]),
                                   bool(r["success"][i]), float(r["peak_ratio"][i])))
        return r["cost"]

    n_gen = max(1, math.ceil(trials / popsize))
    bar = _progress(n_gen, f"{family:9s}", progress)
    if sampler == "cmaes":
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.create_study(
            direction="maximize",
            sampler=optuna.samplers.CmaEsSampler(seed=seed, popsize=popsize, n_startup_trials=0, warn_independent_sampling=False),
        )
        names = [f"x{j}" for j in range(dim)]
        for _ in range(n_gen):
            batch = [study.ask() for _ in range(popsize)]
            x = np.array([[tr.suggest_float(nm, 0.0, 1.0) for nm in names] for tr in batch])
            for tr, c in zip(batch, run_batch(x)):
                study.tell(tr, float(c))
            bar()
    else:
        from scipy.optimize import differential_evolution

        def vec_cost(xT):  # scipy's vectorized=True hands (dim, S)
            out = -run_batch(np.atleast_2d(xT.T))
            bar()
            return out

        pop = max(1, popsize // dim)
        differential_evolution(vec_cost, [(0.0, 1.0)] * dim, maxiter=max(0, n_gen - 1), popsize=pop, seed=seed,
                               vectorized=True, updating="deferred", polish=False, tol=0.0)
    bar(done=True)
    return sorted(found, key=lambda c: -c.cost)


def _progress(total: int, label: str, on: bool):
    state = {"k": 0, "t0": time.time()}

    def tick(done: bool = False):
        if not on:
            return
        if not done:
            state["k"] += 1
        k = state["k"]
        bar = "#" * int(20 * k / total) + "-" * (20 - int(20 * k / total))
        end = "\n" if done else ""
        print(f"\r  {label} [{bar}] {k}/{total} generations, {time.time() - state['t0']:.0f} s", end=end, file=sys.stderr, flush=True)

    return tick


def _distinct(cands: list[Candidate], k: int) -> list[Candidate]:
    """The ``k`` worst candidates, skipping near-duplicates (parameters within 0.05 of a kept one)."""
    out: list[Candidate] = []
    for c in cands:
        if all(np.max(np.abs(c.params - o.params)) > 0.05 for o in out):
            out.append(c)
        if len(out) == k:
            break
    return out


def report(make_policy, *, n_random: int = 200, seeds=(100, 101, 102, 103), version: str = "v1", env_kwargs=None,
           seed: int = 0) -> dict[str, dict[str, float]]:
    """The policy over the shipped worst cases (each with every seed) and ``n_random`` random in-bound
    disturbances (one seed each): termination, success (settled by T in the default band),
    saturation (fraction of steps with a saturated input), and the peak ``|e|/eps`` after T
    (median, max) of the episodes that did not settle."""
    from chained_env.disturbances import worst_case_data

    cases = np.stack([np.asarray(c["params"]) for c in worst_case_data(version)["cases"]])
    rng = np.random.default_rng(seed)
    out = {}
    for name, params, sd in (("worst cases " + version, cases, list(seeds)),
                             (f"{n_random} random in-bound", rng.random((n_random, 2, INBOUND_PARAMS)), [int(seeds[0])])):
        r = evaluate_params(make_policy, params, sd, env_kwargs)
        # a jump (step, bang-bang) in either channel: e moves by up to 2 dmax dt in one period, which
        # no causal controller undoes (e4: 0.2 at dt = 1e-2, twice the band)
        kind = np.floor(params[:, :, 0] * len(INBOUND_FAMILIES)).clip(0, len(INBOUND_FAMILIES) - 1)
        jumps = np.repeat(np.any((kind == 1) | (kind == 3), axis=1), len(sd))
        peak = r["all_peak"]
        for label, mask in (("", np.ones_like(jumps)), (" (no jumps)", ~jumps), (" (with jumps)", jumps)):
            if not mask.any():
                continue
            out[name + label] = {
                "episodes": int(mask.sum()), "terminated": float(np.mean(r["all_terminated"][mask])),
                "success": float(np.mean(r["all_success"][mask])),
                "saturation": float(np.mean(r["all_saturation"][mask])),
                "peak_ratio_max": float(np.max(peak[mask])),
            }
    return out


def main(argv: list[str] | None = None) -> dict[str, list[Candidate]]:
    parser = argparse.ArgumentParser(prog="python -m baselines.worst_case", description=__doc__.split("\n")[0])
    parser.add_argument("--policy", default="implicit", help="implicit or fixed_time (baselines' experts)")
    parser.add_argument("--policy-kwargs", default="{}", help="JSON keyword arguments of the expert (e.g. '{\"first_stage\": \"literal\"}')")
    parser.add_argument("--families", nargs="+", default=list(INBOUND_FAMILIES), choices=INBOUND_FAMILIES)
    parser.add_argument("--trials", type=int, default=96, help="candidates per family (default 96)")
    parser.add_argument("--popsize", type=int, default=16, help="candidates per generation (one vector-env batch)")
    parser.add_argument("--seeds", type=int, default=2, help="episodes (initial errors) per candidate; its cost is the worst")
    parser.add_argument("--seed", type=int, default=0, help="first reset seed, and the sampler's seed")
    parser.add_argument("--sampler", choices=("cmaes", "de"), default="cmaes", help="Optuna CMA-ES or scipy differential evolution")
    parser.add_argument("--keep", type=int, default=2, help="distinct worst cases kept per family")
    parser.add_argument("--save", default=None, help="write the worst cases here (JSON), e.g. chained_env/data/worst_cases_v1.json")
    parser.add_argument("--quick", action="store_true", help="16 candidates per family, popsize 8, one seed (a smoke run)")
    parser.add_argument("--report", type=int, default=None, metavar="N",
                        help="no search: evaluate the policy on the shipped worst cases (4 seeds each) and N random in-bound disturbances")
    parser.add_argument("--env-kwargs", default="{}", help="JSON env keywords on top of ChainedTracking-v0 (e.g. '{\"obs_noise\": [0.001, 0.005, 0.005, 0.01]}')")
    args = parser.parse_args(argv)
    if args.quick:
        args.trials, args.popsize, args.seeds = 16, 8, 1
    kwargs = json.loads(args.policy_kwargs)
    from baselines.fixed_time import FixedTimeExpert
    from baselines.implicit import ImplicitFixedTimeExpert

    cls = {"implicit": ImplicitFixedTimeExpert, "fixed_time": FixedTimeExpert}.get(args.policy)
    if cls is None:
        raise SystemExit(f"--policy must be implicit or fixed_time, got {args.policy!r}")

    def make_policy(env):
        return cls.for_env(env, **kwargs)

    env_kwargs = json.loads(args.env_kwargs)
    if args.report is not None:
        res = report(make_policy, n_random=args.report, env_kwargs=env_kwargs, seed=args.seed)
        print(f"policy {args.policy} {kwargs}, ChainedTracking-v0 {env_kwargs or 'defaults'}")
        for name, r in res.items():
            print(f"  {name:40s}: {r['episodes']:3d} episodes, terminated {r['terminated']:.1%}, settled by T {r['success']:.1%}, "
                  f"steps saturated {r['saturation']:.2%}, max |e|/eps after T {r['peak_ratio_max']:.3g}")
        return res
    seeds = list(range(args.seed, args.seed + args.seeds))
    results: dict[str, list[Candidate]] = {}
    kept: list[Candidate] = []
    print(f"worst-case search: policy {args.policy} {kwargs}, ChainedTracking-v0 defaults, sampler {args.sampler}, "
          f"{args.trials} candidates x {args.seeds} seed(s) per family")
    for fam in args.families:
        cands = search_family(fam, make_policy, trials=args.trials, popsize=args.popsize, seeds=seeds,
                              sampler=args.sampler, seed=args.seed, env_kwargs=env_kwargs)
        results[fam] = cands
        best = _distinct(cands, args.keep)
        kept += best
        n_term = sum(c.terminated for c in cands)
        n_fail = sum(not c.success for c in cands)
        print(f"{fam:9s}: {len(cands)} evaluated, terminated {n_term}, not settled {n_fail}; worst cost "
              f"{best[0].cost:.2f} (terminated {best[0].terminated}, settled {best[0].success}, "
              f"peak |e|/eps after T {best[0].peak_ratio:.3g})")
        for c in best:
            print(f"    d1 u = {np.round(c.params[0, 1:1 + FREE[fam]], 3).tolist()}, d2 u = {np.round(c.params[1, 1:1 + FREE[fam]], 3).tolist()}"
                  f"  cost {c.cost:.2f}")
    if args.save:
        blob = {
            "schema": "chained-env/worst-cases/v1",
            "env_id": "ChainedTracking-v0",
            "policy": args.policy,
            "policy_kwargs": kwargs,
            "env_kwargs": env_kwargs,
            "sampler": args.sampler,
            "command": "python -m baselines.worst_case " + " ".join(argv if argv is not None else sys.argv[1:]),
            "cost": "1000 terminated + 100 (1 - settled) + min(peak |e|/eps after T, 99), worst of the seeds",
            "seeds": seeds,
            "cases": [c.to_dict() for c in kept],
        }
        with open(args.save, "w") as f:
            json.dump(blob, f, indent=1)
        print(f"wrote {len(kept)} worst cases to {args.save}")
    return results


if __name__ == "__main__":
    main()
