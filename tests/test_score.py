"""The normalised score, its IQM and stratified-bootstrap interval, and the leaderboard."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from train.evaluate import iqm
from train.score import (
    anchor_costs,
    leaderboard,
    leaderboard_lines,
    leaderboard_markdown,
    normalised,
    stratified_bootstrap,
    stratified_iqm_ci,
)


def test_normalised_puts_the_anchors_at_0_and_100():
    assert normalised(800.0, 800.0, 60.0) == 0.0 and normalised(60.0, 800.0, 60.0) == 100.0
    assert normalised(430.0, 800.0, 60.0) == pytest.approx(50.0)
    np.testing.assert_allclose(normalised(np.array([800.0, 60.0, 30.0]), 800.0, 60.0), [0, 100, 100 * 770 / 740])
    assert np.isnan(normalised(10.0, 50.0, 50.0))  # no scale: the expert is not cheaper than the zero action


def test_iqm_is_scipys_trimmed_mean():
    from scipy.stats import trim_mean

    rng = np.random.default_rng(0)
    for n in range(1, 23):
        x = rng.normal(size=n)
        assert iqm(x) == pytest.approx(trim_mean(x, 0.25), rel=1e-12, abs=1e-12)


def test_the_stratified_bootstrap_matches_the_exact_resampling_distribution():
    """Brute force: every resample of 3 runs within each of 2 scenarios (27^2 equally likely draws)."""
    scores = np.array([[10.0, 80.0], [40.0, 95.0], [70.0, 20.0]])
    exact = []
    for a, b in itertools.product(itertools.product(range(3), repeat=3), repeat=2):
        exact.append(iqm(np.concatenate([scores[list(a), 0], scores[list(b), 1]])))
    lo_x, hi_x = np.percentile(exact, [2.5, 97.5])
    point, lo, hi = stratified_iqm_ci(scores, reps=20000, seed=1)
    assert point == iqm(scores.ravel())
    span = max(exact) - min(exact)
    assert abs(lo - lo_x) < 0.05 * span and abs(hi - hi_x) < 0.05 * span
    # and the generic form: the same draws for the same seed
    again = stratified_bootstrap([scores[:, 0], scores[:, 1]], lambda st: iqm(np.concatenate(st)), 20000, 1)
    assert again == (lo, hi)


def test_the_interval_agrees_with_rliable():
    try:
        from rliable import library as rly
        from rliable import metrics
    except Exception:  # noqa: BLE001 (not installed, or its arch/pandas pair does not import: TypeError)
        pytest.skip("rliable is not importable here")
    rng = np.random.default_rng(3)
    scores = rng.normal(50.0, 20.0, (5, 8))
    est, ci = rly.get_interval_estimates({"p": scores}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=4000)
    point, lo, hi = stratified_iqm_ci(scores, reps=4000)
    assert point == pytest.approx(float(est["p"][0]), rel=1e-12)
    assert lo == pytest.approx(float(ci["p"][0, 0]), abs=1.0) and hi == pytest.approx(float(ci["p"][1, 0]), abs=1.0)


def _ep(policy, scenario, seed, cost, success):
    return SimpleNamespace(policy=policy, scenario=scenario, seed=seed,
                           metrics=SimpleNamespace(episode_return=-cost, success=success))


def test_the_leaderboard_from_a_comparisons_episodes():
    # nominal and e0_small are in the train split, square in the held-out one
    cost = {"zero": 800.0, "implicit": 60.0, "half": 430.0, "m0": 60.0, "m1": 800.0, "m2": 245.0}
    eps = [_ep(p, s, k, c + k, p != "zero") for p, c in cost.items() for s in ("nominal", "e0_small", "square")
           for k in range(4)]
    names = ["zero", "implicit", "half", "group"]
    roles = {"zero": "classical", "implicit": "expert", "half": "classical", "group": "learned direct"}
    rows = leaderboard(eps, names, roles, ["nominal", "e0_small", "square"], groups={"group": ["m0", "m1", "m2"]},
                       reps=500)
    by = {r.policy: r for r in rows}
    assert by["implicit"].score["train"][0] == pytest.approx(100.0) and by["zero"].score["held-out"][0] == pytest.approx(0.0)
    assert by["half"].score["train"][0] == pytest.approx(50.0, abs=0.5)
    assert by["group"].runs == 3 and by["group"].score["train"][0] == pytest.approx(iqm(np.array([100, 0, 75] * 2)), abs=1.0)
    lo, hi = by["group"].score["held-out"][1:]
    assert lo < by["group"].score["held-out"][0] < hi  # the runs disagree: a wide interval
    assert by["zero"].success["train"] == 0.0 and by["half"].success["held-out"] == 1.0
    assert by["half"].scenarios == {"train": 2, "held-out": 1}
    assert rows[0].policy == "implicit" and rows[-1].policy == "zero"  # best held-out score first
    md = leaderboard_markdown(rows)
    assert "| implicit | expert | 1 | 100 [" in md and "zero action" in md
    text = "\n".join(leaderboard_lines(rows))
    assert text.startswith("Leaderboard (2 train scenarios, 1 held-out scenarios)") and "group [3 seeds]" in text


def test_missing_anchors_are_rolled_on_the_comparisons_seeds():
    eps = [_ep("pd", "dt_5e-2", 3, 100.0, True), _ep("implicit", "dt_5e-2", 3, 50.0, True)]
    costs = anchor_costs(eps, ["dt_5e-2"])
    assert costs["implicit"]["dt_5e-2"] == {3: 50.0}  # from the comparison
    assert set(costs["zero"]["dt_5e-2"]) == {3} and costs["zero"]["dt_5e-2"][3] > 50.0  # rolled here
