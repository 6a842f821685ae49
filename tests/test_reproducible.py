"""The published comparison is what a fresh computation gives.

``docs/results/compare_quick.json`` holds every episode's metrics of the run that wrote the README's
verdict and table (``python -m train.compare --quick --update-docs``). Here a fast subset is
recomputed from scratch: the experts must match exactly (bitwise), the learned policies to 1e-9
(their deterministic actions are computed in float64 numpy, :mod:`train.inference`, so torch's
threads and float32 kernels no longer enter). And the README's and docs' marked blocks must be the
ones rendered from that file, so the tables a reader sees are the numbers that were computed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from chained_env.scenarios import SUITE
from train import compare
from train.evaluate import benchmark_T, rollout_group

REPO = Path(__file__).resolve().parent.parent
COMMITTED = REPO / "docs/results/compare_quick.json"
SUBSET_SCENARIOS = ("nominal", "dt_5e-2")
SUBSET_POLICIES = ("implicit", "fixed_time", "models/sac_residual_v3_s0", "models/dagger_direct_s0")  # (one member of each seed group)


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


def test_a_fresh_computation_equals_the_committed_numbers(committed, monkeypatch):
    # numpy backend: no numba compiles (the backends are bitwise equal, tests/test_fused.py), and the
    # lockstep group (bitwise equal to separate rollouts, tests/test_compare.py): a fast recomputation.
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    rows = {(r["policy"], r["scenario"], r["seed"]): r for r in committed["episodes"]}
    T = benchmark_T()
    specs = compare.resolve_policies([str(REPO / p) if p.startswith("models/") else p for p in SUBSET_POLICIES])
    checked = 0
    for s in SUBSET_SCENARIOS:
        scen = SUITE[s]
        grouped = rollout_group([p.make for p in specs], scen, scen.seeds_for(3), [p.name for p in specs], T)
        for spec, eps in zip(specs, grouped):
            exact = spec.source == "builtin"
            for ep in eps:
                want = rows[(spec.name, s, ep.seed)]
                for k, v in ep.metrics.as_dict().items():
                    assert k in want, f"metric {k!r} is not in {COMMITTED.name}: rerun python -m train.compare --quick --update-docs"
                    w = float(_num(want[k]))
                    v = float(v)
                    if exact or not math.isfinite(v):
                        assert (v == w) or (math.isnan(v) and math.isnan(w)), (spec.name, s, ep.seed, k, v, w)
                    else:
                        assert v == pytest.approx(w, rel=1e-9, abs=1e-12), (spec.name, s, ep.seed, k, v, w)
                    checked += 1
    assert checked > 100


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
