"""The reproducibility contract on other CPUs, simulated on this one (so that CI checks it).

``tests/test_reproducible.py`` is rerun in child processes that behave as another machine would:

- numpy with its dispatched SIMD kernels off (``NPY_DISABLE_CPU_FEATURES``: every target above the
  build's baseline, the AVX-512 ones included), as on an older CPU; this changes the last bits of
  numpy's ``tanh``/``exp`` and so the learned direct policies' closed loops;
- numba compiling for a generic x86-64 (``NUMBA_CPU_NAME=generic``) on an empty cache, the env and
  the experts on the numba backend (no AVX, no FMA in the code it generates; the shipped machine
  code is for another CPU, so it is not used).

The third case, the machine as it is, is ``tests/test_reproducible.py`` itself. Each child must pass
its contract test; where the child is not the machine that wrote the numbers, its bitwise test skips.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from train.reproducibility import env_for, simulated_cpus

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def children(tmp_path_factory):
    """Both simulated CPUs at once (one core each): name -> finished process."""
    if os.environ.get("CHAINED_ENV_SIMULATED_CPU"):
        pytest.skip("already a simulated CPU")
    variants = simulated_cpus()
    if platform.machine() not in ("x86_64", "AMD64"):
        variants.pop("numba-generic")  # ("generic" is an x86-64 CPU name in LLVM)
    procs = {}
    for name, variant in variants.items():
        env = env_for(variant, str(tmp_path_factory.mktemp(f"numba_{name}")))
        env["CHAINED_ENV_SIMULATED_CPU"] = name
        env.setdefault("OMP_NUM_THREADS", "1")
        # (the comparison's subset and the nudge; the models' table is measured on these CPUs by
        # python -m train.reproducibility measure, docs/results/reproducibility.md)
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", "-k",
               "(contract or bitwise) and not models_table", "tests/test_reproducible.py"]
        procs[name] = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return {name: (p, p.communicate(timeout=900)[0]) for name, p in procs.items()}


@pytest.mark.parametrize("name", list(simulated_cpus()))
def test_the_contract_holds_on_a_simulated_cpu(children, name):
    if name not in children:
        pytest.skip(f"{name} is not simulated on {platform.machine()}")
    proc, out = children[name]
    assert proc.returncode == 0, f"{name}:\n{out[-4000:]}"
    assert "test_a_fresh_computation_is_within_the_contract" not in out  # (-q prints failures' names only)
    assert " passed" in out, out[-2000:]
