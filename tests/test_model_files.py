"""Policies from files (issue 17): ``train.policies.load_policy`` and ``train.compare``'s model
loading refuse a folder whose ``config.json`` or files do not match the schema, and a ``.zip``
that is not an SB3 save, with a ``ValueError`` that names the file and the key; before anything is
unpickled."""

import json
import zipfile

import pytest

pytest.importorskip("stable_baselines3")

from train import compare
from train.policies import SCHEMA, check_model_folder, check_sb3_zip, load_policy

HIGH = [100.0] * 4 + [30.8, 13.5, 4.75, 2.25, 10.01]


def _fake_zip(path):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps({"policy_class": {"__module__": "stable_baselines3.sac.policies"}}))
    return path


def _folder(tmp_path, **changes):
    folder = tmp_path / "m"
    folder.mkdir(exist_ok=True)
    _fake_zip(folder / "model.zip")
    config = {
        "schema": SCHEMA, "name": "m", "env_id": "ChainedTracking-v0", "env_kwargs": {}, "algo": "sac",
        "mode": "direct", "model_file": "model.zip", "u_max": [50.0, 2500.0], "obs_high": HIGH,
        "observation": {"wrapper": "raw", "scales": []}, "normalize": {"obs": False, "file": None}, "residual": None,
    }
    for k, v in changes.items():
        if v is KeyError:
            config.pop(k)
        else:
            config[k] = v
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def test_a_matching_folder_passes(tmp_path):
    assert check_model_folder(_folder(tmp_path))["algo"] == "sac"


@pytest.mark.parametrize(
    "changes, match",
    [({"schema": "chained-env/model/v0"}, "schema"), ({"algo": "dqn"}, "`algo`"), ({"mode": "hybrid"}, "`mode`"),
     ({"u_max": [50.0]}, "`u_max`"), ({"obs_high": [1.0] * 8}, "`obs_high`"), ({"env_id": KeyError}, "`env_id`"),
     ({"observation": {"wrapper": "fancy"}}, "`observation`"), ({"normalize": {"obs": "yes"}}, "`normalize`"),
     ({"model_file": "../other.zip"}, "`model_file`"), ({"model_file": "missing.zip"}, "no such model file"),
     ({"normalize": {"obs": True, "file": "vecnormalize.pkl"}}, "normalize.file"),
     ({"mode": "residual", "residual": None}, "`residual`"), ({"env_kwargs": [1]}, "`env_kwargs`")],
)
def test_a_folder_that_does_not_match_is_refused(tmp_path, changes, match):
    folder = _folder(tmp_path, **changes)
    with pytest.raises(ValueError, match=match):
        check_model_folder(folder)
    with pytest.raises(ValueError, match=match):
        load_policy(folder)  # before SB3 or pickle sees a byte
    with pytest.raises(ValueError, match=match):
        compare._model_spec(folder, "cpu", set())


def test_broken_files_are_refused(tmp_path):
    folder = _folder(tmp_path)
    (folder / "model.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a zip archive"):
        load_policy(folder)
    with zipfile.ZipFile(folder / "model.zip", "w") as z:
        z.writestr("weights", b"")
    with pytest.raises(ValueError, match="not an SB3 save"):
        check_sb3_zip(folder / "model.zip")
    (folder / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_policy(folder)
    (folder / "config.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        load_policy(folder)
    with pytest.raises(ValueError, match="not a model folder"):
        load_policy(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no config.json"):
        load_policy(tmp_path / "empty")


def test_a_bare_zip_that_is_not_an_sb3_save_is_refused(tmp_path):
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"PK but not really")
    with pytest.raises(ValueError, match="not a zip archive"):
        compare._model_spec(bad, "cpu", set())
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("other", b"")
    with pytest.raises(ValueError, match="not an SB3 save"):
        compare._model_spec(bad, "cpu", set())
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("data", "{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        compare._model_spec(bad, "cpu", set())
    assert compare._model_spec(_fake_zip(tmp_path / "ok.zip"), "cpu", set()).name == "ok"
