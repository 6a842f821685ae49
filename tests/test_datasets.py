"""train.datasets: rollouts as local Minari datasets, read back with Minari's own API; BC and DAgger read them."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

minari = pytest.importorskip("minari")

import gymnasium as gym

import chained_env  # noqa: F401
from chained_env.scenarios import SUITE_VERSION, suite_fingerprint
from train.datasets import load_transitions, main, write_dataset

ROOT = Path(__file__).resolve().parent.parent
H = 0.3  # s: a short horizon (30 steps at dt = 1e-2)


@pytest.fixture
def datasets_path(tmp_path, monkeypatch):
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def test_write_then_load_with_minari(datasets_path):
    write_dataset("implicit", 3, "test/implicit-v0", seed=5, env_kwargs={"horizon": H})
    assert (datasets_path / "test" / "implicit-v0").is_dir()
    assert "test/implicit-v0" in minari.list_local_datasets()
    ds = minari.load_dataset("test/implicit-v0")
    assert ds.total_episodes == 3 and ds.total_steps == 3 * 30
    meta = json.loads(ds.storage.metadata["chained_env"])
    assert meta["policy"] == "implicit" and meta["seeds"] == [5, 6, 7] and meta["env_kwargs"] == {"horizon": H}
    assert meta["suite_version"] == SUITE_VERSION and meta["suite_fingerprint"] == suite_fingerprint()
    assert ds.storage.metadata["algorithm_name"] == "implicit"
    env = ds.recover_environment()
    assert env.spec.id == "ChainedTracking-v0" and env.unwrapped.params.horizon == H
    episodes = list(ds.iterate_episodes())
    for seed, ep in zip(meta["seeds"], episodes):
        assert ep.observations.shape == (31, 9) and ep.actions.shape == (30, 2) and ep.actions.dtype == np.float64
        assert ep.truncations[-1] and not ep.terminations.any()
        assert set(ep.infos) == {"t", "x", "x_ref", "e", "u", "d", "termination_reason"}
        assert ep.infos["x"].shape == (31, 4) and all(r in (b"", "") for r in ep.infos["termination_reason"])
        # the recovered env, reset with the episode's seed and fed its actions, gives its observations again
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs, ep.observations[0])
        for k, a in enumerate(ep.actions):
            obs, r, *_ = env.step(a)
            np.testing.assert_array_equal(obs, ep.observations[k + 1])
            assert r == ep.rewards[k]


def test_a_terminated_episode_keeps_its_reason(datasets_path):
    write_dataset("random", 1, "test/random-v0", env_kwargs={"horizon": H, "e_max": 0.05})
    ep = next(minari.load_dataset("test/random-v0").iterate_episodes())
    assert ep.terminations[-1]
    assert ep.infos["termination_reason"][-1] in (b"error_bound", "error_bound")


def test_cli_with_a_model_folder_and_a_scenario(datasets_path, capsys):
    main(["--policy", str(ROOT / "models" / "dagger_direct_s0"), "--episodes", "2", "--horizon", str(H),
          "--dataset-id", "test/dagger-v0"])
    assert "test/dagger-v0" in capsys.readouterr().out
    ds = minari.load_dataset("test/dagger-v0")
    assert ds.total_episodes == 2 and json.loads(ds.storage.metadata["chained_env"])["policy_source"].endswith("dagger_direct_s0")
    with pytest.raises(ValueError, match="exists already"):
        main(["--policy", "pd", "--episodes", "1", "--horizon", str(H), "--dataset-id", "test/dagger-v0"])
    main(["--policy", "fixed_time", "--scenario", "paper_rl", "--episodes", "1", "--horizon", str(H),
          "--dataset-id", "test/paper-v0"])
    meta = json.loads(minari.load_dataset("test/paper-v0").storage.metadata["chained_env"])
    assert meta["scenario"] == "paper_rl" and meta["env_kwargs"]["horizon"] == H
    with pytest.raises(ValueError, match="unknown policy"):
        main(["--policy", "no_such_policy", "--dataset-id", "test/x-v0"])


def test_transitions_for_behaviour_cloning_and_the_old_format_refused(datasets_path, tmp_path):
    write_dataset("implicit", 2, "test/bc-v0", env_kwargs={"horizon": H})
    d = load_transitions("test/bc-v0")
    assert d["observations"].shape == (60, 9) and d["next_observations"].dtype == np.float32
    assert d["episode_starts"].sum() == 2 and d["episode_starts"][[0, 30]].all() and d["truncated"][[29, 59]].all()
    np.testing.assert_array_equal(d["observations"][1:30], d["next_observations"][:29])
    assert d["metadata"]["policy"] == "implicit"
    with pytest.raises(ValueError, match="no longer read.*train.datasets"):
        load_transitions(tmp_path / "expert.npz")
    with pytest.raises(ValueError, match="no local Minari dataset"):
        load_transitions("test/missing-v0")


def test_dagger_features_from_a_dataset_rebuild_the_policys_memory(datasets_path):
    """train.imitation.dataset_samples rebuilds an imitation policy's disturbance-estimate memory from a
    dataset's observations and actions: on a dataset the shipped DAgger policy wrote, its network on
    the rebuilt features gives the dataset's actions back, and the labels are the applied controls."""
    from train.imitation import action_to_control, dataset_samples
    from train.policies import load_policy

    folder = ROOT / "models" / "dagger_direct_s0"
    write_dataset(str(folder), 2, "test/dagger-labels-v0", seed=11, env_kwargs={"horizon": H})
    policy = load_policy(folder, gym.make("ChainedTracking-v0", horizon=H))
    X, U, st = dataset_samples("test/dagger-labels-v0", policy.spec)
    assert st["samples"] == len(X) == 60 and st["episodes"] == 2 and st["dataset_policy"] == str(folder)
    d = load_transitions("test/dagger-labels-v0")
    np.testing.assert_allclose(U, d["actions"] * policy.u_max, rtol=1e-15)
    again = np.clip(action_to_control(policy.act(X.astype(np.float64)), policy.spec), -policy.u_max, policy.u_max)
    np.testing.assert_allclose(again / policy.u_max, d["actions"], rtol=1e-5, atol=1e-9)


def test_the_readme_shows_the_two_lines():
    readme = (ROOT / "README.md").read_text()
    assert "python -m train.datasets --policy" in readme and "minari.load_dataset(" in readme


def test_cli_help():
    res = subprocess.run([sys.executable, "-m", "train.datasets", "--help"], cwd=ROOT, capture_output=True, text=True,
                         check=False)
    assert res.returncode == 0 and "--dataset-id" in res.stdout and "--scenario" in res.stdout


def test_imitation_cli_takes_its_first_labels_from_a_dataset(datasets_path, tmp_path):
    """``python -m train.imitation --dataset ID``: iteration 0's labels are the dataset's (its size is
    the dataset's number of transitions), not the teacher's rollouts."""
    from train import imitation

    write_dataset("implicit", 2, "test/teacher-v0", seed=3, env_kwargs={"horizon": H})
    out = imitation.main(["--dataset", "test/teacher-v0", "--iterations", "0", "--grad-steps", "5", "--final-grad-steps",
                          "5", "--batch", "16", "--net-arch", "8", "--eval-seeds", "100", "--save-dir",
                          str(tmp_path / "bc"), "--run-dir", str(tmp_path / "runs")])
    first = out["curve"][0]
    assert first["iteration"] == 0 and first["dataset"] == 2 * round(H / 0.01)
