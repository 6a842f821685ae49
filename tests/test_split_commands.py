"""The training and tuning commands refuse the suite's held-out scenarios unless --allow-held-out."""

from __future__ import annotations

import pytest

from chained_env.scenarios import HeldOutError
from train import imitation, sweep
from train.train import check_args, parse_args


def test_train_refuses_an_env_that_is_a_held_out_scenario():
    check_args(parse_args([]))  # the nominal env: the train split
    check_args(parse_args(["--w-rate", "0.1"]))  # not a suite scenario: allowed
    with pytest.raises(HeldOutError, match="'dt_2e-2'.*--allow-held-out"):
        check_args(parse_args(["--dt", "0.02"]))
    check_args(parse_args(["--dt", "0.02", "--allow-held-out"]))


def test_sweep_passes_the_flag_to_its_trials(monkeypatch, tmp_path):
    assert not sweep.parse(["--study", "synthetic"]).allow_held_out
    assert sweep.parse(["--study", "synthetic", "--allow-held-out"]).allow_held_out
    seen = {}

    def fake_main(argv, extra_files=None):
        seen["argv"] = argv
        raise RuntimeError("stop")

    monkeypatch.setattr(sweep, "train_main", fake_main)
    with pytest.raises(RuntimeError):
        sweep.train_trial({}, seed=0, total_timesteps=1, save_dir=tmp_path / "m", eval_freq=0, max_wall_minutes=0,
                          allow_held_out=True)
    assert "--allow-held-out" in seen["argv"]


def test_imitation_checks_the_envs_it_collects_on(monkeypatch):
    calls = []
    monkeypatch.setattr(imitation, "check_split", lambda **kw: calls.append(kw) or [])
    monkeypatch.setattr(imitation, "train", lambda cfg: {"best": None, "curve": []})
    imitation.main(["--e0-norm-wide", "2.0", "--allow-held-out"])
    assert [c["env_kwargs"] for c in calls] == [{}, {"e0_norm": (0.01, 2.0)}]
    assert all(c["allow_held_out"] for c in calls)
