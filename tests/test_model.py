"""The model's compiled executors: cached on disk, the cache keyed on the package's sources, and
every compiled callee of an entry point in the package whose sources key its cache."""

from __future__ import annotations

import json
import textwrap

import pytest

from chained_env import jit
from tests.helpers import run_python

pytestmark = pytest.mark.skipif(not jit.AVAILABLE, reason="numba is not installed")

_CHILD = r"""
import json, numpy as np, gymnasium as gym, chained_env
from chained_env import model
env = gym.make("ChainedTracking-v0")
env.reset(seed=0)
env.step(np.zeros(2, dtype=np.float32))
venv = gym.make_vec("ChainedTracking-v0", num_envs=4, vectorization_mode="vector_entry_point")
venv.reset(seed=0)
venv.step(np.zeros((4, 2), dtype=np.float32))
stats = {name: (f.stats.cache_hits.total(), f.stats.cache_misses.total())
         for name, f in (("step_envs", model.step_envs), ("reset_envs", model.reset_envs))}
print(json.dumps(stats))
"""


def _run(code: str, **env) -> str:
    return run_python(code, env=env).strip().splitlines()[-1]


def test_a_second_process_loads_the_compiled_step_from_the_cache():
    """The first process may compile (a cold cache); the next one loads every kernel it uses, the
    scalar env's and the vector env's step alike (one kernel: the scalar env is its n = 1 case)."""
    _run(_CHILD)
    stats = json.loads(_run(_CHILD))
    for name, (hits, misses) in stats.items():
        assert misses == 0 and hits >= 1, (name, stats)


def test_an_edit_to_a_callee_in_another_file_invalidates_the_cache(tmp_path):
    """numba's own key is the entry point's file only; :func:`chained_env.jit.compiled` keys the cache
    on every source file of the package, so a changed callee elsewhere is recompiled, not served stale."""
    pkg = tmp_path / "pkg16"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "callee.py").write_text("from chained_env.jit import jitable\n\n@jitable\ndef g(x):\n    return x + 1.0\n")
    (pkg / "entry.py").write_text(textwrap.dedent("""
        from chained_env.jit import compiled
        from .callee import g

        def _f(x):
            return g(x)

        f = compiled(_f)
    """))
    code = (
        "import json, sys; sys.path.insert(0, %r)\n"
        "from pkg16 import entry\n"
        "v = entry.f(1.0)\n"
        "print(json.dumps([v, entry.f.stats.cache_hits.total(), entry.f.stats.cache_misses.total()]))\n"
    ) % str(tmp_path)
    cache = {"NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    assert json.loads(_run(code, **cache)) == [2.0, 0, 1]  # compiled and stored
    assert json.loads(_run(code, **cache)) == [2.0, 1, 0]  # loaded
    (pkg / "callee.py").write_text("from chained_env.jit import jitable\n\n@jitable\ndef g(x):\n    return x + 2.0\n")
    assert json.loads(_run(code, **cache)) == [3.0, 0, 1]  # the edit is seen: recompiled


def test_sources_stamp_changes_with_any_file_of_the_package(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "b.py").write_text("y = 1\n")
    before = jit.sources_stamp(str(tmp_path / "a.py"))
    assert jit.sources_stamp(str(tmp_path / "a.py")) == before
    (tmp_path / "b.py").write_text("y = 2\n")
    assert jit.sources_stamp(str(tmp_path / "a.py")) != before


def test_one_step_function_serves_both_executors():
    """The numba executor compiles the same function objects the numpy executors call: its loop over
    the envs (``_arith_py``, called by ``_step_envs_py``) calls ``env_step`` as ``step_rows`` (rows of
    arrays) and ``step_one`` (one env on floats) do."""
    from chained_env import core, model

    assert model.step_envs.py_func is model._step_envs_py and model.step_arith.py_func is model._arith_py
    assert "step_arith(" in _source(model._step_envs_py)
    for fn in (model._arith_py, model.step_rows, model.step_one):
        assert "env_step(" in _source(fn), fn.__name__
    assert not hasattr(core, "FastScalarCore")


def _source(fn) -> str:
    import inspect

    return inspect.getsource(fn)


_BLAS_CHILD = r"""
import json, sys, threading, numpy as np, gymnasium as gym, chained_env, numba
from chained_env.jit import resolve_backend
threads = [threading.Thread(target=resolve_backend, args=("numba",)) for _ in range(8)]  # (at once: the swap is locked)
for t in threads: t.start()
for t in threads: t.join()
env = gym.make("ChainedTracking-v0")
env.reset(seed=0)
env.step(np.zeros(2, dtype=np.float32))
from numba.np import arraymath, linalg
first = {"scipy.linalg": "scipy.linalg" in sys.modules, "have_blas": arraymath._HAVE_BLAS,
         "restored": linalg.ensure_blas.__module__ == "numba.np.linalg" and arraymath.ensure_blas is linalg.ensure_blas
                     and arraymath._check_blas.__globals__["ensure_blas"] is linalg.ensure_blas}

@numba.njit(cache=False)
def dot(a, b):
    return np.dot(a, b)

a = np.arange(6.0).reshape(2, 3)
first["dot"] = bool(np.array_equal(dot(a, a.T), a @ a.T))
first["scipy.linalg after dot"] = "scipy.linalg" in sys.modules
print(json.dumps(first))
"""


def test_start_up_defers_numbas_blas_probe_and_blas_still_works():
    """A compiled env's start does not import ``scipy.linalg`` (numba's import-time BLAS probe, 0.4-0.5
    s; :func:`chained_env.jit._defer_blas_check`), yet numba still sees BLAS, its own ``ensure_blas``
    is back in place, and ``np.dot`` in compiled code still imports ``scipy.linalg`` and runs numba's
    own check when first used. (Eight threads ask at once first: a smoke check of the locked swap,
    which a race would only sometimes break.)"""
    pytest.importorskip("scipy")
    out = json.loads(_run(_BLAS_CHILD))
    assert out == {"scipy.linalg": False, "have_blas": True, "restored": True, "dot": True,
                   "scipy.linalg after dot": True}, out


def test_sources_stamp_is_the_same_in_every_checkout(tmp_path):
    """Files are named relative to the package, so two checkouts of the same sources share a stamp (a
    shipped cache can serve a fresh clone) and an edit still changes it."""
    for root in ("a", "b"):
        pkg = tmp_path / root / "pkg"
        pkg.mkdir(parents=True)
        (pkg / "__init__.py").write_text("")
        (pkg / "m.py").write_text("x = 1\n")
    a, b = (jit.sources_stamp(str(tmp_path / r / "pkg" / "m.py")) for r in ("a", "b"))
    assert a == b
    (tmp_path / "b" / "pkg" / "m.py").write_text("x = 2\n")
    assert jit.sources_stamp(str(tmp_path / "b" / "pkg" / "m.py")) != a


def test_the_shipped_cache_matches_the_sources():
    """chained_env/_jitcache/ was rebuilt after the last edit of every package's sources: otherwise a
    fresh clone compiles the quick comparison's kernels (rebuild: ``python -m chained_env.jitcache``)."""
    from chained_env import jitcache

    assert jitcache.check() == []
    with open(f"{jit.SHIPPED_CACHE}/MANIFEST.json") as f:
        manifest = json.load(f)
    assert manifest["stamps"] == {pkg: jitcache._stamp(pkg) for pkg in jitcache.PACKAGES}
    assert {pkg: e["functions"] > 0 for pkg, e in manifest["entries"].items()} == dict.fromkeys(jitcache.PACKAGES, True)


def _index(path, version, stamp, overloads):
    import pickle

    with open(path, "wb") as f:
        pickle.dump(version, f)
        f.write(pickle.dumps((stamp, overloads)))


def _cache_file(tmp_path, local="local", stamp="S"):
    """A numba index of one function in ``tmp_path/local``, of sources ``stamp``, that seeds from
    ``tmp_path/shipped``."""
    from numba.core import caching

    cf = caching.IndexDataCacheFile(str(tmp_path / local), "m.f-1.py311", stamp)
    cf._chained_shipped = str(tmp_path / "shipped")
    return cf


def test_seed_index_takes_only_what_numba_would_accept(tmp_path, monkeypatch):
    """Shipped entries are added to a local index entry by entry: only for this machine's target, the
    same numba, sources, numpy, llvmlite and SVML; the local entries are kept, and a seeded data file
    is numbered SEEDED_NUMBERS + its shipped number (never a number numba gives its own entries); a
    stale local index counts as empty; ``CHAINED_ENV_SHIPPED_CACHE=0`` turns it off."""
    import numba
    from numba.core.registry import cpu_target

    monkeypatch.delenv("CHAINED_ENV_SHIPPED_CACHE", raising=False)
    here = cpu_target.target_context.codegen().magic_tuple()
    other = ("x86_64-unknown-linux-gnu", "some-other-cpu", "")
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    facts = jit.shipped_build_facts()
    (tmp_path / "MANIFEST.json").write_text(json.dumps(facts))
    for name, body in (("m.f-1.py311.1.nbc", b"A"), ("m.f-1.py311.2.nbc", b"B"), ("m.f-1.py311.3.nbc", b"C")):
        (shipped / name).write_bytes(body)
    entries = {("sigA", here, "h"): "m.f-1.py311.1.nbc", ("sigB", other, "h"): "m.f-1.py311.2.nbc",
               ("sigC", here, "h"): "m.f-1.py311.3.nbc"}
    _index(shipped / "m.f-1.py311.nbi", numba.__version__, "S", entries)
    seeded = {n: f"m.f-1.py311.{jit.SEEDED_NUMBERS + n}.nbc" for n in (1, 3)}

    cf = _cache_file(tmp_path)
    (tmp_path / "local").mkdir()
    _index(tmp_path / "local" / "m.f-1.py311.nbi", numba.__version__, "S", {("sigC", here, "h"): "m.f-1.py311.1.nbc"})
    (tmp_path / "local" / "m.f-1.py311.1.nbc").write_bytes(b"local C")
    assert jit.seed_index(cf) == 1  # sigA only: sigB is another CPU's, sigC is there already
    local = cf._load_index()
    assert local == {("sigC", here, "h"): "m.f-1.py311.1.nbc", ("sigA", here, "h"): seeded[1]}
    assert (tmp_path / "local" / "m.f-1.py311.1.nbc").read_bytes() == b"local C"
    assert (tmp_path / "local" / seeded[1]).read_bytes() == b"A"
    assert jit.seed_index(cf) == 0  # (nothing left to take)

    _index(tmp_path / "local" / "m.f-1.py311.nbi", numba.__version__, "old sources", {("sigC", here, "h"): "x"})
    assert jit.seed_index(cf) == 2  # a stale index counts as empty: sigA and sigC
    assert cf._load_index() == {("sigA", here, "h"): seeded[1], ("sigC", here, "h"): seeded[3]}
    assert (tmp_path / "local" / seeded[3]).read_bytes() == b"C"

    _index(tmp_path / "local" / "m.f-1.py311.nbi", numba.__version__, "S", {("sigX", here, "h"): seeded[1]})
    assert jit.seed_index(cf) == 1  # sigC; sigA's name is taken by another entry: skipped, not overwritten
    assert cf._load_index() == {("sigX", here, "h"): seeded[1], ("sigC", here, "h"): seeded[3]}

    assert jit.seed_index(_cache_file(tmp_path, "other", stamp="edited sources")) == 0
    assert not (tmp_path / "other").exists()
    (tmp_path / "local" / "m.f-1.py311.nbi").unlink()
    for fact in facts:  # another numpy, llvmlite or SVML than the build's
        jit._shipped_manifest.cache_clear()
        (tmp_path / "MANIFEST.json").write_text(json.dumps({**facts, fact: "something else"}))
        assert jit.seed_index(cf) == 0, fact
    jit._shipped_manifest.cache_clear()
    (tmp_path / "MANIFEST.json").write_text(json.dumps(facts))
    _index(shipped / "m.f-1.py311.nbi", "0.0.1", "S", entries)  # another numba's
    assert jit.seed_index(cf) == 0
    _index(shipped / "m.f-1.py311.nbi", numba.__version__, "S", entries)
    for off in ("0", "false", "OFF"):
        monkeypatch.setenv("CHAINED_ENV_SHIPPED_CACHE", off)
        assert jit.seed_index(cf) == 0
    monkeypatch.setenv("CHAINED_ENV_SHIPPED_CACHE", "1")
    assert jit.seed_index(cf) == 2
    jit._shipped_manifest.cache_clear()


def test_the_shipped_entries_are_the_code_of_their_keys(tmp_path):
    """Each shipped data file is the code of the signature its index files it under (the check that
    would catch numba's own concurrent-write mix-ups in a build), and a swap is caught."""
    import shutil

    from chained_env import jitcache

    assert jitcache.check_entries() == []
    copy = tmp_path / "shipped"
    shutil.copytree(jit.SHIPPED_CACHE, copy)
    data = sorted((copy / "chained_env").glob("model._step_envs_py-*.nbc"))
    assert len(data) >= 2
    a, b = data[0].read_bytes(), data[1].read_bytes()
    data[0].write_bytes(b)
    data[1].write_bytes(a)
    assert len(jitcache.check_entries(str(copy))) == 2


def test_a_cold_cache_loads_the_shipped_machine_code(tmp_path):
    """A process with an empty numba cache (a fresh clone's first run) loads the env's kernels from the
    shipped cache instead of compiling them, where the shipped code is this machine's."""
    import sys

    import numba
    from numba.core.registry import cpu_target

    with open(f"{jit.SHIPPED_CACHE}/MANIFEST.json") as f:
        manifest = json.load(f)
    here = {"target": [str(x) for x in cpu_target.target_context.codegen().magic_tuple()], "numba": numba.__version__,
            "python": f"{sys.version_info[0]}.{sys.version_info[1]}", **jit.shipped_build_facts()}
    if any(manifest[k] != v for k, v in here.items()):
        pytest.skip("the shipped machine code is for another machine, numba, Python or numpy: it is not used here")
    stats = json.loads(_run(_CHILD, NUMBA_CACHE_DIR=str(tmp_path / "cache"), CHAINED_ENV_SHIPPED_CACHE="1"))
    for name, (hits, misses) in stats.items():
        assert misses == 0 and hits >= 1, (name, stats)
