"""The speed paths compute the same maths: floats vs arrays, tables vs the generic kernel, the fast
scalar core vs the batched core, and the random stream of resets."""

from __future__ import annotations

import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401
from chained_env import ChainedTrackingEnv, EnvParams, zoh_step
from chained_env import model
from chained_env.core import TrackingCore, _cost_constants, make_core, step_cost
from chained_env.disturbances import InBoundDisturbance, SquareWave, SumOfSines
from chained_env.dynamics import zoh_moments
from chained_env.model import cost, error_terms, zoh_update


def test_zoh_update_floats_equal_arrays_bitwise():
    rng = np.random.default_rng(0)
    args = rng.normal(size=(16, 500)) * np.array([5, 5, 5, 5, 50, 2500, 1, 1, 1, 1, 1, 1, 1e-3, 1e-3, 1e-6, 1e-6])[:, None]
    args[6] = 0.01
    args[7], args[8] = 0.5 * args[6] ** 2, args[6] ** 3 / 3
    def call(a):
        return zoh_update(tuple(a[0:4]), tuple(a[4:6]), tuple(a[6:9]), tuple(a[9:16]))

    batched = np.stack(call(args))
    for j in range(args.shape[1]):
        one = call([float(v) for v in args[:, j]])
        assert all(type(v) is float for v in one)
        np.testing.assert_array_equal(np.array(one), batched[:, j])


def test_cost_floats_equal_arrays_and_public_step_cost():
    p = EnvParams(w_rate=0.3, error_weights=(1.0, 2.0, 0.5, 1.0))
    scales, w_e, w_u, w_r = _cost_constants(p)
    rng = np.random.default_rng(1)
    e, a, ap = rng.normal(size=(200, 4)) * 3, rng.uniform(-1, 1, (200, 2)), rng.uniform(-1, 1, (200, 2))
    f = error_terms(np.abs(e.T), scales)
    batched = cost(f, a.T, (a - ap).T, (w_e, w_u, w_r))
    for i in range(200):
        fi = [error_terms(abs(float(v)), scales) for v in e[i]]
        one = cost(fi, a[i].tolist(), (a[i] - ap[i]).tolist(), (w_e, w_u, w_r))
        assert one == batched[i]
    # The public step_cost (u / u_max instead of the clipped action) is the same function.
    np.testing.assert_allclose(step_cost(p, e, a * np.array(p.u_max), a, ap), batched, rtol=1e-14)
    # ... and the documented formula.
    ce = np.sum(np.array(p.error_weights) * np.mean(np.abs(e)[..., None] / (np.abs(e)[..., None] + np.array(scales)), -1), -1)
    ce /= sum(p.error_weights)
    doc = (ce + 0.1 * np.mean(a**2, -1) + 0.3 * np.mean((0.5 * (a - ap)) ** 2, -1)) / 1.4
    np.testing.assert_allclose(batched, doc, rtol=1e-13)


@pytest.mark.parametrize("disturbance", ["random_phase", "sines_other", "paper", "zero"])
@pytest.mark.parametrize("substeps", [1, 3])
def test_tabulated_step_equals_the_generic_kernel(disturbance, substeps):
    """The batched core's step (tables) against :func:`zoh_step` on the realised disturbance."""
    n = 16
    core = TrackingCore(EnvParams(disturbance=disturbance, substeps=substeps, u_max=(50.0, 50.0), e_max=1e6), (n,))
    assert core._dist.mode is not None
    rngs = [np.random.default_rng(i) for i in range(n)]
    core.reset_rows(np.arange(n), rngs)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(60):
        x0, k0, dist = core.x.copy(), core.k.copy(), core.disturbance
        a = rng.uniform(-1, 1, (n, 2))
        _, _, _, _, info = core.step(a, rngs)
        ref = zoh_step(x0, info["u"], k0 * core.params.dt, core.params.dt, dist, substeps)
        worst = max(worst, float(np.max(np.abs(info["x"] - ref) / np.linalg.norm(ref, axis=1)[:, None])))
        np.testing.assert_allclose(info["d"], dist.value(k0 * core.params.dt), rtol=0, atol=1e-13)
    assert worst <= 1e-13, worst


def test_phase_table_coefficients_reproduce_the_moments():
    spec = SumOfSines(((1.0, 0.3), (10.0, 2.0)), ((20.0, 3.0), (10.0, 7.0)), None)
    core = TrackingCore(EnvParams(disturbance=spec, dt=0.05, horizon=2.0), (5,))
    rngs = [np.random.default_rng(10 + i) for i in range(5)]
    core.reset_rows(np.arange(5), rngs)
    dist, d = core.disturbance, core._dist
    for k in (0, 7, 39):
        kk0 = np.full(5, k)
        T, _ = model.gather_rows(core.consts, core._tabs, kk0, kk0)
        m = model.moments(core.consts, core._tabs, T, 0, (slice(None), slice(None)), core._state.block)
        m1, m2, p = np.stack(m[0:4]), np.stack(m[4:8]), m[8]
        i, j, kk, pp = zoh_moments(dist, np.full(5, k * 0.05), 0.05)
        np.testing.assert_allclose(np.stack([m1[0], m1[1], m1[2]]), np.stack([i[:, 0], j[:, 0], kk[:, 0]]), rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(np.stack([m2[0], m2[1], m2[2]]), np.stack([i[:, 1], j[:, 1], kk[:, 1]]), rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(p, pp, rtol=1e-12, atol=1e-20)


CONFIGS = [
    {},
    {"obs_noise": 0.05, "w_rate": 1.0},
    {"disturbance": "sines_other", "substeps": 2},
    {"preset": "paper"},
    {"disturbance": "zero", "reference": "bounded"},
    {"reference": "circle", "e_max": 2.0},
]


@pytest.mark.parametrize("kw", CONFIGS, ids=lambda kw: ",".join(kw) or "default")
def test_scalar_core_backends_agree_bitwise(kw):
    """Same seeds, same actions: the scalar env's core on the default backend (compiled, n = 1) and
    on numpy agree bitwise, through terminations, resets and stepping on past the horizon."""
    from chained_env.params import PRESETS

    kw = dict(kw)
    preset = kw.pop("preset", "default")
    p = EnvParams.from_kwargs(**{**PRESETS[preset], "horizon": 0.3, **kw})
    fast, slow = make_core(p), TrackingCore(p, backend="numpy")
    assert type(fast) is TrackingCore and slow.backend == "numpy"
    r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
    rng = np.random.default_rng(8)
    fast.reset_rows(None, r1)
    slow.reset_rows(None, r2)
    for step in range(2 * p.n_steps + 5):
        if step % 17 == 0:
            (o1, i1), (o2, i2) = fast.observe(r1), slow.observe(r2)
            np.testing.assert_array_equal(o1, o2)
            np.testing.assert_array_equal(i1["x"], i2["x"])
            np.testing.assert_array_equal(fast.disturbance_now(), slow.disturbance_now())
        a = (rng.uniform(-1.5, 1.5, 2) * (0.02 if preset == "paper" else 1.0)).astype(rng.choice([np.float32, np.float64]))
        out1, out2 = fast.step(a, r1), slow.step(a, r2)
        np.testing.assert_array_equal(out1[0], out2[0])
        assert out1[1:4] == out2[1:4] and type(out1[1]) is float and type(out1[2]) is bool
        for key in ("t", "x", "x_ref", "e", "u", "d", "termination_reason"):
            past = fast.k > p.n_steps + 1  # evaluated, not tabulated, rows: rounding may differ
            if past and key in ("x", "e", "d"):
                np.testing.assert_allclose(out1[4][key], out2[4][key], rtol=1e-12, atol=1e-12)
            else:
                np.testing.assert_array_equal(out1[4][key], out2[4][key], err_msg=key)
        if out1[2] or (out1[3] and step < p.n_steps):
            fast.reset_rows(None, r1)
            slow.reset_rows(None, r2)
        np.testing.assert_array_equal(fast.x, slow.x)


def test_make_core_falls_back_to_the_generic_path():
    assert not make_core(EnvParams(integrator="rk4")).tabulated
    assert not make_core(EnvParams(disturbance="ou")).tabulated
    assert not make_core(EnvParams(dt=1e-4, horizon=100.0)).tabulated  # grid too long to tabulate
    assert make_core(EnvParams(), (3,)).tabulated


def _core(dist, backend, n, substeps, generic=False, monkeypatch=None):
    """A core of ``n`` envs (0: the unbatched core) on ``dist``, 0.5 s horizon; ``generic``: with the
    disturbance tables off (every step evaluates the realised disturbance, as before tables)."""
    from chained_env import core as core_mod

    params = EnvParams(disturbance=dist, substeps=substeps, horizon=0.5)
    if not generic:
        return TrackingCore(params, (n,) if n else (), backend=backend)
    with monkeypatch.context() as mp:
        mp.setattr(core_mod._DisturbanceTable, "tabulable", staticmethod(lambda *a: None))
        return TrackingCore(params, (n,) if n else (), backend=backend)


def _trajectory(c, n):
    """Step past the horizon with random (partly out-of-range) actions, resetting one env now and
    then; every output stacked."""
    m = max(n, 1)
    rngs = [np.random.default_rng(100 + i) for i in range(m)]
    rr = rngs if n else rngs[0]
    c.reset_rows(np.arange(m) if n else None, rr)
    rng = np.random.default_rng(0)
    out = []
    for k in range(2 * c.n_steps + 10):  # (past the tables' end: the generic path takes over)
        o, r, _, _, info = c.step(rng.uniform(-1.2, 1.2, (m, 2) if n else (2,)), rr)
        out.append(np.concatenate([np.ravel(o), np.ravel(r), np.ravel(info["x"]), np.ravel(info["d"])]))
        if k % 37 == 5:
            c.reset_rows(np.array([k % m]) if n else None, rngs if n else rr)
        if k == 23:  # (a reset with options, and a copy: its tables are its own)
            c.reset_rows(np.array([0]) if n else None, rngs if n else rr, {"e0": np.full(4, 0.1)})
            c = pickle.loads(pickle.dumps(c))
    return np.array(out)


_BATCH = InBoundDisturbance(np.random.default_rng(5).random((4, 2, 6)), batch_shape=(4,))


@pytest.mark.parametrize("dist", ["square", "random_phase_x5", "worst_case_v1", _BATCH],
                         ids=["square", "random_phase_x5", "worst_case_v1", "batch"])
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_per_env_tables_equal_the_generic_path_bitwise(dist, backend, monkeypatch):
    """Disturbances with parameters per env (drawn at each reset, or given for every env) are
    tabulated per env: the same numbers, bit for bit, as evaluating the realisation at every step,
    for the vector and the unbatched core, with substeps, resets mid-episode (one with options),
    a pickled copy and past the horizon."""
    for n in ((4,) if dist is _BATCH else (0, 4)):
        for substeps in ((1, 3) if n else (1,)):
            fast = _core(dist, backend, n, substeps)
            assert fast._dist.mode == "per_env" and fast.tabulated
            assert (fast.backend == "numba") == (backend == "numba" and model.step_envs is not None)
            slow = _core(dist, backend, n, substeps, generic=True, monkeypatch=monkeypatch)
            assert slow._dist.mode is None
            np.testing.assert_array_equal(_trajectory(fast, n), _trajectory(slow, n))
            assert repr(fast.disturbance) == repr(slow.disturbance)  # (the same realisations)


def test_per_env_tables_only_up_to_their_memory_budget(monkeypatch):
    from chained_env import core as core_mod

    assert TrackingCore(EnvParams(disturbance="square"), (8,))._dist.mode == "per_env"
    monkeypatch.setattr(core_mod, "PER_ENV_TABLE_MAX", 8 * 1001 * 9 - 1)  # (8 envs x 1001 rows x 9 moments)
    assert TrackingCore(EnvParams(disturbance="square"), (8,))._dist.mode is None
    assert TrackingCore(EnvParams(disturbance="square"), (7,))._dist.mode == "per_env"
    assert TrackingCore(EnvParams(disturbance="ou"), (2,))._dist.mode is None  # (re-drawn on a grid of its own)
    assert TrackingCore(EnvParams(disturbance="inbound_random"), (2,))._dist.mode is None  # (a table costs ~60 ms a reset)
    unrealised = SquareWave(batch_shape=(3,))  # (random offsets, batched: realised by the env, generically)
    assert TrackingCore(EnvParams(disturbance=unrealised), (3,))._dist.mode is None


def test_per_env_tables_are_made_in_chunks_and_once_per_listed_case(monkeypatch):
    """A table is evaluated a chunk of rows at a time (the same bits as one call), and a listed
    worst case's table once per core."""
    from chained_env import core as core_mod

    c = TrackingCore(EnvParams(disturbance="worst_case_v1"), (6,))
    rngs = [np.random.default_rng(i) for i in range(6)]
    c.reset_rows(np.arange(6), rngs)
    monkeypatch.setattr(core_mod, "TABLE_CHUNK", 7)
    d = core_mod._DisturbanceTable(c.disturbance_spec, c.params.dt, c.params.substeps, c.n_steps + 1, "exact", 6)
    calls = []
    orig = core_mod._grid_moments
    monkeypatch.setattr(core_mod, "_grid_moments", lambda *a: calls.append(1) or orig(*a))
    case = c.disturbance_spec._cases[3]
    np.testing.assert_array_equal(d.tables(case), c._dist.tables(case))
    assert len(calls) == -(-d.n_rows // 7)
    d.tables(case)  # (kept: no new evaluation)
    assert len(calls) == -(-d.n_rows // 7)
    calls.clear()
    for _ in range(8):  # 48 draws of the 10 cases: at most one table per case not met yet
        c.reset_rows(np.arange(6), rngs)
    assert len(calls) <= len(c.disturbance_spec._cases) * -(-d.n_rows // 7)


def test_reset_stream_is_the_documented_one():
    """Per env: 4 normals and a uniform for the start, then the phases, exactly as drawn by
    ``standard_normal(4)``, ``uniform(log lo, log hi)`` and ``uniform(0, 2 pi, (2, k))``. The norm
    is summed left to right (not BLAS's ``dot``, whose rounding depends on the machine)."""
    env = ChainedTrackingEnv()
    for seed in range(5):
        _, info = env.reset(seed=seed)
        rng = np.random.default_rng(np.random.SeedSequence(seed))
        v = rng.standard_normal(4)
        v /= np.sqrt(((v[0] * v[0] + v[1] * v[1]) + v[2] * v[2]) + v[3] * v[3])
        np.testing.assert_allclose(np.linalg.norm(v), 1.0, rtol=1e-15)
        r = np.exp(rng.uniform(*np.log(env.params.e0_norm)))
        np.testing.assert_array_equal(info["x"], env.reference.state(0.0) + r * v * np.asarray(env.params.e0_scale))
        phase = rng.uniform(0.0, 2.0 * np.pi, size=(2, 1))
        np.testing.assert_array_equal(env.unwrapped._core.disturbance.phase, phase)


def test_scalar_info_arrays_are_fresh():
    env = gym.make("ChainedTracking-v0")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    x = env.unwrapped.state
    info["x"][:] = 0.0
    np.testing.assert_array_equal(env.unwrapped.state, x)


def test_benchmark_script_runs(tmp_path):
    out = tmp_path / "speed.md"
    cmd = [sys.executable, "-m", "benchmarks.run", "--quick", "--no-memory", "--sizes", "8", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600)
    text = out.read_text()
    assert "CartPole-v1" in text and "accuracy" in text.lower()


def test_step_breakdown_accounts_for_the_step():
    from benchmarks.breakdown import PARTS, breakdown

    before = [getattr(cls, name) for cls, name, _ in PARTS]
    res = breakdown(n=16, steps=40, repeats=1)
    # every part was timed (a renamed method would be missing), none counted twice (rest >= 0)
    assert {label for _, _, label in PARTS} <= res.keys()
    assert all(res[k] > 0.0 for k in ("kernel", "resets", "outputs", "info masks")) and res["rest"] >= 0.0
    assert res["termination_reason"] <= res["outputs"]  # a part of the outputs
    assert [getattr(cls, name) for cls, name, _ in PARTS] == before  # the timers are removed again
