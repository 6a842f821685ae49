"""Seed groups: several training seeds of one recipe compared as one policy (issue 16, issue 14 item 2)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from train import compare
from train.evaluate import Episode, aggregate, aggregate_seed_groups
from train.policies import group_seeds, resolve_policies, seed_group_members
from train.verdict import paired_bootstrap, paired_bootstrap_groups, verdicts

REPO = Path(__file__).resolve().parent.parent
MEMBERS = ("sac_residual_s0", "sac_residual_s1")


class _M:
    """The metrics fields aggregate reads (every METRICS key; here all equal to ``v``)."""

    def __init__(self, v):
        from chained_env.metrics import METRICS

        for k in METRICS:
            setattr(self, k, v)


def _ep(policy, seed, v):
    return Episode(policy, "s", seed, *([None] * 6), False, None, _M(v), horizon=10.0)


def test_group_rows_aggregate_per_training_seed_first():
    # seed a: episodes 1, 2, 3 (mean 2); seed b: 10, 10 (mean 10); pooled, the mean would be 5.2
    eps = [_ep("a", k, v) for k, v in enumerate((1.0, 2.0, 3.0))] + [_ep("b", k, 10.0) for k in range(2)]
    rows = {r["metric"]: r for r in aggregate_seed_groups(eps, {"g": ["a", "b"]}, 200)}
    r = rows["iae"]
    assert r["policy"] == "g" and r["n"] == 2 and r["n_episodes"] == 5
    assert r["mean"] == pytest.approx(6.0) and r["iqm"] == pytest.approx(6.0)
    assert (r["spread_lo"], r["spread_hi"]) == (2.0, 10.0) and r["std"] == pytest.approx(np.std([2.0, 10.0], ddof=1))
    assert 2.0 <= r["ci_lo"] <= r["ci_hi"] <= 10.0
    # the members' own rows are untouched by grouping
    assert {x["policy"] for x in aggregate(eps, 200)} == {"a", "b"}


def test_group_bootstrap_reduces_to_the_paired_one_and_sees_seed_spread():
    rng = np.random.default_rng(1)
    expert = rng.uniform(1, 2, 5)
    one = 0.5 * expert[None]
    assert paired_bootstrap_groups(one, expert, "ratio") == paired_bootstrap(one[0], expert, "ratio")
    # Two training seeds that disagree (0.5x and 1.5x the expert): no clear difference, though each
    # seed alone is clearly better or worse.
    two = np.stack([0.5 * expert, 1.5 * expert])
    point, lo, hi = paired_bootstrap_groups(two, expert, "ratio")
    assert point == pytest.approx(1.0) and lo < 0.95 and hi > 1.05
    assert paired_bootstrap(two[0], expert, "ratio")[2] < 0.95
    # Seeds that agree: the interval is tight and on one side.
    agree = np.stack([0.5 * expert, 0.52 * expert])
    assert paired_bootstrap_groups(agree, expert, "ratio")[2] < 0.95
    # Deterministic scenario (one evaluation seed): the interval is the spread over training seeds.
    p, lo, hi = paired_bootstrap_groups(np.array([[1.0], [3.0]]), np.array([2.0]), "ratio")
    assert p == pytest.approx(1.0) and lo == pytest.approx(0.5) and hi == pytest.approx(1.5)
    with pytest.raises(ValueError, match="training seeds"):
        paired_bootstrap_groups(np.ones(3), expert[:3], "ratio")


def test_group_verdict_uses_the_common_seeds_of_every_member():
    def vals(x):
        return {"success": 1.0, "iae": x, "rms_after_T": x, "chatter": x, "peak_u": x}

    values = {("implicit", "s"): {k: vals(2.0) for k in range(3)},
              ("a", "s"): {k: vals(1.0) for k in range(3)}, ("b", "s"): {k: vals(1.0) for k in (0, 1)}}
    (pv,) = verdicts(values, "implicit", [("g", "learned residual")], ["s"], groups={"g": ["a", "b"]})
    assert pv.n == 2 and pv.n_train == 2 and pv.label == "better" and pv.to_dict()["n_train"] == 2
    assert pv.metrics["iae"].point == pytest.approx(0.5)


def test_group_names_and_globs_resolve_to_the_members(monkeypatch):
    monkeypatch.chdir(REPO)
    assert [p.name for p in seed_group_members("sac_residual")] == list(MEMBERS)
    (g,) = resolve_policies(["group:sac_residual"])
    assert g.name == "sac_residual" and [m.name for m in g.members] == list(MEMBERS)
    (h,) = resolve_policies(["models/sac_residual_s*"])  # a quoted glob (the shell did not expand it)
    assert h.name == "sac_residual" and [m.name for m in h.members] == list(MEMBERS)
    assert group_seeds(["implicit", "models/sac_residual_s0", "models/ppo_direct_s0", "models/sac_residual_s1"]) == [
        "implicit", "group:models/sac_residual_s*", "models/ppo_direct_s0"]
    with pytest.raises(ValueError, match="no model folder matches"):
        resolve_policies(["group:no_such_recipe"])


def test_compare_reports_a_seed_group_as_one_row(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    out = tmp_path / "g"
    rc = compare.main(["--scenarios", "dt_5e-2", "--seeds", "2", "--policies", "implicit", "group:sac_residual",
                       "--out", str(out), "--no-figures", "--workers", "1"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "sac_residual [2 seeds]" in text
    res = json.loads((out / "results.json").read_text())
    assert [p["name"] for p in res["policies"]] == ["implicit", "sac_residual"]
    assert res["policies"][1]["members"] == list(MEMBERS) and res["policies"][1]["role"] == "learned residual"
    (pair,) = res["verdict"]["pairs"]
    assert pair["policy"] == "sac_residual" and pair["n_train"] == 2 and pair["n"] == 2
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["group"] for r in rows if r["policy"] in MEMBERS} == {"sac_residual"}
    # The group's row is the mean of its seeds' means, which are the members' own rows.
    summ = {(r["policy"], r["metric"]): r for r in res["summary"] if r["scenario"] == "dt_5e-2"}
    m0, m1 = (summ[(m, "iae")]["mean"] for m in MEMBERS)
    assert summ[("sac_residual", "iae")]["mean"] == pytest.approx((m0 + m1) / 2, rel=1e-12)
    assert "| dt_5e-2 | sac_residual | learned residual | 2 |" in (out / "table.md").read_text()
