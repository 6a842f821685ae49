"""The published comparison is what a fresh computation gives, within the reproducibility contract.

``docs/results/compare_quick.json`` holds every episode's metrics of the run that wrote the README's
verdict and table (``python -m train.compare --quick --update-docs``). Here a fast subset is
recomputed from scratch and checked with :func:`train.reproducibility.check`: the experts episode
by episode (to 1e-6 relative), the learned policies on their published means (their closed loop
amplifies last-bit differences of numpy's SIMD kernels, so single episodes are not covered); and
so is a part of the README's table of the shipped models on the test seeds. On this machine and software stack the numbers are also bitwise
the committed ones (:func:`test_on_the_machine_that_wrote_them_the_numbers_are_bitwise`). And the
README's and docs' marked blocks must be the ones rendered from that file, so the tables a reader
sees are the numbers that were computed. ``tests/test_reproducible_cpus.py`` reruns this module on
simulated other CPUs.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import gymnasium as gym
import pytest

from chained_env.scenarios import SUITE
from train import compare
from train import reproducibility as contract
from train.evaluate import (
    aggregate,
    aggregate_seed_groups,
    benchmark_T,
    evaluate_control,
    mean_metrics,
    rollout_scenarios,
)
from train.policies import _policy_from_name

REPO = Path(__file__).resolve().parent.parent
COMMITTED = REPO / "docs/results/compare_quick.json"
SUBSET_SCENARIOS = ("nominal", "dt_5e-2")
DIRECT_GROUP = "dagger_direct"
SUBSET_POLICIES = ("implicit", "fixed_time", "models/sac_residual_v3_s0",
                   *(f"models/{DIRECT_GROUP}_s{k}" for k in range(5)))  # (a direct group whole: its row is published)


@pytest.fixture(scope="module")
def committed():
    if not COMMITTED.is_file():
        pytest.fail(f"{COMMITTED} is missing: run python -m train.compare --quick --update-docs")
    return json.loads(COMMITTED.read_text())


def _num(v):
    if v == "inf":
        return math.inf
    if v == "-inf":
        return -math.inf
    return math.nan if v is None else v


@pytest.fixture(scope="module")
def fresh():
    """The subset, computed now, as compare's results (episodes and summary rows)."""
    # numpy backend unless the environment asks for another (the simulated-CPU run asks for numba):
    # no numba compiles (the backends are bitwise equal, tests/test_fused.py), and the lockstep group
    # (bitwise equal to separate rollouts, tests/test_compare.py).
    mp = pytest.MonkeyPatch()
    mp.setenv("CHAINED_ENV_BACKEND", os.environ.get("CHAINED_ENV_BACKEND", "numpy"))
    try:
        specs = compare.resolve_policies([str(REPO / p) if p.startswith("models/") else p for p in SUBSET_POLICIES])
        scen = [SUITE[s] for s in SUBSET_SCENARIOS]
        per = [rollout_scenarios([p.make for p in specs], [s], [s.seeds_for(3)], [p.name for p in specs], benchmark_T())[0]
               for s in scen]  # (one lockstep each: dt differs)
    finally:
        mp.undo()
    episodes = [ep for block in per for eps in block for ep in eps]
    members = [p.name for p in specs if p.name.startswith(DIRECT_GROUP)]
    summary = aggregate(episodes) + aggregate_seed_groups(episodes, {DIRECT_GROUP: members})
    return {"episodes": [{"policy": ep.policy, "scenario": ep.scenario, "seed": ep.seed, **ep.metrics.as_dict()}
                         for ep in episodes], "summary": summary, "names": [p.name for p in specs]}


def test_a_fresh_computation_is_within_the_contract(committed, fresh):
    keys = {k for r in committed["episodes"] for k in r}
    for r in fresh["episodes"]:
        missing = set(r) - keys
        assert not missing, f"metrics {missing} are not in {COMMITTED.name}: rerun python -m train.compare --quick --update-docs"
    assert len(fresh["episodes"]) == sum(len(SUITE[s].seeds_for(3)) for s in SUBSET_SCENARIOS) * len(SUBSET_POLICIES)
    violations = contract.check(fresh, committed)
    assert not violations, "\n".join(violations[:30])
    # it checked what it should: every model/residual episode, every direct row
    direct = [r for r in fresh["summary"] if r["policy"].startswith(DIRECT_GROUP)]
    assert len(direct) == 6 * len(SUBSET_SCENARIOS) * len(contract.METRICS)


def test_the_contract_catches_a_change(committed, fresh):
    """A check that cannot fail is no check: a nudge beyond each class's tolerance is caught."""
    import copy

    bad = copy.deepcopy(fresh)
    ep = next(r for r in bad["episodes"] if r["policy"] == "implicit")
    ep["iae"] *= 1 + 1e-5
    row = next(r for r in bad["summary"] if r["policy"] == DIRECT_GROUP and r["metric"] == "iae")
    row["mean"] *= 1.2
    res = next(r for r in bad["summary"] if r["policy"].startswith("sac_residual") and r["metric"] == "success")
    res["mean"] -= 2 / 3  # (two episodes of three: past the one-episode slack)
    found = "\n".join(contract.check(bad, committed))
    assert "'implicit'" in found and "iae" in found
    assert f"('{DIRECT_GROUP}'," in found
    assert "('sac_residual_v3_s0', 'nominal') success" in found or "('sac_residual_v3_s0', 'dt_5e-2') success" in found


def test_on_the_machine_that_wrote_them_the_numbers_are_bitwise(committed, fresh):
    """Bitwise where the machine and stack are the ones that wrote the file (else: skipped, the
    contract's tolerances apply)."""
    want = committed.get("machine")
    here = contract.machine()
    if want != here:
        pytest.skip(f"another machine or stack than the committed numbers' ({here} vs {want})")
    rows = {(r["policy"], r["scenario"], r["seed"]): r for r in committed["episodes"]}
    for r in fresh["episodes"]:
        w = rows[(r["policy"], r["scenario"], r["seed"])]
        for k, v in r.items():
            if k in ("policy", "scenario", "seed"):
                continue
            a, b = float(_num(v)), float(_num(w[k]))
            assert a == b or (math.isnan(a) and math.isnan(b)), (r["policy"], r["scenario"], r["seed"], k, a, b)


def _summary(committed):
    return [{k: _num(v) if k in ("mean", "ci_lo", "ci_hi", "iqm") else v for k, v in r.items()}
            for r in committed["summary"]]


def _block(path: Path, tag: str) -> str:
    text = path.read_text()
    return text.split(f"<!-- {tag}:begin -->\n", 1)[1].split(f"\n<!-- {tag}:end -->", 1)[0]


def test_readme_and_docs_show_the_committed_numbers(committed):
    names = [p["name"] for p in committed["policies"]]
    roles = {p["name"]: p["role"] for p in committed["policies"]}
    groups = {p["name"]: p["members"] for p in committed["policies"] if p.get("members")}
    roles |= {m: roles[g] for g, members in groups.items() for m in members}
    scen = [s["name"] for s in committed["suite"]["scenarios"]]
    table = compare.markdown_table(_summary(committed), names, scen, roles)
    from train.report import compute_verdicts
    from train.verdict import verdict_markdown

    class _Ep:  # what train.report.verdict_values reads from an episode
        def __init__(self, r):
            self.policy, self.scenario, self.seed = r["policy"], r["scenario"], r["seed"]
            self.metrics = {k: _num(v) for k, v in r.items()}
            self.u_max = (r["u_max1"], r["u_max2"])

    ref, pairs = compute_verdicts([_Ep(r) for r in committed["episodes"]], names, roles, scen, 2000, groups=groups)
    verdict = verdict_markdown(pairs, ref)
    for doc in (REPO / "README.md", REPO / "docs/comparison.md"):
        assert table in _block(doc, "compare-table"), doc
        assert verdict in _block(doc, "compare-verdict"), doc
    assert committed["verdict"]["reference"] == "implicit"


def test_the_readme_prose_agrees_with_the_committed_numbers(committed):
    """The numbers the README's prose quotes ("Reading the table") are the committed table's."""
    mean = {(r["policy"], r["scenario"], r["metric"]): _num(r["mean"]) for r in committed["summary"]}
    readme = (REPO / "README.md").read_text()
    within = ("paper_rl", "nominal", "e0_large", "obs_noise", "ref_circle", "saturation", "dt_5e-2")
    assert all(mean[("implicit", s, "success")] == 1 for s in within)
    settle = [mean[("implicit", s, "settling_time")] for s in within]
    assert f"settles in {min(settle):.1f}-{max(settle):.1f} s in every quick scenario" in readme
    assert round(mean[("implicit", "inbound_worst", "success")] * 3) == 2 and "in 2 of the 3 in-bound worst cases" in readme
    assert mean[("implicit", "dist_x5", "success")] == 0 and mean[("implicit", "square", "success")] == 0
    assert f"(late, at {mean[('implicit', 'square', 'settling_time')]:.1f} s) with square waves" in readme
    assert mean[("fixed_time", "nominal", "success")] == 0 and mean[("fixed_time", "dt_5e-2", "success")] == 0


#: Models of the README's test-seed table recomputed here: the most sensitive direct one measured
#: (``python -m train.reproducibility measure``) and a residual that never hands over.
TABLE_SUBSET = ("models/dagger_direct_s3", "models/sac_residual_always_s0")


def test_the_models_table_is_within_the_contract():
    mp = pytest.MonkeyPatch()
    mp.setenv("CHAINED_ENV_BACKEND", os.environ.get("CHAINED_ENV_BACKEND", "numpy"))
    try:
        env = gym.make("ChainedTracking-v0")
        table = {str(REPO / n): mean_metrics(evaluate_control(_policy_from_name(str(REPO / n), env),
                                                              list(contract.TABLE_SEEDS), "ChainedTracking-v0"))
                 for n in TABLE_SUBSET}
    finally:
        mp.undo()
    violations = contract.check_policy_table(table)
    assert not violations, "\n".join(violations)
    nudged = {k: {**v, "iae": v["iae"] * 1.2} for k, v in table.items()}
    assert len(contract.check_policy_table(nudged)) == len(TABLE_SUBSET)
