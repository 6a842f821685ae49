"""Benchmarks: chained-env against Gymnasium's CartPole, on this machine, in one run.

    python -m benchmarks.run                  # full run, writes docs/results/speed.md
    python -m benchmarks.run --update-docs    # ... and the ratios table of README.md and docs/speed.md
    python -m benchmarks.run --quick --out /tmp/speed.md

Every speed is measured against a peer in the same run, interleaved (ours, CartPole, ours, ...),
``--repeats`` times; the table gives the median rate of each and the median of the per-repeat
ratios, with their range over the repeats. Nothing here asserts a timing. Each timed case runs
at most ``MAX_STEPS`` steps (small batches step fast: a budget in env-steps made them run for
minutes, with the numpy and implicit closed loops the slowest).

1. Single env through ``gym.make`` (with its PassiveEnvChecker and OrderEnforcing wrappers):
   ``ChainedTracking-v0`` against ``CartPole-v1``, uniform random actions pre-sampled from each
   action space, reset when an episode ends.
2. Native vector envs (``gym.make_vec(..., vectorization_mode="vector_entry_point")``), NextStep
   autoreset, env-steps per second at each ``N``: random actions (short episodes: resets are a
   large part of the cost, each env drawing from its own generator) and the zero action (long
   episodes: the step itself).
3. Closed loops, expert ``predict`` on the whole batch plus the env step, against CartPole's
   vector env with random actions: :class:`baselines.FixedTimeExpert` and, where it exists,
   :class:`baselines.ImplicitFixedTimeExpert`, with its default (numba's threads on batches of
   ``PARALLEL_MIN_ROWS`` rows or more) and with ``threads=1`` (one thread, as the peer). Timed after ``CLOSED_LOOP_WARMUP`` untimed steps
   (3 s of env time), past the experts' switching time ``Ts`` = 2.53 s, so that both subsystems'
   laws run (the implicit expert skips Sigma2's solve before ``Ts``).
4. Physics accuracy at the default ``dt``: the relative one-step state error of the env's own step
   (tables included) against ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-12, atol 1e-14).
5. Memory: peak RSS of a fresh process running the vector env at ``N = 65536``, and traced
   allocations (tracemalloc) over many steps, to show that nothing grows per step.
6. Start-up: fresh processes, from before ``import gymnasium`` to the return of the first step of a
   scalar env (``gym.make``) and, separately, of a vector env: with the on-disk cache warm (median
   of three), cold (an empty ``NUMBA_CACHE_DIR``, the shipped cache off: the compilation, once per
   machine) and shipped (an empty ``NUMBA_CACHE_DIR`` seeded from the shipped cache,
   :mod:`chained_env.jitcache`: a fresh clone's first run on a machine like the one it was built on); and, as
   the floor in the same run, a fresh process that makes the same imports and calls one trivial
   cached numba function (:func:`numba_floor_seconds`). The children keep Python's default
   bytecode caching (``.pyc`` in a temporary ``PYTHONPYCACHEPREFIX``), as a normal install has.

Sections 1-3 run each case with the default backend (numba when installed) and with
``backend="numpy"``, so the table shows what the compiled paths earn.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

import chained_env  # registers the ids

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "docs" / "results" / "speed.md"


@dataclass
class Row:
    """One comparison: our median rate, the peer's, in steps (env-steps) per second, and the median
    (``ratio``) and range (``lo``, ``hi``) of the per-repeat ratios."""

    section: str
    case: str
    ours: float
    peer: float | None
    peer_name: str = ""
    note: str = ""
    ratios: tuple = ()

    @property
    def ratio(self) -> float | None:
        if self.ratios:
            return float(np.median(self.ratios))
        return None if not self.peer else self.ours / self.peer

    @property
    def spread(self) -> str:
        return f"{min(self.ratios):.2f}-{max(self.ratios):.2f}" if self.ratios else ""


@dataclass
class Results:
    rows: list[Row] = field(default_factory=list)
    accuracy: dict = field(default_factory=dict)
    memory: dict = field(default_factory=dict)
    machine: dict = field(default_factory=dict)


# -- timing helpers ------------------------------------------------------------------------------------
def _scalar_rate(env, actions) -> float:
    env.reset(seed=0)
    t = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return len(actions) / (time.perf_counter() - t)


CLOSED_LOOP_WARMUP = 300  # untimed steps (3 s at dt = 0.01) before a closed loop is timed


def _threads_label(n: int) -> str:
    """How many threads the implicit expert's default uses on a batch of ``n`` (numba's count from
    ``PARALLEL_MIN_ROWS`` rows up, else one)."""
    try:
        from baselines.implicit import PARALLEL_MIN_ROWS, thread_count
    except ImportError:
        return ""
    k = thread_count(None) if n >= PARALLEL_MIN_ROWS else 1
    return f", {k} thread{'s' if k > 1 else ''}"


def _closed_loop_rate(env, policy, steps: int, warmup: int = CLOSED_LOOP_WARMUP) -> float:
    obs, _ = env.reset(seed=0)
    state, start = None, np.ones(env.num_envs, dtype=bool)
    for k in range(warmup + steps):
        if k == warmup:  # the clock starts after the untimed steps
            t = time.perf_counter()
        a, state = policy.predict(obs, state, start, True)
        obs, _, term, trunc, _ = env.step(a)
        start = term | trunc
    return steps * env.num_envs / (time.perf_counter() - t)


MAX_STEPS = 4000  # timed steps per case and repeat (at most)


def _interleaved(fns: dict, repeats: int) -> dict:
    """Per case, the rates of all repeats (the cases interleaved within each repeat). Every case runs
    once untimed first: compiling its code (or loading it from numba's cache) is not part of a
    repeat (a run whose kernels were not cached yet read 0.01x in its first repeat)."""
    for fn in fns.values():
        fn()
    rates = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            rates[k].append(fn())
    return rates


def _row(sec, case, rates, key, peer="peer", peer_name="") -> Row:
    ours, other = np.asarray(rates[key]), np.asarray(rates[peer])
    return Row(sec, case, float(np.median(ours)), float(np.median(other)), peer_name, ratios=tuple(ours / other))


# -- sections ------------------------------------------------------------------------------------------
def bench_single(res: Results, steps: int, repeats: int) -> None:
    # Twice the repeats on half the steps: the same time, interleaved more finely (a slow stretch of
    # the shared machine then spoils fewer of one case's repeats).
    steps, repeats = max(1, min(steps, 2 * MAX_STEPS) // 2), 2 * repeats
    ours, peer = gym.make("ChainedTracking-v0"), gym.make("CartPole-v1")
    slow = gym.make("ChainedTracking-v0", backend="numpy")
    ours.action_space.seed(0)
    peer.action_space.seed(0)
    a_ours = [ours.action_space.sample() for _ in range(steps)]
    a_peer = [peer.action_space.sample() for _ in range(steps)]
    a_zero = [np.zeros(2, dtype=np.float32)] * steps

    from baselines import FixedTimeExpert

    expert = FixedTimeExpert.for_env(ours)

    def loop():
        obs, _ = ours.reset(seed=0)
        t = time.perf_counter()
        for _ in range(steps // 4):
            obs, _, term, trunc, _ = ours.step(expert.predict(obs)[0])
            if term or trunc:
                obs, _ = ours.reset()
        return (steps // 4) / (time.perf_counter() - t)

    rates = _interleaved(
        {
            "ours": lambda: _scalar_rate(ours, a_ours),
            "peer": lambda: _scalar_rate(peer, a_peer),
            "zero": lambda: _scalar_rate(ours, a_zero),
            "numpy": lambda: _scalar_rate(slow, a_ours[: steps // 4]),
            "numpy_zero": lambda: _scalar_rate(slow, a_zero[: steps // 4]),
            "expert": loop,
        },
        repeats,
    )
    sec, backend, peer_name = "single env (gym.make)", ours.unwrapped._core.backend, "CartPole-v1"
    res.rows.append(_row(sec, f"random actions ({backend})", rates, "ours", peer_name=peer_name))
    res.rows.append(_row(sec, f"zero action, long episodes ({backend})", rates, "zero", peer_name=peer_name))
    res.rows.append(_row(sec, "random actions (backend='numpy')", rates, "numpy", peer_name=peer_name))
    res.rows.append(_row(sec, "zero action, long episodes (backend='numpy')", rates, "numpy_zero", peer_name=peer_name))
    res.rows.append(_row(sec, "FixedTimeExpert closed loop", rates, "expert", peer_name=peer_name))


def bench_vector(res: Results, sizes, steps_budget: int, repeats: int) -> None:
    from baselines import FixedTimeExpert
    from baselines.bench_implicit import vector_rate

    try:
        from baselines import ImplicitFixedTimeExpert
    except ImportError:  # another engineer's expert; benchmarked when it exists
        ImplicitFixedTimeExpert = None
    for n in sizes:
        steps = max(10, min(MAX_STEPS, steps_budget // n))
        slow_steps = max(10, steps // 4)  # the numpy backend and the closed loops: fewer steps
        ours = gym.make_vec("ChainedTracking-v0", num_envs=n, vectorization_mode="vector_entry_point")
        slow = gym.make_vec("ChainedTracking-v0", num_envs=n, vectorization_mode="vector_entry_point", backend="numpy")
        peer = gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
        ours.action_space.seed(0)
        peer.action_space.seed(0)
        a_ours = [ours.action_space.sample() for _ in range(steps)]
        a_zero = [np.zeros((n, 2), dtype=np.float32)] * steps
        a_peer = [peer.action_space.sample() for _ in range(steps)]
        experts = {"fixed_time": FixedTimeExpert.for_env(ours), "fixed_time_numpy": FixedTimeExpert.for_env(ours, backend="numpy")}
        fns = {
            "random": lambda e=ours, a=a_ours: vector_rate(e, a),
            "zero": lambda e=ours, a=a_zero: vector_rate(e, a),
            "peer": lambda e=peer, a=a_peer: vector_rate(e, a),
            "numpy": lambda e=slow, a=a_ours[:slow_steps]: vector_rate(e, a),
            "numpy_zero": lambda e=slow, a=a_zero[:slow_steps]: vector_rate(e, a),
            "fixed_time": lambda e=ours, s=slow_steps: _closed_loop_rate(e, experts["fixed_time"], s),
            "fixed_time_numpy": lambda e=slow, s=slow_steps: _closed_loop_rate(e, experts["fixed_time_numpy"], s),
        }
        if ImplicitFixedTimeExpert is not None:
            experts["implicit"] = ImplicitFixedTimeExpert.for_env(ours)
            experts["implicit_1"] = ImplicitFixedTimeExpert.for_env(ours, threads=1)
            experts["implicit_numpy"] = ImplicitFixedTimeExpert.for_env(ours, backend="numpy")
            fns["implicit"] = lambda e=ours, s=slow_steps: _closed_loop_rate(e, experts["implicit"], s)
            fns["implicit_1"] = lambda e=ours, s=slow_steps: _closed_loop_rate(e, experts["implicit_1"], s)
            fns["implicit_numpy"] = lambda e=slow, s=slow_steps: _closed_loop_rate(e, experts["implicit_numpy"], s)
        rates = _interleaved(fns, repeats)
        sec, peer_name, backend = f"vector env, N = {n}", "CartPole vector env", ours.unwrapped._core.backend
        res.rows.append(_row(sec, f"random actions ({backend})", rates, "random", peer_name=peer_name))
        res.rows.append(_row(sec, f"zero action, long episodes ({backend})", rates, "zero", peer_name=peer_name))
        res.rows.append(_row(sec, "random actions (backend='numpy')", rates, "numpy", peer_name=peer_name))
        res.rows.append(_row(sec, "zero action, long episodes (backend='numpy')", rates, "numpy_zero", peer_name=peer_name))
        res.rows.append(_row(sec, f"FixedTimeExpert closed loop ({backend})", rates, "fixed_time", peer_name=peer_name))
        res.rows.append(_row(sec, "FixedTimeExpert closed loop (backend='numpy')", rates, "fixed_time_numpy", peer_name=peer_name))
        if "implicit" in rates:
            res.rows.append(_row(sec, f"ImplicitFixedTimeExpert closed loop ({backend}{_threads_label(n)})", rates, "implicit",
                                 peer_name=peer_name))
            res.rows.append(_row(sec, f"ImplicitFixedTimeExpert closed loop, one thread ({backend}, threads=1)", rates,
                                 "implicit_1", peer_name=peer_name))
            res.rows.append(
                _row(sec, "ImplicitFixedTimeExpert closed loop (backend='numpy')", rates, "implicit_numpy", peer_name=peer_name)
            )
        # The policy alone, to tell its share of a closed loop (on observations past Ts, as above).
        obs, _ = ours.reset(seed=0)
        driver = experts["fixed_time"]
        for _ in range(CLOSED_LOOP_WARMUP):
            obs = ours.step(driver.predict(obs)[0])[0]
        peer_rate = float(np.median(rates["peer"]))
        for name, key in (("FixedTimeExpert", "fixed_time"), ("ImplicitFixedTimeExpert", "implicit")):
            if key not in experts:
                continue
            pol = experts[key]
            reps = max(3, slow_steps)
            t = time.perf_counter()
            for _ in range(reps):
                pol.predict(obs, None, np.ones(n, dtype=bool), True)
            label = f"{name}.predict alone" + (f" ({_threads_label(n)[2:]})" if key == "implicit" else "")
            res.rows.append(Row(sec, label, reps * n / (time.perf_counter() - t), peer_rate, peer_name))
        ours.close()
        peer.close()


_FIRST_STEP_CHILD = r"""
import time
t0 = time.perf_counter()
import json, sys
import numpy as np
import gymnasium as gym
import chained_env
kind, backend = sys.argv[1], sys.argv[2]
if kind == "scalar":
    env = gym.make("ChainedTracking-v0", backend=backend)
    env.reset(seed=0)
    env.step(np.zeros(2, dtype=np.float32))
else:
    env = gym.make_vec("ChainedTracking-v0", num_envs=8, vectorization_mode="vector_entry_point", backend=backend)
    env.reset(seed=0)
    env.step(np.zeros((8, 2), dtype=np.float32))
print(json.dumps({"first_step_s": time.perf_counter() - t0}))
"""


_FLOOR_CHILD = r"""
import time
t0 = time.perf_counter()
import json, sys
import numpy as np
import gymnasium as gym
import chained_env
from chained_env.jit import resolve_backend
resolve_backend("numba")  # as making a compiled env does (it defers numba's BLAS probe)
sys.path.insert(0, sys.argv[1])
import floor_kernel  # one trivial cached numba function: numba's target set-up + a cache load
floor_kernel.one(1.0)
print(json.dumps({"first_step_s": time.perf_counter() - t0}))
"""

_FLOOR_KERNEL = "import numba\n\n@numba.njit(cache=True)\ndef one(x):\n    return x + 1.0\n"


def numba_floor_seconds(repeats: int = 3) -> float | None:
    """Seconds from a fresh process's start to the return of ONE trivial cached numba function
    (after ``import gymnasium`` and ``import chained_env``, as the env's start-up is timed, and with
    numba's BLAS probe deferred as a compiled env defers it: :func:`chained_env.jit._defer_blas_check`):
    what any cached numba code costs to start in this environment, before the env is made and its
    kernels are loaded (median of ``repeats`` warm runs)."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        with open(os.path.join(d, "floor_kernel.py"), "w") as f:
            f.write(_FLOOR_KERNEL)
        runs = []
        for _ in range(repeats + 1):  # the first run fills the cache
            try:
                out = subprocess.run([sys.executable, "-c", _FLOOR_CHILD, d], capture_output=True, text=True, check=True,
                                     env=_child_environ(NUMBA_CACHE_DIR=os.path.join(d, "cache")), cwd=ROOT)
            except subprocess.CalledProcessError:  # numba not installed
                return None
            runs.append(json.loads(out.stdout.strip().splitlines()[-1])["first_step_s"])
    return float(np.median(runs[1:]))


def _child_environ(**extra) -> dict:
    """The environment of a start-up child: this one's, with Python's default bytecode caching (the
    ``.pyc`` files a normal install has; a ``PYTHONDONTWRITEBYTECODE`` set here would make every
    child compile this package's sources, about 0.08 s) kept in a temporary directory
    (``PYTHONPYCACHEPREFIX``), not in the tree."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    return {**env, "PYTHONPYCACHEPREFIX": _pycache_prefix(), **extra}


@functools.cache
def _pycache_prefix() -> str:
    import atexit
    import shutil
    import tempfile

    d = tempfile.mkdtemp(prefix="chained_env_pycache_")
    atexit.register(shutil.rmtree, d, ignore_errors=True)
    return d


def first_step_seconds(kind: str, backend: str = "numba", cache_dir: str | None = None,
                       shipped: bool = True) -> float | None:
    """Seconds from a fresh process's start (before ``import gymnasium``) to its first ``kind``
    (``"scalar"`` or ``"vector"``) step's return; ``cache_dir``: numba's cache there (empty: cold, or
    seeded from the shipped cache unless ``shipped=False``)."""
    extra = {"NUMBA_CACHE_DIR": cache_dir} if cache_dir else {}
    env = _child_environ(**extra, **({} if shipped else {"CHAINED_ENV_SHIPPED_CACHE": "0"}))
    try:
        out = subprocess.run([sys.executable, "-c", _FIRST_STEP_CHILD, kind, backend], capture_output=True, text=True,
                             check=True, env=env, cwd=ROOT)
    except subprocess.CalledProcessError:  # numba not installed
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])["first_step_s"]


def bench_first_step(res: Results, cold: bool = True, repeats: int = 3) -> None:
    """Start-up in fresh processes: warm cache (median of ``repeats``, after one run that fills the
    cache), cold cache (an empty cache directory, the shipped cache off: what numba's compilation
    costs), an empty cache seeded from the shipped one, and numpy."""
    import tempfile

    for kind in ("scalar", "vector"):
        first_step_seconds(kind)  # fills the cache if it is cold
        warm = [first_step_seconds(kind) for _ in range(repeats)]
        entry = {"warm_median_s": float(np.median(warm)), "warm_min_s": min(warm), "warm_max_s": max(warm)}
        if cold:
            with tempfile.TemporaryDirectory() as d:
                entry["cold_s"] = first_step_seconds(kind, cache_dir=d, shipped=False)
            with tempfile.TemporaryDirectory() as d:
                entry["shipped_s"] = first_step_seconds(kind, cache_dir=d)
        entry["numpy_s"] = first_step_seconds(kind, backend="numpy")
        res.memory[f"first {kind} step"] = entry
    floor = numba_floor_seconds(repeats)
    if floor is not None:
        res.memory["numba floor"] = {"warm_median_s": floor}


def bench_accuracy(res: Results, n: int) -> None:
    """The env's own step against DOP853, from random states with random actions (default and paper ids)."""
    from scipy.integrate import solve_ivp

    from chained_env import ChainedTrackingVectorEnv, rhs

    out = {}
    for env_id, preset in (("ChainedTracking-v0", "default"), ("ChainedTrackingPaper-v0", "paper")):
        venv = ChainedTrackingVectorEnv(n, preset=preset, autoreset_mode="Disabled")
        venv.reset(seed=0)
        rng = np.random.default_rng(1)
        core = venv._core
        dt = core.params.dt
        errs = []
        # Advance to a spread of times, then compare one step from there.
        for _ in range(int(rng.integers(5, 50))):
            venv.step(np.zeros((n, 2)))
        a = rng.uniform(-0.2, 0.2, (n, 2))
        x0, k0, dist = core.x.copy(), core.k.copy(), core.disturbance
        _, _, _, _, info = venv.step(a)
        for i in range(n):
            d_i = _one_env(dist, i)
            t0 = k0[i] * dt
            u = info["u"][i]
            sol = solve_ivp(lambda s, y, u=u, d=d_i: rhs(y, u, d.value(s)), (t0, t0 + dt), x0[i], method="DOP853", rtol=1e-12, atol=1e-14)
            ref = sol.y[:, -1]
            errs.append(np.linalg.norm(info["x"][i] - ref) / np.linalg.norm(ref))
        out[env_id] = {"dt": dt, "n": n, "max": float(np.max(errs)), "median": float(np.median(errs))}
    res.accuracy = out


def _one_env(dist, i: int):
    """Env ``i``'s realisation of a (possibly batched) sum of sines."""
    from chained_env import SumOfSines

    if isinstance(dist, SumOfSines) and dist.batch_shape:
        return SumOfSines(dist.amplitude, dist.omega, dist.phase[i])
    return dist


_MEMORY_CHILD = r"""
import json, sys, time, tracemalloc
import numpy as np, gymnasium as gym, chained_env
def peak_kb():  # VmHWM: this process's own peak (ru_maxrss would include the parent's RSS at fork)
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmHWM"))
n, steps, backend = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
rss_import = peak_kb()
env = gym.make_vec("ChainedTracking-v0", num_envs=n, vectorization_mode="vector_entry_point", backend=backend)
env.action_space.seed(0)
acts = [env.action_space.sample() for _ in range(8)]
env.reset(seed=0)
for i in range(10):
    env.step(acts[i % 8])
rss_warm = peak_kb()
t = time.perf_counter()
for i in range(steps):
    env.step(acts[i % 8])
rate = steps * n / (time.perf_counter() - t)
core = env.unwrapped._core
state = sum(a.nbytes for a in (core.X, core._k, core.A_prev, core._G, core._phase) if a is not None)
print(json.dumps({"n": n, "steps": steps, "backend": backend, "rss_after_import_mb": rss_import / 1024,
                  "peak_rss_mb": peak_kb() / 1024,
                  "peak_rss_after_warmup_mb": rss_warm / 1024, "state_bytes_per_env": state / n, "env_steps_per_s": rate}))
"""


def bench_memory(res: Results, n: int, steps: int, trace_steps: int) -> None:
    for backend in ("numba", "numpy"):
        try:
            out = subprocess.run(
                [sys.executable, "-c", _MEMORY_CHILD, str(n), str(steps), backend], capture_output=True, text=True, check=True
            )
        except subprocess.CalledProcessError:  # numba not installed
            continue
        res.memory["rss" if backend == "numba" else "rss (numpy)"] = json.loads(out.stdout.strip().splitlines()[-1])
    # Growth: traced memory after warm-up, then after many more steps (scalar and vector env).
    for name, make in (
        ("vector env N=1024", lambda: gym.make_vec("ChainedTracking-v0", num_envs=1024, vectorization_mode="vector_entry_point")),
        ("scalar env", lambda: gym.make("ChainedTracking-v0")),
    ):
        env = make()
        env.action_space.seed(0)
        acts = [env.action_space.sample() for _ in range(16)]
        env.reset(seed=0)
        vector = hasattr(env, "num_envs")

        def run(k, env=env, acts=acts, vector=vector):
            for i in range(k):
                _, _, term, trunc, _ = env.step(acts[i % 16])
                if not vector and (term or trunc):
                    env.reset()

        run(200)
        tracemalloc.start()
        samples = []
        for _ in range(20):  # lazily refilled table chunks come and go; a leak would trend upwards
            run(max(1, trace_steps // 20))
            samples.append(tracemalloc.get_traced_memory()[0])
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        half = len(samples) // 2
        trend = (np.mean(samples[half:]) - np.mean(samples[:half])) / (half * max(1, trace_steps // 20))
        res.memory[name] = {"steps": trace_steps, "traced_min_kb": min(samples) / 1024, "traced_max_kb": max(samples) / 1024,
                            "traced_peak_kb": peak / 1024, "trend_bytes_per_step": float(trend)}


# -- reporting -----------------------------------------------------------------------------------------
def machine_info() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    import scipy

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_average_start": os.getloadavg() if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "scipy": scipy.__version__,
        "chained_env": chained_env.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def _fmt_rate(v: float) -> str:
    return f"{v / 1e6:.2f}M" if v >= 1e6 else f"{v / 1e3:.1f}k"


def to_markdown(res: Results, argv: list[str]) -> str:
    lines = [
        "# Speed, accuracy and memory (generated)",
        "",
        f"Command: `{' '.join(['python -m benchmarks.run', *argv])}`",
        "",
        "Rates are the medians of the interleaved repeats; *ratio* = ours / peer in the same repeat,",
        "median and range over the repeats.",
        "",
        "| section | case | ours (steps/s) | peer | peer (steps/s) | ratio | range |",
        "|---|---|---:|---|---:|---:|---:|",
    ]
    for r in res.rows:
        ratio = "" if r.ratio is None else f"{r.ratio:.2f}x"
        peer = "" if r.peer is None else _fmt_rate(r.peer)
        lines.append(f"| {r.section} | {r.case} | {_fmt_rate(r.ours)} | {r.peer_name} | {peer} | {ratio} | {r.spread} |")
    lines += ["", "## Physics accuracy (relative one-step state error vs solve_ivp DOP853, rtol 1e-12)", ""]
    lines += ["| id | dt | envs | max | median |", "|---|---:|---:|---:|---:|"]
    for k, v in res.accuracy.items():
        lines.append(f"| {k} | {v['dt']:g} | {v['n']} | {v['max']:.2e} | {v['median']:.2e} |")
    if res.memory:
        lines += ["", "## Memory and start-up", ""]
        for key in ("rss", "rss (numpy)"):
            m = res.memory.get(key)
            if m:
                lines.append(
                    f"- Vector env at N = {m['n']}, backend {m['backend']}: peak RSS {m['peak_rss_mb']:.0f} MB after "
                    f"{m['steps']} steps ({m['peak_rss_after_warmup_mb']:.0f} MB after warm-up, "
                    f"{m['rss_after_import_mb']:.0f} MB after the imports); state {m['state_bytes_per_env']:.0f} B/env; "
                    f"{_fmt_rate(m['env_steps_per_s'])} env-steps/s there."
                )
        for k, v in res.memory.items():
            if k.startswith("first "):
                cold = f", cold cache {v['cold_s']:.1f} s (compilation, once per machine)" if v.get("cold_s") else ""
                if v.get("shipped_s"):
                    cold += f", an empty cache seeded from the shipped one {v['shipped_s']:.2f} s"
                numpy_s = f"; backend='numpy' {v['numpy_s']:.2f} s" if v.get("numpy_s") else ""
                lines.append(
                    f"- {k} of a fresh process (from before `import gymnasium` to the step's return): warm cache "
                    f"{v['warm_median_s']:.2f} s (median; {v['warm_min_s']:.2f}-{v['warm_max_s']:.2f}){cold}{numpy_s}."
                )
            elif k == "numba floor":
                lines.append(
                    f"- numba's own start-up floor: a fresh process, the same imports and `import chained_env` (numba's "
                    f"BLAS probe deferred, as a compiled env does), then ONE trivial cached numba function: "
                    f"{v['warm_median_s']:.2f} s (median). No cached numba code starts faster here."
                )
            elif not k.startswith("rss"):
                lines.append(
                    f"- {k}, {v['steps']} steps under tracemalloc: live traced allocations between "
                    f"{v['traced_min_kb']:.0f} and {v['traced_max_kb']:.0f} kB (peak {v['traced_peak_kb']:.0f} kB, "
                    f"one step's temporaries), trend {v['trend_bytes_per_step']:+.1f} B/step between the halves."
                )
    lines += ["", "## Machine", ""]
    lines += [f"- {k}: {v}" for k, v in res.machine.items()]
    return "\n".join(lines) + "\n"


def _ratio(res: Results, section: str, case: str) -> str:
    for r in res.rows:
        if r.section == section and r.case.startswith(case) and r.ratio is not None:
            return f"{r.ratio:.2f}x" + (f" ({r.spread})" if r.spread else "")
    return "-"


def summary_markdown(res: Results, sizes) -> str:
    """The ratios table that ``--update-docs`` puts into README.md and docs/speed.md."""
    one = "single env (gym.make)"
    lines = [
        "| ours / CartPole (same run) | numba (default) | `backend='numpy'` |",
        "|---|---:|---:|",
        (
            f"| single env, `gym.make`, random actions (short episodes: resets count) "
            f"| **{_ratio(res, one, 'random actions (numba')}** | {_ratio(res, one, 'random actions (backend')} |"
        ),
        (
            f"| single env, zero action (long episodes: the step itself) "
            f"| **{_ratio(res, one, 'zero action, long episodes (numba')}** "
            f"| {_ratio(res, one, 'zero action, long episodes (backend')} |"
        ),
    ]
    for kind, label in (("random actions", "random actions"), ("zero action, long episodes", "zero action")):
        fast = " / ".join(_ratio(res, f"vector env, N = {n}", f"{kind} (numba") for n in sizes)
        slow = " / ".join(_ratio(res, f"vector env, N = {n}", f"{kind} (backend") for n in sizes)
        lines.append(f"| vector env, N = {' / '.join(map(str, sizes))}, {label} | **{fast}** | {slow} |")
    big = f"vector env, N = {max(sizes)}"
    lines.append(
        f"| `FixedTimeExpert` + vector env closed loop, N = {max(sizes)} | **{_ratio(res, big, 'FixedTimeExpert closed loop (numba')}** "
        f"| {_ratio(res, big, 'FixedTimeExpert closed loop (backend')} |"
    )
    lines.append(
        f"| `ImplicitFixedTimeExpert` + vector env closed loop, N = {max(sizes)}{_threads_label(max(sizes))} (default) "
        f"| **{_ratio(res, big, 'ImplicitFixedTimeExpert closed loop (numba')}** "
        f"| {_ratio(res, big, 'ImplicitFixedTimeExpert closed loop (backend')} |"
    )
    lines.append(
        f"| `ImplicitFixedTimeExpert(threads=1)` + vector env closed loop, N = {max(sizes)} (one thread, like the peer) "
        f"| {_ratio(res, big, 'ImplicitFixedTimeExpert closed loop, one thread')} | |"
    )
    acc = " / ".join(f"{v['max']:.1e}" for v in res.accuracy.values())
    dts = " / ".join(f"{v['dt']:g}" for v in res.accuracy.values())
    lines.append(f"| physics: max relative one-step error vs `solve_ivp` DOP853 (rtol 1e-12), dt = {dts} | {acc} | |")
    m, mn = res.memory.get("rss"), res.memory.get("rss (numpy)")
    if m or mn:
        n = (m or mn)["n"]
        def cell(v):
            return "-" if not v else f"{v['peak_rss_mb']:.0f} MB"

        lines.append(f"| memory: peak RSS of a process running the vector env at N = {n} (104 B of state per env) | {cell(m)} | {cell(mn)} |")
    fv, fsc = res.memory.get("first vector step"), res.memory.get("first scalar step")
    if fv and fsc:
        cold = f"; cold cache {fv['cold_s']:.0f} s / {fsc['cold_s']:.0f} s" if fv.get("cold_s") and fsc.get("cold_s") else ""
        if fv.get("shipped_s") and fsc.get("shipped_s"):
            cold += f"; empty cache, seeded from the shipped one, {fv['shipped_s']:.2f} s / {fsc['shipped_s']:.2f} s"
        numpy_s = f"{fv['numpy_s']:.2f} s / {fsc['numpy_s']:.2f} s" if fv.get("numpy_s") and fsc.get("numpy_s") else ""
        lines.append(
            f"| start-up: a fresh process to its first vector / scalar step, warm cache{cold} "
            f"| {fv['warm_median_s']:.2f} s / {fsc['warm_median_s']:.2f} s | {numpy_s} |"
        )
        floor = res.memory.get("numba floor")
        if floor:
            lines.append(
                "| start-up floor: a fresh process to the return of one trivial cached numba function "
                f"(the same imports and `import chained_env`; numba's own start) | {floor['warm_median_s']:.2f} s | |"
            )
    return "\n".join(lines) + "\n"


def update_docs(res: Results, sizes) -> None:
    table = summary_markdown(res, sizes)
    for path in (ROOT / "README.md", ROOT / "docs" / "speed.md"):
        text = path.read_text()
        begin, end = "<!-- speed-table:begin -->", "<!-- speed-table:end -->"
        if begin in text and end in text:
            head, rest = text.split(begin, 1)
            path.write_text(head + begin + "\n" + table + end + rest.split(end, 1)[1])
            print(f"updated {path}")


def print_table(res: Results) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # rich is in the train extra; fall back to plain text
        print(to_markdown(res, []))
        return
    table = Table(title="chained-env vs CartPole (medians of interleaved repeats)")
    for col in ("section", "case", "ours steps/s", "peer", "peer steps/s", "ratio", "range"):
        table.add_column(col, justify="right" if "steps" in col or col in ("ratio", "range") else "left")
    for r in res.rows:
        table.add_row(r.section, r.case, _fmt_rate(r.ours), r.peer_name, "" if r.peer is None else _fmt_rate(r.peer),
                      "" if r.ratio is None else f"{r.ratio:.2f}x", r.spread)
    console = Console()
    console.print(table)
    for k, v in res.accuracy.items():
        console.print(f"accuracy {k}: dt={v['dt']:g}, max rel. one-step error {v['max']:.2e} (median {v['median']:.2e})")
    for k, v in res.memory.items():
        console.print(f"memory {k}: {v}")


def main(argv: list[str] | None = None) -> Results:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny budgets: checks that everything runs (numbers meaningless)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 256, 4096], help="vector env sizes N")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats; medians and ranges are reported")
    ap.add_argument("--memory-n", type=int, default=65536, help="N for the peak-RSS measurement")
    ap.add_argument("--no-memory", action="store_true", help="skip the memory section")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-cache start-up (it compiles: a minute or more)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="markdown report to write")
    ap.add_argument("--update-docs", action="store_true", help="write the ratios table into README.md and docs/speed.md")
    args = ap.parse_args(argv)
    single_steps, vector_budget, acc_n, mem_steps, trace_steps = 40_000, 400_000, 64, 100, 2000
    if args.quick:
        single_steps, vector_budget, acc_n, mem_steps, trace_steps = 500, 5_000, 4, 3, 20
        args.repeats, args.memory_n = 1, min(args.memory_n, 1024)
    res = Results(machine=machine_info())
    bench_single(res, single_steps, args.repeats)
    bench_vector(res, args.sizes, vector_budget, args.repeats)
    bench_accuracy(res, acc_n)
    if not args.no_memory:
        bench_memory(res, args.memory_n, mem_steps, trace_steps)
    bench_first_step(res, cold=not args.quick and not args.no_cold, repeats=1 if args.quick else 3)
    res.machine["load_average_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    print_table(res)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(to_markdown(res, argv))
    print(f"wrote {args.out}")
    if args.update_docs:
        update_docs(res, args.sizes)
    return res


if __name__ == "__main__":
    main()
