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


def test_the_comparison_says_it_before_its_workers_compile(tmp_path):
    code = ("import sys; from train import compare; "
            "sys.exit(compare.main(['--scenarios', 'nominal', '--policies', 'zero', '--seeds', '1', '--workers', '1', "
            f"'--no-figures', '--out', {str(tmp_path / 'run')!r}]))")
    err = _run(code, tmp_path / "cache")
    assert err.count(COMPILE_NOTICE) == 1
    assert COMPILE_NOTICE not in _run(code, tmp_path / "cache")
