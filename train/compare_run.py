"""Running a comparison: every policy on every scenario, in lockstep per scenario, in worker
processes or in this one (the results do not depend on which).

A seed group (:class:`train.policies.PolicySpec` with ``members``) runs as its members; the caller
aggregates them (:func:`train.evaluate.aggregate_seed_groups`).
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import os
import sys
import time
from collections.abc import Callable
from typing import Any

from chained_env.scenarios import SUITE

from .evaluate import Episode, rollout_scenarios
from .policies import PolicySpec, resolve_policies

__all__ = ["compile_shares", "evaluate_all", "flat_policies", "lockstep_key", "n_workers", "stop_pool", "work_units", "worker_pool"]


def flat_policies(policies: list[PolicySpec]) -> list[PolicySpec]:
    """The policies that run: every single policy, and every member of a seed group, in order."""
    return [m for p in policies for m in (p.members or (p,))]


def _set_torch_threads(n: int) -> None:
    """Torch's CPU threads, if torch is imported (a comparison of float64 actors never imports it)."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != n:
        torch.set_num_threads(n)


def _threaded(make: Callable[[Any], Any], n: int) -> Callable[[Any], Any]:
    """``make``, then torch's threads set to ``n`` if building the policy imported torch (and by a
    model read without torch, :class:`train.inference.InferenceModel`, if it ever loads SB3)."""
    from .inference import InferenceModel

    def build(env):
        policy = make(env)
        _set_torch_threads(n)
        model = getattr(policy, "model", None)
        if isinstance(model, InferenceModel):
            model.torch_threads = n
        return policy

    return build


@functools.cache
def _worker_spec(key: str, device: str, torch_threads: int) -> PolicySpec:
    _set_torch_threads(torch_threads)
    return resolve_policies([key], device)[0]


def _evaluate_unit(keys: tuple[str, ...], names: tuple[str, ...], device: str, torch_threads: int,
                   scenarios: tuple[str, ...], seeds: tuple, T: float):
    """Worker: some policies on one or more scenarios in one lockstep
    (:func:`train.evaluate.rollout_scenarios`; ``seeds[j]`` for ``scenarios[j]``). Returns the
    episodes (per scenario, per policy), the seconds rolling them and the seconds resolving the
    policies (imports and checks, once per process)."""
    t0 = time.perf_counter()
    specs = [_worker_spec(k, device, torch_threads) for k in keys]
    t1 = time.perf_counter()
    makers = [_threaded(s.make, torch_threads) for s in specs]
    episodes = rollout_scenarios(makers, [SUITE[s] for s in scenarios], list(seeds), list(names), T)
    return episodes, time.perf_counter() - t1, t1 - t0


def lockstep_key(scen, n_seeds: int | None) -> tuple:
    """Scenarios with one key run in one lockstep (:func:`train.evaluate.rollout_scenarios`): the
    same number of steps and of seeds, which the lockstep needs, and the same env id, control
    period, horizon, action bounds and reference, the facts the policies are built from (an
    expert's parameters, a safety net's checks), so that their policies share their calls. The
    others would run correctly together too, but gain nothing."""
    kw = dict(scen.kwargs)
    facts = tuple(repr(kw.get(k)) for k in ("dt", "horizon", "u_max", "reference"))
    return (scen.env_id, len(scen.seeds_for(n_seeds)), *facts)


#: The cost of a scenario run in the lockstep of another, relative to its own
#: (:func:`_scenario_cost`): the Python around the arrays is paid once a step for all of them. The
#: six dt = 1e-2 scenarios of the quick run that share their policies' calls took 12.2 s together
#: (``train.evaluate.rollout_scenarios``) against 16.9 s one after the other (``rollout_group``
#: each), in one process, warm cache, 2026-12-17, before their disturbances were tabulated per env.
LOCKSTEP_SHARE = 0.6
#: Most rows (envs) of one lockstep set: the quick run's six scenarios of 36 rows are one set; the
#: full suite's (about 180 rows each: 10 seeds of 18 policies) go two by two, so that one worker's
#: records (about 130 kB a row for 1,000 steps) and the episodes it sends back stay small.
LOCKSTEP_ROWS = 512


def work_units(scenarios: list, n_policies: int, n_seeds: int | None, workers: int,
               blocks: list[int] | None = None) -> list[tuple[tuple[int, ...], slice]]:
    """``(scenario indices, policy slice)`` units of work, the costliest first (for a greedy schedule).

    The scenarios of one :func:`lockstep_key` are one unit (up to :data:`LOCKSTEP_ROWS` rows, else
    several), run in one lockstep (their policies share their calls per step; every row of a
    lockstep batch equals its separate rollout bitwise, so this changes no result). A unit that
    alone costs more than the rest of the run spread over the other workers is split: its policies
    into up to ``workers`` contiguous parts at the boundaries of ``blocks`` (the sizes of the units
    that stay together, a seed group's members; default: every policy alone), so that the workers
    finish together (a family's call per step stays whole, for every scenario of the unit).
    """
    blocks = [1] * n_policies if blocks is None else list(blocks)
    if sum(blocks) != n_policies:
        raise ValueError(f"`blocks` must add up to n_policies = {n_policies}, got {blocks}")
    edges = list(itertools.accumulate(blocks, initial=0))
    sets: dict[tuple, list[list[int]]] = {}
    for j, scen in enumerate(scenarios):  # (a set of at most LOCKSTEP_ROWS rows: its records stay small)
        chunks = sets.setdefault(lockstep_key(scen, n_seeds), [[]])
        rows = len(scen.seeds_for(n_seeds)) * n_policies
        if chunks[-1] and (len(chunks[-1]) + 1) * rows > LOCKSTEP_ROWS:
            chunks.append([])
        chunks[-1].append(j)
    groups = []
    for members in (m for chunks in sets.values() for m in chunks):
        costs = sorted((_scenario_cost(scenarios[j], n_seeds) for j in members), reverse=True)
        groups.append((tuple(members), costs[0] + LOCKSTEP_SHARE * sum(costs[1:])))
    total = sum(c for _, c in groups)
    units = []
    for members, c in groups:
        parts = 1
        if workers > 1 and len(blocks) > 1 and c > (total - c) / (workers - 1):
            parts = min(workers, len(blocks))
        bounds = sorted({min(edges, key=lambda e: abs(e - k * n_policies / parts)) for k in range(parts + 1)})
        units += [(members, slice(a, b), c * (b - a) / n_policies) for a, b in itertools.pairwise(bounds)]
    units.sort(key=lambda u: -u[2])
    return [(js, sl) for js, sl, _ in units]


def n_workers(args: Any, n_scenarios: int | None = None, n_policies: int | None = None) -> int:
    """The worker processes of a comparison: ``args.workers``, or 0 for ``min(2, cores)``; with
    ``n_scenarios`` and ``n_policies`` (every policy and seed-group member), at most one per pair
    and at least one (1: everything runs in this process)."""
    n = min(2, os.cpu_count() or 1) if args.workers == 0 else args.workers
    return n if n_scenarios is None or n_policies is None else max(1, min(n, n_scenarios * n_policies))


#: Where ``train.compare``'s work units run (``--engine``).
ENGINES = ("local", "dask")


@contextlib.contextmanager
def worker_pool(workers: int, figures: bool = False, engine: str = "local", scheduler: str = ""):
    """A pool of ``workers`` processes (spawned: torch and BLAS threads do not survive a fork
    reliably), or ``None`` for one worker (everything runs in this process). ``train.compare``
    keeps it for the whole run: the workers evaluate the policies, then draw the bar figures.

    :param figures: the workers will draw figures: each imports Matplotlib and loads its fonts as it
        starts (:func:`train.compare_figures.warm_up`, about a second), not at the end of the run.
    :param engine: ``"local"`` (this machine's processes) or ``"dask"`` (:func:`dask_pool`: Dask
        distributed, a local cluster of ``workers`` processes or the cluster at ``scheduler``)."""
    if engine == "dask":
        with dask_pool(workers, figures, scheduler) as pool:
            yield pool
        return
    if workers <= 1:
        yield None
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(workers)  # (for compile_shares: one share per worker)
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(figures, barrier)) as pool:
        with _sigint_ignored():  # the workers are spawned ignoring Ctrl-C (this process handles it: one line, no tracebacks)
            for _ in range(workers):  # start them all now (Python spawns a pool's processes as work arrives)
                pool.submit(_started)
        pool._chained_workers = workers  # (compile_shares submits one share per worker)
        try:
            yield pool
        except BaseException:  # (Ctrl-C, or an error: the workers' jobs are of no use any more; not waited for)
            stop_pool(pool)
            raise


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored while the block runs (in the main thread; elsewhere: nothing). A process spawned
    meanwhile inherits the ignored signal and Python keeps it ignored, so a Ctrl-C on the terminal,
    which reaches every process of the group, interrupts only this one."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class DaskPool:
    """The pool interface :func:`train.compare` uses (``submit`` returning a
    :class:`concurrent.futures.Future`, ``shutdown(wait, cancel_futures)``) on a Dask client's
    executor (``distributed.Client.get_executor``)."""

    def __init__(self, client: Any):
        self.client = client
        self._executor = client.get_executor(pure=False)

    def submit(self, fn, /, *args, **kwargs):
        return self._executor.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        if cancel_futures:
            self.client.cancel(list(self._executor._futures))  # (the executor's own futures: none of anybody else's)
        self._executor.shutdown(wait=wait)


@contextlib.contextmanager
def dask_pool(workers: int, figures: bool = False, scheduler: str = ""):
    """A :class:`DaskPool` on Dask distributed: the cluster at ``scheduler`` (an address such as
    ``tcp://host:8786``; its workers must have this package and its versions installed), or a
    local cluster of ``max(workers, 1)`` single-threaded worker processes, closed at the end. Every
    worker is set up as :func:`_init_worker` sets up a local one (no compile shares: numba's cache
    is each machine's own)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as err:  # pragma: no cover - the `distributed` extra
        raise ValueError("--engine dask needs Dask distributed: pip install 'chained-env[distributed]'") from err
    import logging

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        client.run(_init_worker, figures)
        yield DaskPool(client)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _started() -> None:
    """A job that does nothing: submitted once per worker by :func:`worker_pool` to start its processes."""


def stop_pool(pool) -> None:
    """End a :func:`worker_pool`'s processes now (SIGTERM; pending jobs cancelled), without waiting
    for their interpreter's exit (numba, LLVM and Matplotlib unloading: about a second): for a pool
    whose work is all in (the end of ``train.compare``; a job still running is killed). Best effort,
    nothing for ``None``."""
    if pool is None:
        return
    procs = list((getattr(pool, "_processes", None) or {}).values())  # (CPython's executor keeps them there)
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()


_BARRIER: Any = None  # the pool's barrier, in a worker (:func:`_init_worker`)


def _init_worker(figures: bool, barrier: Any = None) -> None:
    """A worker's start: the implicit expert's law on one thread (``CHAINED_ENV_THREADS=1``: the
    workers already share the cores, and a large batch would otherwise use all of them in each), and
    Matplotlib warmed up when the worker will draw figures (:func:`train.compare_figures.warm_up`,
    which never raises). ``barrier``: the pool's, for :func:`compile_shares`."""
    global _BARRIER
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():  # (a Dask worker runs this in another thread)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # (Ctrl-C is the main process's: it ends the workers)
    _BARRIER = barrier
    os.environ["CHAINED_ENV_THREADS"] = "1"
    if figures:
        from .compare_figures import warm_up

        warm_up()


#: How long a worker waits at the barrier of :func:`compile_shares` for the others (s); then it
#: goes on alone (what it has not compiled, it compiles when it needs it, as without shares).
SHARE_TIMEOUT = 120.0


def compile_shares(pool: Any, keys: tuple[str, ...], names: tuple[str, ...], device: str, torch_threads: int,
                   scenarios: tuple[str, ...], slices: list[slice]) -> list:
    """Submit one compile share per worker of ``pool`` (:func:`worker_pool`), ahead of the rollouts.

    On a cold numba cache that the shipped one (:mod:`chained_env.jitcache`) does not seed (another
    machine or versions, or edited sources) every worker would compile every kernel it runs (about 36 s
    of CPU for the quick run's: the implicit expert's law 14-16 s, the env's step 13 s for the first
    table mode and 6.5 s for the other, the explicit expert's law, the safety net's check, the dense
    layers), each worker the same ones at the same time. Instead worker 0 compiles the policies'
    kernels (each set of policies a unit runs together, ``slices`` of ``keys``, on a two-step
    episode of the first scenario, on the env's numpy path) and the others the env's kernels of
    every configuration of ``scenarios`` (a reset and a step each), all at once; a barrier before
    and after makes every worker take one share and start its rollouts once all are compiled, which
    then load each other's from numba's disk cache. With a warm cache a share only loads them.
    Returns the futures (nothing to collect)."""
    from chained_env.jit import AVAILABLE

    workers = getattr(pool, "_chained_workers", 0)
    if pool is None or workers < 2 or not AVAILABLE:
        return []
    sets = list(dict.fromkeys((sl.start, sl.stop) for sl in slices))
    return [pool.submit(_compile_share, k, workers, keys, names, device, torch_threads, scenarios, sets)
            for k in range(workers)]


def _compile_share(share: int, n_shares: int, keys, names, device, torch_threads, scenarios, sets) -> tuple:
    """Worker: share ``share`` of :func:`compile_shares`. Returns ``(pid, what it ran)``: the policy
    sets ``(start, stop)`` or the scenarios whose env kind it stepped. An error stays in its future
    (nobody waits for it: the rollouts then compile what they need themselves)."""
    import dataclasses
    import threading

    def wait() -> None:
        try:
            _BARRIER.wait(SHARE_TIMEOUT)
        except threading.BrokenBarrierError:
            pass

    def short(name: str):
        scen = SUITE[name]
        return dataclasses.replace(scen, kwargs={**scen.kwargs, "horizon": 2 * _dt(scen)})

    ran: list = []
    wait()
    try:  # (an error is the future's; the barrier after is met either way)
        if share == 0:
            from .evaluate import run_policies

            scen = short(scenarios[0])
            for a, b in sets:
                ran.append((a, b))  # (a policy's kernels' signatures depend on whom it shares its calls with)
                specs = [_worker_spec(k, device, torch_threads) for k in keys[a:b]]
                env = scen.make_vec(len(specs), backend="numpy")  # (the policies' kernels only)
                try:
                    run_policies([_threaded(sp.make, torch_threads)(env) for sp in specs], env, [0], list(names[a:b]),
                                 scen.name)
                finally:
                    env.close()
        else:
            from chained_env.rollout import run_episodes

            from .registry import ZeroPolicy

            kinds = {}
            for name in dict.fromkeys(scenarios):  # one env per kind of compiled step (its constants' record type)
                env = short(name).make_vec(2)
                core = env.unwrapped._core
                kind = core._rec.dtype if core._kernel is not None else None
                if kind is not None and kind not in kinds:
                    kinds[kind] = (name, env)
                else:
                    env.close()
            for j, (name, env) in enumerate(kinds.values()):
                if j % (n_shares - 1) == share - 1:
                    run_episodes(ZeroPolicy(), env, seed=[0, 1])
                    ran.append(name)
                env.close()
    finally:
        wait()
    return os.getpid(), ran


def _dt(scen) -> float:
    kw = dict(scen.kwargs)
    return float(kw.get("dt", 1e-3 if "Paper" in scen.env_id else 1e-2))


def evaluate_all(policies: list[PolicySpec], scenarios: list, n_seeds: int | None, T: float, args: Any,
                 on_scenario: Callable[[int, list[list[Episode]]], None] | None = None, pool: Any = None):
    """Every (policy, scenario) pair, with progress; in ``args.workers`` processes if > 1.

    All policies of one scenario run in lockstep on one vector env, and the scenarios of one
    :func:`lockstep_key` in one lockstep together (``train.evaluate.rollout_scenarios``: one
    env step per control period and env, one policy call for all their rows, one call of the
    implicit expert's law for itself and every residual on it); each episode equals its separate
    rollout bitwise. The units of work (:func:`work_units`) are such sets of scenarios, or blocks
    of their policies, the costliest first, and the episodes (returned in (policy, scenario)
    order) do not depend on the number of workers. ``timings`` has one entry per unit (its
    scenarios joined by ``+``, the seconds of its parts summed; in one process, the first unit
    includes compiling on a cold numba cache, which workers do in :func:`compile_shares` first)
    and ``worker_setup`` (resolving the policies in the workers: imports, model checks). A seed group's members run as policies of their own:
    the episodes are labelled with the members' names.

    :param on_scenario: called as ``on_scenario(j, episodes per policy)`` when scenario ``j`` is
        complete (``train.compare`` draws its figures there, while the workers run the rest).
    :param pool: the :func:`worker_pool` of :func:`n_workers` processes to run in (``None``: a pool
        for this call, or this process for one worker).
    """
    from .report import Progress

    blocks = [len(p.members) if p.members else 1 for p in policies]
    policies = flat_policies(policies)
    workers = n_workers(args, len(scenarios), len(policies))
    units = work_units(scenarios, len(policies), n_seeds, workers, blocks)
    parts: dict[int, dict[int, list[list[Episode]]]] = {j: {} for j in range(len(scenarios))}
    n_parts = {j: sum(1 for js, _ in units if j in js) for j in range(len(scenarios))}
    per_scenario: dict[int, list[list[Episode]]] = {}
    timings: dict[str, float] = {}
    keys = tuple(p.key for p in policies)
    names = tuple(p.name for p in policies)
    bar = Progress(len(scenarios), "compare", unit="scenario")

    def done(js: tuple[int, ...], sl: slice, episodes: list[list[list[Episode]]], seconds: float) -> None:
        label = "+".join(scenarios[j].name for j in js)
        timings[label] = timings.get(label, 0.0) + seconds
        for j, eps in zip(js, episodes):
            parts[j][sl.start] = eps
            if len(parts[j]) == n_parts[j]:
                per_scenario[j] = [e for start in sorted(parts[j]) for e in parts[j][start]]
                if on_scenario is not None:
                    on_scenario(j, per_scenario[j])
                bar.update(scenarios[j].name)

    def seeds_of(js: tuple[int, ...]) -> tuple:
        return tuple(scenarios[j].seeds_for(n_seeds) for j in js)

    with bar:
        if workers == 1 and pool is None:
            _set_torch_threads(args.torch_threads)
            for js, sl in units:
                t0 = time.perf_counter()
                eps = rollout_scenarios([_threaded(p.make, args.torch_threads) for p in policies[sl]],
                                        [scenarios[j] for j in js], list(seeds_of(js)), list(names[sl]), T)
                done(js, sl, eps, time.perf_counter() - t0)
        else:
            from concurrent.futures import as_completed

            with contextlib.nullcontext(pool) if pool is not None else worker_pool(workers) as pool:
                compile_shares(pool, keys, names, args.device, args.torch_threads,
                               tuple(scenarios[j].name for js, _ in units for j in js), [sl for _, sl in units])
                futures = {
                    pool.submit(_evaluate_unit, keys[sl], names[sl], args.device, args.torch_threads,
                                tuple(scenarios[j].name for j in js), seeds_of(js), T): (js, sl)
                    for js, sl in units
                }
                for fut in as_completed(futures):
                    js, sl = futures[fut]
                    eps, seconds, setup = fut.result()
                    timings["worker_setup"] = timings.get("worker_setup", 0.0) + setup
                    done(js, sl, eps, seconds)
    episodes = [ep for i in range(len(policies)) for j in range(len(scenarios)) for ep in per_scenario[j][i]]
    return episodes, timings


#: Relative cost of a control period of a scenario whose disturbance the env evaluates per env and
#: step (``chained_env.core``'s generic path: in-bound families drawn at every reset), against a
#: tabulated one: ``inbound_worst`` took 8.1 s against 3.0-5.3 s for the other 1,000-step scenarios
#: of the quick run when it was on that path (one process, warm cache, 2026-12-17).
PER_ENV_DISTURBANCE_COST = {"inbound_random": 2.0}


def _scenario_cost(scen, n_seeds: int | None) -> float:
    """A scenario's relative cost: its steps (horizon over dt) times ``1 + seeds / 8``, times
    :data:`PER_ENV_DISTURBANCE_COST` for its disturbance. A step of a batch costs about the same
    for 1 or 10 seeds (the Python around the arrays dominates), so the 10,000-step ``paper``
    scenario of 1 seed costs about 7x a 1,000-step one of 3 seeds (measured)."""
    factor = PER_ENV_DISTURBANCE_COST.get(str(dict(scen.kwargs).get("disturbance", "")), 1.0)
    return factor * (1.0 + len(scen.seeds_for(n_seeds)) / 8.0) * float(dict(scen.kwargs).get("horizon", 10.0)) / _dt(scen)
