"""``python -m train.compare --engine dask``: the work units on Dask distributed give the local pool's results."""

from __future__ import annotations

import csv

import pytest

from train import compare

pytest.importorskip("distributed")

ARGS = ["--scenarios", "nominal", "dt_5e-2", "--policies", "implicit", "zero", "--seeds", "2", "--no-figures",
        "--workers", "2"]


def _episodes(out):
    with open(out / "episodes.csv") as f:
        return list(csv.DictReader(f))


def test_a_two_worker_local_cluster_gives_the_local_pools_results(tmp_path):
    assert compare.main([*ARGS, "--out", str(tmp_path / "local")]) == 0
    assert compare.main([*ARGS, "--engine", "dask", "--out", str(tmp_path / "dask")]) == 0
    local, dask = _episodes(tmp_path / "local"), _episodes(tmp_path / "dask")
    assert len(local) == 2 * 2 * 2 and local == dask  # (every metric, as written: the same bits)
    assert (tmp_path / "local/table.md").read_text() == (tmp_path / "dask/table.md").read_text()


def test_engine_and_scheduler_are_checked(tmp_path, capsys):
    assert compare.main([*ARGS, "--engine", "ray", "--out", str(tmp_path / "x")]) == 2
    assert "`engine` must be one of ('local', 'dask'), got 'ray'" in capsys.readouterr().err
    assert compare.main([*ARGS, "--scheduler", "tcp://127.0.0.1:1", "--out", str(tmp_path / "y")]) == 2
    assert "`scheduler` needs --engine dask" in capsys.readouterr().err
