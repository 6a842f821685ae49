"""The comparison CLI end to end on a tiny suite: outputs, determinism, refusal of unknown names."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from chained_env.scenarios import SUITE as SUITE_
from chained_env.scenarios import SUITE_VERSION
from train import compare

REPO_ = Path(__file__).resolve().parent.parent

TINY = ["--scenarios", "dt_5e-2", "paper_rl", "--seeds", "2"]


@pytest.fixture(scope="module")
def tiny_zip(tmp_path_factory):
    """An untrained PPO saved as a bare zip (a direct policy on the raw observation)."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    import chained_env  # noqa: F401

    path = tmp_path_factory.mktemp("model") / "tiny_ppo.zip"
    model = PPO("MlpPolicy", gym.make("ChainedTracking-v0"), n_steps=16, batch_size=16, seed=0,
                policy_kwargs={"net_arch": [8]}, device="cpu")
    model.save(path)
    return path


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, tiny_zip):
    out = tmp_path_factory.mktemp("cmp")
    rc = compare.main(TINY + ["--policies", "fixed_time", "zero", "random", str(tiny_zip), "--out", str(out), "--workers", "2"])
    assert rc == 0
    return out


def test_end_to_end_writes_every_output(full_run, capsys):
    out = full_run
    for name in ("episodes.csv", "summary.csv", "results.json", "table.md"):
        assert (out / name).is_file(), name
    for s in ("dt_5e-2", "paper_rl"):
        for kind in ("errors", "controls", "paths"):
            assert (out / f"{kind}_{s}.png").stat().st_size > 1000
    for m in compare.BAR_METRICS:
        assert (out / f"bars_{m}.png").is_file()
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    # 4 policies x (2 seeds of dt_5e-2 + 1 of the deterministic paper_rl)
    assert len(rows) == 4 * 3
    assert {r["policy"] for r in rows} == {"fixed_time", "zero", "random", "tiny_ppo"}
    res = json.loads((out / "results.json").read_text())
    assert res["suite"]["version"] == SUITE_VERSION and len(res["suite"]["scenarios"]) == 2
    assert {s["split"] for s in res["suite"]["scenarios"]} == {"held-out", "train"}  # dt_5e-2, paper_rl
    assert res["metrics"]["T"] == pytest.approx(5.06, abs=5e-3)
    assert {p["name"] for p in res["policies"]} == {"fixed_time", "zero", "random", "tiny_ppo"}
    md = (out / "table.md").read_text()
    assert "| dt_5e-2 | fixed_time | expert | 2 |" in md and "| dt_5e-2 | tiny_ppo | learned direct | 2 |" in md
    assert {p["name"]: p["role"] for p in res["policies"]} == {
        "fixed_time": "expert", "zero": "classical", "random": "classical", "tiny_ppo": "learned direct"}
    # fixed_time is the only expert here, so it is the reference of the verdict
    assert res["verdict"]["reference"] == "fixed_time" and {v["policy"] for v in res["verdict"]["pairs"]} == {
        "tiny_ppo", "zero", "random"}  # every policy but the reference is judged
    assert (out / "verdict.md").read_text().count("| tiny_ppo |") == 3  # the leaderboard, then 2 scenarios


def test_terminal_opens_with_the_verdict_and_stays_short(tmp_path, tiny_zip, capsys):
    rc = compare.main(TINY + ["--policies", "implicit", "fixed_time", str(tiny_zip), "--out", str(tmp_path),
                              "--workers", "1", "--no-figures"])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("Verdict"))
    assert first < 40 and "implicit expert" in lines[first]
    assert len(lines) <= 60 and max(len(line) for line in lines if str(tmp_path) not in line) <= 120
    assert any(line.startswith("In words:") for line in lines)
    assert not any("[" in line and "]" in line and "|" in line for line in lines)  # no full table without --full


def test_lockstep_group_equals_separate_rollouts(tiny_zip):
    from chained_env.scenarios import SUITE
    from train.evaluate import rollout, rollout_group

    specs = compare.resolve_policies(["implicit", "fixed_time", "zero", str(tiny_zip)])
    scen = SUITE["dt_5e-2"]
    grouped = rollout_group([s.make for s in specs], scen, (0, 1), [s.name for s in specs])
    for spec, eps in zip(specs, grouped):
        alone = rollout(spec.make, scen, (0, 1), spec.name)
        for a, b in zip(alone, eps):
            assert a.metrics == b.metrics and np.array_equal(a.u, b.u), spec.name


def test_identical_seeds_give_identical_results(full_run, tmp_path, tiny_zip):
    """Also across worker counts: the first run used 2 processes, this one runs in-process."""
    again = tmp_path / "again"
    rc = compare.main(TINY + ["--policies", "fixed_time", "zero", "random", str(tiny_zip), "--out", str(again), "--no-figures",
                              "--workers", "1"])
    assert rc == 0
    for name in ("episodes.csv", "summary.csv"):
        assert (again / name).read_bytes() == (full_run / name).read_bytes(), name


@pytest.mark.parametrize(
    "argv, needle, valid",
    [
        (["--scenarios", "atlantis"], "atlantis", "nominal"),
        (["--policies", "oracle"], "oracle", "fixed_time"),
    ],
)
def test_unknown_names_are_refused_with_the_valid_ones(argv, needle, valid, capsys, tmp_path):
    import multiprocessing

    rc = compare.main(argv + ["--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and valid in err
    assert not (tmp_path / "x").exists()
    assert _all_ended(multiprocessing.active_children())  # the workers main had started are not left running


def test_list_prints_scenarios_and_policies(capsys):
    assert compare.main(["--list"]) == 0
    out = capsys.readouterr().out
    assert "paper" in out and "fixed_time" in out and "zero" in out


def test_update_docs_writes_the_fragment_and_figures(tmp_path, monkeypatch):
    monkeypatch.setattr(compare, "REPO", tmp_path)
    monkeypatch.setattr(compare, "DOCS_FIGURES", ("errors_dt_5e-2", "bars_success"))
    doc = tmp_path / "docs/comparison.md"
    doc.parent.mkdir()
    doc.write_text("intro\n<!-- compare-table:begin -->\nold\n<!-- compare-table:end -->\noutro\n"
                   "<!-- compare-scenarios:begin --><!-- compare-scenarios:end -->\n")
    rc = compare.main(["--scenarios", "dt_5e-2", "--seeds", "1", "--policies", "zero", "--out", str(tmp_path / "o"),
                       "--update-docs", "--workers", "1"])
    assert rc == 0
    frag = (tmp_path / "docs/results/compare_quick.md").read_text()
    assert "python -m train.compare --scenarios dt_5e-2" in frag and "--update-docs" in frag
    assert "| dt_5e-2 | zero | classical |" in frag
    assert str(tmp_path / "o") not in frag
    text = doc.read_text()
    assert text.startswith("intro\n") and text.count("outro") == 1 and "old" not in text
    assert "| dt_5e-2 | zero | classical |" in text
    assert "| ref_circle | held-out | reference |" in text
    assert (tmp_path / "docs/figures/compare_errors_dt_5e-2.png").is_file()
    assert (tmp_path / "docs/figures/compare_bars_success.png").is_file()


def test_args_parse_lists_and_flags():
    a = compare.parse_args(["--quick", "--policies", "pd", "zero", "--no-figures", "--seeds", "4"])
    assert a.quick and a.policies == ("pd", "zero") and not a.figures and a.seeds == 4
    assert compare.parse_args([]).scenarios == ()


def test_zero_and_random_policies_are_batched_and_seeded():
    obs = np.zeros((5, 9), np.float32)
    assert compare.ZeroPolicy().predict(obs)[0].shape == (5, 2)
    a1 = compare.RandomPolicy(0).predict(obs)[0]
    a2 = compare.RandomPolicy(0).predict(obs)[0]
    np.testing.assert_array_equal(a1, a2)
    assert np.all(np.abs(a1) <= 1)


def test_a_model_folder_is_loaded_through_its_config(tmp_path, tiny_zip, monkeypatch):
    """A folder as train.train writes it (config.json + model.zip) is evaluated via train.policies.load_policy."""
    pytest.importorskip("train.policies")
    import shutil

    from chained_env import EnvParams
    from train.policies import SCHEMA

    folder = tmp_path / "models" / "tiny_direct"
    folder.mkdir(parents=True)
    shutil.copyfile(tiny_zip, folder / "model.zip")
    import gymnasium as gym

    high = gym.make("ChainedTracking-v0").observation_space.high.tolist()
    config = {
        "schema": SCHEMA, "name": "tiny_direct", "env_id": "ChainedTracking-v0", "env_kwargs": {}, "algo": "ppo",
        "mode": "direct", "model_file": "model.zip", "u_max": list(EnvParams().u_max), "obs_high": high,
        "observation": {"wrapper": "raw", "scales": []}, "normalize": {"obs": False, "file": None}, "residual": None,
    }
    (folder / "config.json").write_text(json.dumps(config))
    out = tmp_path / "o"
    assert compare.main(["--scenarios", "dt_5e-2", "--seeds", "2", "--policies", str(folder), str(tiny_zip), "--out",
                         str(out), "--no-figures", "--workers", "1"]) == 0
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    by = {}
    for r in rows:
        by.setdefault(r["policy"], []).append(r["iae"])
    # The same network through the folder (load_policy) and as a bare zip acts identically.
    assert set(by) == {"tiny_direct", "tiny_ppo"} and by["tiny_direct"] == by["tiny_ppo"]
    # Shipped models are found under ./models.
    monkeypatch.chdir(tmp_path)
    assert any(p.name == "tiny_direct" for p in compare.shipped_models())


def test_help_prints(capsys):
    """``--help`` works (argparse formats help strings with %: a field docstring's "95%" broke it)."""
    with pytest.raises(SystemExit) as ex:
        compare.parse_args(["--help"])
    assert ex.value.code == 0 and "95%" in capsys.readouterr().out


def test_lockstep_shares_the_safety_nets_bitwise(monkeypatch):
    """Residuals behind their safety nets in one lockstep group: interchangeable nets certify all their
    rows in one call, the other nets' fallback experts join the shared implicit call, and every episode,
    its intervention rate and each net's counters equal those of its separate rollout."""
    import dataclasses
    from pathlib import Path

    from chained_env.scenarios import SUITE
    from train.evaluate import PolicyGroup

    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    models = Path(__file__).resolve().parent.parent / "models"
    specs = compare.resolve_policies(["implicit", *(str(models / m) for m in (
        "sac_residual_s0", "sac_residual_s1", "sac_residual_rate_s0"))])
    big = SUITE["e0_large"]  # initial errors outside the training region: the nets intervene
    scen, seeds = dataclasses.replace(big, kwargs={**big.kwargs, "horizon": 6.0}), (0, 1)
    env = scen.make_vec(len(seeds) * len(specs))
    policies = [s.make(env) for s in specs]
    group = PolicyGroup(policies, len(seeds))
    assert group.shared_nets == [[1, 2]]  # s0 and s1 were trained in the same region; rate_s0's reward differs
    assert any(len(m) > 1 for m in group.shared)  # rate_s0's fallback shares the implicit expert's call
    grouped = _lockstep_equals_alone(specs, policies, env, scen, seeds)
    assert any(ep.policy_stats and ep.policy_stats["intervention_rate"] > 0 for eps in grouped for ep in eps)


def test_lockstep_runs_seed_families_as_one_call_bitwise(monkeypatch):
    """The quick run's seed families (DAgger actors with their own memory; residuals behind
    interchangeable safety nets) run as one stacked call per step (``PolicyGroup.families``,
    ``train.inference.StackedActor``); every episode, intervention rate and net counter equals its
    separate rollout, and a residual whose gate is off skips its network with the same actions."""
    import dataclasses
    from pathlib import Path

    from chained_env import OBS_INDEX
    from chained_env.scenarios import SUITE
    from chained_env.wrappers import base_control, residual_control, residual_gate
    from train.evaluate import PolicyGroup

    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    models = Path(__file__).resolve().parent.parent / "models"
    names = ["implicit", *(f"dagger_direct_s{k}" for k in range(2)), *(f"sac_residual_v3_s{k}" for k in range(2))]
    specs = compare.resolve_policies([n if n == "implicit" else str(models / n) for n in names])
    nominal = SUITE["nominal"]  # in the training region: the residuals' own actions are applied
    scen, seeds = dataclasses.replace(nominal, kwargs={**nominal.kwargs, "horizon": 6.0}), (0, 1)  # past T and t_off
    env = scen.make_vec(len(seeds) * len(specs))
    policies = [s.make(env) for s in specs]
    group = PolicyGroup(policies, len(seeds))
    assert [m for m, _ in group.families] == [[1, 2], [3, 4]] and group.shared_nets == [[3, 4]]
    grouped = _lockstep_equals_alone(specs, policies, env, scen, seeds)
    assert all(ep.policy_stats["intervention_rate"] < 1 for eps in grouped[3:] for ep in eps)
    # The network skipped past t_off gives the actions it would give evaluated.
    res = policies[3]
    env2 = scen.make_vec(2)
    o, _ = env2.reset(seed=[0, 1])
    env2.close()
    o = np.array(o, dtype=np.float64)
    o[:, OBS_INDEX["t"]] = res.residual["t_off"] + 0.1
    starts = np.ones(2, bool)
    act, _ = res.propose(o, None, starts)
    u_base, _ = base_control(res.base_policy, o, None, starts, res.u_max)
    a = res._actor(res._features(o, u_base))
    gate = residual_gate(o[:, OBS_INDEX["t"]], res.residual["t_off"], res.residual["t_fade"])
    assert not gate.any() and np.any(a != 0)
    np.testing.assert_array_equal(act, residual_control(u_base, a, np.asarray(res.residual["scale"]), res.u_max, gate))


def test_the_summary_from_per_scenario_parts_equals_the_one_of_all_episodes():
    from train.evaluate import aggregate, aggregate_seed_groups

    specs = compare.resolve_policies(["pd", "zero", "implicit"])
    names = [p.name for p in specs]
    groups = {"g": ["pd", "zero"]}
    per = {j: compare.rollout_group([p.make for p in specs], SUITE_[s], (0, 1), names, 5.06)
           for j, s in enumerate(("dt_5e-2", "dt_2e-2"))}
    parts = {j: (aggregate([e for es in pp for e in es], 200), aggregate_seed_groups([e for es in pp for e in es], groups, 200))
             for j, pp in reversed(list(per.items()))}  # (in the order the scenarios complete)
    episodes = [ep for i in range(len(names)) for j in range(2) for ep in per[j][i]]  # (train.compare_run's order)
    want = aggregate(episodes, 200) + aggregate_seed_groups(episodes, groups, 200)
    got = compare.summary_in_order(parts, names, list(groups))
    assert json.dumps(got) == json.dumps(want)


def test_work_units_run_the_quick_scenarios_that_share_their_policies_in_one_lockstep():
    from chained_env.scenarios import QUICK, get_scenarios
    from train.compare_run import LOCKSTEP_SHARE, _scenario_cost, lockstep_key, work_units

    scen = get_scenarios(QUICK)
    names = [s.name for s in scen]
    # The six dt = 1e-2 scenarios of 3 seeds on the default facts (u_max, reference) are one set;
    # the paper's case (1 seed), the circle, the saturation and dt = 5e-2 run alone.
    shared = {"nominal", "e0_large", "dist_x5", "square", "obs_noise", "inbound_worst"}
    keys = {s.name: lockstep_key(s, 3) for s in scen}
    assert len({keys[n] for n in shared}) == 1 and len(set(keys.values())) == 5
    units = work_units(scen, 12, 3, 2, blocks=[1, 1, 5, 5])
    big = tuple(names.index(n) for n in names if n in shared)
    # The set outweighs the rest spread over the other worker: split between the seed groups, first.
    assert units[:2] == [(big, slice(0, 7)), (big, slice(7, 12))]
    assert sorted(names[js[0]] for js, _ in units[2:]) == ["dt_5e-2", "paper_rl", "ref_circle", "saturation"]
    assert all(len(js) == 1 and sl == slice(0, 12) for js, sl in units[2:])
    assert work_units(scen, 12, 3, 1, blocks=[1, 1, 5, 5])[0] == (big, slice(0, 12))  # one worker: nothing split
    assert _scenario_cost(SUITE_["inbound_worst"], 3) == _scenario_cost(SUITE_["nominal"], 3)  # (its tables are per env now)
    assert _scenario_cost(SUITE_["inbound_random"], 3) == 2 * _scenario_cost(SUITE_["nominal"], 3)  # (generic: drawn per reset)
    assert _scenario_cost(SUITE_["dt_5e-2"], 3) == _scenario_cost(SUITE_["nominal"], 3) / 5
    assert 0 < LOCKSTEP_SHARE < 1
    # The full suite's scenarios of 10 seeds x 18 policies (180 rows) go at most two to a set.
    full = get_scenarios(None)
    sizes = [len(js) for js, _ in work_units(full, 18, None, 1)]
    assert max(sizes) == 2 and sum(sizes) == len(full)


def test_scenarios_in_one_lockstep_equal_their_separate_rollouts(monkeypatch):
    """Scenarios run together (``train.evaluate.rollout_scenarios``): each seed family runs as one
    call per step for the rows of every scenario, the interchangeable safety nets certify them
    all in one call, and every episode, intervention rate and net counter equals its separate
    rollout bitwise (a scenario on per-env disturbance tables, 5x sines, included)."""
    import dataclasses

    from chained_env.scenarios import SUITE
    from train.evaluate import PolicyGroup, rollout_group, rollout_scenarios, run_policies_together

    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    names = ["implicit", "fixed_time", *(f"dagger_direct_s{k}" for k in range(2)),
             *(f"sac_residual_v3_s{k}" for k in range(2))]
    specs = compare.resolve_policies([n if n in ("implicit", "fixed_time") else str(REPO_ / "models" / n) for n in names])
    scens = [dataclasses.replace(SUITE[s], kwargs={**SUITE[s].kwargs, "horizon": 2.0})
             for s in ("nominal", "e0_large", "dist_x5")]
    seeds = (0, 1)
    envs = [s.make_vec(len(seeds) * len(specs)) for s in scens]
    blocks = [([sp.make(env) for sp in specs], env, seeds, s.name) for s, env in zip(scens, envs)]
    group = PolicyGroup([p for b in blocks for p in b[0]], len(seeds))
    assert len(group.families) == 2 and all(len(m) == 2 * len(scens) for m, _ in group.families)  # across scenarios
    assert len(group.shared_nets) == 1 and len(group.shared_nets[0]) == 2 * len(scens)
    for env in envs:
        env.close()
    together = rollout_scenarios([sp.make for sp in specs], scens, [seeds] * len(scens), [sp.name for sp in specs])
    for s, per_policy in zip(scens, together):
        alone = rollout_group([sp.make for sp in specs], s, seeds, [sp.name for sp in specs])
        for name, a, b in zip(names, alone, per_policy):
            for ea, eb in zip(a, b):
                np.testing.assert_equal(ea.metrics.as_dict(), eb.metrics.as_dict(), err_msg=f"{s.name} {name}")  # (NaN: after T)
                assert np.array_equal(ea.u, eb.u) and np.array_equal(ea.e, eb.e), (s.name, name)
                assert ea.policy_stats == eb.policy_stats, (s.name, name)
    assert any(ep.policy_stats["intervention_rate"] > 0 for per in together for eps in per[4:] for ep in eps)
    with pytest.raises(ValueError, match="one number of seeds"):
        run_policies_together([blocks[0], (blocks[1][0][:3], blocks[1][1], seeds, "x")], names)


def test_load_sb3_does_not_import_dynamo_and_leaves_torch_as_it_was(tiny_zip):
    from tests.helpers import run_python

    # A fresh process: whether torch._dynamo is imported depends on what ran before.
    code = ("import sys, torch\n"
            "from train.registry import load_sb3, zip_algo\n"
            f"m = load_sb3(zip_algo({str(tiny_zip)!r}), {str(tiny_zip)!r})\n"
            "assert 'torch._dynamo' not in sys.modules, 'dynamo imported'\n"
            "for n in ('add_param_group', 'load_state_dict', 'state_dict', 'zero_grad'):\n"
            "    assert getattr(getattr(torch.optim.Optimizer, n).__wrapped__, '__dynamo_disable', None) is None, n\n"
            "assert m.policy is not None and len(m.policy.optimizer.param_groups) == 1\n")
    run_python(code, cwd=REPO_)


def test_reused_figure_canvases_draw_the_same_pixels(tmp_path):
    from PIL import Image

    from train import compare_figures
    from train.compare_figures import scenario_figures

    T = compare.benchmark_T()
    specs = compare.resolve_policies(["implicit", "pd"])
    roles = compare.roles_of(specs)
    names = [p.name for p in specs]
    eps = {s: [ep for per in compare.rollout_group([p.make for p in specs], SUITE_[s], (0,), names, T) for ep in per]
           for s in ("dt_5e-2", "saturation")}
    compare_figures._CANVASES.clear()
    (tmp_path / "fresh").mkdir()
    (tmp_path / "reused").mkdir()
    fresh = scenario_figures(eps["saturation"], "saturation", names, tmp_path / "fresh", T, roles)
    scenario_figures(eps["dt_5e-2"], "dt_5e-2", names, tmp_path / "reused", T, roles)  # (then drawn over)
    reused = scenario_figures(eps["saturation"], "saturation", names, tmp_path / "reused", T, roles)
    compare_figures._CANVASES.clear()
    assert [f.name for f in fresh] == [f.name for f in reused] == [f"{k}_saturation.png" for k in ("errors", "controls", "paths")]
    for a, b in zip(fresh, reused):
        assert np.array_equal(np.asarray(Image.open(a)), np.asarray(Image.open(b))), a.name


def test_bar_figures_split_between_workers_draw_the_same_pixels(full_run, tmp_path):
    """The bar charts drawn in chunks (some through an executor, as ``train.compare`` does with its
    worker pool at the end of a run) are the files and pixels of drawing them all in one process:
    those of ``full_run`` (drawn by two worker processes and the main one) and of an executor here."""
    from concurrent.futures import Future

    from PIL import Image

    from chained_env.scenarios import get_scenarios
    from train.compare_figures import BAR_METRICS, bar_figures, submit_bar_figures
    from train.compare_report import seeds_description

    class Inline:  # an executor that runs each job at once (the process pool is run by full_run)
        def submit(self, fn, *args):
            fut = Future()
            fut.set_result(fn(*args))
            return fut

    res = json.loads((full_run / "results.json").read_text())
    names = [p["name"] for p in res["policies"]]
    roles = {p["name"]: p["role"] for p in res["policies"]}
    scen = [s["name"] for s in res["suite"]["scenarios"]]
    desc = seeds_description(get_scenarios(scen), 2)
    for d in ("one", "split", "sent"):
        (tmp_path / d).mkdir()
    one = bar_figures(res["summary"], names, scen, tmp_path / "one", roles, desc)
    split = bar_figures(res["summary"], names, scen, tmp_path / "split", roles, desc, pool=Inline(), workers=2)
    # all of them sent to the workers (train.compare writes its tables meanwhile), collected later
    sent = submit_bar_figures(res["summary"], names, scen, tmp_path / "sent", roles, desc, pool=Inline(), workers=2)()
    assert ([f.name for f in one] == [f.name for f in split] == [f.name for f in sent]
            == [f"bars_{m}.png" for m in BAR_METRICS])
    for a, b, c in zip(one, split, sent):
        pixels = np.asarray(Image.open(a))
        assert np.array_equal(pixels, np.asarray(Image.open(b))), a.name
        assert np.array_equal(pixels, np.asarray(Image.open(c))), a.name
        assert np.array_equal(pixels, np.asarray(Image.open(full_run / a.name))), a.name  # (the workers' files)


def test_work_units_split_a_big_scenario_only_between_seed_groups():
    from chained_env.scenarios import get_scenarios
    from train.compare_run import work_units

    scen = get_scenarios(["paper", "nominal"])  # paper (10,000 steps) outweighs nominal: split in two
    units = work_units(scen, 12, 1, 2, blocks=[1, 1, 5, 5])
    assert [u for u in units if u[0] == (0,)] == [((0,), slice(0, 7)), ((0,), slice(7, 12))]  # not inside a group of 5
    assert work_units(scen, 12, 1, 2)[:2] == [((0,), slice(0, 6)), ((0,), slice(6, 12))]
    assert work_units(scen, 12, 1, 1, blocks=[1, 1, 5, 5]) == [((0,), slice(0, 12)), ((1,), slice(0, 12))]
    with pytest.raises(ValueError, match="blocks"):
        work_units(scen, 12, 1, 2, blocks=[1, 1, 5])


def _lockstep_equals_alone(specs, policies, env, scen, seeds):
    """Run ``policies`` in lockstep on ``env`` (closed after), then each alone on ``seeds``: every
    episode (metrics, controls, policy stats) and every safety net's counters must be equal.
    Returns the lockstep episodes."""
    from train.evaluate import run_policies

    grouped = run_policies(policies, env, seeds, [s.name for s in specs], scen.name)
    env.close()
    for spec, p, eps in zip(specs, policies, grouped):
        env1 = scen.make_vec(len(seeds))
        p1 = spec.make(env1)
        (alone,) = run_policies([p1], env1, seeds, [spec.name], scen.name)
        env1.close()
        for a, b in zip(alone, eps):
            assert a.metrics == b.metrics and np.array_equal(a.u, b.u), spec.name
            assert a.policy_stats == b.policy_stats, spec.name
        if getattr(p, "safety", None) is not None:
            assert p.safety.stats == p1.safety.stats, spec.name
    return grouped


def test_early_workers_never_start_more_than_the_run_uses():
    """``main`` starts its worker processes before resolving the policies: as many as
    ``n_workers`` allows for the scenarios and policy names given, no more (one pair: none)."""
    assert compare.early_workers(compare.parse_args(["--quick"])) == compare.n_workers(compare.parse_args(["--quick"]))
    one = compare.parse_args(["--scenarios", "nominal", "--policies", "implicit", "--workers", "4"])
    assert compare.early_workers(one) == 1  # (worker_pool(1) is no pool: the run goes in-process)
    few = compare.parse_args(["--scenarios", "nominal", "dt_5e-2", "--policies", "implicit", "--workers", "16"])
    assert compare.early_workers(few) == 2
    with pytest.raises(ValueError, match="atlantis"):
        compare.early_workers(compare.parse_args(["--scenarios", "atlantis"]))


def test_compile_shares_give_each_worker_one_share():
    """On a cold numba cache the workers compile one share each of the run's kernels (worker 0 the
    policies', for each set of policies a unit runs together; the others one env per kind of
    compiled step), each in its own process, all before any rollout starts."""
    from chained_env.jit import AVAILABLE
    from train.compare_run import compile_shares, stop_pool, worker_pool

    assert compile_shares(None, (), (), "cpu", 1, (), []) == []
    if not AVAILABLE or os.environ.get("CHAINED_ENV_BACKEND") == "numpy":
        pytest.skip("numba is not installed or turned off: nothing to compile")
    keys, names = ("implicit", "fixed_time"), ("implicit", "fixed_time")
    scenarios = ("nominal", "dist_x5", "dt_5e-2", "saturation")  # kinds: sums of sines, one table per env
    with worker_pool(2) as pool:
        futs = compile_shares(pool, keys, names, "cpu", 1, scenarios, [slice(0, 2), slice(0, 1), slice(0, 2)])
        done = sorted((f.result(timeout=300) for f in futs), key=lambda r: len(r[1]) and isinstance(r[1][0], str))
        stop_pool(pool)
    (pid0, sets), (pid1, kinds) = done
    assert pid0 != pid1  # (the barrier: one share per worker)
    assert sets == [(0, 2), (0, 1)] and kinds == ["nominal", "dist_x5"]


def test_stop_pool_ends_the_workers_without_waiting_for_them():
    """``stop_pool`` (the end of a comparison) ends the processes now, even one still in a job."""
    import multiprocessing
    import time

    from train.compare_run import stop_pool, worker_pool

    with worker_pool(2) as pool:
        procs = list(pool._processes.values())
        assert len(procs) == 2  # (started up front, not as work arrives)
        pool.submit(time.sleep, 60)
        t0 = time.perf_counter()
        stop_pool(pool)
    assert _all_ended(procs, 15.0) and time.perf_counter() - t0 < 15.0  # (not after the job's 60 s)
    assert _all_ended(multiprocessing.active_children())
    stop_pool(None)  # (nothing to stop)


def _all_ended(procs, timeout: float = 20.0) -> bool:
    """Whether every process has ended within ``timeout`` s. Polled, not joined: the executor's own
    thread reaps its processes, and a second waiter could miss the exit status."""
    import time

    deadline = time.perf_counter() + timeout
    while any(p.is_alive() for p in procs):
        if time.perf_counter() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_ctrl_c_ends_in_one_line_saying_what_was_written(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) during the evaluation: exit
    code 130, no traceback from the main process nor its workers, one line naming the output folder."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    repo = Path(__file__).resolve().parent.parent
    cmd = [sys.executable, "-m", "train.compare", "--scenarios", "nominal", "obs_noise", "--policies", "implicit",
           "fixed_time", "pd", "--seeds", "400", "--workers", "2", "--no-figures", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,  # (SIGINT at its default: a shell's background job ignores it)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not out.is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # (into the evaluation)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr[-2000:]
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("train.compare: interrupted (Ctrl-C)") and str(out) in last, last
    assert compare.interrupted_line(None).startswith("train.compare: interrupted")
