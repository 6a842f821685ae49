"""Running a comparison: every policy on every scenario, in lockstep per scenario, in worker
processes or in this one (the results do not depend on which).

A seed group (:class:`train.policies.PolicySpec` with ``members``) runs as its members; the caller
aggregates them (:func:`train.evaluate.aggregate_seed_groups`).
"""

from __future__ import annotations

import functools
import time
from typing import Any

from chained_env.scenarios import SUITE

from .evaluate import Episode, rollout_group
from .policies import PolicySpec, resolve_policies

__all__ = ["evaluate_all", "flat_policies"]


def flat_policies(policies: list[PolicySpec]) -> list[PolicySpec]:
    """The policies that run: every single policy, and every member of a seed group, in order."""
    return [m for p in policies for m in (p.members or (p,))]


def _set_torch_threads(n: int) -> None:
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(n)


@functools.cache
def _worker_spec(key: str, device: str, torch_threads: int) -> PolicySpec:
    _set_torch_threads(torch_threads)
    return resolve_policies([key], device)[0]


def _evaluate_scenario(keys: tuple[str, ...], names: tuple[str, ...], device: str, torch_threads: int, scenario: str,
                       seeds, T: float):
    """Worker: every policy on one scenario in lockstep (:func:`train.evaluate.rollout_group`)."""
    specs = [_worker_spec(k, device, torch_threads) for k in keys]
    t0 = time.perf_counter()
    episodes = rollout_group([s.make for s in specs], SUITE[scenario], seeds, list(names), T)
    return episodes, time.perf_counter() - t0


def evaluate_all(policies: list[PolicySpec], scenarios: list, n_seeds: int | None, T: float, args: Any):
    """Every (policy, scenario) pair, with progress; in ``args.workers`` processes if > 1.

    All policies of one scenario run in lockstep on one vector env (``train.evaluate.rollout_group``:
    one env step per control period for all of them, and one call of the implicit expert's law for
    itself and every residual on it); each episode equals its separate rollout bitwise. Scenarios are
    the units of work, the longest first, so the episodes (returned in (policy, scenario) order) do
    not depend on the number of workers. ``timings`` has one entry per scenario. A seed group's
    members run as policies of their own: the episodes are labelled with the members' names.
    """
    import os

    from .report import Progress

    workers = min(2, os.cpu_count() or 1) if args.workers == 0 else args.workers
    workers = max(1, min(workers, len(scenarios)))
    order = sorted(range(len(scenarios)), key=lambda j: -_scenario_cost(scenarios[j], n_seeds))
    policies = flat_policies(policies)
    per_scenario: dict[int, list[list[Episode]]] = {}
    timings: dict[str, float] = {}
    keys = tuple(p.key for p in policies)
    names = tuple(p.name for p in policies)
    bar = Progress(len(scenarios), "compare", unit="scenario")
    with bar:
        if workers == 1:
            if any(p.source != "builtin" for p in policies):
                _set_torch_threads(args.torch_threads)
            for j in order:
                scen = scenarios[j]
                t0 = time.perf_counter()
                per_scenario[j] = rollout_group([p.make for p in policies], scen, scen.seeds_for(n_seeds), list(names), T)
                timings[scen.name] = time.perf_counter() - t0
                bar.update(scen.name)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            # spawn, not fork: torch and BLAS threads do not survive a fork reliably.
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {
                    pool.submit(_evaluate_scenario, keys, names, args.device, args.torch_threads, scenarios[j].name,
                                scenarios[j].seeds_for(n_seeds), T): j
                    for j in order
                }
                for fut in as_completed(futures):
                    j = futures[fut]
                    per_scenario[j], seconds = fut.result()
                    timings[scenarios[j].name] = seconds
                    bar.update(scenarios[j].name)
    episodes = [ep for i in range(len(policies)) for j in range(len(scenarios)) for ep in per_scenario[j][i]]
    return episodes, timings


def _scenario_cost(scen, n_seeds: int | None) -> float:
    """Steps x seeds of a scenario (its horizon over its dt): to start the longest first."""
    kw = dict(scen.kwargs)
    dt = float(kw.get("dt", 1e-3 if "Paper" in scen.env_id else 1e-2))
    return len(scen.seeds_for(n_seeds)) * 10.0 / dt

