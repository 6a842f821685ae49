"""The one gain search of the classical controllers (baselines.tune) and its shipped results."""

from __future__ import annotations

import json

import gymnasium as gym
import pytest

import chained_env  # noqa: F401
from baselines import tune
from train.evaluate import evaluate_control
from train.registry import CONTROLLERS, make_controller

TUNED = ("pd", "backstepping", "smc", "terminal_smc")


def test_the_shipped_file_is_read_and_documents_one_search():
    data = json.loads(tune.DEFAULT_OUT.read_text())
    assert data["schema"] == tune.SCHEMA and set(data["controllers"]) == set(TUNED)
    budgets = {e["budget"] for e in data["controllers"].values()}
    assert len(budgets) == 1  # the same trial budget for every controller
    for name, entry in data["controllers"].items():
        assert entry["trials"] == entry["budget"] and entry["scenario"] == "nominal"
        assert entry["seeds"] == list(range(10))  # the training split's seeds, never the test seeds
        assert entry["command"] == f"python -m baselines.tune --controller {name} --trials {entry['budget']}"
        assert entry["best"]["value"] <= entry["textbook"]["value"]  # the textbook gains are trial 0
        assert tune.tuned_params(name) == entry["params"] and entry["params"]
        assert entry["best_trials"][0]["value"] == entry["best"]["value"]


def test_the_names_resolve_to_tuned_and_textbook_controllers():
    env = gym.make("ChainedTracking-v0")
    for name in TUNED:
        assert f"{name}_textbook" in CONTROLLERS
        tuned, textbook = make_controller(name)(env), make_controller(f"{name}_textbook")(env)
        assert type(tuned) is type(textbook)
        params = tune.tuned_params(name)
        for k, v in params.items():
            assert getattr(tuned, k) == pytest.approx(v)
        assert any(getattr(textbook, k) != pytest.approx(v) for k, v in params.items())


def test_the_tuned_pd_meets_the_target_on_test_seeds():
    rows = evaluate_control(make_controller("pd")(gym.make("ChainedTracking-v0")), [1000, 1001, 1002, 1003])
    assert all(r["success"] for r in rows) and not any(r["terminated"] for r in rows)


def test_the_search_runs_end_to_end(tmp_path):
    out = tmp_path / "tuned.json"
    args = ["--controller", "pd", "--trials", "2", "--seeds", "2", "--storage", str(tmp_path / "db"), "--out", str(out)]
    assert tune.main(args) == 0
    entry = json.loads(out.read_text())["controllers"]["pd"]
    assert entry["trials"] == 2 and entry["seeds"] == [0, 1] and (tmp_path / "db" / "pd.db").is_file()
    assert any(t["params"] == tune.TEXTBOOK["pd"] for t in entry["best_trials"])  # trial 0: the textbook gains
    assert tune.main(args) == 0  # resumed from the storage: no trial is added
    assert json.loads(out.read_text())["controllers"]["pd"]["trials"] == 2
    with pytest.raises(SystemExit):
        tune.main(["--controller", "nope"])


def test_a_held_out_scenario_is_refused_without_allow_held_out(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        tune.main(["--controller", "pd", "--trials", "1", "--scenario", "square", "--storage", ""])
    assert err.value.code == 2 and "held-out" in capsys.readouterr().err
    out = tmp_path / "tuned.json"
    assert tune.main(["--controller", "pd", "--trials", "1", "--seeds", "1", "--scenario", "square", "--allow-held-out",
                      "--storage", "", "--out", str(out)]) == 0
    entry = json.loads(out.read_text())["controllers"]["pd"]
    assert entry["scenario"] == "square" and entry["command"].endswith("--scenario square --allow-held-out")
