"""rl-zoo3 end to end from the README's set-up (``pip install -e ".[all]"``), offline.

Fast: every module that ``rl_zoo3.train``, ``rl_zoo3.enjoy`` and ``rl_zoo3.record_video`` import
at start-up is importable (``enjoy`` needs ``requests``, which rl-zoo3 does not declare), and each
one's dependency is declared in pyproject's extras. Slow (two fresh processes, ~15 s CPU each):
a 256-step PPO train on ChainedTracking-v0 with train/hyperparams/ppo.yml, then enjoy and
record_video of the saved agent.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parent.parent


def test_zoo_entry_points_import():
    for mod in ("rl_zoo3.train", "rl_zoo3.enjoy", "rl_zoo3.record_video", "rl_zoo3.load_from_hub"):
        importlib.import_module(mod)


def test_zoo_runtime_dependencies_are_declared():
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    train = " ".join(extras["train"])
    render = " ".join(extras["render"])
    assert "rl-zoo3" in train and "requests" in train  # rl_zoo3.enjoy -> load_from_hub -> requests
    assert "moviepy" in render  # rl_zoo3.record_video -> VecVideoRecorder
    assert "render" in extras["all"][0] and "train" in extras["all"][0]


def _run(args, cwd):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "SDL_VIDEODRIVER": "dummy",
           "HF_HUB_OFFLINE": "1"}
    res = subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return res


@pytest.mark.slow
def test_zoo_train_then_enjoy_and_record_offline(tmp_path):
    common = ["--algo", "ppo", "--env", "ChainedTracking-v0", "--gym-packages", "chained_env", "--num-threads", "1"]
    _run(["rl_zoo3.train", *common, "-conf", str(REPO / "train/hyperparams/ppo.yml"), "-n", "256", "--seed", "0",
          "-f", "logs", "--eval-freq", "-1", "--hyperparams", "n_envs:1", "n_steps:128", "batch_size:64", "n_epochs:1"],
         tmp_path)
    run_dir = tmp_path / "logs/ppo/ChainedTracking-v0_1"
    assert (run_dir / "ChainedTracking-v0.zip").is_file()
    assert (run_dir / "ChainedTracking-v0/vecnormalize.pkl").is_file()
    res = _run(["rl_zoo3.enjoy", *common, "-f", "logs", "--exp-id", "1", "-n", "120", "--no-render", "--deterministic"],
               tmp_path)
    assert "Loading running average" in res.stdout
    # record_video has no --gym-packages: train.zoo registers the ids, then runs it
    _run(["train.zoo", "record_video", "--algo", "ppo", "--env", "ChainedTracking-v0", "-f", "logs", "--exp-id", "1",
          "-n", "20", "--deterministic", "-o", str(tmp_path / "videos")], tmp_path)
    assert list((tmp_path / "videos").glob("*.mp4"))
