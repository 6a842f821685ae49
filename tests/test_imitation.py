"""train.imitation (issue 14, item 5): a direct policy cloned from the implicit expert by DAgger.

- the policy's own memory (the one-step disturbance estimate) is the expert's (to the float32
  rounding of the observed reference), when the same controls are applied: this is what makes the DAgger labels the expert's on the learner's
  history, and the policy's features what the expert uses;
- a tiny end-to-end run (expert data, fit, one DAgger iteration, save, load) learns: its actions on
  fresh states are far closer to the expert's than an untrained network's;
- the shipped models load through ``train.policies.load_policy`` (and compare's loader), act
  deterministically, and keep their memory through ``state``/``episode_start``.
"""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import gymnasium as gym

import chained_env  # noqa: F401
from baselines.implicit import MEMORY_FIELDS, ImplicitFixedTimeExpert
from chained_env import ChainedTrackingVectorEnv
from train import imitation
from train.imitation import (
    FeatureSpec,
    ImitationPolicy,
    TrainConfig,
    advance_memory,
    collect,
    control_to_target,
    disturbance_estimate,
    make_model,
)

REPO = Path(__file__).resolve().parent.parent
SHIPPED = sorted(p.parent for p in (REPO / "models").glob("*/config.json")
                 if json.loads(p.read_text()).get("loader") == "imitation")


@pytest.fixture(autouse=True)
def _numpy_backend(monkeypatch):
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")  # no numba compile in these short runs


@pytest.fixture(scope="module")
def env():
    return gym.make("ChainedTracking-v0")


def test_memory_is_the_experts(env):
    expert = ImplicitFixedTimeExpert.for_env(env)
    assert len(MEMORY_FIELDS) == imitation.MEMORY_WIDTH
    venv = ChainedTrackingVectorEnv(6, autoreset_mode="Disabled")
    obs, _ = venv.reset(seed=list(range(6)))
    mine, theirs, checked = np.zeros((6, 6)), None, 0
    d1, d2 = expert.d1max, expert.d2max
    for k in range(300):  # across Ts = 2.53 s
        o = np.asarray(obs, np.float64)
        theirs_prev = theirs
        u, theirs = expert.control(o, state=theirs, episode_start=np.full(6, k == 0))
        m1, d2_hat, m2 = disturbance_estimate(o, mine, venv.dt, d1, d2)
        if k >= 2 and o[0, 8] < 2.5:
            # the expert's own estimate: its control with the memory minus its control without
            # (d_hat = 0): u1 = f(obs) - d1_hat, and before Ts u2 = u2_ref - d2_hat
            fresh = theirs_prev.copy()
            fresh[:, 0] = 0.0
            u0, _ = expert.control(o, state=fresh)
            u_mem, _ = expert.control(o, state=theirs_prev)
            np.testing.assert_allclose(u0 - u_mem, np.stack([m1, d2_hat], axis=-1), rtol=0, atol=2e-3)
            checked += 1
        mine = advance_memory(mine, o, np.clip(u, -venv.u_max, venv.u_max), m2)
        # equal up to the float32 rounding of the observed reference (the expert reads x2_ref, x4_ref
        # from the reference itself, in float64; the policy from its observation)
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-4)
        assert mine[:, 0].tolist() == theirs[:, 0].tolist()
        # the expert given *our* memory acts as with its own (the DAgger label)
        obs, *_ = venv.step(np.clip(u / venv.u_max, -1, 1))
    assert np.any(mine[:, 5] != 0) and checked > 200


def test_features_and_action_map(env):
    spec = FeatureSpec.for_env(env)
    assert spec.dim == len(imitation.feature_names(spec)) == 4 * 5 + 5 + 5 + 1 + 2
    obs = np.zeros((3, 9))
    obs[:, 8] = [0.0, 2.52, 2.53]
    x = imitation.features(obs, np.zeros(3), np.zeros(3), spec)
    assert x.shape == (3, spec.dim) and x.dtype == np.float32
    assert list(x[:, -3]) == [0.0, 0.0, 1.0]  # the phase t >= Ts (2.5298 s)
    u = np.array([[1e-3, -4.0], [50.0, -2500.0], [-70.0, 0.5]])
    back = imitation.action_to_control(control_to_target(u, spec, limit=1.0), spec)
    np.testing.assert_allclose(back, np.clip(u, -np.array(spec.u_max), spec.u_max), rtol=1e-12)
    with pytest.raises(ValueError, match="power"):
        FeatureSpec.for_env(env, power=0.5)
    with pytest.raises(ValueError, match="obs_high"):
        FeatureSpec(obs_high=(1.0,))


def test_tiny_dagger_learns_the_expert(env, tmp_path):
    expert = ImplicitFixedTimeExpert.for_env(env)
    spec = FeatureSpec.for_env(env)
    spec = FeatureSpec(**{**spec.__dict__, "Ts": float(expert.Ts)})
    rng = np.random.default_rng(0)
    model = make_model(spec, (64, 64), seed=0)
    policy = ImitationPolicy(model, spec, inference="sb3")
    short = {"horizon": 3.0}  # across Ts = 2.53 s
    X, U, st = collect(policy, expert, [7, 8, 9, 10], 1.0, rng, env_kwargs=short)
    assert st["samples"] == len(X) == 4 * 300
    Y = control_to_target(U, spec)
    Xt, Ut, _ = collect(policy, expert, [20, 21], 1.0, rng, env_kwargs=short)  # fresh states
    Yt = control_to_target(Ut, spec)

    def err():
        return float(np.mean((policy.act(Xt) - Yt) ** 2))

    before = err()
    loss = imitation.fit(model, X, Y, 600, 256, 3e-3, rng)
    after = err()
    assert after < 0.3 * before, (before, after, loss)  # (an untrained or broken fit: about 1x)
    # one DAgger iteration with the learner acting: labels on its states, mixture reported
    X2, U2, st2 = collect(policy, expert, [30, 31], 0.5, rng, env_kwargs=short)
    assert 0.3 < st2["expert_fraction"] < 0.7 and len(X2) == len(U2) > 0


def test_train_save_load_round_trip(tmp_path, env):
    cfg = TrainConfig(iterations=1, envs_per_iteration=2, grad_steps=60, final_grad_steps=60, batch=128,
                      net_arch=(32,), eval_seeds=(100,), env_kwargs={"horizon": 3.0}, save_dir=str(tmp_path / "m"))
    rec = imitation.train(cfg, log=lambda *_: None)
    assert [r["iteration"] for r in rec["curve"]] == [0, 1]
    folder = tmp_path / "m"
    for f in ("model.zip", "config.json", "eval.json", "evaluations.csv", "README.md"):
        assert (folder / f).is_file(), f
    from train.policies import check_model_folder, load_policy

    cfg_json = check_model_folder(folder)
    assert cfg_json["loader"] == "imitation" and cfg_json["mode"] == "direct"
    p = load_policy(folder, env)
    assert isinstance(p, ImitationPolicy)
    obs = np.zeros((2, 9), np.float32)
    a1, s1 = p.predict(obs, None, np.ones(2, bool))
    a2, s2 = p.predict(obs, None, np.ones(2, bool))
    np.testing.assert_array_equal(a1, a2)
    with pytest.raises(ValueError, match="state"):
        p.predict(obs, np.zeros((2, 3)))


@pytest.mark.skipif(not SHIPPED, reason="no shipped imitation models")
@pytest.mark.parametrize("folder", SHIPPED[:1], ids=lambda p: p.name)
def test_shipped_model_loads_and_acts_deterministically(folder, env):
    from train.compare import resolve_policies
    from train.policies import load_policy

    p = load_policy(folder, env)
    assert p.mode == "direct" and p.safety is None
    venv = ChainedTrackingVectorEnv(2, autoreset_mode="Disabled")
    runs = []
    for _ in range(2):
        obs, _ = venv.reset(seed=[1000, 1001])
        state, start, acts = None, np.ones(2, bool), []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(300):
                a, state = p.predict(obs, state, start)
                start = np.zeros(2, bool)
                acts.append(a)
                obs, *_ = venv.step(a)
        runs.append(np.array(acts))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.all(np.abs(runs[0]) <= 1)
    (spec,) = resolve_policies([str(folder)])
    assert isinstance(spec.make(env), ImitationPolicy)
