"""The quick run's wording: seeds per scenario, the "In words" sentence, ratio cells as plain numbers."""

from chained_env.scenarios import QUICK, get_scenarios
from train.compare_report import seeds_note
from train.verdict import DECIDING, MetricVerdict, PairVerdict, _cell, in_words


def _pair(policy, scenario, label, role="learned residual", ratio=1.0):
    metrics = {k: MetricVerdict(k, 0.0 if k == "success" else ratio, 0.0, 0.0,
                                "same" if k == "success" else label, 1.0, 1.0) for k, _, _ in DECIDING}
    return PairVerdict(scenario, policy, role, 3, metrics)


def test_seeds_in_words():
    assert seeds_note(get_scenarios(QUICK), 3) == "1 seed for the deterministic scenario (paper_rl), 3 for the others"
    assert seeds_note(get_scenarios(["nominal", "obs_noise"]), 3) == "3 seeds per scenario"
    assert seeds_note(get_scenarios(["paper_rl"]), 3) == "1 seed per scenario (deterministic)"
    assert "seed(s)" not in seeds_note(get_scenarios(None), None)


def test_in_words_counts_policies_in_words():
    one = in_words([_pair("sac_residual_v3", "nominal", "better", ratio=0.5),
                    _pair("sac_residual_v3", "obs_noise", "better", ratio=0.6)], "implicit")
    assert one.startswith("The residual policy (1 policy: sac_residual_v3) is better than the implicit expert in 2 of 2")
    assert "it wins on" in one and "(1)" not in one
    two = in_words([_pair("a", "nominal", "worse", "learned direct", 2.0),
                    _pair("b", "nominal", "worse", "learned direct", 3.0)], "implicit")
    assert two.startswith("The direct policies (2 policies: a and b) are better") and "they lose on" in two


def test_ratio_cells_are_readable_numbers():
    def cell(x):
        return _cell(MetricVerdict("iae", x, x, x, "worse", 1.0, x))

    assert cell(145.3) == "145x-" and cell(100.0) == "100x-" and cell(13.54) == "13.54x-" and cell(0.53) == "0.53x-"
    assert cell(0.005) == "0.005x-" and cell(2.5e5) == "2.5e+05x-"
    assert not any("e2x" in cell(x) for x in (100.0, 150.0, 999.0))
