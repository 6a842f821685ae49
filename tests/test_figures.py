"""The comparison's figures: the two experts told apart, the chattering one behind, a policy equal to
the expert said so in the legend, the bar charts without empty space."""

import dataclasses

import numpy as np
import pytest

from chained_env.scenarios import SUITE
from train import compare, compare_figures
from train.report import OTHER_EXPERT_COLOR, styles

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def paper_episodes():
    T = compare.benchmark_T()
    specs = compare.resolve_policies(["implicit", "fixed_time", "pd"])
    names = [p.name for p in specs]
    eps = [ep for per in compare.rollout_group([p.make for p in specs], SUITE["paper_rl"], (0,), names, T) for ep in per]
    # a policy whose episode is the implicit expert's (as a residual's is when its net is off), listed first
    twin = dataclasses.replace(next(ep for ep in eps if ep.policy == "implicit"), policy="twin")
    roles = {**compare.roles_of(specs), "twin": "learned residual"}
    return [twin, *eps], ["twin", *names], roles, T


def test_the_two_experts_have_distinct_colours_and_styles():
    st = styles(["fixed_time", "implicit"], {"fixed_time": "expert", "implicit": "expert"})
    assert st["implicit"]["color"] == "black" and st["implicit"]["ls"] == "-"
    assert st["fixed_time"]["color"] == OTHER_EXPERT_COLOR and st["fixed_time"]["ls"] == "--"
    assert st["implicit"]["zorder"] > st["fixed_time"]["zorder"]


def test_equal_to_the_expert_and_chattering_are_told(paper_episodes):
    eps, _, roles, _ = paper_episodes
    assert compare_figures._same_as_reference(eps, roles) == {"twin": "implicit expert"}
    assert compare_figures._chattering(eps, roles) == {"fixed_time"}  # the explicit law, not pd nor the twin


def test_the_legends_say_it(paper_episodes, tmp_path):
    eps, names, roles, T = paper_episodes
    compare_figures._CANVASES.clear()
    compare_figures.scenario_figures(eps, "paper_rl", names, tmp_path, T, roles)
    labels = {kind: [t.get_text() for leg in compare_figures._CANVASES[kind][0].legends for t in leg.get_texts()]
              for kind in ("errors", "controls", "paths")}
    compare_figures._CANVASES.clear()
    for texts in labels.values():
        assert any(t.startswith("twin") and "(= implicit expert" in t for t in texts), texts
    assert any(t.startswith("fixed_time expert") and "chattering: thin, behind" in t for t in labels["controls"])
    assert not any("chattering" in t for t in labels["errors"])


def test_bar_charts_have_no_wide_empty_margin(tmp_path):
    from PIL import Image

    scen = list(SUITE)[:10]
    names = ["implicit", "fixed_time", "dagger_direct", "sac_residual_v3"]  # (the quick run's)
    roles = {"implicit": "expert", "fixed_time": "expert", "dagger_direct": "learned direct",
             "sac_residual_v3": "learned residual"}
    summary = [{"policy": p, "scenario": s, "metric": "success", "mean": 0.5, "ci_lo": 0.4, "ci_hi": 0.6, "iqm": 0.5,
                "n": 3} for p in names for s in scen]
    (path,) = compare_figures.bar_figures(summary, names, scen, tmp_path, roles, "seeds 0-2", ("success",))
    img = np.asarray(Image.open(path).convert("L"))
    used_cols = np.flatnonzero((img < 250).any(axis=0))
    used_rows = np.flatnonzero((img < 250).any(axis=1))
    # the drawing (axes, legend, caption) spans nearly the whole width and height: no ~30% empty band
    assert (used_cols[-1] - used_cols[0]) / img.shape[1] > 0.92  # (0.88 before: the legend left a band empty)
    assert (used_rows[-1] - used_rows[0]) / img.shape[0] > 0.9
    right = img[:, int(0.8 * img.shape[1]):]
    assert (right < 250).any(axis=0).mean() > 0.6  # the legend fills the right-hand strip (0.43 before)
