"""The verdict: paired bootstrap, labels, the terminal section's shape, roles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from train import registry, report, verdict
from train.verdict import PairVerdict, paired_bootstrap, verdicts


def _vals(success, iae, rms=1.0, chatter=1.0, peak=1.0):
    return {"success": success, "iae": iae, "rms_after_T": rms, "chatter": chatter, "peak_u": peak}


def test_paired_bootstrap_ratio_and_difference():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0])
    point, lo, hi = paired_bootstrap(a, b, "ratio")
    assert point == pytest.approx(0.5) and lo == pytest.approx(0.5) and hi == pytest.approx(0.5)
    point, lo, hi = paired_bootstrap(np.array([1.0, 1.0, 0.0]), np.array([1.0, 1.0, 1.0]), "difference")
    assert point == pytest.approx(-1 / 3) and lo <= point <= hi <= 0.0
    # One pair (a deterministic scenario): the point is the interval.
    assert paired_bootstrap(np.array([3.0]), np.array([4.0]), "ratio") == (0.75, 0.75, 0.75)
    # 0/0 is no difference, x/0 is infinitely worse.
    assert paired_bootstrap(np.zeros(3), np.zeros(3), "ratio")[0] == 1.0
    assert math.isinf(paired_bootstrap(np.ones(3), np.zeros(3), "ratio")[0])
    with pytest.raises(ValueError, match="kind"):
        paired_bootstrap(a, b, "mean")


def test_pairing_matters_where_unpaired_means_would_not_decide():
    # Seeds differ wildly in difficulty, the learned policy is 20% better on every one of them:
    # paired, that is a clear win; the unpaired spread of either policy is far wider than 20%.
    expert = np.array([1.0, 10.0, 100.0, 1000.0, 5.0])
    learned = 0.8 * expert
    point, _, hi = paired_bootstrap(learned, expert, "ratio")
    assert hi < 1 - verdict.MARGIN and point == pytest.approx(0.8)


def test_labels_and_the_overall_rule():
    values = {
        ("implicit", "s"): {k: _vals(1.0, 10.0 + k, peak=1.0) for k in range(3)},
        ("better", "s"): {k: _vals(1.0, 1.0 + k, peak=1.0) for k in range(3)},
        ("mixed", "s"): {k: _vals(1.0, 1.0, peak=2.0) for k in range(3)},
        ("fails", "s"): {k: _vals(0.0, 1.0) for k in range(3)},
        ("same", "s"): {k: _vals(1.0, 10.0 + k + 0.01) for k in range(3)},
    }
    names = [("better", "learned residual"), ("mixed", "learned residual"), ("fails", "learned direct"),
             ("same", "learned direct")]
    out = {p.policy: p for p in verdicts(values, "implicit", names, ["s"])}
    assert out["better"].label == "better" and out["better"].metrics["iae"].label == "better"
    assert out["mixed"].label == "mixed" and out["mixed"].metrics["peak_u"].label == "worse"
    assert out["fails"].label == "worse"  # success decides, whatever the IAE
    assert out["same"].label == "same"  # within the 5% margin
    assert out["fails"].metrics["success"].point == pytest.approx(-1.0)


def test_only_common_seeds_are_paired():
    values = {("implicit", "s"): {0: _vals(1, 2.0), 1: _vals(1, 2.0)}, ("p", "s"): {1: _vals(1, 1.0), 7: _vals(1, 9.0)}}
    (pv,) = verdicts(values, "implicit", [("p", "learned direct")], ["s"])
    assert pv.n == 1 and pv.metrics["iae"].point == pytest.approx(0.5)


def test_format_fits_120_columns_and_names_the_expert():
    values = {("implicit", s): {k: _vals(1.0, 10.0 + k) for k in range(3)} for s in ("nominal", "ref_circle")}
    for s in ("nominal", "ref_circle"):
        values[("sac_residual_always_s0", s)] = {k: _vals(0.0, 1.0 + k) for k in range(3)}
    pairs = verdicts(values, "implicit", [("sac_residual_always_s0", "learned residual")], ["nominal", "ref_circle"])
    lines = verdict.format_verdict(pairs, "implicit", "seeds 0-2")
    assert lines[0].startswith("Verdict") and "implicit expert" in lines[0]
    assert all(len(line) <= 120 for line in lines)
    assert any("worse" in line for line in lines)
    md = verdict.verdict_markdown(pairs, "implicit")
    assert "**implicit expert** (reference)" in md and "In words:" in md


def test_roles(tmp_path):
    experts = ("fixed_time", "implicit")
    assert report.policy_role("implicit", "builtin", "implicit", experts) == "expert"
    assert report.policy_role("pd", "builtin", "pd", experts) == "classical"
    assert report.policy_role("zero", "builtin", "zero", experts) == "classical"
    for name in ("nmpc", "nmpc_nominal", "nmpc_long", "nmpc_ipopt"):  # NMPC is judged as optimal control
        assert report.policy_role(name, "builtin", name, experts) == "optimal control"
    assert set(registry.OPTIMAL_CONTROL) == {n for n in registry.CONTROLLERS if n.startswith("nmpc")}
    (tmp_path / "config.json").write_text('{"mode": "residual"}')
    assert report.policy_role("m", str(tmp_path), str(tmp_path), experts) == "learned residual"
    assert report.policy_role("z", str(tmp_path / "x.zip"), "", experts) == "learned residual"  # config beside it
    assert report.policy_role("z", "/nowhere/x.zip", "", experts) == "learned direct"
    st = report.styles(["implicit", "fixed_time", "pd", *[f"m{k}" for k in range(10)]],
                       {"implicit": "expert", "fixed_time": "expert", "pd": "classical",
                        **{f"m{k}": "learned direct" for k in range(10)}})
    assert st["implicit"]["color"] == "black" and st["implicit"]["ls"] == "-"
    assert st["fixed_time"]["color"] == report.OTHER_EXPERT_COLOR != "black" and st["fixed_time"]["ls"] == "--"
    assert len({st[f"m{k}"]["color"] for k in range(10)}) == 10  # ten distinct learned colours
    st = report.styles(["implicit", "nmpc", "nmpc_long", "pd"],
                       {"implicit": "expert", "nmpc": "optimal control", "nmpc_long": "optimal control", "pd": "classical"})
    assert st["nmpc"]["color"] == report.OPTIMAL_CONTROL_COLORS[0] != st["nmpc_long"]["color"]
    assert st["nmpc"]["ls"] == "--" and st["nmpc"]["label"] == "nmpc (optimal control)"
    assert st["nmpc"]["color"] not in report.LEARNED_PALETTE


def test_optimal_control_is_judged_with_its_role():
    values = {("implicit", "s"): {k: _vals(1, 2.0) for k in range(3)},
              ("nmpc", "s"): {k: _vals(1, 0.5) for k in range(3)}}
    pairs = verdicts(values, "implicit", [("nmpc", "optimal control")], ["s"])
    assert [(p.policy, p.role) for p in pairs] == [("nmpc", "optimal control")]
    lines = verdict.format_verdict(pairs, "implicit", "seeds 0-2")
    assert any(line.split()[:2] == ["nmpc", "optimal"] for line in lines)  # (the row under its scenario)
    words = verdict.in_words(pairs, "implicit")
    assert words.startswith("The optimal-control policy (1 policy: nmpc) is better than the implicit expert")
    assert "| s | nmpc | optimal control | 3 |" in verdict.verdict_markdown(pairs, "implicit")


def test_progress_prints_lines_when_not_a_terminal(capsys):
    import io

    buf = io.StringIO()
    with report.Progress(25, "x", stream=buf) as bar:
        for k in range(25):
            bar.update(f"item {k}")
    lines = buf.getvalue().splitlines()
    assert 3 <= len(lines) <= 11 and all(len(line) < 120 for line in lines) and lines[-1].startswith("x: 25/25")
    assert "\r" not in buf.getvalue()


def test_pair_verdict_dict_roundtrip():
    values = {("implicit", "s"): {0: _vals(1, 2.0)}, ("p", "s"): {0: _vals(1, 1.0)}}
    (pv,) = verdicts(values, "implicit", [("p", "learned direct")], ["s"])
    d = pv.to_dict()
    assert isinstance(pv, PairVerdict) and d["label"] == "better" and d["iae_point"] == 0.5
