"""Model folders read for their float64 actor without torch (``train.inference.read_inference_model``):
the same actor, bitwise, as the one built from the SB3 model; anything it does not read is loaded by SB3."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import run_python
from train.inference import InferenceModel, numpy_actor, read_inference_model
from train.registry import load_sb3

REPO = Path(__file__).resolve().parent.parent
FOLDERS = sorted(p.parent for p in (REPO / "models").glob("*/config.json"))


def _same_actor(a, b) -> bool:
    if a.signature() != b.signature() or len(a.layers) != len(b.layers):
        return False
    for la, lb in zip(a.layers, b.layers):
        if la[0] != lb[0]:
            return False
        if la[0] == "linear":
            if not (la[1].dtype == lb[1].dtype == np.float64 and np.array_equal(la[1], lb[1]) and np.array_equal(la[2], lb[2])
                    and la[1].flags.c_contiguous == lb[1].flags.c_contiguous):
                return False
        elif la != lb:
            return False
    return np.array_equal(a.low, b.low) and np.array_equal(a.high, b.high) and a.squash == b.squash


@pytest.mark.parametrize("folder", FOLDERS, ids=[f.name for f in FOLDERS])
def test_shipped_models_read_without_torch_give_the_same_actor(folder):
    cfg = json.loads((folder / "config.json").read_text())
    light = read_inference_model(folder / cfg["model_file"], cfg["algo"])
    if cfg["algo"] not in ("sac", "td3"):
        assert light is None  # (PPO: loaded by SB3)
        return
    assert isinstance(light, InferenceModel)
    model = load_sb3(cfg["algo"], folder / cfg["model_file"])
    ref = numpy_actor(model)
    assert numpy_actor(light) is light.actor and _same_actor(light.actor, ref)
    x = np.random.default_rng(0).normal(size=(5, ref.n_in)).astype(np.float32)
    assert np.array_equal(light.actor(x), ref(x))
    assert light.observation_space == model.observation_space and light.action_space == model.action_space


@pytest.mark.parametrize("kwargs, readable", [
    ({"policy_kwargs": {"net_arch": [8, 8], "activation_fn": "Tanh"}}, True),
    ({"policy_kwargs": {"net_arch": [8], "activation_fn": "LeakyReLU"}}, False),  # (not read: SB3 loads it)
    ({"use_sde": True, "policy_kwargs": {"net_arch": [8]}}, False),
])
def test_other_architectures_are_read_exactly_or_left_to_sb3(tmp_path, kwargs, readable):
    import gymnasium as gym
    from stable_baselines3 import SAC
    from torch import nn

    import chained_env  # noqa: F401

    kw = {k: (dict(v, activation_fn=getattr(nn, v["activation_fn"])) if k == "policy_kwargs" and "activation_fn" in v else v)
          for k, v in kwargs.items()}
    model = SAC("MlpPolicy", gym.make("ChainedTracking-v0"), buffer_size=10, seed=0, device="cpu", **kw)
    model.save(tmp_path / "m.zip")
    light = read_inference_model(tmp_path / "m.zip", "sac")
    if not readable:
        assert light is None
        return
    assert _same_actor(light.actor, numpy_actor(model))
    obs = np.random.default_rng(1).normal(size=(4, 9)).astype(np.float32)
    # anything else is the SB3 model's, loaded on first use: its predict is SB3's
    np.testing.assert_array_equal(light.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert light.sb3_model() is light.sb3_model()


def test_a_residual_policy_on_the_read_model_acts_as_on_the_sb3_model():
    from chained_env.scenarios import SUITE
    from train.policies import load_model, load_policy

    folder = REPO / "models/sac_residual_v3_s0"
    env = SUITE["nominal"].make_vec(3)
    light, full = load_model(folder, for_inference=True), load_model(folder)
    assert isinstance(light, InferenceModel) and not isinstance(full, InferenceModel)
    a, b = load_policy(folder, env, model=light), load_policy(folder, env, model=full)
    obs, _ = env.reset(seed=[0, 1, 2])
    sa = sb = None
    for _ in range(30):
        ua, sa = a.predict(obs, sa)
        ub, sb = b.predict(obs, sb)
        np.testing.assert_array_equal(ua, ub)
        obs, *_ = env.step(ua)
    env.close()


def test_the_quick_runs_models_build_without_importing_torch():
    # what a comparison worker does: resolve the quick run's policies and build them for an env
    code = ("import sys\n"
            "from train import compare\n"
            "from chained_env.scenarios import SUITE\n"
            "specs = compare.flat_policies(compare.plan(compare.parse_args(['--quick'])).policies)\n"
            "from train.compare_run import _threaded\n"
            "env = SUITE['nominal'].make_vec(3)\n"
            "pols = [_threaded(s.make, 3)(env) for s in specs]\n"
            "assert len(pols) == 12, len(pols)\n"
            "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules\n"
            # a stochastic action needs the SB3 model: loaded then, with torch's threads as asked
            "res = [p for p in pols if getattr(p, 'mode', '') == 'residual'][0]\n"
            "obs, _ = env.reset(seed=[0, 1, 2])\n"
            "res.predict(obs, None, None, deterministic=False)\n"
            "import torch\n"
            "assert res.model._sb3 is not None and torch.get_num_threads() == 3, torch.get_num_threads()\n")
    run_python(code, cwd=REPO)
