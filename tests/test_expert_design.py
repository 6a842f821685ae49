"""The experts' design (issue 16): one law on records, two executors bitwise equal, cached compilation,
and no function in baselines/ with more than 10 positional parameters."""

from __future__ import annotations

import ast
import dataclasses
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from baselines import FixedTimeExpert, ImplicitFixedTimeExpert
from baselines.fixed_time import FixedTimeConstants, Observation, fixed_time_law, observation_record
from baselines.implicit import ImplicitConstants
from chained_env.jit import AVAILABLE
from chained_env.references import BoundedSpeedReference, GeneratedReference, PaperReference, Reference
from tests.expert_trajectories import same_bits

ROOT = Path(__file__).resolve().parents[1]
REF = PaperReference()
NOISE = (1e-3, 5e-3, 5e-3, 1e-2)
needs_numba = pytest.mark.skipif(not AVAILABLE, reason="numba not installed")


def _observations(rng, n, extreme=False):
    """Random observations on both sides of Ts, over nine decades of error; ``extreme`` adds rows
    with inf and NaN entries, zero references and huge errors."""
    scale = 10.0 ** rng.uniform(-6, 3, (n, 1))
    obs = np.zeros((n, 9))
    obs[:, :4] = rng.standard_normal((n, 4)) * scale
    obs[:, 4] = rng.uniform(0.5, 30.0, n)
    obs[:, 5:8] = rng.uniform(-3, 3, (n, 3))
    obs[:, 8] = rng.choice([0.0, 0.01, 1.0, 2.52, 2.54, 3.0, 7.123, 9.99], n)
    if extreme:
        obs[0, 0], obs[1, 2], obs[2, 3], obs[3, 1] = np.inf, np.nan, -np.inf, 1e300
        obs[4, 4] = 0.0  # x2_ref = 0: divisions by zero
        obs[5, :4] = 0.0
    return obs


IMPLICIT_VARIANTS = [
    {}, {"first_stage": "literal"}, {"first_stage": "closed"}, {"estimate": False}, {"extrapolate_d2": False},
    {"saturation_aware": False}, {"u2_first": 0.5}, {"reference": None}, {"observer": "kalman", "obs_noise": NOISE},
    {"reference": None, "observer": "kalman", "obs_noise": NOISE, "first_stage": "closed"},
]


@needs_numba
@pytest.mark.parametrize("kw", IMPLICIT_VARIANTS, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()) or "default")
def test_implicit_law_compiled_equals_numpy_columns_bitwise(kw):
    """The compiled row loop and the numpy columns run the same source: the same bits for u, the
    memory and the action, over random batches with memory, episode starts and non-finite rows."""
    kw = {"reference": REF, **kw}
    pols = [ImplicitFixedTimeExpert(dt=1e-2, u_max=(50.0, 2500.0), backend=b, **kw) for b in ("numba", "numpy")]
    rng = np.random.default_rng(11)
    states = [None, None]
    for k in range(5):
        obs = _observations(rng, 300, extreme=k == 2)
        start = rng.random(300) < 0.2 if k else None
        outs = []
        for i, pol in enumerate(pols):
            with np.errstate(all="ignore"):
                u, states[i] = pol.control(obs, states[i], start)
            outs.append(u)
        assert same_bits(outs[0], outs[1]), k
        if pols[0].estimate:
            assert same_bits(states[0], states[1]), k
        else:
            assert states[0] is None and states[1] is None
    # predict (float32 observations, as the env returns them): the compiled action equals the base class's
    obs32 = _observations(rng, 64).astype(np.float32)
    a0, m0 = pols[0].predict(obs32, None, np.ones(64, dtype=bool))
    a1, m1 = pols[1].predict(obs32, None, np.ones(64, dtype=bool))
    assert same_bits(a0, a1) and (m0 is None or same_bits(m0, m1))


@needs_numba
@pytest.mark.parametrize("kw", [{}, {"paper_literal": True}, {"exact_zeta4": True}, {"k2_scales_with_speed": False}])
def test_fixed_time_law_compiled_equals_numpy_columns_bitwise(kw):
    rng = np.random.default_rng(5)
    obs = _observations(rng, 500, extreme=True)
    pols = [FixedTimeExpert(u_max=(50.0, 2500.0), backend=b, **kw) for b in ("numba", "numpy")]
    with np.errstate(all="ignore"):
        u = [p.control(obs)[0] for p in pols]
    assert same_bits(u[0], u[1])
    obs32 = _observations(rng, 64).astype(np.float32)
    assert same_bits(pols[0].predict(obs32)[0], pols[1].predict(obs32)[0])


def test_the_laws_take_named_records():
    """The law's configuration is a record (an argument of the compiled code, not a global), and the
    public law is a function of two records, callable on floats as on arrays."""
    ex = FixedTimeExpert(u_max=(50.0, 2500.0))
    assert isinstance(ex.constants, FixedTimeConstants) and ex.constants.Ts == ex.Ts
    im = ImplicitFixedTimeExpert(dt=2e-2, reference=REF, first_stage="closed")
    assert isinstance(im.constants, ImplicitConstants)
    assert im.constants.dt == 2e-2 and im.constants.closed and not im.constants.cancel
    row = np.array([0.1, -0.2, 0.3, 0.05, 2.0, 1.0, 0.5, 0.2, 3.0])
    u_floats = fixed_time_law(Observation(*(float(v) for v in row)), ex.constants)
    u_arrays = fixed_time_law(observation_record(row[:, None]), ex.constants)
    assert u_floats[0] == u_arrays[0][0] and u_floats[1] == u_arrays[1][0]


_CACHE_CHILD = r"""
import json, sys
import numpy as np
from baselines import FixedTimeExpert, ImplicitFixedTimeExpert
from baselines import fixed_time, implicit
from chained_env.references import BoundedSpeedReference, GeneratedReference, PaperReference, Reference

rng = np.random.default_rng(0)
obs = rng.standard_normal((8, 9)); obs[:, 4] += 3.0; obs[:, 8] = [0, 1, 2, 3, 4, 5, 6, 7]
for kw in ({}, {"observer": "kalman", "obs_noise": 1e-3}, {"estimate": False}, {"first_stage": "closed"}):
    pol = ImplicitFixedTimeExpert(reference=PaperReference(), u_max=(50.0, 2500.0), backend="numba", **kw)
    _, state = pol.predict(obs.astype(np.float32), None, None)
    pol.predict(obs, state, np.zeros(8, dtype=bool))
    pol.predict(obs[0].astype(np.float32), None if state is None else state[:1], np.ones(1, dtype=bool))
FixedTimeExpert(u_max=(50.0, 2500.0), backend="numba").predict(obs.astype(np.float32))
FixedTimeExpert(u_max=(50.0, 2500.0), backend="numba").control(obs)
stats = {name: (sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values()))
         for name, d in (("implicit", implicit._ROWS), ("fixed_time", fixed_time._ROWS))}
print(json.dumps(stats))
"""


@needs_numba
def test_a_fresh_process_with_a_warm_cache_compiles_no_expert():
    """numba's on-disk cache works for the experts (their constants are arguments): after one process
    has run them (and compiled them, if the cache was cold or stale), a fresh process loads every
    compiled expert from the cache and compiles nothing. (numba's own cache directory: the run is
    quick when the suite has already warmed it.)"""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def run():
        out = subprocess.run([sys.executable, "-c", _CACHE_CHILD], check=False, capture_output=True, text=True, env=env,
                             cwd=ROOT, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    run()  # warms the cache if it was cold or stale
    warm = run()
    assert all(hits > 0 and misses == 0 for hits, misses in warm.values()), warm


def _positional(fn: ast.AST) -> int:
    return len(fn.args.posonlyargs) + len(fn.args.args)


def test_no_function_in_baselines_takes_more_than_10_positional_parameters():
    """Keyword-only parameters or records beyond ten (baselines/safety.py is issue 14's, checked there)."""
    bad = []
    for path in sorted((ROOT / "baselines").glob("*.py")):
        if path.name == "safety.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) and _positional(node) > 10:
                bad.append(f"{path.name}:{node.lineno} {getattr(node, 'name', 'lambda')} ({_positional(node)})")
    assert not bad, bad


@needs_numba
def test_cube_root_is_glibcs_on_both_executors():
    """The Newton starts' cube root: the compiled inline version, the numpy formula and (where the
    probe found it so) numpy's own cbrt give the same bits, zeros, infinities, NaN and subnormals included."""
    import numba

    from baselines import implicit as imp

    from chained_env import lanes

    @numba.njit(error_model="numpy")
    def rows(x, out):
        for i in range(x.shape[0]):
            out[i] = imp._cbrt(x[i])

    @numba.njit(error_model="numpy")
    def eight_rows(x, out):  # the compiled law's executor: eight rows per value
        for i in range(0, x.shape[0], 8):
            y = imp._cbrt(lanes.pack(x[i], x[i + 1], x[i + 2], x[i + 3], x[i + 4], x[i + 5], x[i + 6], x[i + 7]))
            for k in range(8):
                out[i + k] = lanes.lane(y, k)

    rng = np.random.default_rng(2)
    with np.errstate(over="ignore"):
        x = rng.standard_normal(200_000) * 10.0 ** rng.uniform(-320, 308, 200_000)
    x[:8] = (0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, -2.2e-308, 1.7e308)
    out, out8 = np.empty_like(x), np.empty_like(x)
    rows(x, out)
    eight_rows(x, out8)
    assert same_bits(out, imp._cbrt_glibc(x))
    assert same_bits(out8, out)
    if imp._NP_CBRT_IS_GLIBC:
        assert same_bits(out, np.cbrt(x))


@needs_numba
def test_implicit_threads_give_the_same_bits(monkeypatch):
    """A large batch runs on numba's threads by default (``threads=None``); ``threads=1`` and
    ``threads=2`` and the numpy columns give the same bits, memory included, for a batch whose size
    is not a multiple of the groups of eight rows nor its groups of the chunks."""
    import numba

    from baselines import implicit as imp

    monkeypatch.delenv("CHAINED_ENV_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    if imp.thread_count(2) == 1:
        pytest.skip("numba has one thread here")
    launches = []
    real = imp._compiled_parallel_rows

    def counted():
        launches.append(1)
        return real()

    monkeypatch.setattr(imp, "_compiled_parallel_rows", counted)
    n = imp.GROUP * imp.PARALLEL_CHUNK * 4 + imp.GROUP * 3 + 5  # 4 full chunks, a partial one, a partial group
    assert n >= imp.PARALLEL_MIN_ROWS
    rng = np.random.default_rng(8)
    have, chunk = numba.get_num_threads(), numba.get_parallel_chunksize()
    for kw in ({}, {"observer": "kalman", "obs_noise": NOISE}, {"reference": None, "first_stage": "closed"}):
        kw = {"reference": REF, **kw}
        pols = [ImplicitFixedTimeExpert(dt=1e-2, u_max=(50.0, 2500.0), threads=t, **kw) for t in (None, 1, 2)]
        pols.append(ImplicitFixedTimeExpert(dt=1e-2, u_max=(50.0, 2500.0), backend="numpy", **kw))
        obs = _observations(rng, n, extreme=True)
        state = rng.standard_normal((n, len(pols[0].memory_fields))) * 0.1
        state[:, 0] = rng.choice([0.0, 1.0, 2.0], n)
        start = rng.random(n) < 0.3
        with np.errstate(all="ignore"):
            (u0, m0), *rest = (pol.control(obs, state, start) for pol in pols)
        for u, m in rest:
            assert same_bits(u, u0) and same_bits(m, m0), kw
    # numba's settings are restored, and the parallel law did run (twice per variant: None and 2)
    assert (numba.get_num_threads(), numba.get_parallel_chunksize()) == (have, chunk)
    assert len(launches) == 6 and imp._PARALLEL_ROWS is not None and not imp._PARALLEL_BROKEN[0]
    with pytest.raises(ValueError, match="`threads` must be None or an int >= 1"):
        ImplicitFixedTimeExpert(threads=0)
    with pytest.raises(ValueError, match="`threads`"):
        ImplicitFixedTimeExpert(threads=1.5)


_BIG = 1024 + 8 * 32 + 7  # PARALLEL_MIN_ROWS rows and more: several chunks, a partial group at the end


@needs_numba
@pytest.mark.parametrize("n, threads, row", [(5, None, 4), (_BIG, 2, _BIG - 1), (_BIG, 1, _BIG - 1), (_BIG, 2, 0),
                                             (_BIG, 2, 8 * 32 * 2 + 3)])
def test_implicit_compiled_law_reports_a_nan_action(n, threads, row, monkeypatch):
    """The compiled law itself says whether an action is NaN (``predict`` checks the actions only
    then): a NaN observation in the last, partial group of eight, in the first row or in a middle
    chunk, on one thread or several, is reported with its row."""
    from baselines import implicit as imp

    assert imp.GROUP * imp.PARALLEL_CHUNK == 8 * 32 and _BIG >= imp.PARALLEL_MIN_ROWS
    monkeypatch.delenv("CHAINED_ENV_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    pol = ImplicitFixedTimeExpert(dt=1e-2, u_max=(50.0, 2500.0), reference=REF, threads=threads)
    obs = _observations(np.random.default_rng(1), n).astype(np.float32)
    pol.predict(obs, None, np.ones(n, dtype=bool))  # finite: no error
    obs[row, 0] = np.nan
    with pytest.raises(ValueError, match=rf"observation row\(s\) \[{row}\]"):
        pol.predict(obs, None, np.ones(n, dtype=bool))


@needs_numba
def test_implicit_parallel_failure_falls_back_to_one_thread(monkeypatch):
    """A parallel kernel that cannot launch (a threading layer missing) warns once and leaves the
    process on one thread, with the same actions; an error of the arguments is not taken for one."""
    from baselines import implicit as imp

    monkeypatch.delenv("CHAINED_ENV_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)

    def broken(*args):
        raise RuntimeError("no threading layer")

    monkeypatch.setattr(imp, "_compiled_parallel_rows", lambda: broken)
    monkeypatch.setattr(imp, "_PARALLEL_BROKEN", [False])
    n = imp.PARALLEL_MIN_ROWS + 3
    obs = _observations(np.random.default_rng(4), n).astype(np.float32)
    ref = ImplicitFixedTimeExpert(dt=1e-2, reference=REF, threads=1).predict(obs)[0]
    pol = ImplicitFixedTimeExpert(dt=1e-2, reference=REF, threads=2)
    if imp.thread_count(2) == 1:
        pytest.skip("numba has one thread here")
    with pytest.warns(RuntimeWarning, match="parallel law failed"):
        a = pol.predict(obs)[0]
    assert same_bits(a, ref) and imp._PARALLEL_BROKEN[0] and imp.thread_count(2) == 1


def test_implicit_thread_count_follows_the_environment(monkeypatch):
    from baselines import implicit as imp

    assert imp.thread_count(1) == 1
    monkeypatch.setenv("CHAINED_ENV_THREADS", "1")
    assert imp.thread_count(None) == 1 and imp.thread_count(2) == 1
    monkeypatch.delenv("CHAINED_ENV_THREADS")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert imp.thread_count(None) == 1
    if AVAILABLE:
        import numba

        monkeypatch.setenv("OMP_NUM_THREADS", "junk")
        assert imp.thread_count(None) == max(1, numba.get_num_threads())


@needs_numba
@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_implicit_forked_child_runs_on_one_thread():
    """GNU OpenMP's thread pool does not survive fork: a forked child never launches the parallel law."""
    from baselines import implicit as imp

    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        os._exit(0 if imp._FORKED[0] else 1)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 0
    assert not imp._FORKED[0]


@needs_numba
@pytest.mark.parametrize("kw", [{}, {"observer": "kalman", "obs_noise": NOISE}, {"reference": None}])
def test_implicit_compiled_batches_of_any_size_equal_numpy(kw):
    """The compiled law runs eight rows per pass; a batch whose size is not a multiple of eight fills
    the last pass with copies of its last row: every size gives the numpy executor's bits, and a
    row's result does not depend on its neighbours (each row alone equals its batch row)."""
    kw = {"reference": REF, **kw}
    pols = [ImplicitFixedTimeExpert(dt=1e-2, u_max=(50.0, 2500.0), backend=b, **kw) for b in ("numba", "numpy")]
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 5, 7, 8, 9, 13, 15, 17):
        obs = _observations(rng, n, extreme=n == 13)
        state = rng.standard_normal((n, len(pols[0].memory_fields))) * 0.1
        state[:, 0] = rng.choice([0.0, 1.0, 2.0], n)
        start = rng.random(n) < 0.3
        with np.errstate(all="ignore"):
            (u0, m0), (u1, m1) = (pol.control(obs, state, start) for pol in pols)
            assert same_bits(u0, u1) and same_bits(m0, m1), n
            for i in range(n):
                ui, mi = pols[0].control(obs[i:i + 1], state[i:i + 1], start[i:i + 1])
                assert same_bits(ui, u0[i:i + 1]) and same_bits(mi, m0[i:i + 1]), (n, i)


def _u1_test(t):
    return 2.0 + np.sin(t)


def _u2_test(t):
    return np.cos(0.5 * t)


def _shared_and_rows(pol, steps, dt):
    """The shared-time period at each step (alone, as a lockstep batch of 3 rows) and the rows' own
    path for all the steps at once (their times differ)."""
    obs = np.zeros((len(steps), 9), dtype=np.float32)
    obs[:, 4] = 2.0
    obs[:, 8] = np.array(steps, dtype=np.float64) * dt  # float32 times, snapped to k dt
    rows = pol._periods(obs)
    assert rows.shape == (len(steps), 7)
    shared = [pol._periods(np.repeat(obs[i:i + 1], 3, axis=0)) for i in range(len(steps))]
    return shared, rows


@pytest.mark.parametrize("ref", [PaperReference(), BoundedSpeedReference(slope=0.7),
                                 GeneratedReference(_u1_test, _u2_test, (0.0, 2.0, 0.0, 0.0), t_max=3.0)],
                         ids=["paper", "bounded", "generated"])
def test_implicit_shared_period_table_equals_the_rows_path_bitwise(ref):
    """In lockstep (one time for all rows, the scalar env too) the period comes from a table of
    PERIOD_BLOCK steps evaluated at once: at every step it equals, bit for bit, the period each row
    computes for itself, for two dt and two reference objects asked in turn; near the end of a
    generated reference's table, where a block would run past it, the step is evaluated alone (the
    same bits), and past the end the reference still raises."""
    from baselines import implicit as imp

    imp._PERIOD_BLOCKS.clear()
    imp._LAST_PERIOD[0] = None
    other = dataclasses.replace(ref)  # equal, but another object: its own tables
    assert other is not ref
    pols = [ImplicitFixedTimeExpert(dt=dt, reference=r) for dt in (1e-2, 2e-2) for r in (ref, other)]
    steps = list(range(300 if not isinstance(ref, GeneratedReference) else 299))
    results = [_shared_and_rows(pol, steps if pol.dt == 1e-2 else steps[:150], pol.dt) for pol in pols]
    for pol, (shared, rows) in zip(pols, results):
        for i, table in enumerate(shared):
            assert table.shape == (1, 7) and same_bits(table[0], rows[i]), (pol.dt, i)
            assert table.flags.writeable  # (a read-only table would be another type for the compiled law)
    # the four (reference, dt) pairs asked in turn: each from its own table
    for pol in pols:
        for k in (0, 70, 140):
            t = np.float32(k * pol.dt)
            a = pol._periods(np.array([[0, 0, 0, 0, 2, 0, 0, 0, t]] * 2, dtype=np.float32))
            b = pol._periods(np.array([[0, 0, 0, 0, 2, 0, 0, 0, t], [0, 0, 0, 0, 2, 0, 0, 0, 0.5]], dtype=np.float32))
            assert same_bits(a[0], b[0]), (pol.dt, k)
    assert any(r is ref for r, *_ in imp._PERIOD_BLOCKS)
    if isinstance(ref, GeneratedReference):
        imp._PERIOD_FAILED[0] = None
        assert pols[0]._period_at_step(290) is None  # the block would pass t_max = 3 s
        assert imp._PERIOD_FAILED[0][0] is ref and pols[0]._period_at_step(291) is None  # not tried again
        with pytest.raises(ValueError):
            pols[0]._periods(np.full((2, 9), 3.5, dtype=np.float32))


@dataclasses.dataclass(frozen=True)
class _NanAfter(PaperReference):
    """The paper's reference, NaN from ``t_nan`` on (a reference that stops somewhere)."""

    t_nan: float = 1.0

    def state(self, t):
        x = super().state(t)
        return np.where(np.asarray(t)[..., None] >= self.t_nan, np.nan, x)


class _Mutable(Reference):
    """A reference that is not a frozen dataclass: its values can change between steps."""

    def __init__(self):
        self.scale = 1.0

    def state(self, t):
        return PaperReference().state(t) * self.scale

    def control(self, t):
        return PaperReference().control(t) * self.scale


@dataclasses.dataclass(frozen=True)
class _Overflowing(PaperReference):
    """Overflows (a finite result, a numpy warning) from ``t_warn`` on."""

    t_warn: float = 0.5

    def state(self, t):
        x = super().state(t)
        t = np.asarray(t, dtype=np.float64)
        return x + 0.0 * np.minimum(np.exp(np.where(t >= self.t_warn, 800.0, 0.0)), 1.0)[..., None]


def test_implicit_shared_period_edge_cases():
    """Where a table cannot be had, or must not be used, the step is evaluated alone, as before:
    t = -0.0 keeps its sign, a time that does not snap and ``snap_time=False`` use no table, a
    reference that is not a frozen dataclass is evaluated every step, a block that is not finite
    somewhere falls back for that block (and is not retried for PERIOD_BLOCK steps), and a numpy
    warning the reference raises still reaches the caller."""
    from baselines import implicit as imp

    imp._PERIOD_BLOCKS.clear()
    imp._LAST_PERIOD[0] = None

    def shared(pol, t):
        return pol._periods(np.array([[0, 0, 0, 0, 2, 0, 0, 0, t]] * 2, dtype=np.float32))[0]

    def alone(pol, t):  # the one-step path, table or not
        return pol._periods(np.array([[0, 0, 0, 0, 2, 0, 0, 0, t], [0, 0, 0, 0, 2, 0, 0, 0, 7.0]],
                                     dtype=np.float32))[0]

    pol = ImplicitFixedTimeExpert(dt=1e-2, reference=REF)
    for t in (-0.0, 0.0, 0.004, 0.0123, 1.0):
        assert same_bits(shared(pol, t), alone(pol, t)), t
    assert np.signbit(shared(pol, -0.0)[0])
    free = ImplicitFixedTimeExpert(dt=1e-2, reference=REF, snap_time=False)
    assert same_bits(shared(free, 0.5), alone(free, 0.5))
    assert pol._period_at_step(3) is not None
    mutable = _Mutable()
    mut = ImplicitFixedTimeExpert(dt=1e-2, reference=mutable)
    assert mut._period_at_step(3) is None
    before = shared(mut, np.float32(0.03)).copy()
    mutable.scale = 2.0
    assert shared(mut, np.float32(0.04))[1] == 2.0 * shared(pol, np.float32(0.04))[1] != before[1]
    nan = ImplicitFixedTimeExpert(dt=1e-2, reference=_NanAfter(t_nan=1.0))
    for k in (0, 60, 70, 99, 100, 130):
        t = np.float32(k * 1e-2)
        with np.errstate(invalid="ignore"):
            assert same_bits(shared(nan, t), alone(nan, t)), k
    assert nan._period_at_step(70) is None and imp._PERIOD_FAILED[0][2] <= 70
    warn = ImplicitFixedTimeExpert(dt=1e-2, reference=_Overflowing(t_warn=0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the block from 0.1 s overflows (at 0.5 s): silently, the step alone
        first = shared(warn, np.float32(0.1))
    assert np.isfinite(first).all() and imp._PERIOD_FAILED[0][0] is warn.reference
    with pytest.warns(RuntimeWarning, match="overflow"):
        shared(warn, np.float32(0.5))  # where the step itself overflows, the caller is warned as before
