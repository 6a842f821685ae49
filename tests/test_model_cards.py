"""Every shipped model has an up-to-date model card, and the code in the cards and the README runs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from train import model_card

REPO = Path(__file__).resolve().parent.parent
MODELS = sorted(p.parent for p in (REPO / "models").glob("*/config.json"))


def _blocks(text: str, lang: str = "python") -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.DOTALL)


def test_every_model_has_a_current_card():
    assert MODELS, "no shipped models"
    for m in MODELS:
        assert (m / "README.md").is_file(), f"{m} has no model card: python -m train.model_card models/*"
        assert (m / "README.md").read_text() == model_card.card(m), f"{m}/README.md is stale"
    assert model_card.main(["--check", *map(str, MODELS)]) == 0


def test_cards_say_what_the_network_takes():
    text = model_card.card(REPO / "models/sac_residual_s0")
    assert "23 features" in text and "tanh(e1 / 0.01)" in text and "u1_base" in text
    assert "load_policy('models/sac_residual_s0'" in text and "SAC.load(" in text
    assert "python -m train.train --algo sac --mode residual" in text


def test_readme_shows_load_policy_and_it_runs(monkeypatch):
    monkeypatch.chdir(REPO)
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")  # no numba compiles for one episode
    readme = (REPO / "README.md").read_text()
    code = next(b for b in _blocks(readme) if "load_policy(" in b)
    ns: dict = {}
    exec(compile(code, "README", "exec"), ns)  # noqa: S102 (the README's own code)
    assert ns["done"] and ns["action"].shape == (2,)


@pytest.mark.parametrize("name", ["sac_residual_s0", "ppo_direct_s0"])
def test_plain_sb3_code_of_a_card_runs(name, monkeypatch):
    monkeypatch.chdir(REPO)
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    code = _blocks((REPO / "models" / name / "README.md").read_text())[1]
    assert ".load(" in code
    ns: dict = {}
    exec(compile(code, name, "exec"), ns)  # noqa: S102 (the card's own code)
    assert ns["done"]
