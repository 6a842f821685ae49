"""The env through other RL libraries, as they are: TorchRL's ``GymEnv``/``GymWrapper`` with its own
``check_env_specs``, and skrl's ``wrap_env`` (installed by the ``clients`` extra, which the README's
test command installs)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from chained_env import REASONS, ChainedTrackingVectorEnv

torch = pytest.importorskip("torch")
torchrl_envs = pytest.importorskip("torchrl.envs")
torchrl_utils = pytest.importorskip("torchrl.envs.utils")


def test_unknown_keywords_raise_as_python_does():
    """Libraries parse Python's wording to drop a keyword they offer every env (TorchRL: frameskip)."""
    with pytest.raises(TypeError, match=r"got an unexpected keyword argument 'frameskip'") as err:
        gym.make("ChainedTracking-v0", frameskip=1)
    assert "valid:" in str(err.value) and "u_max" in str(err.value)
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'a' \(and 'b'\)"):
        ChainedTrackingVectorEnv(num_envs=2, a=1, b=2)


@pytest.mark.parametrize("env_id", ["ChainedTracking-v0", "ChainedTrackingPaper-v0"])
def test_torchrl_gymenv_by_id(env_id):
    env = torchrl_envs.GymEnv(env_id)
    env.set_seed(0)
    torch.manual_seed(0)  # (TorchRL's random actions: an error bound may end an episode early)
    torchrl_utils.check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)
    assert td["next", "observation"].shape == (20, 9) and td["action"].shape == (20, 2)
    assert torch.isfinite(td["next", "reward"]).all()


def test_torchrl_gymwrapper_scalar_across_episode_ends():
    env = torchrl_envs.GymWrapper(gym.make("ChainedTracking-v0", horizon=0.3))
    torchrl_utils.check_env_specs(env)
    td = env.rollout(100, break_when_any_done=False)
    assert int(td["next", "done"].sum()) >= 3  # (30-step episodes: it reset and went on)


@pytest.mark.parametrize("mode", ["SameStep", "Disabled"])
def test_torchrl_gymwrapper_vector_across_episode_ends(mode):
    venv = ChainedTrackingVectorEnv(num_envs=4, autoreset_mode=mode, horizon=0.3)
    env = torchrl_envs.GymWrapper(venv)
    torchrl_utils.check_env_specs(env)
    td = env.rollout(100, break_when_any_done=False)
    assert td.shape == (4, 100)
    assert int(td["next", "done"].sum()) >= 4 * 3
    assert torch.isfinite(td["next", "observation"]).all()


def test_vector_env_has_autoreset_mode_as_gymnasium_does():
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    ref = SyncVectorEnv([lambda: gym.make("CartPole-v1")], autoreset_mode=AutoresetMode.SAME_STEP)
    venv = ChainedTrackingVectorEnv(num_envs=2, autoreset_mode="SameStep")
    assert venv.autoreset_mode == ref.autoreset_mode == AutoresetMode.SAME_STEP
    assert ChainedTrackingVectorEnv(num_envs=2).autoreset_mode == AutoresetMode.NEXT_STEP
    assert venv.metadata["autoreset_mode"] == venv.autoreset_mode


@pytest.mark.parametrize("mode", ["NextStep", "SameStep", "Disabled"])
def test_vector_info_has_one_dtype_per_key(mode):
    """Numbers only, one dtype and shape per key at reset, mid-episode, at and after an episode's end,
    a termination included."""
    venv = ChainedTrackingVectorEnv(num_envs=3, autoreset_mode=mode, horizon=0.2, e_max=0.3, e0_norm=(0.2, 0.25))
    _, info = venv.reset(seed=0)
    seen = {k: (v.dtype, v.shape) for k, v in info.items() if not k.startswith("final")}
    rng = np.random.default_rng(0)
    codes = set()
    for _ in range(60):
        _, _, term, trunc, info = venv.step(rng.uniform(-1, 1, (3, 2)).astype(np.float32))
        for k, v in info.items():
            if k.startswith(("final", "_final")):
                continue
            assert v.dtype != object and (v.dtype, v.shape) == seen[k], (k, v.dtype, v.shape, seen[k])
        codes |= set(info["termination_reason"].tolist())
        if mode == "Disabled" and (term | trunc).any():
            venv.reset(options={"reset_mask": term | trunc})
    assert info["termination_reason"].dtype == np.int8
    assert codes <= set(range(len(REASONS))) and 1 in codes  # (e_max = 0.3: some episodes end on the bound)


def test_scalar_info_reason_is_always_a_str():
    env = gym.make("ChainedTracking-v0", e_max=0.3, e0_norm=(0.2, 0.25))
    _, info = env.reset(seed=0)
    assert info["termination_reason"] == ""
    for _ in range(200):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        assert isinstance(info["termination_reason"], str)
        if term or trunc:
            break
    assert term and info["termination_reason"] == "error_bound" == REASONS[1]


def test_skrl_wrap_env_scalar_and_vector():
    wrappers = pytest.importorskip("skrl.envs.wrappers.torch")
    env = wrappers.wrap_env(gym.make("ChainedTracking-v0", horizon=0.3), wrapper="gymnasium")
    obs, _ = env.reset()
    ends = 0
    for _ in range(100):
        obs, r, te, tr, _ = env.step(torch.as_tensor(env.action_space.sample()).reshape(1, -1))
        if bool((te | tr).any()):
            ends += 1
            obs, _ = env.reset()
    assert obs.shape == (1, 9) and ends >= 3
    venv = wrappers.wrap_env(ChainedTrackingVectorEnv(num_envs=4, horizon=0.3), wrapper="gymnasium")
    obs, _ = venv.reset()
    ends = 0
    for _ in range(100):
        obs, r, te, tr, _ = venv.step(torch.rand(4, 2) * 2 - 1)
        ends += int((te | tr).sum())
    assert venv.num_envs == 4 and obs.shape == (4, 9) and r.shape == (4, 1) and ends >= 4 * 3
    assert torch.isfinite(obs).all()



def test_sb3_adapter_gives_each_env_the_reason_by_name():
    pytest.importorskip("stable_baselines3")
    from chained_env.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env(3, seed=0, info_keys=("termination_reason",), horizon=0.3, e_max=0.3, e0_norm=(0.2, 0.25))
    venv.reset()
    names = set()
    for _ in range(40):
        _, _, _, infos = venv.step(np.ones((3, 2), dtype=np.float32))
        names |= {i["termination_reason"] for i in infos}
    assert names <= set(REASONS) and "error_bound" in names
