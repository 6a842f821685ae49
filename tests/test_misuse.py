"""Misuse gets a sane answer (issue 17): a regression test for each case.

- stepping after the episode ended, without ``reset()``: the env holds, returns the terminal
  outputs with reward -1 (cost 1) and warns once; scalar env and ``Disabled`` vector env, both
  backends, tabulated and generic paths (``chained_env.core.post_end_outputs``);
- the vector env stepped before ``reset()``: ``ResetNeeded`` on every path;
- action dtypes: any real dtype gives the same numbers on both backends; complex, bool, str and
  object arrays raise ``TypeError`` naming the action;
- numpy scalars as ``EnvParams`` values;
- a headless ``check_env`` is silent (SDL dummy drivers when there is no display).
"""

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401 (registers the ids)
from chained_env import REASONS, ChainedTrackingEnv, ChainedTrackingVectorEnv, EnvParams
from chained_env.core import POST_END_REWARD, check_action
from chained_env.rendering import headless_sdl_defaults

BACKENDS = ("numba", "numpy")
PATHS = ({}, {"integrator": "rk4"}, {"disturbance": "ou"}, {"obs_noise": 0.01})
PATH_IDS = ("tabulated", "rk4", "ou", "noise")


def _post_end_warnings(record):
    return [w for w in record if "called after the episode ended" in str(w.message)]


def _run_to_end(env, action):
    obs, info = env.reset(seed=3)
    total = 0.0
    for _ in range(10_000):
        obs, r, term, trunc, info = env.step(action)
        total += r
        if term or trunc:
            return obs, r, term, trunc, info, total
    raise AssertionError("episode did not end")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("action, ending", [(np.zeros(2), "truncated"), (np.ones(2), "terminated")])
def test_scalar_env_after_the_end_holds_and_pays_minus_one(backend, action, ending):
    env = ChainedTrackingEnv(backend=backend, horizon=0.1, e_max=1.0, e0_norm=(0.01, 0.05))
    obs, _, term, trunc, info, total = _run_to_end(env, action)
    assert (term if ending == "terminated" else trunc) and not (term and trunc)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        outs = [env.step(action) for _ in range(5)]
    assert len(_post_end_warnings(rec)) == 1  # once per env
    for o, rr, te, tr, inf in outs:
        np.testing.assert_array_equal(o, obs)
        assert rr == POST_END_REWARD == -1.0 and type(rr) is float
        assert (te, tr) == (term, trunc) and type(te) is bool
        assert inf["t"] == info["t"] and inf["termination_reason"] == info["termination_reason"]
        np.testing.assert_array_equal(inf["x"], info["x"])
        np.testing.assert_array_equal(inf["u"], [0.0, 0.0])
    assert env.t == info["t"]  # did not advance
    # ending never pays, whatever the loop does after the end
    assert total + sum(o[1] for o in outs) < total
    outs[0][0][:] = 7.0  # the returned arrays are copies
    assert not np.array_equal(env.step(action)[0], outs[0][0])
    # the action is still validated; and reset() starts a live episode again
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan, 0.0]))
    env.reset(seed=3)
    env.step(action)
    assert env.t == pytest.approx(env.dt)


def test_scalar_env_after_the_end_on_the_generic_path():
    env = ChainedTrackingEnv(integrator="rk4", horizon=0.05)
    obs, *_ = _run_to_end(env, np.zeros(2))
    with pytest.warns(UserWarning, match="after the episode ended"):
        o, r, te, tr, _ = env.step(np.zeros(2))
    np.testing.assert_array_equal(o, obs)
    assert (r, te, tr) == (-1.0, False, True)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kw", PATHS, ids=PATH_IDS)
def test_disabled_vector_env_holds_ended_envs_and_matches_scalar_envs(backend, kw):
    """Env 0 terminates early, the others run to the horizon; ended envs are held at -1 per step,
    the live ones stay bitwise equal to scalar envs seeded alike, also after a masked reset."""
    n, steps = 3, 6
    cfg = {"horizon": 0.05, "e_max": 1.0, "e0_norm": (0.01, 0.05), **kw}
    venv = ChainedTrackingVectorEnv(n, autoreset_mode="Disabled", backend=backend, **cfg)
    envs = [ChainedTrackingEnv(backend=backend, **cfg) for _ in range(n)]
    vobs, _ = venv.reset(seed=10)
    for i, e in enumerate(envs):
        np.testing.assert_array_equal(e.reset(seed=10 + i)[0], vobs[i])
    a = np.zeros((n, 2))
    a[0] = 1.0
    ended_at, stepped_after_end = {}, set()
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        for k in range(steps + 3):
            if k == steps:  # env 0 reset alone: it runs again, the others stay held
                vobs, _ = venv.reset(options={"reset_mask": np.array([True, False, False])})
                np.testing.assert_array_equal(envs[0].reset()[0], vobs[0])
                ended_at.pop(0)
            out = venv.step(a)
            for i, e in enumerate(envs):
                so = e.step(a[i])
                np.testing.assert_array_equal(out[0][i], so[0], err_msg=f"obs env {i} step {k}")
                assert out[1][i] == so[1] and out[2][i] == so[2] and out[3][i] == so[3], (i, k)
                for key in ("t", "x", "e", "u"):
                    np.testing.assert_array_equal(out[4][key][i], so[4][key], err_msg=f"{key} env {i} step {k}")
                assert REASONS[out[4]["termination_reason"][i]] == so[4]["termination_reason"]
                if i in ended_at:
                    stepped_after_end.add(i)
                    assert out[1][i] == -1.0
                    np.testing.assert_array_equal(out[0][i], ended_at[i])
                if so[2] or so[3]:
                    ended_at.setdefault(i, so[0].copy())
    assert stepped_after_end == {0, 1, 2} and set(ended_at) == {0, 1, 2}
    assert len(_post_end_warnings(rec)) == 1 + 3  # once per env: the vector env and each scalar env


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kw", PATHS, ids=PATH_IDS)
def test_vector_env_before_reset_raises_reset_needed(backend, kw):
    for mode in ("NextStep", "SameStep", "Disabled"):
        venv = ChainedTrackingVectorEnv(2, autoreset_mode=mode, backend=backend, **kw)
        with pytest.raises(gym.error.ResetNeeded, match=r"reset\(\)"):
            venv.step(np.zeros((2, 2)))
        venv.reset(seed=0, options={"reset_mask": np.array([False, True])})
        with pytest.raises(gym.error.ResetNeeded, match=r"envs \[0\]"):
            venv.step(np.zeros((2, 2)))
        venv.reset(options={"reset_mask": np.array([True, False])})
        assert np.isfinite(venv.step(np.zeros((2, 2)))[1]).all()
    wrapped = gym.make_vec("ChainedTracking-v0", num_envs=2, vectorization_mode="vector_entry_point", integrator="rk4")
    with pytest.raises(gym.error.ResetNeeded):
        wrapped.step(np.zeros((2, 2)))


REAL_ACTIONS = [
    np.array([0.25, -0.5], dtype=np.float16),
    np.array([0.25, -0.5], dtype=np.float32),
    np.array([0.25, -0.5], dtype=np.longdouble),
    np.array([0.25, -0.5], dtype=">f8"),  # non-native byte order
    np.array([0.25, -0.5]),
    [0.25, -0.5],
    (0.25, -0.5),
    np.array([1, -1], dtype=np.int8),
    np.array([3, 0], dtype=np.uint64),
    np.array([10**30, -(10**30)], dtype=object).tolist(),  # Python ints beyond int64
    np.array([0.25, -0.5])[::-1][::-1],  # a view
    np.array([[0.25, 0.0], [-0.5, 0.0]])[:, 0],  # non-contiguous
]


@pytest.mark.parametrize("action", REAL_ACTIONS, ids=lambda a: type(a).__name__ + str(getattr(a, "dtype", "")))
def test_any_real_action_dtype_gives_the_same_numbers_on_both_backends(action):
    ref = np.clip(np.asarray(action, dtype=np.float64), -1, 1)
    outs = []
    for backend in BACKENDS:
        env = ChainedTrackingEnv(backend=backend)
        env.reset(seed=0)
        out = env.step(action)
        env.reset(seed=0)
        outs.append((out, env.step(ref)))
    for (o, o64) in outs:
        np.testing.assert_array_equal(o[0], o64[0])
        assert o[1] == o64[1]
        np.testing.assert_array_equal(o[4]["u"], o64[4]["u"])
    np.testing.assert_array_equal(outs[0][0][0], outs[1][0][0])
    assert outs[0][0][1] == outs[1][0][1]
    for backend in BACKENDS:  # the vector env, batched, alike
        venv = ChainedTrackingVectorEnv(2, backend=backend)
        venv.reset(seed=0)
        batch = np.stack([np.asarray(action)] * 2) if not isinstance(action, (list, tuple)) else [action, action]
        vo = venv.step(batch)
        venv.reset(seed=0)
        np.testing.assert_array_equal(vo[0], venv.step(np.stack([ref, ref]))[0])


@pytest.mark.parametrize(
    "action",
    [np.array([0.1 + 1j, 0.0]), np.array([True, False]), np.array(["a", "b"]), np.array([0.1, None], dtype=object),
     np.array([0.1, 0.2], dtype=object), [0.1, None], [1j, 0], [True, False], np.array(["2000-01-01"] * 2, dtype="M8[D]")],
    ids=["complex", "bool", "str", "object-none", "object-floats", "list-none", "list-complex", "list-bool", "datetime"],
)
@pytest.mark.parametrize("backend", BACKENDS)
def test_non_real_actions_raise_type_error_naming_the_action(action, backend):
    env = ChainedTrackingEnv(backend=backend)
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning on the way
        with pytest.raises(TypeError, match="action"):
            env.step(action)
        venv = ChainedTrackingVectorEnv(2, backend=backend)
        venv.reset(seed=0)
        with pytest.raises(TypeError, match="action"):
            venv.step(np.stack([np.asarray(action)] * 2))


@pytest.mark.parametrize("action", [[[0.1, 0.2], [0.3]], "ab", object(), 0.5, None])
def test_unreadable_actions_raise_value_or_type_errors_naming_the_action(action):
    with pytest.raises((ValueError, TypeError), match="action"):
        check_action(action, ())


def test_numpy_scalars_as_parameters():
    env = gym.make("ChainedTracking-v0", dt=np.float32(0.01), e_max=np.int64(50), horizon=np.int32(5),
                   substeps=np.int64(2), w_rate=np.float16(0.5), x2_ref_min=np.float64(0.2), u_max=np.float32(40))
    p = env.unwrapped.params
    for name in ("dt", "horizon", "e_max", "w_rate", "x2_ref_min"):
        assert type(getattr(p, name)) is float, name  # normalised: no float32/int arithmetic inside
    assert type(p.substeps) is int and p.substeps == 2
    assert (p.e_max, p.horizon, p.dt) == (50.0, 5.0, 0.01)  # float32 read as its shortest decimal
    assert env.unwrapped.n_steps == 500
    env.reset(seed=0)
    assert np.isfinite(env.step(np.zeros(2, np.float32))[1])
    assert EnvParams(dt=np.array(0.02)).dt == 0.02  # a 0-d array too


@pytest.mark.parametrize(
    "kwargs, name",
    [({"dt": np.float32(np.nan)}, "dt"), ({"dt": np.float64(2.0)}, "dt"), ({"dt": True}, "dt"),
     ({"dt": np.bool_(True)}, "dt"), ({"dt": "0.01"}, "dt"), ({"horizon": np.int32(0)}, "horizon"),
     ({"e_max": np.int64(0)}, "e_max"), ({"e_max": np.float64(1e31)}, "e_max"), ({"e_max": 1 + 0j}, "e_max"),
     ({"substeps": np.float64(2.0)}, "substeps"), ({"substeps": np.bool_(True)}, "substeps"),
     ({"w_control": np.float32(-1)}, "w_control"), ({"x2_ref_min": np.int8(0)}, "x2_ref_min"),
     ({"x0": ["a", 1, 2, 3]}, "x0"), ({"x0": [1j, 0, 0, 0]}, "x0"), ({"reference": ["paper"]}, "reference"),
     ({"disturbance": {}}, "disturbance"), ({"e0_norm": [[1, 2]]}, "e0_norm"), ({"error_scales": "ab"}, "error_scales"),
     ({"obs_noise": [True] * 4}, "obs_noise"), ({"integrator": 3}, "integrator"), ({"u_max": np.array([1, 2, 3])}, "u_max")],
)
def test_really_bad_parameters_keep_clear_errors(kwargs, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        EnvParams(**kwargs)


def test_headless_sdl_defaults_keep_explicit_settings():
    env = {}
    assert headless_sdl_defaults(env, "linux")
    assert env == {"SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}
    env = {"SDL_VIDEODRIVER": "x11"}
    headless_sdl_defaults(env, "linux")
    assert env["SDL_VIDEODRIVER"] == "x11"  # a user's explicit choice
    for env, plat in (({"DISPLAY": ":0"}, "linux"), ({"WAYLAND_DISPLAY": "wayland-0"}, "linux"), ({}, "darwin"), ({}, "win32")):
        assert not headless_sdl_defaults(env, plat) and "SDL_VIDEODRIVER" not in env


def test_headless_check_env_is_silent():
    """gymnasium's check_env renders a human-mode env from the spec: in a fresh process with no
    display and no SDL settings, it prints nothing (SDL used to print an XDG_RUNTIME_DIR error)."""
    pytest.importorskip("pygame")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER", "SDL_AUDIODRIVER", "XDG_RUNTIME_DIR")}
    env["CHAINED_ENV_BACKEND"] = "numpy"  # (no compile in the child)
    code = (
        "import warnings, gymnasium as gym, chained_env\n"
        "from gymnasium.utils.env_checker import check_env\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    check_env(gym.make('ChainedTracking-v0').unwrapped)\n"
        "print('warnings:', [str(x.message) for x in w])\n"
    )
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=False,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert res.returncode == 0, res.stderr
    assert res.stderr == "", res.stderr
    assert res.stdout.strip() == "warnings: []"


@pytest.mark.parametrize(
    "scales, vector",
    [((1.0,), False), pytest.param((1.0,), True, marks=pytest.mark.slow),
     pytest.param((0.1, 1.0, 10.0), True, marks=pytest.mark.slow), pytest.param((1, 2, 3, 4, 5), True, marks=pytest.mark.slow)],
)  # (numba compiles the kernels once per number of scales, seconds each: the vector ones run with --runslow)
def test_any_number_of_error_scales_on_both_backends(scales, vector):
    """Found by tests/test_fuzz.py: the compiled kernels failed to compile unless there were four."""
    rewards = []
    for backend in BACKENDS:
        env = ChainedTrackingEnv(error_scales=scales, backend=backend)
        env.reset(seed=0)
        rewards.append(env.step(np.full(2, 0.1))[1])
        if not vector:
            continue
        venv = ChainedTrackingVectorEnv(2, error_scales=scales, backend=backend)
        venv.reset(seed=0)
        rewards.append(float(venv.step(np.full((2, 2), 0.1))[1][0]))  # (env 0: seeded as the scalar env)
    assert len(set(rewards)) == 1 and -1 <= rewards[0] <= 0


def test_vector_reset_masks_and_per_env_options_are_validated():
    venv = ChainedTrackingVectorEnv(3)
    venv.reset(seed=0)
    obs, _ = venv.reset(options={"reset_mask": np.zeros(3, bool)})  # found by the fuzz: crashed
    for kw in ({}, {"disturbance": "ou"}):  # (found by the fuzz: an all-false first reset crashed with OU)
        fresh = ChainedTrackingVectorEnv(2, **kw)
        with pytest.raises(ValueError, match="reset_mask.*no env has been reset"):
            fresh.reset(seed=0, options={"reset_mask": np.zeros(2, bool)})
    assert obs.shape == (3, 9)
    for bad, name in (({"reset_mask": [True]}, "reset_mask"), ({"reset_mask": np.ones(4, bool)}, "reset_mask"),
                      ({"e0": np.zeros((2, 4))}, "e0"), ({"x0": np.zeros((4, 4))}, "x0")):
        with pytest.raises(ValueError, match=name):
            venv.reset(options=bad)
    with pytest.raises(TypeError, match="options"):
        venv.reset(options=[("e0", [0, 0, 0, 0])])
    env = ChainedTrackingEnv()
    with pytest.raises(TypeError, match="options"):
        env.reset(options=[("e0", [0, 0, 0, 0])])


@pytest.mark.parametrize("copier", ["pickle", "deepcopy"])
def test_a_pickled_vector_env_draws_from_its_own_generators(copier):
    """Found by tests/test_fuzz.py (a segfault): the compiled resets kept the generators' raw state
    addresses through pickling, so the copy drew from the original's generators (or freed memory)."""
    import copy
    import pickle

    v = ChainedTrackingVectorEnv(3, backend="numba", horizon=0.05)
    v.reset(seed=0)
    for _ in range(7):  # (NextStep autoresets run the compiled reset)
        v.step(np.zeros((3, 2)))
    w = pickle.loads(pickle.dumps(v)) if copier == "pickle" else copy.deepcopy(v)
    for k in range(12):
        a, b = v.step(np.zeros((3, 2))), w.step(np.zeros((3, 2)))
        np.testing.assert_array_equal(a[0], b[0], err_msg=f"step {k}")
        np.testing.assert_array_equal(a[1], b[1])
