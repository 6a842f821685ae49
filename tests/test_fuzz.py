"""Fuzz at scale (issue 17): hypothesis strategies for every ``EnvParams`` field (valid and invalid),
every reset option, actions of any dtype, shape and value (+-inf, NaN, 1e30, subnormals) and call
orders (step before reset, after the end, reset with options then without, close then step,
pickling mid-episode), on the scalar and the vector env and both backends, and for the experts'
``predict`` (bad shapes, NaN observations, missing or wrong state).

Properties: outputs finite and in their spaces; reward ``-cost`` with cost in [0, 1] on every
running step, ``-(1 + steps left)`` on a terminating one, exactly -1 after the end (and 0 on a
NextStep autoreset step); errors only ``ValueError`` / ``TypeError`` / Gymnasium's own error types,
with a message naming the thing; same seed and calls = same bits, and the numba and numpy backends
give the same bits.

Two sizes: the reduced form runs in the default suite (``python -m pytest -q``, derandomised, a
few dozen examples per property); ``--runslow`` runs every property at scale (``FUZZ_EXAMPLES``
examples each, default 2000, so >= 10^4 in all):

    python -m pytest -q tests/test_fuzz.py --runslow -k at_scale
"""

from __future__ import annotations

import math
import os
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from chained_env import ChainedTrackingEnv, ChainedTrackingVectorEnv, EnvParams
from chained_env.disturbances import DISTURBANCES
from chained_env.references import REFERENCES

AT_SCALE = int(os.environ.get("FUZZ_EXAMPLES", "2000"))
_COMMON = {
    "deadline": None,
    "database": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
}
REDUCED = settings(max_examples=int(os.environ.get("FUZZ_REDUCED", "12")), derandomize=True, **_COMMON)
SCALE = settings(max_examples=AT_SCALE, **_COMMON)

ALLOWED_ERRORS = (ValueError, TypeError, gym.error.Error)
SPECIAL = [0.0, -0.0, 1.0, -1.0, 0.5, 1e30, -1e30, 1e300, 5e-324, -5e-324, 2.2250738585072014e-308, math.inf, -math.inf,
           math.nan, 1 + 1e-16, -1 - 1e-16]

# -- strategies ---------------------------------------------------------------------------------------
numpy_real = st.sampled_from([float, np.float64, np.float32, np.int64, np.int32])


def _as(kind, x):
    """``x`` as a Python/numpy scalar of ``kind`` (ints only where ``x`` is integral)."""
    if kind in (np.int64, np.int32):
        return kind(x) if float(x).is_integer() and abs(x) < 2**31 else float(x)
    return kind(x)


_SCALE_RUN: list[bool] = [False]


def _light() -> bool:
    """The reduced run draws fewer distinct compiled-kernel configurations (numba compiles one per
    number of error scales, substeps and table mode, seconds each); the at-scale run draws all."""
    return not _SCALE_RUN[0]


@st.composite
def valid_params(draw, vector_numba: bool = False):
    """Keyword arguments of a valid, small configuration (short horizons: a few dozen steps).
    ``vector_numba``: only configurations whose compiled vector kernel is one of a few (numba
    compiles one per table mode, substeps and number of sinusoids)."""
    dt = draw(st.sampled_from([1e-3, 5e-3, 1e-2, 2e-2, 0.05, 0.1, 0.3]))
    kw = {"dt": _as(draw(st.sampled_from([float, np.float64, np.float32])), dt)}
    n = draw(st.integers(1, 40))
    kw["horizon"] = _as(draw(numpy_real), n * dt)
    if draw(st.booleans()):
        kw["u_max"] = draw(st.one_of(st.floats(1e-3, 1e6), st.tuples(st.floats(1e-3, 1e6), st.floats(1e-3, 1e6))))
    if draw(st.booleans()):
        kw["e_max"] = _as(draw(numpy_real), draw(st.sampled_from([1.0, 2, 10.0, 100, 1e3, 1e30])))
    if not vector_numba:
        kw["reference"] = draw(st.sampled_from(sorted(REFERENCES)))
        kw["disturbance"] = draw(st.sampled_from(sorted(DISTURBANCES)))
        kw["substeps"] = draw(st.sampled_from([1, np.int64(1)] if _light() else [1, 2, 3, np.int64(2)]))
        kw["integrator"] = draw(st.sampled_from(["exact", "rk4"]))
    else:
        kw["disturbance"] = draw(st.sampled_from(["random_phase", "zero", "ou", "paper"]))
    if draw(st.booleans()):
        kw["x0"] = tuple(draw(st.lists(st.floats(-3, 3), min_size=4, max_size=4)))
    if draw(st.booleans()):
        kw["e0_scale"] = draw(st.one_of(st.floats(1e-3, 10), st.lists(st.floats(1e-3, 10), min_size=4, max_size=4)))
    if draw(st.booleans()):
        lo = draw(st.floats(1e-4, 1.0))
        kw["e0_norm"] = (lo, lo * draw(st.floats(1.0, 10.0)))
    if draw(st.booleans()):
        kw["obs_noise"] = draw(st.one_of(st.just(0.0), st.floats(0, 0.1), st.lists(st.floats(0, 0.1), min_size=4, max_size=4)))
    if draw(st.booleans()):
        # (numba compiles the kernels once per number of scales: the reduced run keeps four)
        size = {"min_size": 4, "max_size": 4} if _light() else {"min_size": 1, "max_size": 5}
        kw["error_scales"] = tuple(draw(st.lists(st.floats(1e-3, 100), **size)))
    if draw(st.booleans()):
        kw["error_weights"] = draw(st.lists(st.floats(0, 5), min_size=4, max_size=4).filter(lambda w: sum(w) > 0))
    for name in ("w_error", "w_control", "w_rate"):
        if draw(st.booleans()):
            kw[name] = _as(draw(numpy_real), draw(st.sampled_from([0, 0.1, 1.0, 3])))
    if kw.get("w_error", 1.0) + kw.get("w_control", 0.1) + kw.get("w_rate", 0.0) == 0:
        kw["w_error"] = 1.0
    if draw(st.booleans()):
        kw["x2_ref_min"] = draw(st.floats(1e-3, 0.5))
    return kw


BAD = {
    "dt": [0, -1e-3, 1.5, math.nan, math.inf, "0.01", None, True, [0.01], np.float32(math.nan), 1j],
    "horizon": [0, -1, math.inf, math.nan, "10", None, False, 1e-9],
    "u_max": [0, -1, (1, 2, 3), (1, -1), math.nan, "x", None, [[1, 2]], 1j, (True, True)],
    "e_max": [0, -1, 1e31, math.inf, math.nan, "100", None, True, (1, 2)],
    "reference": ["spiral", 3, None, ["paper"], {}],
    "disturbance": ["gale", 3, ["paper"], {}, 1.5],
    "x0": [(1, 2), (math.nan, 0, 0, 0), ("a", 1, 2, 3), 5, [[1, 2], [3, 4]], (1j, 0, 0, 0)],
    "e0_scale": [0, -1, (1, 2), math.nan, "x", (1, 1, 1, 0)],
    "e0_norm": [(1, 0.1), (0, 1), (-1, 1), (1,), 1.0, (math.nan, 1), "ab", (1, math.inf)],
    "integrator": ["euler", 3, None, ["exact"]],
    "substeps": [0, -1, 1.5, True, "2", None, np.float64(2.0)],
    "obs_noise": [-1, math.nan, (1, 2, 3), "x", [True] * 4],
    "error_scales": [(), (0,), (-1,), (math.nan,), "ab", [[1, 2]]],
    "error_weights": [(0, 0, 0, 0), (-1, 1, 1, 1), (1, 2), math.nan, "x"],
    "w_error": [-1, math.nan, math.inf, "1", None, True],
    "w_control": [-0.1, math.nan, "x", None],
    "w_rate": [-1, math.inf, [0.1]],
    "x2_ref_min": [0, -1, math.nan, "x", None],
}
assert set(BAD) == {f for f in EnvParams.__dataclass_fields__}, "a strategy for every EnvParams field"


@st.composite
def invalid_params(draw):
    kw = draw(valid_params())
    name = draw(st.sampled_from(sorted(BAD)))
    kw[name] = draw(st.sampled_from(BAD[name]))
    return kw, name


_DTYPES = ["float16", "float32", "float64", ">f8", "longdouble", "int8", "int64", "uint8", "uint64", "bool",
           "complex64", "complex128", "object", "U3"]


@st.composite
def actions(draw, batch: tuple[int, ...]):
    """An action of any dtype, shape and value; a list now and then; mostly the right shape."""
    want = batch + (2,)
    shape = draw(st.one_of(st.just(want), st.just(want), st.just(want), hnp.array_shapes(min_dims=0, max_dims=3, max_side=3)))
    dtype = draw(st.sampled_from(_DTYPES + ["float64", "float32", "float64"]))
    if dtype == "float64":
        elements = st.one_of(st.sampled_from(SPECIAL), st.floats(-2, 2), st.floats(allow_nan=True, allow_infinity=True))
        arr = draw(hnp.arrays(np.float64, shape, elements=elements))
    elif dtype == "object":
        arr = np.empty(shape, dtype=object)
        for idx in np.ndindex(shape):
            arr[idx] = draw(st.one_of(st.floats(-2, 2), st.none(), st.integers(-(10**30), 10**30), st.text(max_size=2)))
    elif dtype == "U3":
        arr = draw(hnp.arrays("U3", shape, elements=st.text(alphabet="0.12-", max_size=3)))
    elif dtype in ("longdouble", ">f8"):
        arr = draw(hnp.arrays(np.float64, shape, elements=st.sampled_from(SPECIAL))).astype(dtype)
    else:
        arr = draw(hnp.arrays(np.dtype(dtype), shape))
    if draw(st.integers(0, 5)) == 0:
        return arr.tolist()
    return arr


def _action_is_valid(action, batch) -> bool:
    """The documented rule: real numbers (no bool/complex/str/object array; a list of real numbers
    is fine), the shape ``batch + (2,)``, all finite."""
    if isinstance(action, np.ndarray):
        if action.dtype.kind not in "fiu":
            return False
        a = action
    else:
        a = np.asarray(action)
        if a.dtype.kind == "O":
            flat = a.reshape(-1).tolist()
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat):
                return False
            a = np.array([float(v) for v in flat]).reshape(a.shape)
        elif a.dtype.kind not in "fiu":
            return False
    if a.shape != batch + (2,):
        return False
    with np.errstate(all="ignore"):
        return bool(np.isfinite(a.astype(np.float64)).all())


@st.composite
def reset_options(draw, n: int | None = None):
    """``None``, valid ``x0``/``e0`` (per env too for the vector env, and ``reset_mask``), or invalid ones."""
    kind = draw(st.sampled_from(["none", "none", "e0", "x0", "bad"] + (["mask", "per_env"] if n else [])))
    vec4 = st.lists(st.floats(-0.3, 0.3), min_size=4, max_size=4)
    if kind == "none":
        return draw(st.sampled_from([None, {}]))
    if kind == "e0":
        return {"e0": draw(vec4)}
    if kind == "x0":
        return {"x0": (np.array([0.0, 2.0, 0.0, 0.0]) + np.array(draw(vec4))).tolist()}
    if kind == "mask":
        return {"reset_mask": np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))}
    if kind == "per_env":
        return {"e0": np.array(draw(st.lists(vec4, min_size=n, max_size=n)))}
    bad = draw(st.sampled_from([
        {"e0": [0.1, 0.2]}, {"x0": [math.nan, 0, 0, 0]}, {"e0": [1e9, 0, 0, 0]}, {"e0": [0, 0, 0, 0], "x0": [0, 2, 0, 0]},
        {"speed": 1}, {"e0": "abcd"}, {"e0": [1j, 0, 0, 0]}, [1, 2], {1: 2, "e0": [0, 0, 0, 0]},
        {"reset_mask": [True]}, {"reset_mask": "yes"}, {"e0": np.zeros((3, 4, 1))}, {"e0": np.zeros(((n or 1) + 1, 4))},
    ]))
    return bad


def _check_error(exc: BaseException, *names: str) -> None:
    assert isinstance(exc, ALLOWED_ERRORS), f"{type(exc).__name__}: {exc}"
    msg = str(exc).lower()
    assert any(nm.lower() in msg for nm in names), f"message names none of {names}: {exc}"


def _in_box(obs, space) -> None:
    assert isinstance(obs, np.ndarray) and obs.dtype == np.float32, obs.dtype
    assert obs.shape == space.shape
    assert np.isfinite(obs).all(), obs
    assert space.contains(obs), (obs, space.low, space.high)


def _canon(x):
    """Outputs with arrays as (dtype, shape, bytes): memory layout aside, the same bits."""
    if isinstance(x, np.ndarray):
        if x.dtype == object:
            return ("O", x.shape, [_canon(v) for v in x.reshape(-1).tolist()])
        return (x.dtype.str, x.shape, np.ascontiguousarray(x).tobytes())
    if isinstance(x, dict):
        return {k: _canon(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_canon(v) for v in x)
    if isinstance(x, float):
        return ("f", x.hex())
    return x


def _first_difference(x, y, path="out"):
    """Where two canonical outputs differ first (for the assertion message)."""
    if type(x) is not type(y):
        return f"{path}: {type(x).__name__} != {type(y).__name__}"
    if isinstance(x, (list, tuple)):
        if len(x) != len(y):
            return f"{path}: length {len(x)} != {len(y)}"
        for i, (u, v) in enumerate(zip(x, y)):
            d = _first_difference(u, v, f"{path}[{i}]")
            if d:
                return d
        return None
    if isinstance(x, dict):
        for k in x:
            d = _first_difference(x[k], y.get(k), f"{path}.{k}")
            if d:
                return d
        return None
    return None if x == y else f"{path}: {x!r:.200} != {y!r:.200}"


def _assert_same_bits(a, b, what):
    ca, cb = _canon(a), _canon(b)
    assert ca == cb, f"{what}: {_first_difference(ca, cb)}"  # (values: pickle bytes also differ by object identity)



# -- construction -----------------------------------------------------------------------------------
def _construct_valid(kw, backend):
    env = ChainedTrackingEnv(backend=backend, **kw)
    obs, _ = env.reset(seed=0)
    _in_box(obs, env.observation_space)
    out = env.step(np.zeros(2, np.float32))
    _in_box(out[0], env.observation_space)
    return env


def _prop_construct(kw, backend):
    try:
        env = _construct_valid(kw, backend)
    except ValueError as exc:
        # a valid field set may still describe an infeasible reference (Assumption 2) or a start outside the box
        _check_error(exc, "x2_ref", "reference", "e_max")
        return
    p = env.params
    for name in ("dt", "horizon", "e_max", "w_error", "w_control", "w_rate", "x2_ref_min"):
        assert type(getattr(p, name)) is float, name


def _prop_construct_invalid(kw_name, backend):
    kw, name = kw_name
    with pytest.raises(ALLOWED_ERRORS) as info:
        ChainedTrackingEnv(backend=backend, **kw)
    _check_error(info.value, f"`{name}`", "horizon" if name == "dt" else f"`{name}`")


# -- call orders on the scalar env --------------------------------------------------------------------
OPS = st.lists(
    st.one_of(
        st.tuples(st.just("reset"), st.one_of(st.none(), st.integers(0, 2**31), st.just(-1)), reset_options()),
        st.tuples(st.just("step"), actions(())),
        st.tuples(st.just("step"), actions(())),
        st.tuples(st.just("step_ok"), st.floats(-1.5, 1.5)),
        st.tuples(st.just("step_ok"), st.floats(-1.5, 1.5)),
        st.tuples(st.just("step_ok"), st.floats(-1.5, 1.5)),
        st.tuples(st.just("close")),
        st.tuples(st.just("pickle")),
    ),
    min_size=1,
    max_size=30,
)


def _scalar_run(kw, backend, ops):
    """Run ``ops`` on a fresh scalar env, check every property, return the outputs (for bit compares)."""
    env = ChainedTrackingEnv(backend=backend, **kw)
    n_steps = env.n_steps
    started, ended, k, final, seeded = False, False, 0, None, False
    record = []
    for op in ops:
        try:
            if op[0] == "reset":
                _, seed, options = op
                seed = 0 if seed is None and not seeded else seed  # (an unseeded first reset is random)
                res = env.reset(seed=seed, options=options)
                _in_box(res[0], env.observation_space)
                started, ended, k, final = True, False, 0, None
                seeded = True
            elif op[0] in ("step", "step_ok"):
                action = op[1] if op[0] == "step" else np.array([op[1], -op[1] / 2], dtype=np.float32)
                valid = _action_is_valid(action, ())
                res = env.step(action)
                assert started and valid, "step should have raised"
                obs, r, term, trunc, info = res
                _in_box(obs, env.observation_space)
                assert type(r) is float and type(term) is bool and type(trunc) is bool
                assert np.isfinite(info["u"]).all() and np.isfinite(info["x_ref"]).all()
                if ended:  # post-end: hold, -1, flags and observation as at the end
                    assert r == -1.0 and (term, trunc) == final[1:] and np.array_equal(obs, final[0])
                else:
                    k += 1
                    if term:
                        assert r == -(1.0 + n_steps - k) and not trunc
                        assert info["termination_reason"] in ("error_bound", "non_finite")
                    else:
                        assert -1.0 <= r <= 0.0, r
                        assert trunc == (k >= n_steps)
                    if term or trunc:
                        ended, final = True, (obs.copy(), term, trunc)
            elif op[0] == "close":
                res = env.close()
            else:
                env = pickle.loads(pickle.dumps(env))
                res = None
        except ALLOWED_ERRORS as exc:
            if op[0] == "reset":
                _check_error(exc, "option", "seed", "e0", "x0")
            elif op[0].startswith("step"):
                if not started:
                    assert isinstance(exc, gym.error.ResetNeeded), exc
                    _check_error(exc, "reset()")
                else:
                    assert not _action_is_valid(op[1], ()), f"valid action raised: {exc!r}"
                    _check_error(exc, "action")
            else:
                raise
            res = (type(exc).__name__, str(exc))
        record.append(res)
    return record


def _prop_scalar_calls(kw, ops):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ChainedTrackingEnv(backend="numpy", **kw)
        except ValueError:
            return  # (infeasible reference; covered by the construction property)
        a = _scalar_run(kw, "numba", ops)
        b = _scalar_run(kw, "numba", ops)
        c = _scalar_run(kw, "numpy", ops)
    _assert_same_bits(a, b, "same seed and calls, different bits")
    _assert_same_bits(a, c, "numba and numpy backends differ")


# -- call orders on the vector env ----------------------------------------------------------------------
def _vector_ops(n):
    return st.lists(
        st.one_of(
            st.tuples(st.just("reset"), st.one_of(st.none(), st.integers(0, 2**31)), reset_options(n)),
            st.tuples(st.just("step"), actions((n,))),
            st.tuples(st.just("step_ok"), st.lists(st.floats(-1.5, 1.5), min_size=2 * n, max_size=2 * n)),
            st.tuples(st.just("step_ok"), st.lists(st.floats(-1.5, 1.5), min_size=2 * n, max_size=2 * n)),
            st.tuples(st.just("step_ok"), st.lists(st.floats(-1.5, 1.5), min_size=2 * n, max_size=2 * n)),
            st.tuples(st.just("pickle")),
        ),
        min_size=1,
        max_size=25,
    )


def _vector_run(kw, backend, mode, n, ops):
    env = ChainedTrackingVectorEnv(n, autoreset_mode=mode, backend=backend, **kw)
    n_steps = env.n_steps
    started = np.zeros(n, dtype=bool)
    ended = np.zeros(n, dtype=bool)
    final_obs = np.zeros((n, 9), dtype=np.float32)
    seeded = False
    record = []
    for op in ops:
        try:
            if op[0] == "reset":
                _, seed, options = op
                seed = 0 if seed is None and not seeded else seed
                obs, info = env.reset(seed=seed, options=options)
                seeded = True
                assert obs.shape == (n, 9) and np.isfinite(obs).all()
                rows = np.ones(n, bool) if not options or "reset_mask" not in options else np.asarray(options["reset_mask"])
                started |= rows
                ended &= ~rows
                res = (obs, info["t"])
            elif op[0] in ("step", "step_ok"):
                action = op[1] if op[0] == "step" else np.array(op[1]).reshape(n, 2)
                valid = _action_is_valid(action, (n,))
                obs, r, term, trunc, info = env.step(action)
                assert started.all() and valid, "step should have raised"
                _in_box(obs, env.observation_space)
                assert r.dtype == np.float64 and np.isfinite(r).all() and (r <= 0).all(), r
                running = ~term
                assert (r[running] >= -1.0).all(), r
                assert (r[term] <= -1.0).all() and (r[term] >= -(n_steps + 1.0)).all() and (r[term] == np.round(r[term])).all()
                if mode == "Disabled":
                    assert (r[ended] == -1.0).all() and np.array_equal(obs[ended], final_obs[ended])
                    new = (term | trunc) & ~ended
                    final_obs[new] = obs[new]
                    ended |= new
                assert np.isfinite(info["u"]).all()
                res = (obs, r, term, trunc, info["t"], info["termination_reason"])
            else:
                env = pickle.loads(pickle.dumps(env))
                res = None
        except ALLOWED_ERRORS as exc:
            if op[0] == "reset":
                _check_error(exc, "option", "seed", "e0", "x0", "reset_mask")
            elif not started.all():
                assert isinstance(exc, gym.error.ResetNeeded), exc
                _check_error(exc, "reset()")
            else:
                assert not _action_is_valid(op[1], (n,)), f"valid action raised: {exc!r}"
                _check_error(exc, "action")
            res = (type(exc).__name__, str(exc))
        record.append(res)
    return record


def _prop_vector_calls(kw, mode, n, data):
    ops = data.draw(_vector_ops(n))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ChainedTrackingEnv(backend="numpy", **kw)
        except ValueError:
            return
        a = _vector_run(kw, "numba", mode, n, ops)
        b = _vector_run(kw, "numba", mode, n, ops)
        c = _vector_run(kw, "numpy", mode, n, ops)
    _assert_same_bits(a, b, "same seed and calls, different bits")
    _assert_same_bits(a, c, "numba and numpy backends differ")


# -- the experts' predict -------------------------------------------------------------------------------
def _policies():
    from baselines import FixedTimeExpert, ImplicitFixedTimeExpert
    from baselines.classical import (
        BacksteppingController, PDController, SlidingModeController, TerminalSlidingModeController,
    )

    env = ChainedTrackingEnv()
    return env, {
        "fixed_time": FixedTimeExpert.for_env(env),
        "fixed_time_literal": FixedTimeExpert.for_env(env, paper_literal=True),
        "implicit": ImplicitFixedTimeExpert.for_env(env),
        "pd": PDController.for_env(env),
        "backstepping": BacksteppingController.for_env(env),
        "smc": SlidingModeController.for_env(env),
        "terminal_smc": TerminalSlidingModeController.for_env(env),
    }


_POLICY_CACHE: list = []


def _policy(name):
    if not _POLICY_CACHE:
        _POLICY_CACHE.append(_policies())
    return _POLICY_CACHE[0][0], _POLICY_CACHE[0][1][name]


@st.composite
def observations(draw, space):
    n = draw(st.sampled_from([None, 1, 3]))
    width = draw(st.sampled_from([9, 9, 9, 12, 8]))
    shape = (width,) if n is None else (n, width)
    if draw(st.integers(0, 6)) == 0:
        shape = draw(hnp.array_shapes(min_dims=0, max_dims=3, max_side=4))
    lo, hi = np.resize(space.low.astype(np.float64), 12), np.resize(space.high.astype(np.float64), 12)
    inside = hnp.arrays(np.float64, shape, elements=st.floats(0, 1)).map(
        lambda u: lo[: u.shape[-1]] + u * (hi - lo)[: u.shape[-1]] if u.ndim and u.shape[-1] <= 12 else u
    )
    arr = draw(st.one_of(inside, inside, hnp.arrays(np.float64, shape, elements=st.sampled_from(SPECIAL))))
    dtype = draw(st.sampled_from(["float64", "float64", "float32", "int64", "complex128", "bool", "object"]))
    with np.errstate(all="ignore"):
        arr = arr.astype(dtype)
    return arr.tolist() if draw(st.integers(0, 8)) == 0 else arr


def _obs_ok(obs, space) -> bool:
    """Observations the experts must answer with a finite action: real, (9+,) or (N, 9+), finite,
    inside the box, and with |x2_ref| >= 0.1 (the paper's Assumption 2: the laws divide by it)."""
    a = np.asarray(obs)
    if a.dtype.kind not in "fiu" or a.ndim not in (1, 2) or a.shape[-1] < 9:
        return False
    a = a.astype(np.float64)
    inside = (a[..., :9] >= space.low).all() and (a[..., :9] <= space.high).all()
    return bool(np.isfinite(a).all() and inside and (np.abs(a[..., 4]) >= 0.1).all())


def _prop_predict(name, data):
    env, pol = _policy(name)
    space = env.observation_space
    obs = data.draw(observations(space))
    n = np.shape(obs)[0] if np.ndim(obs) == 2 else 1
    state = data.draw(st.sampled_from(["none", "returned", "garbage", "wrong_shape"]))
    start = data.draw(st.sampled_from(["none", "ones", "zeros", "wrong", "scalar"]))
    es = {"none": None, "ones": np.ones(n, bool), "zeros": np.zeros(n, bool), "wrong": np.ones(n + 2, bool),
          "scalar": True}[start]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (overflow warnings on inputs far outside the box are fine)
        if state == "returned":
            _, st_arg = pol.predict(np.zeros((n, 9)) + space.high / 4, None, np.ones(n, bool))
        else:
            st_arg = {"none": None, "garbage": np.full((n, 3), np.nan), "wrong_shape": np.zeros((n + 1, 7))}[state]
        try:
            action, _ = pol.predict(obs, st_arg, es)
        except ALLOWED_ERRORS as exc:
            _check_error(exc, "observation", "state", "episode_start")
            good_state = state in ("none", "returned") or name != "implicit"
            assert not (_obs_ok(obs, space) and good_state and start != "wrong"), f"a good call raised: {exc!r}"
            return
    a = np.asarray(action)
    assert a.dtype == np.float64 and a.shape == ((2,) if np.ndim(obs) == 1 else (np.shape(obs)[0], 2)), a.shape
    assert np.isfinite(a).all() and (np.abs(a) <= 1.0).all(), a


# -- the tests: reduced (default suite) and at scale (--runslow) -------------------------------------------
def _both(prop, *strategies, **named):
    """``(reduced, at_scale)`` hypothesis tests of ``prop``."""
    reduced = REDUCED(given(*strategies, **named)(prop))
    scaled = SCALE(given(*strategies, **named)(prop))

    def at_scale():
        _SCALE_RUN[0] = True
        try:
            scaled()
        finally:
            _SCALE_RUN[0] = False

    at_scale.__doc__ = f"{prop.__name__} at scale ({AT_SCALE} examples)."
    return reduced, pytest.mark.slow(at_scale)


test_construct_valid, test_construct_valid_at_scale = _both(_prop_construct, valid_params(), st.sampled_from(["numba", "numpy"]))
test_construct_invalid, test_construct_invalid_at_scale = _both(
    _prop_construct_invalid, invalid_params(), st.sampled_from(["numba", "numpy"])
)
test_scalar_calls, test_scalar_calls_at_scale = _both(_prop_scalar_calls, valid_params(), OPS)
test_vector_calls, test_vector_calls_at_scale = _both(
    _prop_vector_calls, valid_params(vector_numba=True), st.sampled_from(["NextStep", "SameStep", "Disabled"]),
    st.sampled_from([1, 3]), st.data(),
)
test_predict, test_predict_at_scale = _both(
    _prop_predict,
    st.sampled_from(["fixed_time", "fixed_time_literal", "implicit", "pd", "backstepping", "smc", "terminal_smc"]),
    st.data(),
)


def test_every_reset_option_has_a_strategy():
    from chained_env.core import RESET_OPTIONS

    assert set(RESET_OPTIONS) == {"x0", "e0"}  # reset_options draws both (and the vector env's reset_mask)
