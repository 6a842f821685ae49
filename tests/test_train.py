"""Training entry points with tiny budgets, the rl-zoo3 path, save/load round trips, shipped models."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

import chained_env  # noqa: F401
from train.policies import evaluate_control, load_policy, make_base_policy

ROOT = Path(__file__).resolve().parents[1]
HYPER = ROOT / "train" / "hyperparams"
MODELS = ROOT / "models"
SHIPPED = sorted(p for p in MODELS.glob("*") if (p / "config.json").exists()) if MODELS.exists() else []

pytest.importorskip("stable_baselines3")
from stable_baselines3.common.monitor import Monitor


def _tiny_yaml(tmp_path: Path, name: str, **over) -> Path:
    """The shipped YAML with a tiny network and replay buffer, so a few hundred steps include updates."""
    entry = yaml.safe_load((HYPER / name).read_text())["ChainedTracking-v0"]
    kind = name.split("_")[0].split(".")[0]
    if kind == "ppo":
        entry.update(n_steps=64, batch_size=32, n_epochs=1, policy_kwargs="dict(net_arch=[16])")
    else:
        net = "dict(net_arch=[16], n_quantiles=5)" if kind == "tqc" else "dict(net_arch=[16])"
        entry.update(learning_starts=50, buffer_size=1000, batch_size=16, policy_kwargs=net)
    entry.update(over)
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"ChainedTracking-v0": entry}))
    return path


def _train(tmp_path, algo, mode, *extra, yaml_name=None, steps=300):
    from train.train import main

    yaml_name = yaml_name or (f"{algo}_residual.yml" if mode == "residual" else f"{algo}.yml")
    out = tmp_path / f"{algo}_{mode}"
    argv = [
        "--algo",
        algo,
        "--mode",
        mode,
        "--total-timesteps",
        str(steps),
        "--eval-freq",
        "200",
        "--eval-seeds",
        "100",
        "--save-dir",
        str(out),
        "--run-dir",
        str(tmp_path / "runs"),
        "--hyperparams",
        str(_tiny_yaml(tmp_path, yaml_name)),
        "--no-progress-bar",
        "--verbose",
        "0",
        *extra,
    ]
    return main(argv)


CASES = [
    ("sac", "residual", ()),
    ("sac", "direct", ()),
    ("td3", "residual", ()),
    ("td3", "direct", ()),
    ("tqc", "residual", ()),
    ("ppo", "direct", ("--n-envs", "2")),
    ("ppo", "residual", ("--n-envs", "2", "--normalize", "on")),
]


@pytest.mark.parametrize("algo,mode,extra", CASES, ids=[f"{a}-{m}" for a, m, _ in CASES])
def test_entry_point_smoke_and_round_trip(tmp_path, algo, mode, extra):
    out = _train(tmp_path, algo, mode, *extra)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["mode"] == mode and cfg["algo"] == algo and cfg["total_timesteps"] >= 300
    assert {"python", "numpy", "torch", "stable_baselines3", "gymnasium"} <= set(cfg["versions"])
    assert cfg["command"].startswith("python -m train.train") and (out / "evaluations.csv").exists()
    assert (out / "vecnormalize.pkl").exists() == cfg["normalize"]["obs"]
    assert list((tmp_path / "runs").glob("*/tb"))  # TensorBoard logs

    # Round trip: the loaded policy acts like the model behind the training wrapper stack.
    policy = load_policy(out)
    env = gym.make("ChainedTracking-v0")
    obs, _ = env.reset(seed=7)
    a, _ = policy.predict(obs, None, np.array([True]))
    assert a.shape == (2,) and a.dtype == np.float64 and np.all(np.abs(a) <= 1)
    from train.train import Args, make_env

    args = Args(
        **{
            **cfg["args"],
            "eval_seeds": tuple(cfg["args"]["eval_seeds"]),
            "residual_scale": tuple(cfg["args"]["residual_scale"]),
        }
    )
    wrapped = make_env(args, 7)()
    wobs, _ = wrapped.reset(seed=7)
    if policy.vecnormalize is not None:
        wobs = policy.vecnormalize.normalize_obs(wobs)
    a_model, _ = policy.model.predict(wobs, deterministic=True)
    if mode == "direct":
        np.testing.assert_allclose(a, np.clip(a_model, -1, 1), rtol=1e-6, atol=1e-7)
    else:
        _, _, _, _, info = wrapped.step(a_model)
        # load_policy's float64 actor against SB3's float32 predict: equal to float32 precision ...
        np.testing.assert_allclose(a * env.unwrapped.u_max, info["u"], rtol=1e-6, atol=1e-6)
        # ... and with inference="sb3" (SB3's own predict inside), equal to float64 rounding.
        a_sb3, _ = load_policy(out, env, inference="sb3").predict(obs, None, np.array([True]))
        np.testing.assert_allclose(a_sb3 * env.unwrapped.u_max, info["u"], rtol=1e-9, atol=1e-9)


def test_residual_starts_near_the_expert(tmp_path):
    out = _train(tmp_path, "sac", "residual", steps=40)  # < learning_starts: the initial actor
    policy = load_policy(out)
    rows = evaluate_control(policy, [100], env_kwargs={"horizon": 3.0})
    expert = evaluate_control(
        make_base_policy(policy.config["residual"]["base_policy"], gym.make("ChainedTracking-v0")),
        [100],
        env_kwargs={"horizon": 3.0},
    )
    assert abs(rows[0]["ise"] - expert[0]["ise"]) <= 0.05 * expert[0]["ise"]

    # The final-table CLI and the learning-curve plot on the same folder.
    from train.plot_curves import plot_curves
    from train.policies import main as table

    result = table([str(out), "fixed_time", "--seeds", "5", "--write-eval"])
    assert set(result) == {str(out), "fixed_time"} and result["fixed_time"]["n_episodes"] == 1
    assert json.loads((out / "eval.json").read_text())["test"]["seeds"] == [5]
    assert plot_curves([out], tmp_path / "curves.png").stat().st_size > 0


def test_bc_warm_start_and_dataset_export(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    from train.datasets import load_transitions
    from train.export_expert import main as export

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    data = export(["--episodes", "1", "--dataset-id", "test/expert-v0"])  # a Minari dataset (train.datasets)
    d = load_transitions(data)
    n = d["rewards"].shape[0]
    assert d["observations"].shape == (n, 9) and d["actions"].shape == (n, 2) and d["episode_starts"][0]
    assert d["episode_starts"].sum() == 1 and d["truncated"][-1] and d["metadata"]["policy"] == "implicit"
    out = _train(tmp_path, "sac", "direct", "--bc-dataset", str(data), "--bc-epochs", "1", steps=100)
    bc = json.loads((out / "config.json").read_text())["bc"]
    assert bc["bc_samples"] == n and np.isfinite(bc["bc_loss_last"])


def test_rl_zoo3_path(tmp_path):
    conf = _tiny_yaml(tmp_path, "sac_residual.yml")
    cmd = [
        sys.executable,
        "-m",
        "rl_zoo3.train",
        "--algo",
        "sac",
        "--env",
        "ChainedTracking-v0",
        "--gym-packages",
        "chained_env",
        "-conf",
        str(conf),
        "-n",
        "300",
        "-f",
        str(tmp_path / "zoo"),
        "--eval-freq",
        "-1",
        "--seed",
        "0",
        "--device",
        "cpu",
        "--num-threads",
        "1",
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    assert list((tmp_path / "zoo" / "sac").glob("ChainedTracking-v0_*/ChainedTracking-v0.zip"))


def test_cli_help_lists_every_field():
    res = subprocess.run(
        [sys.executable, "-m", "train.train", "--help"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert res.returncode == 0 and "--residual-t-off" in res.stdout and "--no-progress-bar" in res.stdout


def test_bad_args_are_refused():
    from train.train import main

    with pytest.raises(ValueError, match="mode"):
        main(["--mode", "hybrid"])
    with pytest.raises(ValueError, match="BC warm start"):
        main(["--mode", "residual", "--bc-dataset", "x.npz"])


def test_evaluate_policy_on_the_expert():
    from stable_baselines3.common.evaluation import evaluate_policy

    env = Monitor(gym.make("ChainedTracking-v0", horizon=1.0))
    mean, _ = evaluate_policy(make_base_policy("auto", env), env, n_eval_episodes=1)
    assert -100 <= mean <= 0


@pytest.mark.skipif(not SHIPPED, reason="no shipped models")
@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_model_loads_and_evaluates(path):
    from stable_baselines3.common.evaluation import evaluate_policy

    cfg = json.loads((path / "config.json").read_text())
    for key in ("command", "seed", "total_timesteps", "wall_time_s", "versions"):
        assert key in cfg
    env = Monitor(gym.make(cfg["env_id"], **cfg["env_kwargs"], horizon=1.0))
    mean, _ = evaluate_policy(load_policy(path, env), env, n_eval_episodes=1)
    assert np.isfinite(mean)
