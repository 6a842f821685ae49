"""Training loses nothing (train.durable): no silent overwrite, atomic model folders, resume after a kill.

- an existing model folder is refused (exit status 2, the message names the folder and --overwrite)
  and left byte for byte as it was;
- training subprocesses killed with SIGKILL at named points (``CHAINED_TRAIN_FAULT``: before the
  first checkpoint, between checkpoints, during the final save, and during the final save of an
  --overwrite run) leave no model folder (or the old one, unchanged), only a hidden partial one that
  the model discovery skips and load_policy refuses; ``--resume`` finishes each, and the finished
  model equals an uninterrupted run's bit for bit (parameters, optimiser states, learning curve);
- the same for PPO with VecNormalize (in-process stand-in for the kill), DAgger (train.imitation)
  and a sweep (train.sweep: a resumed worker skips the finished trials and queues the killed one).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
optuna = pytest.importorskip("optuna")

from train import durable, imitation
from train.policies import _model_dirs, check_model_folder, load_policy
from train.sweep import main as sweep_main
from train.sweep import make_storage
from train.train import main

ROOT = Path(__file__).resolve().parents[1]
SAC_YAML = {"ChainedTracking-v0": {
    "n_timesteps": 200, "n_envs": 2, "policy": "MlpPolicy", "learning_rate": 3e-4, "buffer_size": 1000,
    "batch_size": 16, "learning_starts": 50, "gamma": 0.99, "tau": 0.005, "train_freq": 1, "gradient_steps": 1,
    "ent_coef": "auto_0.01", "policy_kwargs": "dict(net_arch=[16])"}}
PPO_YAML = {"ChainedTracking-v0": {
    "n_timesteps": 256, "n_envs": 2, "policy": "MlpPolicy", "normalize": "dict(norm_obs=True, norm_reward=False)",
    "n_steps": 32, "batch_size": 32, "n_epochs": 2, "learning_rate": 3e-4, "policy_kwargs": "dict(net_arch=[16])"}}


@pytest.fixture(autouse=True)
def _numpy_backend(monkeypatch):
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")  # no numba compile in these short runs
    monkeypatch.delenv(durable.FAULT_ENV, raising=False)
    durable.reset_fault_counts()


def _argv(tmp_path: Path, save: Path, algo: str = "sac", *extra: str) -> list[str]:
    conf = tmp_path / f"{algo}.yml"
    conf.write_text(yaml.safe_dump(SAC_YAML if algo == "sac" else PPO_YAML))
    mode = ["--mode", "direct"] + (["--action-power", "3", "--vec-env", "dummy"] if algo == "ppo" else [])
    return ["--algo", algo, *mode, "--dt", "0.04", "--total-timesteps", "200" if algo == "sac" else "256",
            "--eval-freq", "100" if algo == "sac" else "128", "--eval-seeds", "100",
            "--checkpoint-freq", "60" if algo == "sac" else "64",
            "--save-dir", str(save), "--run-dir", str(tmp_path / "runs"), "--hyperparams", str(conf),
            "--no-progress-bar", "--verbose", "0", *extra]


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _tensors(model_zip: Path) -> dict[str, np.ndarray]:
    """Every tensor of an SB3 zip (policy parameters and the optimisers' states)."""
    import torch

    out = {}

    def walk(prefix, v):
        if isinstance(v, torch.Tensor):
            out[prefix] = v.detach().numpy()
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}", x)
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(f"{prefix}.{i}", x)

    with zipfile.ZipFile(model_zip) as z:
        for name in z.namelist():
            if name.endswith(".pth"):
                walk(name, torch.load(io.BytesIO(z.read(name)), weights_only=False))
    return out


def _assert_same_model(a: Path, b: Path, model_file: str = "model.zip") -> None:
    ta, tb = _tensors(a / model_file), _tensors(b / model_file)
    assert ta.keys() == tb.keys() and ta
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    ca, cb = (json.loads((d / "eval.json").read_text())["curve"] for d in (a, b))
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in ca] == \
           [{k: v for k, v in r.items() if k != "wall_s"} for r in cb]


def _visible(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if not p.name.startswith("."))


# -- no silent overwrite --------------------------------------------------------------------------------
def test_existing_folder_is_refused_and_left_unchanged(tmp_path):
    folder = tmp_path / "models" / "ppo_direct_s0"
    shutil.copytree(ROOT / "models" / "ppo_direct_s0", folder)
    (folder / "sub").mkdir()
    (folder / "sub" / "note.txt").write_text("mine")
    before = _hashes(folder)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "train.train", "--algo", "ppo", "--mode", "direct", "--seed", "0",
           "--total-timesteps", "2048", "--save-dir", str(folder), "--run-dir", str(tmp_path / "runs")]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2, res.stderr[-2000:]
    assert str(folder) in res.stderr and "--overwrite" in res.stderr
    assert _hashes(folder) == before and not (tmp_path / "runs").exists()
    assert _visible(folder.parent) == ["ppo_direct_s0"] and len(list(folder.parent.iterdir())) == 1
    res = subprocess.run([sys.executable, "-m", "train.imitation", "--save-dir", str(folder)], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2 and str(folder) in res.stderr and "--overwrite" in res.stderr
    with pytest.raises(durable.FolderExistsError, match="--overwrite"):
        imitation.train(imitation.TrainConfig(save_dir=str(folder), run_dir=str(tmp_path / "runs")))
    assert _hashes(folder) == before


def test_publish_and_partial_folders(tmp_path):
    final = tmp_path / "m"
    part = durable.partial_path(final)
    part.mkdir()
    (part / "a").write_text("new")
    durable.publish(part, final)
    assert (final / "a").read_text() == "new" and not part.exists()
    part.mkdir()
    (part / "a").write_text("newer")
    with pytest.raises(durable.FolderExistsError, match="--overwrite"):
        durable.publish(part, final)
    assert (final / "a").read_text() == "new" and part.exists()  # both untouched
    durable.publish(part, final, overwrite=True)
    assert (final / "a").read_text() == "newer" and sorted(p.name for p in tmp_path.iterdir()) == ["m"]
    # a dead process's partial is removed, a live one's kept
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    stale, live = durable.partial_path(final, int(dead.stdout)), durable.partial_path(final, os.getppid())
    stale.mkdir()
    live.mkdir()
    assert durable.remove_stale_partials(final, log=lambda *_: None) == [stale] and live.exists()
    # the discovery skips hidden folders; load_policy's check refuses a partial one by name
    shutil.copytree(ROOT / "models" / "ppo_direct_s0", tmp_path / "models" / "ok")
    shutil.copytree(ROOT / "models" / "ppo_direct_s0", tmp_path / "models" / ".ok.partial-1")
    assert _model_dirs(tmp_path / "models") == [tmp_path / "models" / "ok"]
    with pytest.raises(ValueError, match="temporary folder"):
        check_model_folder(tmp_path / "models" / ".ok.partial-1")


# -- SIGKILL at named points, then --resume ------------------------------------------------------------
KILLS = {  # name: (fault point, the save folder exists before (an --overwrite run))
    "before_first_checkpoint": ("step@20", False),  # 40 env steps; the first checkpoint is at 60
    "between_checkpoints": ("checkpoint@2", False),  # after the one at 120 (an evaluation at 100 before it)
    "during_final_save": ("final_save", False),  # model.zip in the partial folder, no config.json yet
    "overwrite_during_final_save": ("final_save", True),
}


def test_killed_runs_leave_no_half_folder_and_resume_to_the_uninterrupted_model(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    old = tmp_path / "old"
    shutil.copytree(ROOT / "models" / "ppo_direct_s0", old)
    procs = {}
    for name, (point, existing) in KILLS.items():
        parent = tmp_path / name
        parent.mkdir()
        if existing:
            shutil.copytree(old, parent / "m")
        argv = _argv(parent, parent / "m", "sac", *(["--overwrite"] if existing else []))
        procs[name] = subprocess.Popen([sys.executable, "-m", "train.train", *argv], cwd=tmp_path,
                                       env={**env, durable.FAULT_ENV: point}, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True)
    ref = main(_argv(tmp_path, tmp_path / "ref"))  # the uninterrupted run, meanwhile
    for name, p in procs.items():
        _, err = p.communicate(timeout=300)
        assert p.returncode == -9, (name, err[-2000:])  # SIGKILL
        parent, existing = tmp_path / name, KILLS[name][1]
        if existing:  # the old folder is still there, byte for byte
            assert _hashes(parent / "m") == _hashes(old)
        else:
            assert not (parent / "m").exists()
        hidden = [q for q in parent.iterdir() if q.name.startswith(".m.partial-")]
        assert len(hidden) == (1 if "final_save" in name else 0), name
        assert _model_dirs(parent) == ([parent / "m"] if existing else [])
        for h in hidden:
            with pytest.raises(ValueError):
                load_policy(h)
    for name, (_, existing) in KILLS.items():
        parent = tmp_path / name
        out = main(_argv(parent, parent / "m", "sac", "--resume", *(["--overwrite"] if existing else [])))
        assert out == parent / "m" and _visible(parent) == ["m", "runs", "sac.yml"]
        assert not [q for q in parent.iterdir() if q.name.startswith(".")]  # the partial is gone
        _assert_same_model(ref, out)
        cfg = json.loads((out / "config.json").read_text())
        assert cfg["resumed"] and cfg["total_timesteps"] == 200
        load_policy(out)
        # the run is done: --resume again has nothing to do, a plain run refuses the folder
        before = _hashes(out)
        assert main(_argv(parent, parent / "m", "sac", "--resume")) == out and _hashes(out) == before
        with pytest.raises(durable.FolderExistsError):
            main(_argv(parent, parent / "m", "sac"))


def test_ppo_vecnormalize_resume_in_process(tmp_path, monkeypatch):
    """On-policy with VecNormalize (DummyVecEnv, PowerAction): the rollout-boundary checkpoint."""
    ref = main(_argv(tmp_path, tmp_path / "ref", "ppo"))
    monkeypatch.setenv(durable.FAULT_ENV, "checkpoint@2:raise")
    with pytest.raises(durable.SimulatedKill):
        main(_argv(tmp_path, tmp_path / "m", "ppo"))
    assert not (tmp_path / "m").exists()
    monkeypatch.delenv(durable.FAULT_ENV)
    out = main(_argv(tmp_path, tmp_path / "m", "ppo", "--resume"))
    _assert_same_model(ref, out)
    a, b = (pickle.loads((d / "vecnormalize.pkl").read_bytes()) for d in (ref, out))
    np.testing.assert_array_equal(a.obs_rms.mean, b.obs_rms.mean)
    np.testing.assert_array_equal(a.obs_rms.var, b.obs_rms.var)


# -- DAgger and sweeps ----------------------------------------------------------------------------------
def test_imitation_resumes_after_the_last_completed_iteration(tmp_path, monkeypatch):
    def cfg(name, **kw):
        return imitation.TrainConfig(iterations=1, envs_per_iteration=2, grad_steps=40, final_grad_steps=40, batch=64,
                                     net_arch=(16,), eval_seeds=(100,), env_kwargs={"horizon": 3.0},
                                     save_dir=str(tmp_path / name), run_dir=str(tmp_path / "runs"), **kw)

    quiet = lambda *_: None
    imitation.train(cfg("ref"), log=quiet)
    monkeypatch.setenv(durable.FAULT_ENV, "iteration@1:raise")  # after iteration 0 is committed
    with pytest.raises(durable.SimulatedKill):
        imitation.train(cfg("m"), log=quiet)
    assert not (tmp_path / "m").exists()
    monkeypatch.setenv(durable.FAULT_ENV, "final_save:raise")  # resumed, then killed while saving
    durable.reset_fault_counts()
    with pytest.raises(durable.SimulatedKill):
        imitation.train(cfg("m", resume=True), log=quiet)
    assert not (tmp_path / "m").exists() and _model_dirs(tmp_path) == [tmp_path / "ref"]
    monkeypatch.delenv(durable.FAULT_ENV)
    logs = []
    imitation.train(cfg("m", resume=True), log=logs.append)
    assert any("after iteration 1" in m for m in logs)  # nothing left to train: straight to the save
    _assert_same_model(tmp_path / "ref", tmp_path / "m")
    assert len(json.loads((tmp_path / "m" / "config.json").read_text())["resumed"]) == 2
    with pytest.raises(durable.FolderExistsError):
        imitation.train(cfg("m"), log=quiet)


def test_resumed_sweep_skips_finished_trials(tmp_path):
    journal = str(tmp_path / "s.journal")
    cmd = [sys.executable, "-m", "train.sweep", "--study", "synthetic", "--storage", journal, "--n-trials", "4"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), durable.FAULT_ENV: "trial@3"}
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == -9, res.stderr[-2000:]
    study = optuna.load_study(study_name="synthetic", storage=make_storage(journal))
    killed = study.trials[2]
    assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE", "RUNNING"]
    assert sweep_main(["--study", "synthetic", "--storage", journal, "--n-trials", "4", "--resume"]) == 2
    study = optuna.load_study(study_name="synthetic", storage=make_storage(journal))
    states = [t.state.name for t in study.trials]
    assert states == ["COMPLETE", "COMPLETE", "FAIL", "COMPLETE", "COMPLETE"]
    assert study.trials[3].params == killed.params and study.trials[3].user_attrs["resumes_trial"] == 2
    assert sweep_main(["--study", "synthetic", "--storage", journal, "--n-trials", "4", "--resume"]) == 0
