"""python -m train.policies show FOLDER: what a model folder expects, and the lines it prints run."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from train.model_info import SB3_SHAPE_ERROR, show
from train.policies import load_model
from train.policies import main as policies_main

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = ["models/sac_residual_s0", "models/ppo_direct_s0", "models/dagger_direct_s0"]


def _block(text: str, heading: str) -> str:
    """The indented code block under the line starting with ``heading``."""
    lines = text.splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith(heading)) + 2
    block = []
    while k < len(lines) and (lines[k].startswith("    ") or not lines[k]):
        block.append(lines[k])
        k += 1
    return textwrap.dedent("\n".join(block))


@pytest.mark.parametrize("folder", FOLDERS)
def test_show_names_the_networks_input_and_sb3s_error_points_there(folder):
    text = show(ROOT / folder)
    model = load_model(ROOT / folder)
    n = model.observation_space.shape[0]
    assert f"the network takes {n} features" in text and f"please use ({n},)" in text
    assert "load_policy(" in text and "python -m train.policies show" in text
    with pytest.raises(ValueError) as err:  # what a plain-SB3 user sees with the raw observation
        model.predict(np.zeros(9, np.float32), deterministic=True)
    assert SB3_SHAPE_ERROR in str(err.value) and f"({n},)" in str(err.value)


@pytest.mark.parametrize("folder", ["models/sac_residual_s0", "models/ppo_direct_s0"])
def test_the_printed_lines_run(folder, monkeypatch):
    monkeypatch.chdir(ROOT)
    text = show(folder)
    for heading in ("Load and predict", "Plain SB3"):
        code = _block(text, heading).replace("gym.make('ChainedTracking-v0')", "gym.make('ChainedTracking-v0', horizon=0.5)")
        scope: dict = {}
        exec(compile(code, f"<{heading}>", "exec"), scope)  # noqa: S102  (the lines show prints, as a user runs them)
        assert scope["done"] and np.isfinite(scope["obs"]).all()


def test_the_cli_keeps_policy_names_positional_and_refuses_a_non_model(capsys, tmp_path):
    texts = policies_main(["show", str(ROOT / "models/sac_residual_s0")])
    assert "23 features" in capsys.readouterr().out and len(texts) == 1
    with pytest.raises(SystemExit):
        policies_main(["show", str(tmp_path)])
    assert "not a model folder" in capsys.readouterr().err
    res = subprocess.run([sys.executable, "-m", "train.policies", "pd", "--seeds", "1000"], cwd=ROOT,
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "| pd |" in res.stdout


def test_every_model_card_points_to_show():
    for card in sorted((ROOT / "models").glob("*/README.md")):
        text = card.read_text()
        assert f"python -m train.policies show models/{card.parent.name}" in text and "Unexpected observation shape (9,)" in text, card
