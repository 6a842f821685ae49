"""The shipped numba cache: machine code for the quick comparison's kernels, so that a fresh clone's
first ``python -m train.compare --quick`` loads its kernels instead of compiling them: that first
run takes what a second one does (here 18-26 s on two cores, 34 s with the host loaded, against
36-39 s with the shipped cache off; the README's "What it costs" has the measurements and the command).

    python -m chained_env.jitcache            # rebuild chained_env/_jitcache/ from the current sources
    python -m chained_env.jitcache --check    # exit 1 if it does not match the sources (what a test checks)

How it works: :func:`build` runs the commands of :data:`COMMANDS` (the quick comparison and the
first steps of the README) in fresh processes on an empty ``NUMBA_CACHE_DIR`` and copies numba's
own index (``.nbi``) and data (``.nbc``) files of the three packages into
``chained_env/_jitcache/<package>/``, with a ``MANIFEST.json``. At run time each compiled function's
cache index, before its first read, takes the shipped entries it lacks
(:func:`chained_env.jit.seed_index`), entry by entry and only where numba's own checks agree: the
same numba version, the same sources (:func:`chained_env.jit.sources_stamp`, which names files by
folder and name, not by absolute path, so that every checkout has the same stamp), the same Python and the same
target (numba's ``magic_tuple``: triple, CPU name and CPU features). Anywhere else (another CPU,
another numba, edited sources) nothing is taken and numba compiles, as without a shipped cache.
The build's numpy (major.minor), llvmlite and SVML must be the process's too (the manifest records
them; numba's key has none of them). ``CHAINED_ENV_SHIPPED_CACHE=0`` (or ``false``, ``no``, ``off``)
turns the seeding off (to measure a cold compile).

The machine code is the host's: it was built on the machine named in the manifest. Any edit to a
``.py`` file of a package makes that package's shipped entries stale, and an edit to
``chained_env/jit.py`` or ``chained_env/lanes.py`` (the toolkit every package's stamp includes) makes
all three stale; the test ``test_the_shipped_cache_matches_the_sources`` then fails. A stale entry is
never used (it only costs a compile), but rebuild and commit it with the edit (after a merge, too).
The build refuses ``.py`` files git does not track in the packages (they would change the stamp
that a clean clone computes) and a numba that uses SVML.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import glob
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile

from chained_env.jit import SEEDED_NUMBERS, SHIPPED_CACHE, data_number, read_index, shipped_build_facts, sources_stamp

__all__ = ["COMMANDS", "PACKAGES", "build", "check", "check_entries", "main", "shipped_stamps"]

#: The packages whose compiled functions are shipped (each one's cache is keyed on its own sources).
PACKAGES = ("chained_env", "baselines", "train")

_FIRST_STEPS = r"""
import numpy as np, gymnasium as gym, chained_env
from baselines import FixedTimeExpert, ImplicitFixedTimeExpert
env = gym.make("ChainedTracking-v0")
obs, _ = env.reset(seed=0)
for expert in (ImplicitFixedTimeExpert.for_env(env), FixedTimeExpert.for_env(env)):
    action, _ = expert.predict(obs, None, np.ones(1, bool))
    obs, *_ = env.step(action)
venv = gym.make_vec("ChainedTracking-v0", num_envs=4, vectorization_mode="vector_entry_point")
venv.reset(seed=0)
venv.step(np.zeros((4, 2), dtype=np.float32))
"""

#: What :func:`build` runs (``python`` arguments), each in a fresh process, in order, on one cache;
#: ``{out}`` is a scratch folder. The README's main command (in one process first, so that nearly
#: everything is compiled without concurrent writes to numba's index, then with its workers, whose
#: compile shares run one policy episode on the numpy env), and the first steps of its quick start.
COMMANDS = (
    ("-m", "train.compare", "--quick", "--workers", "1", "--out", "{out}"),  # (one process: no concurrent writes)
    ("-m", "train.compare", "--quick", "--out", "{out}"),  # (then what only the workers' compile shares compile)
    ("-c", _FIRST_STEPS),
)


def _package_dir(pkg: str) -> str:
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), pkg)


def _stamp(pkg: str) -> str:
    return sources_stamp(os.path.join(_package_dir(pkg), "__init__.py"))


def _untracked_sources(root: str) -> list[str]:
    """The packages' ``.py`` files that git does not track (none outside a git checkout)."""
    try:
        out = subprocess.run(["git", "ls-files", "--others", "--", *(f"{p}/*.py" for p in PACKAGES)], cwd=root,
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return []
    return [line for line in out.splitlines() if line.count("/") == 1]


def build(out: str = SHIPPED_CACHE, commands=COMMANDS, quiet: bool = False) -> dict:
    """Run ``commands`` on an empty numba cache (the shipped one off, none of numba's ``NUMBA_*``
    settings passed on: numba's defaults) and ship what they compiled into ``out``, replacing its
    contents; the manifest written there. Refuses untracked sources and SVML (module docstring)."""
    import numba
    from numba.core import caching
    from numba.core.registry import cpu_target

    root = os.path.dirname(_package_dir("chained_env"))
    untracked = _untracked_sources(root)
    if untracked:
        raise RuntimeError(f"untracked .py files in the packages would change their stamp: {untracked}")
    if shipped_build_facts()["svml"]:
        raise RuntimeError("numba uses Intel's SVML here: code built with it fails where SVML is not installed")
    with tempfile.TemporaryDirectory(prefix="chained_jitcache_") as tmp:
        cache = os.path.join(tmp, "numba")
        env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
        env.update(NUMBA_CACHE_DIR=cache, CHAINED_ENV_SHIPPED_CACHE="0", CHAINED_ENV_BACKEND="numba")
        for cmd in commands:
            args = [a.replace("{out}", os.path.join(tmp, "out")) for a in cmd]
            if not quiet:
                print("jitcache: python", " ".join(a if "\n" not in a else "-c <first steps>" for a in args[:6]))
            subprocess.run([sys.executable, *args], env=env, cwd=root, check=True,
                           stdout=subprocess.DEVNULL if quiet else None)
        os.makedirs(out, exist_ok=True)
        entries = {}
        for pkg in PACKAGES:
            src = os.path.join(cache, caching._CacheLocator.get_suitable_cache_subpath(
                os.path.join(_package_dir(pkg), "__init__.py")))
            dst = os.path.join(out, pkg)
            shutil.rmtree(dst, ignore_errors=True)
            os.makedirs(dst)
            stamp = _stamp(pkg)
            n_fn = n_data = 0
            for index in sorted(glob.glob(os.path.join(src, "*.nbi"))):
                version, index_stamp, overloads = read_index(index)
                if (version, index_stamp) != (numba.__version__, stamp):  # pragma: no cover - a source edited mid-build
                    raise RuntimeError(f"{index} was compiled from other sources than the current ones: rebuild")
                if any(data_number(name) >= SEEDED_NUMBERS for name in overloads.values()):
                    raise RuntimeError(f"{index} has entries numbered like seeded ones: the cache was not empty")
                shutil.copy2(index, dst)
                n_fn += 1
                for name in sorted(overloads.values()):
                    shutil.copy2(os.path.join(src, name), dst)
                    n_data += 1
            entries[pkg] = {"functions": n_fn, "data_files": n_data}
    size = sum(os.path.getsize(f) for f in glob.glob(os.path.join(out, "*", "*")))
    problems = check_entries(out)
    if problems:  # pragma: no cover - a numba that wrote one entry's code under another's key
        raise RuntimeError("; ".join(problems))
    manifest = {
        "what": "numba's cache files of the commands below, seeded into a cold cache by chained_env.jit.seed_index",
        "rebuild": "python -m chained_env.jitcache",
        "built": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "numba": numba.__version__,
        "python": f"{sys.version_info[0]}.{sys.version_info[1]}",
        **shipped_build_facts(),
        "target": [str(x) for x in cpu_target.target_context.codegen().magic_tuple()],
        "stamps": {pkg: _stamp(pkg) for pkg in PACKAGES},
        "entries": entries,
        "bytes": size,
        "commands": [" ".join(a if "\n" not in a else "<first steps>" for a in c) for c in commands],
    }
    with open(os.path.join(out, "MANIFEST.json"), "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")
    return manifest


def shipped_stamps(out: str = SHIPPED_CACHE) -> dict:
    """``{package: {(numba version, source stamp) of each shipped index}}``."""
    return {pkg: {read_index(p)[:2] for p in glob.glob(os.path.join(out, pkg, "*.nbi"))} for pkg in PACKAGES}


def check_entries(out: str = SHIPPED_CACHE) -> list[str]:
    """Entries whose data file is not the code of its key's signature (each shipped data file loaded
    and its signature compared with the index's key), or whose data file is missing."""
    problems = []
    for index in sorted(glob.glob(os.path.join(out, "*", "*.nbi"))):
        for key, name in read_index(index)[2].items():
            try:
                with open(os.path.join(os.path.dirname(index), name), "rb") as f:
                    signature = pickle.loads(f.read())[3]
            except OSError:
                problems.append(f"{name}: missing")
                continue
            if tuple(signature.args) != tuple(key[0]):
                problems.append(f"{name}: the code of {signature.args}, filed under {key[0]}")
    return problems


def check(out: str = SHIPPED_CACHE) -> list[str]:
    """What is wrong with the shipped cache against the current sources (empty: nothing): a package
    with no shipped index, one whose indexes were built from other sources, or an entry whose data is
    not its key's (:func:`check_entries`)."""
    problems = []
    for pkg, stamps in shipped_stamps(out).items():
        stamp = _stamp(pkg)
        if not stamps:
            problems.append(f"{pkg}: no shipped index in {os.path.join(out, pkg)}")
        elif {s for _, s in stamps} != {stamp}:
            problems.append(f"{pkg}: shipped entries were built from other sources (its .py files changed since)")
    return problems + check_entries(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m chained_env.jitcache", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only check that the shipped cache matches the sources")
    args = ap.parse_args(argv)
    if args.check:
        problems = check()
        for p in problems:
            print("stale:", p)
        print("rebuild with: python -m chained_env.jitcache" if problems else "the shipped cache matches the sources")
        return 1 if problems else 0
    manifest = build()
    print(json.dumps({k: manifest[k] for k in ("numba", "python", "target", "entries", "bytes")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
