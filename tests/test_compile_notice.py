"""A first run on a new machine says that numba compiles, once (issue: results that hold on any CPU)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from chained_env.jit import AVAILABLE, COMPILE_NOTICE

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")

COMPILE_ONE = ("from chained_env import jit; jit.resolve_backend('numba'); "
               "f = jit.compiled(lambda x: x + 1, cache=False); f(1)")


def _run(code: str, cache: Path, **env) -> str:
    e = {k: v for k, v in os.environ.items() if k != "CHAINED_ENV_BACKEND"}
    e |= {"NUMBA_CACHE_DIR": str(cache), "CHAINED_ENV_SHIPPED_CACHE": "0", **env}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=e, capture_output=True, text=True, check=True)
    return out.stderr


def test_the_notice_shows_once_per_machine(tmp_path):
    assert COMPILE_NOTICE in _run(COMPILE_ONE, tmp_path)
    assert COMPILE_NOTICE not in _run(COMPILE_ONE, tmp_path)  # (the marker: numba's cache holds the code)
    assert COMPILE_NOTICE in _run(COMPILE_ONE, tmp_path / "other")  # (another cache: it compiles again)


def test_a_process_that_compiled_nothing_leaves_the_notice_for_the_next(tmp_path):
    assert COMPILE_NOTICE in _run("from chained_env import jit; jit.resolve_backend('numba')", tmp_path)
    assert COMPILE_NOTICE in _run(COMPILE_ONE, tmp_path)


def test_a_users_own_script_gets_the_notice_from_gym_make(tmp_path):
    """The README's first lines, as a user's script runs them (the env resolves the numba backend)."""
    assert COMPILE_NOTICE in _run("import gymnasium as gym, chained_env; gym.make('ChainedTracking-v0')", tmp_path)


def test_no_notice_on_the_numpy_backend(tmp_path):
    code = "import gymnasium as gym, chained_env; gym.make('ChainedTracking-v0')"
    assert COMPILE_NOTICE not in _run(code, tmp_path, CHAINED_ENV_BACKEND="numpy")


def test_the_comparison_says_it_before_its_workers_start_and_marks_it_done(tmp_path, monkeypatch):
    """``train.compare`` calls the notice before its worker pool starts (the workers compile, and a
    worker never prints it) and marks the kernels compiled once its run is done."""
    from train import compare

    calls = []
    real_pool = compare.worker_pool
    monkeypatch.setattr(compare, "compile_notice", lambda: calls.append("notice"))
    monkeypatch.setattr(compare, "mark_compiled", lambda: calls.append("marked"))

    def pool(*args, **kwargs):
        calls.append("pool")
        return real_pool(*args, **kwargs)

    monkeypatch.setattr(compare, "worker_pool", pool)
    monkeypatch.setenv("CHAINED_ENV_BACKEND", "numpy")
    assert compare.main(["--scenarios", "nominal", "--policies", "zero", "--seeds", "1", "--workers", "1",
                         "--no-figures", "--out", str(tmp_path / "run")]) == 0
    assert calls[:2] == ["notice", "pool"] and calls[-1] == "marked" and calls.count("notice") == 1
    calls.clear()
    assert compare.main(["--list"]) == 0 and calls == []  # (no notice for a listing)
