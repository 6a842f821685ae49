"""The native vector env: equal to N scalar envs step for step (bitwise), autoreset modes, seeding,
Gymnasium's SyncVectorEnv, O(N) state, and the Stable-Baselines3 adapter."""

from __future__ import annotations

import tracemalloc
import warnings

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401  (registers the ids)
from chained_env import REASONS, ChainedTrackingVectorEnv

# Configurations covering every step path: tabulated random phases (1 and 2 sinusoids, substeps),
# observation noise and the action-rate cost, the paper's fixed disturbance, a generic (re-drawn)
# family and the rk4 integrator.
CONFIGS = {
    "default": {},
    "noise_rate": {"obs_noise": 0.02, "w_rate": 0.5},
    "two_sines_substeps": {"disturbance": "sines_other", "substeps": 3},
    "paper": {"preset": "paper", "horizon": 0.05},
    "square_generic": {"disturbance": "square"},
    "rk4": {"integrator": "rk4", "substeps": 2},
}
SHORT = {"horizon": 0.4}  # 40 steps: episodes end by truncation inside the tests, too


def _actions(rng, n, scale=0.3):
    return rng.uniform(-scale, scale, (n, 2)).astype(np.float32)


def _assert_step_equal(vec_out, scalar_outs, keys=("x", "e", "u", "d", "x_ref")):
    obs, rew, term, trunc, info = vec_out
    np.testing.assert_array_equal(obs, np.stack([o[0] for o in scalar_outs]))
    np.testing.assert_array_equal(rew, np.array([o[1] for o in scalar_outs]))
    np.testing.assert_array_equal(term, np.array([o[2] for o in scalar_outs]))
    np.testing.assert_array_equal(trunc, np.array([o[3] for o in scalar_outs]))
    for k in keys:
        np.testing.assert_array_equal(info[k], np.stack([o[4][k] for o in scalar_outs]), err_msg=k)
    assert [REASONS[c] for c in info["termination_reason"]] == [o[4]["termination_reason"] for o in scalar_outs]


@pytest.mark.parametrize("name", list(CONFIGS))
def test_next_step_autoreset_equals_scalar_envs_bitwise(name):
    kw = {**SHORT, **CONFIGS[name]}
    n = 4
    venv = ChainedTrackingVectorEnv(n, **kw)
    envs = [gym.make("ChainedTracking-v0", **kw) for _ in range(n)]
    obs, info = venv.reset(seed=5)
    outs = [e.reset(seed=5 + i) for i, e in enumerate(envs)]
    np.testing.assert_array_equal(obs, np.stack([o[0] for o in outs]))
    np.testing.assert_array_equal(info["d"], np.stack([o[1]["d"] for o in outs]))
    rng, done, resets = np.random.default_rng(0), np.zeros(n, dtype=bool), 0
    for _ in range(100):
        a = _actions(rng, n, 1.0 if name == "default" else 0.3)
        vec = venv.step(a)
        scal = []
        for i, e in enumerate(envs):
            if done[i]:  # NextStep: the step after the end resets, with reward 0 and no flags
                o, inf = e.reset()
                scal.append((o, 0.0, False, False, {**inf, "u": np.zeros(2)}))
                resets += 1
            else:
                scal.append(e.step(a[i]))
        _assert_step_equal(vec, scal)
        done = vec[2] | vec[3]
    assert resets > 0


def test_same_step_autoreset_equals_scalar_envs():
    n = 3
    venv = ChainedTrackingVectorEnv(n, autoreset_mode="SameStep", obs_noise=0.01, **SHORT)
    envs = [gym.make("ChainedTracking-v0", obs_noise=0.01, **SHORT) for _ in range(n)]
    venv.reset(seed=2)
    for i, e in enumerate(envs):
        e.reset(seed=2 + i)
    rng, ended = np.random.default_rng(1), 0
    for _ in range(90):
        a = _actions(rng, n, 1.0)
        obs, rew, term, trunc, info = venv.step(a)
        for i, e in enumerate(envs):
            o, r, te, tr, inf = e.step(a[i])
            assert r == rew[i] and te == term[i] and tr == trunc[i]
            if te or tr:
                ended += 1
                np.testing.assert_array_equal(info["final_obs"][i], o)
                np.testing.assert_array_equal(info["final_info"]["x"][i], inf["x"])
                assert REASONS[info["final_info"]["termination_reason"][i]] == inf["termination_reason"]
                o, inf = e.reset()
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["x"][i], inf["x"])
            assert info["t"][i] == inf["t"]
        assert np.array_equal(info["_final_obs"], term | trunc) if "_final_obs" in info else not (term | trunc).any()
    assert ended > 0


def test_disabled_mode_resets_by_mask_only():
    venv = ChainedTrackingVectorEnv(3, autoreset_mode="Disabled", **SHORT)
    venv.reset(seed=0)
    for _ in range(venv.n_steps):
        _, _, term, trunc, info = venv.step(np.zeros((3, 2)))
    assert trunc.all() and not term.any()
    obs, info = venv.reset(options={"reset_mask": np.array([True, False, True])})
    assert info["t"].tolist() == [0.0, venv.n_steps * venv.dt, 0.0]
    ref = gym.make("ChainedTracking-v0", **SHORT)
    ref.reset(seed=0)
    ref.reset()  # env 0's generator: the second episode
    np.testing.assert_array_equal(obs[0], ref.unwrapped._core.observe(ref.unwrapped.np_random)[0])


def test_matches_gymnasium_sync_vector_env():
    """Same seeding (env i gets seed + i) and the same NextStep autoreset as SyncVectorEnv."""
    n = 4
    ours = gym.make_vec("ChainedTracking-v0", num_envs=n, vectorization_mode="vector_entry_point", **SHORT)
    sync = gym.make_vec("ChainedTracking-v0", num_envs=n, vectorization_mode="sync", **SHORT)
    o1, _ = ours.reset(seed=9)
    o2, _ = sync.reset(seed=9)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(3)
    for _ in range(120):
        a = _actions(rng, n, 1.0)
        r1, r2 = ours.step(a), sync.step(a)
        for x, y in zip(r1[:4], r2[:4]):
            np.testing.assert_array_equal(x, y)


def test_seed_list_and_per_env_options():
    venv = ChainedTrackingVectorEnv(2)
    e0 = np.array([[0.1, 0.0, 0.0, 0.0], [0.0, 0.0, -0.2, 0.1]])
    _, info = venv.reset(seed=[11, 3], options={"e0": e0})
    np.testing.assert_allclose(info["e"], e0, atol=1e-15)
    a = venv.reset(seed=[11, 3])[0]
    b = gym.make("ChainedTracking-v0").reset(seed=3)[0]
    np.testing.assert_array_equal(a[1], b)
    with pytest.raises(ValueError, match="num_envs"):
        venv.reset(seed=[1, 2, 3])


def test_spaces_dtypes_and_fresh_outputs():
    venv = ChainedTrackingVectorEnv(5, **SHORT)
    obs, info = venv.reset(seed=0)
    assert venv.observation_space.contains(obs) and obs.dtype == np.float32 and obs.shape == (5, 9)
    assert set(info) >= {"t", "x", "x_ref", "e", "u", "d", "termination_reason", "_x"}
    obs2, rew, term, trunc, info2 = venv.step(np.zeros((5, 2), dtype=np.float32))
    assert rew.dtype == np.float64 and term.dtype == bool and trunc.dtype == bool
    x_before = venv._core.x.copy()
    for arr in (obs2, info2["x"], info2["e"], info2["x_ref"], info2["u"], info2["d"]):
        arr[...] = 123.0  # handing out arrays never exposes internal state
    np.testing.assert_array_equal(venv._core.x, x_before)
    obs3, *_ = venv.step(np.zeros((5, 2)))
    assert np.all(np.abs(obs3[:, :4]) < 10)
    with pytest.raises(ValueError, match=r"shape \(5, 2\)"):
        venv.step(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.full((5, 2), np.nan))


def test_state_is_o_of_n_and_steps_do_not_grow_memory():
    n = 256
    venv = ChainedTrackingVectorEnv(n)
    venv.reset(seed=0)
    core = venv._core
    per_env = sum(a.nbytes for a in (core.X, core._k, core.A_prev, core._G, core._phase)) / n
    assert per_env <= 128  # 4 + 2 states, a step count, 2 phases with their cos/sin
    rng = np.random.default_rng(0)
    acts = [_actions(rng, n, 1.0) for _ in range(8)]
    for i in range(50):
        venv.step(acts[i % 8])
    tracemalloc.start()
    for i in range(20):
        venv.step(acts[i % 8])
    first, _ = tracemalloc.get_traced_memory()
    for i in range(300):
        venv.step(acts[i % 8])
    last, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert last - first < 64 * 1024, (first, last)


# -- Stable-Baselines3 adapter --------------------------------------------------------------------------
sb3 = pytest.importorskip("stable_baselines3")


def test_sb3_adapter_follows_the_vec_env_api():
    from chained_env.sb3 import GymnasiumVecEnvToSB3, make_sb3_vec_env

    venv = make_sb3_vec_env(3, seed=4, info_keys=("termination_reason",), **SHORT)
    obs = venv.reset()
    assert isinstance(obs, np.ndarray) and obs.shape == (3, 9) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[2], gym.make("ChainedTracking-v0", **SHORT).reset(seed=6)[0])
    seen_done = False
    for _ in range(venv.get_attr("n_steps")[0] + 1):
        obs, rew, dones, infos = venv.step(np.zeros((3, 2), dtype=np.float32))
        assert isinstance(infos, list) and len(infos) == 3 and rew.shape == (3,) and dones.dtype == bool
        for i in np.flatnonzero(dones):
            seen_done = True
            assert infos[i]["TimeLimit.truncated"] and infos[i]["terminal_observation"].shape == (9,)
            assert obs[i, 8] == 0.0  # already the reset observation
    assert seen_done
    assert venv.get_attr("dt") == [0.01] * 3 and venv.get_attr("dt", [1]) == [0.01]
    assert venv.env_method("__getattribute__", "n_steps") == [40, 40, 40]
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * 3
    assert venv.seed(10) == [10, 11, 12]
    venv.set_attr("custom", 1)
    assert venv.get_attr("custom") == [1, 1, 1]
    with pytest.raises(ValueError, match="shared"):
        venv.set_attr("custom", 2, indices=[0])
    with pytest.raises(ValueError, match="SameStep"):
        GymnasiumVecEnvToSB3(ChainedTrackingVectorEnv(2))
    venv.close()


@pytest.mark.parametrize("algo", ["PPO", "SAC"])
def test_sb3_learns_on_the_adapter(algo):
    from stable_baselines3.common.vec_env import VecMonitor

    from chained_env.sb3 import make_sb3_vec_env

    venv = VecMonitor(make_sb3_vec_env(4, seed=0, **SHORT))
    kwargs = {"n_steps": 32, "batch_size": 64} if algo == "PPO" else {"learning_starts": 32, "batch_size": 32}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = getattr(sb3, algo)("MlpPolicy", venv, seed=0, verbose=0, **kwargs).learn(256)
    assert model.num_timesteps >= 256
