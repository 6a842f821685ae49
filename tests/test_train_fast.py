"""Issue 14: the fast residual configuration (batched vector wrappers), the sweep workers, seed tables."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401
from chained_env.vector_env import ChainedTrackingVectorEnv
from chained_env.wrappers import (
    MultiScaleObservation,
    ResidualAction,
    VectorMultiScaleObservation,
    VectorResidualAction,
)
from train.policies import make_base_policy

ROOT = Path(__file__).resolve().parents[1]


def _vector_and_singles(n, **kw):
    # numpy backends throughout: no JIT compile in the test (the numba paths equal them bitwise)
    ve = ChainedTrackingVectorEnv(n, autoreset_mode="SameStep", **kw)
    base = make_base_policy("implicit", ve, backend="numpy")
    w = VectorMultiScaleObservation(VectorResidualAction(ve, base, scale=20, append_base_action=True, t_off=0.1))
    singles = []
    for _ in range(n):
        e = gym.make("ChainedTracking-v0", **kw)
        b = make_base_policy("implicit", e, backend="numpy")
        singles.append(MultiScaleObservation(ResidualAction(e, b, scale=20, append_base_action=True, t_off=0.1)))
    return w, singles


def test_vector_residual_matches_wrapped_single_envs_bitwise():
    """Env i of the batched stack follows the single wrapped env seeded i, through autoresets."""
    n = 2
    w, singles = _vector_and_singles(n, horizon=0.2, backend="numpy")  # numpy: no JIT compile in the test
    obs, _ = w.reset(seed=list(range(n)))
    assert obs.shape == (n, 23) and w.single_observation_space.shape == (23,)
    ref = np.stack([s.reset(seed=i)[0] for i, s in enumerate(singles)])
    np.testing.assert_array_equal(obs, ref)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(45):  # 20 steps per episode: two autoresets per env
        a = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        obs, r, te, tr, info = w.step(a)
        assert info["u_base"].shape == (n, 2) and info["residual_gate"].shape == (n,)
        for i, s in enumerate(singles):
            oi, ri, tei, tri, _ = s.step(a[i])
            assert r[i] == ri and te[i] == tei and tr[i] == tri
            if tei or tri:
                ends += 1
                np.testing.assert_array_equal(info["final_obs"][i], oi)
                oi, _ = s.reset()
            np.testing.assert_array_equal(obs[i], oi)
    assert ends == 2 * n


def test_vector_wrappers_refuse_bad_input():
    ve = ChainedTrackingVectorEnv(2, backend="numpy")  # NextStep autoreset
    with pytest.raises(ValueError, match="SameStep"):
        VectorResidualAction(ve, make_base_policy("implicit", ve, backend="numpy"))
    ve = ChainedTrackingVectorEnv(2, autoreset_mode="SameStep", backend="numpy")
    with pytest.raises(TypeError, match="base_policy"):
        VectorResidualAction(ve, object())
    with pytest.raises(ValueError, match="scale"):
        VectorResidualAction(ve, make_base_policy("implicit", ve, backend="numpy"), scale=-1.0)
    w = VectorResidualAction(ve, make_base_policy("implicit", ve, backend="numpy"))
    w.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        w.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="scales"):
        VectorMultiScaleObservation(ve, scales=(0.0,))


def test_fast_default_configuration_end_to_end(tmp_path, monkeypatch):
    """The shipped default YAML (8 envs, native vector env, 128x128, UTD 1/8), a few hundred steps."""
    import yaml

    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")  # no numba compiles for a tiny run

    from train.policies import load_policy
    from train.train import main

    entry = yaml.safe_load((ROOT / "train/hyperparams/sac_residual.yml").read_text())["ChainedTracking-v0"]
    assert entry["n_envs"] >= 4 and entry["gradient_steps"] < entry["train_freq"] * entry["n_envs"]
    assert entry["policy_kwargs"] == "dict(net_arch=[128, 128])"
    entry.update(learning_starts=200, buffer_size=2000)
    conf = tmp_path / "fast.yml"
    conf.write_text(yaml.safe_dump({"ChainedTracking-v0": entry}))
    out = main(["--total-timesteps", "480", "--eval-freq", "0", "--eval-seeds", "100", "--save-dir",
                str(tmp_path / "m"), "--run-dir", str(tmp_path / "runs"), "--hyperparams", str(conf),
                "--no-progress-bar", "--verbose", "0"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["vec_env"] == "native" and cfg["n_envs"] == 8 and cfg["total_timesteps"] >= 480
    assert cfg["residual"]["base_kwargs"] == {} and cfg["residual"]["base_defaults"] == "v2"  # the default expert
    assert cfg["steps_per_s"] > 0
    pol = load_policy(out)
    a, _ = pol.predict(gym.make("ChainedTracking-v0").reset(seed=3)[0], None, np.array([True]))
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)


def test_vec_env_argument_is_checked():
    from train.train import Args, check_args

    with pytest.raises(ValueError, match="vec_env"):
        check_args(Args(vec_env="subproc"))
    with pytest.raises(ValueError, match="PowerAction"):
        check_args(Args(mode="direct", vec_env="native", action_power=3.0))


def test_two_sweep_workers_share_one_journal(tmp_path):
    """Two worker processes on one JournalFileBackend study both write trials into it."""
    import optuna

    from train.sweep import make_storage

    journal = tmp_path / "sweep.journal"
    cmd = [sys.executable, "-m", "train.sweep", "--study", "synthetic", "--storage", str(journal),
           "--n-trials", "3", "--synthetic-sleep", "0.3"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    for p in procs:
        _out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err[-2000:]
    study = optuna.load_study(study_name="synthetic", storage=make_storage(str(journal)))
    trials = study.get_trials()
    assert len(trials) == 6 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    assert len({t.number for t in trials}) == 6
    workers = {t.user_attrs["worker"] for t in trials}
    assert len(workers) == 2, workers  # both processes wrote trials

    from train.sweep import main

    res = main(["--study", "synthetic", "--storage", str(journal), "--report", "--export", str(tmp_path / "x")])
    assert res["best"]["value"] == min(t.value for t in trials)
    assert json.loads((tmp_path / "x" / "best.json").read_text())["best"]["number"] == res["best"]["number"]


def test_sweep_arguments_are_checked(tmp_path):
    from train.sweep import main, make_storage

    with pytest.raises(ValueError, match="--study"):
        main(["--study", "nope"])
    with pytest.raises(ValueError, match="save-prefix"):
        main(["--study", "residual-seeds", "--storage", str(tmp_path / "j")])
    with pytest.raises(ValueError, match="storage"):
        make_storage("")


def test_seed_table_statistics(tmp_path):
    from train.evaluate import bootstrap_ci, iqm
    from train.seed_table import main

    ises = [1.0, 2.0, 3.0, 4.0, 100.0]
    folders = []
    for s, v in enumerate(ises):
        d = tmp_path / f"m_s{s}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"seed": s}))
        (d / "eval.json").write_text(json.dumps({"test": {"seeds": [1000, 1001], "success": 1.0, "ise": v}}))
        folders.append(str(d))
    stats = main([*folders, "--metrics", "success", "ise"])
    assert stats["ise"]["iqm"] == pytest.approx(iqm(np.array(ises))) and stats["ise"]["iqm"] == pytest.approx(3.0)
    assert (stats["ise"]["ci_lo"], stats["ise"]["ci_hi"]) == bootstrap_ci(np.array(ises))
    assert stats["ise"]["min"] == 1.0 and stats["ise"]["max"] == 100.0 and stats["success"]["n"] == 5
    (tmp_path / "m_s0" / "eval.json").write_text(json.dumps({}))
    with pytest.raises(ValueError, match="write-eval"):
        main(folders)
