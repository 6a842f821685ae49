"""The compiled (numba) paths equal the numpy ones bitwise: vector step, reset draws, scalar table fills."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from chained_env import REASONS, ChainedTrackingEnv, ChainedTrackingVectorEnv, _rng, jit, model

pytestmark = pytest.mark.skipif(not jit.AVAILABLE, reason="numba is not installed (pip install 'chained-env[fast]')")

CONFIGS = [
    {},  # random-phase sum of sines, one sinusoid per channel
    {"preset": "paper"},  # fixed phases, dt = 1e-3
    {"substeps": 3},
    {"disturbance": "zero"},  # fixed table
    {"disturbance": "paper_x2"},  # fixed table of a scaled signal
    {"disturbance": "sines_other"},  # two sinusoids per channel: the bilinear P terms
    {"disturbance": "sines_other", "substeps": 5},  # substeps x sinusoids > 8: the generic kernel
]


def _assert_same(out_a, out_b, where):
    for j, name in enumerate(("obs", "reward", "terminated", "truncated")):
        np.testing.assert_array_equal(out_a[j], out_b[j], err_msg=f"{name} at {where}")
        assert out_a[j].dtype == out_b[j].dtype, (name, where)
    _assert_same_info(out_a[4], out_b[4], where)


def _assert_same_info(ia, ib, where):
    assert ia.keys() == ib.keys()
    for key, va in ia.items():
        vb = ib[key]
        if key == "termination_reason":
            assert (list(va) if isinstance(va, np.ndarray) else va) == (list(vb) if isinstance(vb, np.ndarray) else vb), where
        elif key == "final_obs":
            for oa, ob in zip(va, vb):
                assert (oa is None and ob is None) or np.array_equal(oa, ob), where
        elif key == "final_info":
            _assert_same_info(va, vb, f"{where} final_info")
        else:
            np.testing.assert_array_equal(va, vb, err_msg=f"info[{key!r}] at {where}")


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()) or "default")
@pytest.mark.parametrize("autoreset_mode", ["NextStep", "SameStep"])
def test_vector_step_numba_equals_numpy(config, autoreset_mode):
    n = 48
    envs = [ChainedTrackingVectorEnv(n, autoreset_mode=autoreset_mode, backend=b, **config) for b in ("numba", "numpy")]
    assert [e._core.backend for e in envs] == ["numba", "numpy"]
    outs = [e.reset(seed=7)[0] for e in envs]
    np.testing.assert_array_equal(*outs)
    rng = np.random.default_rng(0)
    ended = 0
    for k in range(400):
        # Large actions (clipped, many episodes end on the error bound) alternate with small ones.
        a = rng.uniform(-1.5, 1.5, (n, 2)) * (1.0 if k % 3 == 0 else 0.02)
        a = a.astype(np.float32 if k % 2 else np.float64)
        out = [e.step(a) for e in envs]
        _assert_same(out[0], out[1], f"step {k}")
        ended += int(out[0][2].sum())
    assert ended > 10  # the termination branch was exercised
    np.testing.assert_array_equal(envs[0]._core.X, envs[1]._core.X)


def test_vector_numba_equals_scalar_envs_with_options_and_reset_mask():
    n = 6
    venv = ChainedTrackingVectorEnv(n, autoreset_mode="Disabled", backend="numba")
    scal = [ChainedTrackingEnv(backend="numpy") for _ in range(n)]
    e0 = np.random.default_rng(1).uniform(-0.5, 0.5, (n, 4))
    obs, _ = venv.reset(seed=3, options={"e0": e0})
    for i, env in enumerate(scal):
        o, _ = env.reset(seed=3 + i, options={"e0": e0[i]})
        np.testing.assert_array_equal(obs[i], o)
    rng = np.random.default_rng(2)
    for k in range(120):
        a = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        obs, rew, term, trunc, _ = venv.step(a)
        for i, env in enumerate(scal):
            o, r, te, tr, _ = env.step(a[i])
            np.testing.assert_array_equal(obs[i], o, err_msg=f"env {i} step {k}")
            assert r == rew[i] and te == term[i] and tr == trunc[i]
        done = term | trunc
        if done.any():
            obs, _ = venv.reset(options={"reset_mask": done})
            for i in np.flatnonzero(done):
                o, _ = scal[i].reset()
                np.testing.assert_array_equal(obs[i], o)


def test_non_finite_action_is_rejected_and_changes_nothing():
    env = ChainedTrackingVectorEnv(4, backend="numba")
    env.reset(seed=0)
    x, k = env._core.X.copy(), env._core._k.copy()
    a = np.zeros((4, 2), dtype=np.float32)
    a[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        env.step(a)
    np.testing.assert_array_equal(env._core.X, x)
    np.testing.assert_array_equal(env._core._k, k)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 2)))


def test_reset_draws_equal_the_generators_own_calls():
    """The compiled draws advance each PCG64 exactly as ``standard_normal(4)`` then ``random(k)``, and
    turn the uniforms into the radius' exponent and the phases as the numpy path does."""
    rngs = [np.random.default_rng(s) for s in range(40)]
    twins = [np.random.default_rng(s) for s in range(40)]
    addrs = _rng.state_addresses(rngs)
    lo, span = np.log(0.05), np.log(2.0) - np.log(0.05)
    for _ in range(300):
        z, w = _rng.draw_resets(addrs, 4, 3, lo, span)
        for j, r in enumerate(twins):
            np.testing.assert_array_equal(z[j], r.standard_normal(4))
            u = r.random(3)
            np.testing.assert_array_equal(w[:, j], [lo + span * u[0], *(2.0 * np.pi * u[1:])])
    # 2e5 normals from one generator reach the ziggurat's rare branches (tail and wedges) many times.
    z, _ = _rng.draw_resets(addrs[:1], 200_000, 0, lo, span)
    np.testing.assert_array_equal(z[0], twins[0].standard_normal(200_000))
    assert np.abs(z[0]).max() > 3.6541528853610088  # the tail (idx == 0) was drawn
    assert _rng.state_addresses([np.random.Generator(np.random.MT19937(0))]) is None  # not a PCG64: Python draws


def test_reseeding_replaces_the_generators_and_their_addresses():
    n = 3
    env = ChainedTrackingVectorEnv(n, autoreset_mode="Disabled", backend="numba")
    env.reset(seed=0)
    first = env.np_random_generators
    assert type(first) is tuple  # immutable: the compiled resets may keep its state addresses
    for _ in range(5):
        env.step(np.zeros((n, 2)))
    obs, _ = env.reset(seed=11)
    assert env.np_random_generators is not first
    twins = [ChainedTrackingEnv(backend="numpy") for _ in range(n)]
    for i, twin in enumerate(twins):
        np.testing.assert_array_equal(obs[i], twin.reset(seed=11 + i)[0])
    obs, _ = env.reset(options={"reset_mask": np.array([False, True, True])})
    for i in (1, 2):
        np.testing.assert_array_equal(obs[i], twins[i].reset()[0])
    # A core driven with a list of generators checks, per reset row, that they are the same objects.
    core, rngs = env._core, list(env.np_random_generators)
    rngs[1] = np.random.default_rng(123)
    core.reset_rows(np.array([1]), rngs)
    twin = ChainedTrackingEnv(backend="numpy")
    twin.reset(seed=0)
    twin.np_random = np.random.default_rng(123)
    o, _ = twin.reset()
    np.testing.assert_array_equal(core.observe_rows([1], rngs)[0][0], o)


@pytest.mark.parametrize("config", CONFIGS[:3] + CONFIGS[5:], ids=["default", "paper", "substeps3", "sines_other", "sines_other,substeps5"])
def test_scalar_env_numba_equals_numpy(config):
    envs = [ChainedTrackingEnv(backend=b, **config) for b in ("numba", "numpy")]
    assert envs[0]._core.backend == "numba" and envs[1]._core.backend == "numpy"
    rng = np.random.default_rng(0)
    for ep in range(4):
        outs = [e.reset(seed=ep) for e in envs]
        np.testing.assert_array_equal(outs[0][0], outs[1][0])
        _assert_same_info(outs[0][1], outs[1][1], f"reset {ep}")  # d at t = 0 included
        for k in range(300):
            a = (rng.uniform(-1, 1, 2) * (1.0 if ep == 0 else 0.05)).astype(np.float32)
            out = [e.step(a) for e in envs]
            np.testing.assert_array_equal(out[0][0], out[1][0])
            assert out[0][1:4] == out[1][1:4], (ep, k)
            for key in out[0][4]:
                if key == "termination_reason":
                    assert out[0][4][key] == out[1][4][key]
                else:
                    np.testing.assert_array_equal(out[0][4][key], out[1][4][key])
            if out[0][2] or out[0][3]:
                break


def test_backend_argument_and_environment_variable(monkeypatch):
    with pytest.raises(ValueError, match="backend"):
        ChainedTrackingVectorEnv(2, backend="cuda")
    with pytest.raises(ValueError, match="backend"):
        ChainedTrackingEnv(backend="fortran")
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    assert ChainedTrackingVectorEnv(2)._core.backend == "numpy"
    assert ChainedTrackingVectorEnv(2, backend="numba")._core.backend == "numba"  # an explicit choice wins
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "gpu")
    with pytest.raises(ValueError, match="CHAINED_ENV_BACKEND"):
        ChainedTrackingVectorEnv(2)
    monkeypatch.delenv("CHAINED_ENV_BACKEND")
    # Configurations without tables (re-drawn disturbances, RK4) run on numpy whatever the backend.
    assert ChainedTrackingVectorEnv(2, disturbance="ou", backend="numba")._core.backend == "numpy"
    assert ChainedTrackingVectorEnv(2, integrator="rk4", backend="numba")._core.backend == "numpy"
    assert ChainedTrackingVectorEnv(2, obs_noise=(0.1, 0, 0, 0), backend="numba")._core.backend == "numpy"


def _random_obs(n, seed=0):
    rng = np.random.default_rng(seed)
    e = rng.normal(0.0, 1.0, (n, 4)) * np.exp(rng.uniform(-9.0, 3.0, (n, 1)))
    ref = rng.uniform(-3.0, 3.0, (n, 4))
    ref[:3, 0] = 0.0  # x2_ref = 0: the law divides by it (inf/NaN, as numpy gives them)
    t = rng.uniform(0.0, 8.0, (n, 1))
    t[:3] = 7.5  # after Ts: u2 uses the division
    return np.concatenate([e, ref, t], axis=1)


@pytest.mark.parametrize(
    "kw",
    [{}, {"paper_literal": True}, {"exact_zeta4": True}, {"u2_first": 1.0, "signed_s2": False}, {"Ts": 0.0}],
    ids=["corrected", "literal", "exact_zeta4", "unsigned_s2", "Ts0"],
)
def test_fixed_time_expert_numba_equals_numpy(kw):
    from baselines import FixedTimeExpert

    fast = FixedTimeExpert(backend="numba", u_max=(50.0, 2500.0), **kw)
    slow = FixedTimeExpert(backend="numpy", u_max=(50.0, 2500.0), **kw)
    obs64 = _random_obs(3000)
    finite = ~np.isnan(slow.control(obs64)[0]).any(axis=1)  # (an infinite u clips to +-1)
    if not finite.all():  # (x2_ref = 0 rows: predict refuses a NaN action, naming the observation)
        for pol in (fast, slow):
            with pytest.raises(ValueError, match="observation"):
                pol.predict(obs64)
        obs64 = obs64[finite]
    for obs in (obs64, obs64.astype(np.float32)):
        a_fast, s_fast = fast.predict(obs)
        a_slow, s_slow = slow.predict(obs)
        np.testing.assert_array_equal(a_fast, a_slow)
        assert s_fast is None and s_slow is None and a_fast.dtype == a_slow.dtype == np.float64
        for i in (0, 5, 100):  # one observation at a time
            np.testing.assert_array_equal(fast.predict(obs[i])[0], a_slow[i])
    obs64 = _random_obs(3000)
    u_slow = slow.control(obs64)[0]
    np.testing.assert_array_equal(fast.control(obs64)[0], u_slow)  # the raw u too (NaN where x2_ref = 0)
    if not kw.get("exact_zeta4"):  # (which divides by x2, not x2_ref)
        assert not np.isfinite(u_slow[:3, 1]).any()  # the division by x2_ref = 0 was exercised


def test_sig_uses_exact_operations_for_the_laws_powers():
    from baselines.policy import sig

    z = np.random.default_rng(0).normal(0.0, 10.0, 10_000)
    np.testing.assert_array_equal(sig(z, 3), np.sign(z) * (np.abs(z) * np.abs(z) * np.abs(z)))
    np.testing.assert_array_equal(sig(z, 2), z * np.abs(z))
    np.testing.assert_array_equal(sig(z, 0.5), np.sign(z) * np.sqrt(np.abs(z)))
    np.testing.assert_allclose(sig(z, 1.5), np.sign(z) * np.abs(z) ** 1.5)
    assert [sig(float(v), 3) for v in z[:50]] == sig(z[:50], 3).tolist()  # floats and arrays alike


def test_stepping_past_the_tables_and_mixed_action_types():
    """Past the horizon the compiled step hands over to numpy, and actions that are not float arrays
    (lists) take the numpy path; both backends agree throughout. (The envs no longer step past the
    end, tests/test_misuse.py: the cores are stepped directly there.)"""
    n = 5
    kw = {"horizon": 0.3, "autoreset_mode": "Disabled"}
    envs = [ChainedTrackingVectorEnv(n, backend=b, **kw) for b in ("numba", "numpy")]
    for env in envs:
        env.reset(seed=2)
    steps = envs[0]._core.n_steps
    rng = np.random.default_rng(3)
    for k in range(steps + 6):
        a = rng.uniform(-0.1, 0.1, (n, 2))
        a = a.tolist() if k % 4 == 1 else a
        out = [env._core.step(a, env.np_random_generators) if k >= steps else env.step(a) for env in envs]
        _assert_same(out[0], out[1], f"step {k}")
    assert envs[0]._core.k.max() == steps + 6
    obs, _ = envs[0].reset(seed=2)
    np.testing.assert_array_equal(obs, envs[1].reset(seed=2)[0])
    for k in range(3):  # and back inside the tables
        a = np.full((n, 2), 0.05)
        _assert_same(envs[0].step(a), envs[1].step(a), f"after reset {k}")


@pytest.mark.parametrize("u_max, reason", [(1e35, "error_bound"), (1e300, "non_finite")])
def test_huge_errors_end_with_clipped_observations(u_max, reason):
    """Errors beyond float32 (u_max 1e35: finite, past e_max) and a plant driven to inf/NaN
    (u_max 1e300): both backends end those envs alike, with clipped, finite observations."""
    import warnings

    n = 4
    kw = {"u_max": (u_max, u_max), "e_max": 1e30}
    envs = [ChainedTrackingVectorEnv(n, backend=b, **kw) for b in ("numba", "numpy")]
    for env in envs:
        env.reset(seed=0)
    a = np.array([[1.0, 1.0], [-1.0, 1.0], [0.0, 0.0], [1.0, -1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning from the casts either
        out = [env.step(a) for env in envs]
    _assert_same(out[0], out[1], "first step")
    assert np.isfinite(out[0][0]).all()
    assert list(out[0][2]) == [True, True, False, True]
    assert {REASONS[c] for c in out[0][4]["termination_reason"][[0, 1, 3]]} == {reason}
    np.testing.assert_array_equal(np.abs(out[0][0][[0, 1, 3], 1]), np.float32(1e30))  # e2 at the bound


def test_kernel_choice_and_vectorisation():
    """Configs up to 8 substeps x sinusoids get a compiled record with the counts in its type (a kernel
    of their own), others the generic one; the default config's arithmetic loop
    (:func:`chained_env.model._arith_py`) compiles to packed (SIMD) divisions on x86-64. Silent ways
    to lose that (about 1.6x slower): a call left in the loop (reference counting of an array passed
    to a callee), rows of one 2-d block written in the loop (more run-time overlap checks than LLVM
    allows), a branch, or a loop index into a tuple (a switch)."""
    import platform

    def tags(**kw):
        rec = ChainedTrackingVectorEnv(2, backend="numba", **kw)._core._rec
        return tuple(rec.dtype[f].shape[0] for f in ("tag_S", "tag_ns", "tag_mode"))

    assert tags() == (1, 1, 2)  # S = 1, ns = 1, mode 1 (sum of sines) + 1
    assert tags(disturbance="zero", substeps=3) == (3, 0, 1)
    assert tags(disturbance="sines_other", substeps=5) == (0, 0, 0)  # 10 > 8: the generic kernel
    env = ChainedTrackingVectorEnv(8, backend="numba")
    env.reset(seed=0)
    env.step(np.zeros((8, 2)))
    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("the packed-division check reads x86-64 assembly")
    kernel = model.step_arith
    asms = [kernel.inspect_asm(sig) for sig in kernel.signatures]
    if not any(re.search(r"\bv?div[sp]d\b", a) for a in asms):  # loaded from numba's cache: no assembly kept
        pytest.skip("the kernel was loaded from numba's on-disk cache, which keeps no assembly to inspect")
    assert any(re.search(r"\bv?divpd\b", a) for a in asms), "the vector step's arithmetic loop is no longer vectorised"


def numba_record(rec):
    from numba import typeof

    return typeof(rec).dtype


def _same_bits(a, b):
    """Equal values, equal signs of zero, NaN where NaN."""
    return bool(np.all(((a == b) & (np.signbit(a) == np.signbit(b))) | (np.isnan(a) & np.isnan(b))))


def test_implicit_solvers_numba_equal_numpy():
    """The compiled Newton solves (row by row) give the batched numpy ones' results bitwise, over
    twelve decades of scale, zero targets, ``rho = 0`` and ``K = 0`` rows, NaN and inf inputs."""
    from baselines import implicit as imp

    solvers = imp._compiled_solvers()
    rng = np.random.default_rng(1)
    n = 4000
    for trial in range(12):
        scale = 10.0 ** rng.uniform(-8.0, 4.0, n)
        s = rng.standard_normal(n) * scale * rng.choice([0.0, 1.0], n, p=[0.05, 0.95])
        K = np.abs(rng.standard_normal(n)) * rng.choice([0.0, 1.0, 100.0], n)
        A = rng.standard_normal(n) * scale
        rho = np.abs(rng.standard_normal(n)) * rng.choice([0.0, 1e-3, 1.0], n)
        sigma = rng.standard_normal(n) * scale * rng.choice([0.0, 1.0], n)
        s[:2], A[2:4], sigma[4] = (np.nan, np.inf), (np.inf, np.nan), -np.inf
        dt = (1e-2, 1e-3, 5e-2)[trial % 3]
        with np.errstate(all="ignore"):
            assert _same_bits(imp._solve_target(solvers, s, K, dt, 10.0, 10.0), imp.implicit_sign_target(s, K, dt, 10.0, 10.0))
            for r in (rho, 0.5 * dt):
                assert _same_bits(imp._solve_surface(solvers, A, r, sigma, 20.0, 20.0), imp.solve_surface(A, r, sigma, 20.0, 20.0))
    # One row with a scalar rho (a scalar env's call): the rows handed to numba are the solver's own
    # (a broadcast view made numba warn, reading its `writeable` flag, at its first call in a process).
    def spy(*args):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert all(a.flags.writeable for a in args if isinstance(a, np.ndarray))
        return solvers[1](*args)

    one = imp._solve_surface((solvers[0], spy), A[5:6], 0.005, sigma[5:6], 20.0, 20.0)
    assert _same_bits(one, imp.solve_surface(A[5:6], 0.005, sigma[5:6], 20.0, 20.0))


def test_implicit_expert_closed_loop_numba_equals_numpy():
    """The implicit expert on the vector env (random resets, past Ts so both subsystems solve): the
    same actions and observations with either backend, and its memory alike."""
    from baselines import ImplicitFixedTimeExpert

    n, runs = 32, []
    for backend in ("numba", "numpy"):
        env = ChainedTrackingVectorEnv(n, backend="numba")
        policy = ImplicitFixedTimeExpert.for_env(env, backend=backend)
        assert policy.backend == backend
        obs, _ = env.reset(seed=3)
        state, start, trace = None, np.ones(n, dtype=bool), []
        for _ in range(320):  # 3.2 s > Ts = 2.53 s
            a, state = policy.predict(obs, state, start, True)
            obs, _, term, trunc, _ = env.step(a)
            start = term | trunc
            trace.append((a, obs, state))
        runs.append(trace)
    for (a, o, m), (a2, o2, m2) in zip(*runs):
        assert _same_bits(a, a2) and _same_bits(o, o2) and _same_bits(m, m2)
