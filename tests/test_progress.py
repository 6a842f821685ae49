"""Progress output that suits a pipe: baselines.progress, and the CLIs of baselines that use it."""

import io

import pytest

from baselines import dt_map, reproduce_paper
from baselines.progress import progress


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_plain_lines_into_a_file_or_a_pipe():
    out = io.StringIO()
    assert list(progress(range(25), "work", "item", label=lambda k: f"#{k}", stream=out)) == list(range(25))
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 9 and lines[-1].startswith("work: 25/25 items, ") and lines[-1].endswith("(last: #24)")


def test_a_bar_on_a_terminal_and_nothing_when_disabled():
    pytest.importorskip("tqdm")
    tty = _Terminal()
    list(progress(range(5), "work", stream=tty))
    assert "\r" in tty.getvalue() and "5/5" in tty.getvalue()
    quiet = io.StringIO()
    assert list(progress(iter(range(3)), "work", stream=quiet, enabled=False)) == [0, 1, 2]
    assert quiet.getvalue() == ""


def test_dt_map_writes_lines_not_a_bar_into_a_pipe(capsys):
    rows = dt_map.map_rows(dts=(1e-2,), saturations=())[:2]
    dt_map.run_map(n_per_decade=1, horizon=0.2, rows=rows)
    err = capsys.readouterr().err
    assert "\r" not in err and "dt map: 2/2 rows" in err


def test_reproduce_paper_writes_lines_not_a_bar_into_a_pipe(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(reproduce_paper, "simulate", lambda law, dt: (law, dt))
    monkeypatch.setattr(reproduce_paper, "plot_figures", lambda runs, out: [])
    monkeypatch.setattr(reproduce_paper, "table_row", lambda run: run)
    monkeypatch.setattr(reproduce_paper, "write_table", lambda rows, out: f"{len(rows)} rows")
    reproduce_paper.main(["--quick", "--figures", str(tmp_path), "--results", str(tmp_path)])
    captured = capsys.readouterr()
    assert "\r" not in captured.err and "dt table: 6/6 runs" in captured.err and "6 rows" in captured.out
