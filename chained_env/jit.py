"""The project's public JIT toolkit: one place that knows whether numba is there and how to compile.

Everything compiled in chained_env and baselines goes through this module, so that

- import never fails: without numba, :data:`AVAILABLE` is false, :func:`compiled` returns
  ``None`` and callers run their numpy path;
- compiled functions are cached on disk (``cache=True``): a fresh process with a warm cache loads
  machine code instead of compiling it. For that, compiled functions take every constant as an
  argument (no module globals bound per configuration);
- the package ships the machine code of the quick comparison's kernels (:mod:`chained_env.jitcache`):
  a cold cache is seeded with it, entry by entry, where the machine, numba, Python and the sources
  are the ones it was built with (else numba compiles, as without it);
- a kernel is written once: :func:`jitable` leaves a function an ordinary Python function (callable
  on numpy arrays, for the numpy executor) that compiled code can also call
  (``numba.extending.register_jitable``), so the numpy and numba paths run the same source.

``backend="numpy"`` on an env or an expert, or ``CHAINED_ENV_BACKEND=numpy`` in the environment,
forces the numpy path (for comparisons and debugging).
"""

from __future__ import annotations

import functools
import hashlib
import os
import threading

import numpy as np

__all__ = [
    "AVAILABLE",
    "BACKENDS",
    "compile_notice",
    "compiled",
    "jitable",
    "mark_compiled",
    "noalias_options",
    "prange",
    "resolve_backend",
    "sources_stamp",
    "static_tuple",
    "where",
]

BACKENDS = ("auto", "numba", "numpy")

try:  # pragma: no cover - exercised by whichever of the two the environment has
    import numba
    from numba.extending import register_jitable as _register_jitable

    AVAILABLE = True
except ImportError:  # pragma: no cover
    numba = None
    _register_jitable = None
    AVAILABLE = False

#: numba's parallel range (in a function compiled ``parallel=True``, its iterations are shared between
#: numba's threads); ``range`` without numba.
prange = numba.prange if numba is not None else range


def resolve_backend(backend: str | None) -> str:
    """``"numba"`` or ``"numpy"`` for a requested backend (``None``/``"auto"``: numba when installed,
    unless the environment variable ``CHAINED_ENV_BACKEND`` says ``numpy``)."""
    if backend is None:
        backend = "auto"
    if backend not in BACKENDS:
        raise ValueError(f"`backend` must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        env = os.environ.get("CHAINED_ENV_BACKEND", "auto")
        if env not in BACKENDS:
            raise ValueError(f"environment variable CHAINED_ENV_BACKEND must be one of {BACKENDS}, got {env!r}")
        backend = env if env != "auto" else ("numba" if AVAILABLE else "numpy")
    if backend == "numba" and not AVAILABLE:
        raise ValueError("`backend='numba'` needs numba: pip install 'chained-env[fast]' (or use backend='numpy')")
    if backend == "numba":
        _defer_blas_check()
        compile_notice()
    return backend


#: What :func:`compile_notice` prints (to stderr), once per machine, numba and code version.
COMPILE_NOTICE = ("chained-env: numba is compiling this package's kernels for this machine (once per machine "
                  "and code version: about 15 s of CPU for an env, 40 s for the quick comparison); later runs "
                  "load them from numba's cache")
_NOTICE: list = []


def compile_notice(stream=None) -> bool:
    """Say once, before a cold numba cache makes a first run slow, that numba compiles (and why).

    Printed (to ``stream``, default stderr) by the first process on a machine that resolves the numba
    backend (an env, an expert, a learned policy: so every entry point and a user's own script),
    unless a marker says this machine, numba and these sources compiled before (numba's cache then
    holds the code) or the shipped machine code (:mod:`chained_env.jitcache`) serves this machine.
    The marker (:func:`compile_marker`) is written when the process exits, if it compiled (or loaded)
    any kernel. Not in worker processes
    (their parent said it). Returns whether it printed."""
    if _NOTICE:
        return False
    _NOTICE.append(True)
    import multiprocessing

    marker = compile_marker()
    if marker is None or os.path.exists(marker) or multiprocessing.parent_process() is not None:
        return False
    import atexit
    import sys

    if not _shipped_serves_this_machine():
        print(COMPILE_NOTICE, file=stream or sys.stderr, flush=True)
        printed = True
    else:
        printed = False
    atexit.register(_write_marker, marker)
    return printed


def compile_marker() -> str | None:
    """The file that says numba compiled this code on this machine: in numba's cache folder
    (``NUMBA_CACHE_DIR``, else this package's ``__pycache__``, else a user folder), named by numba's
    and llvmlite's versions, the CPU numba compiles for and the sources' stamps. ``None`` without numba."""
    if numba is None:
        return None
    import llvmlite
    import llvmlite.binding as llvm

    cpu = numba.config.CPU_NAME or llvm.get_host_cpu_name()
    features = numba.config.CPU_FEATURES or llvm.get_host_cpu_features().flatten()
    here = os.path.dirname(os.path.abspath(__file__))
    stamps = [sources_stamp(os.path.join(os.path.dirname(here), pkg, "__init__.py"))
              for pkg in ("chained_env", "baselines", "train") if os.path.isdir(os.path.join(os.path.dirname(here), pkg))]
    key = hashlib.sha256(repr((numba.__version__, llvmlite.__version__, cpu, features, np.__version__,
                               stamps)).encode()).hexdigest()[:16]
    if numba.config.CACHE_DIR:
        folder = numba.config.CACHE_DIR
    elif os.access(here, os.W_OK):
        folder = os.path.join(here, "__pycache__")
    else:
        folder = os.path.join(os.path.expanduser("~"), ".cache", "chained_env")
    return os.path.join(folder, f"chained_env.compiled.{cpu}.{key}")


def mark_compiled() -> None:
    """Record that this machine compiled the kernels (an entry point calls it when its run is done:
    whatever it needed, its workers included, is then in numba's cache), so :func:`compile_notice`
    stays quiet from now on."""
    marker = compile_marker()
    if marker is not None and not os.path.exists(marker):
        _write_marker(marker, force=True)


def _write_marker(path: str, force: bool = False) -> None:
    if not force and not any(d.signatures for d in _DISPATCHERS):  # (nothing compiled: the next one will)
        return
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write("numba compiled chained-env's kernels for this machine and these sources\n")
    except OSError:  # (a read-only cache: the notice shows again, nothing worse)
        pass


def _shipped_serves_this_machine() -> bool:
    """Whether the shipped machine code was built for this process's target, versions and sources."""
    import json

    if not shipped_cache_enabled():
        return False
    try:
        with open(os.path.join(SHIPPED_CACHE, "MANIFEST.json")) as f:
            manifest = json.load(f)
        from numba.core.registry import cpu_target

        target = list(cpu_target.target_context.codegen().magic_tuple())
    except (OSError, ValueError, ImportError, AttributeError):
        return False
    import sys

    python = f"{sys.version_info.major}.{sys.version_info.minor}"
    if manifest.get("target") != target or manifest.get("numba") != numba.__version__ or manifest.get("python") != python:
        return False
    if any(manifest.get(k) != v for k, v in shipped_build_facts().items()):
        return False
    here = os.path.dirname(os.path.abspath(__file__))
    for pkg, stamp in (manifest.get("stamps") or {}).items():
        init = os.path.join(os.path.dirname(here), pkg, "__init__.py")
        if not os.path.exists(init) or sources_stamp(init) != stamp:
            return False
    return True


_BLAS_CHECK = threading.Lock()  # held while numba's probe is swapped (two threads must not nest the swap)


def _defer_blas_check() -> None:
    """Spare a process numba's import-time BLAS probe (0.4-0.5 s of its start-up).

    When numba first sets up its CPU target (the first compiled call), ``numba.np.arraymath`` asks
    ``numba.np.linalg.ensure_blas`` whether ``np.dot`` may call BLAS, and that imports
    ``scipy.linalg`` (with SciPy's array-API layer and ``numpy.f2py``), which nothing here uses. For
    that one import-time question, this answers with whether ``scipy.linalg`` can be found, without
    importing it. numba's real check (the import and its LP64/ILP64 guard) still runs, unchanged,
    when compiled code first uses BLAS (``numba.np.linalg._BLAS``). Nothing is done if numba's target
    is already set up or its internals are not as expected.

    Two differences from numba's own probe, both only for code that uses BLAS: a SciPy whose
    ``scipy.linalg`` is found but whose ``cython_blas`` cannot be imported now fails when such code
    compiles (numba's probe would have fallen back to a plain loop for ``np.dot`` of vectors); and a
    SciPy of the wrong LAPACK integer width is reported there, not when numba's target is set up."""
    import sys

    if numba is None or "numba.np.arraymath" in sys.modules:
        return
    with _BLAS_CHECK:
        if "numba.np.arraymath" not in sys.modules:
            _swap_blas_probe()


def _swap_blas_probe() -> None:
    """:func:`_defer_blas_check`'s work (under its lock): import ``numba.np.arraymath`` with the probe."""
    try:
        import importlib.util

        from numba.np import linalg

        real = linalg.ensure_blas
    except Exception:  # pragma: no cover - depends on numba's internals
        return

    def probe():
        if importlib.util.find_spec("scipy.linalg") is None:  # (ModuleNotFoundError without scipy)
            raise ImportError("scipy 0.16+ is required for linear algebra")

    linalg.ensure_blas = probe
    try:
        from numba.np import arraymath  # its import-time `_HAVE_BLAS = _check_blas()` calls probe

        # numba's own name back where `from numba.np.linalg import ensure_blas` bound the probe: the
        # module's namespace, and the one `_check_blas` reads (another module's where numba
        # versions redirect `arraymath` to an implementation module).
        check = getattr(arraymath, "_check_blas", None)
        for ns in (getattr(arraymath, "__dict__", None), getattr(check, "__globals__", None)):
            if ns is not None and ns.get("ensure_blas") is probe:
                ns["ensure_blas"] = real
    except Exception:  # pragma: no cover - depends on numba's internals
        pass
    finally:
        linalg.ensure_blas = real


def jitable(fn=None, *, inline: bool = False):
    """``fn`` unchanged as a Python function, and callable from compiled code (compiled once per
    signature and linked into its callers, where LLVM inlines it if small). ``inline=True``: always
    inlined by LLVM (numba's ``forceinline``, LLVM's ``alwaysinline``), for large bodies LLVM would
    keep as calls (a call stops a loop from vectorising). Not numba's ``inline="always"``, which
    inlines at numba's IR level and re-types the callee at every call site: the same machine code
    here, about 3x the compile time (45 s against 15 s for the env kernel).

    Without numba it is just ``fn``."""
    if fn is None:
        return functools.partial(jitable, inline=inline)
    if _register_jitable is None:
        return fn
    return _register_jitable(forceinline=True)(fn) if inline else _register_jitable(fn)


def compiled(fn, *, cache: bool = True, **options):
    """``fn`` compiled in nopython mode (``error_model="numpy"``, no fastmath: IEEE operations in
    source order, so results equal the numpy path bitwise), cached on disk unless ``cache=False``;
    ``None`` without numba.

    The cache is keyed on the sources of the whole package that defines ``fn`` and of this module
    (:func:`sources_stamp`), not only on ``fn``'s own file as numba's default is: a compiled function
    inlines its :func:`jitable` callees, and with numba's key an edit to a callee in another file
    would keep serving the old machine code. If numba's cache internals are not as expected, the
    function is compiled without a cache (never a stale one)."""
    if numba is None:
        return None
    if cache and not _install_locator():  # pragma: no cover - depends on numba's internals
        cache = False
    if cache:
        _KEYED.add(fn)
    opts = {"cache": cache, "nogil": True, "error_model": "numpy", **options}
    dispatcher = numba.njit(**opts)(fn)
    _DISPATCHERS.append(dispatcher)
    if cache:
        _seed_from_shipped(dispatcher, fn)
    return dispatcher


_KEYED: set = set()  # functions compiled with the package-keyed cache
_DISPATCHERS: list = []  # every dispatcher made here (compile_notice's marker: whether any compiled)
_TOOLKIT_FILES = tuple(os.path.join(os.path.dirname(os.path.abspath(__file__)), f) for f in ("jit.py", "lanes.py"))
_LOCATOR: list = []


def sources_stamp(py_file: str) -> str:
    """A hash of every ``.py`` file of the package that holds ``py_file`` and of the toolkit (this module
    and :mod:`chained_env.lanes`, whose code generators compiled functions use): the cache key of
    :func:`compiled`; re-read when a file's size or time changes. Files are named by their folder's
    name and their own (``chained_env/jit.py``), so the stamp is the same in every checkout of the
    same sources (what lets a shipped cache, :mod:`chained_env.jitcache`, serve a fresh clone)."""
    pkg = os.path.dirname(os.path.abspath(py_file))
    files = sorted({os.path.join(pkg, f) for f in os.listdir(pkg) if f.endswith(".py")} | set(_TOOLKIT_FILES))
    h = hashlib.sha256()
    for f in files:
        st = os.stat(f)
        h.update(f"{os.path.basename(os.path.dirname(f))}/{os.path.basename(f)}".encode())
        h.update(_file_hash(f, st.st_mtime_ns, st.st_size))
    return h.hexdigest()


@functools.lru_cache(maxsize=None)
def _file_hash(path: str, mtime_ns: int, size: int) -> bytes:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).digest()


def _install_locator() -> bool:
    """Put the package-keyed cache locators first in numba's list (once); whether it worked."""
    if _LOCATOR:
        return _LOCATOR[0]
    try:
        from numba.core import caching, config

        class _Keyed:
            def get_source_stamp(self):
                return sources_stamp(self._py_file)

            @classmethod
            def from_function(cls, py_func, py_file):
                if py_func not in _KEYED or not cls._applies():
                    return None
                return super().from_function(py_func, py_file)

        class _KeyedUserDir(_Keyed, caching.UserProvidedCacheLocator):
            @staticmethod
            def _applies():
                return bool(config.CACHE_DIR)

        class _KeyedInTree(_Keyed, caching.InTreeCacheLocator):
            @staticmethod
            def _applies():
                return not config.CACHE_DIR

        class _KeyedUserWide(_Keyed, caching.UserWideCacheLocator):  # (a package folder that is not writable)
            @staticmethod
            def _applies():
                return not config.CACHE_DIR

        impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl
        classes = impl._locator_classes
        classes[:0] = [_KeyedUserDir, _KeyedInTree, _KeyedUserWide]
        _LOCATOR.append(True)
    except Exception:  # pragma: no cover - depends on numba's internals
        _LOCATOR.append(False)
    return _LOCATOR[0]


#: Where the shipped machine code is (one directory per package, numba's own index and data files;
#: made by ``python -m chained_env.jitcache``).
SHIPPED_CACHE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_jitcache")
_SEEDED_CLASS: list = []


def _seed_from_shipped(dispatcher, fn) -> None:
    """Let ``dispatcher``'s cache index seed itself from the shipped cache when first read (in the
    process's first load or save of ``fn``, not at import). Only if numba's cache internals are as
    expected; otherwise nothing changes."""
    try:
        from numba.core import caching

        cache_file = dispatcher._cache._cache_file
        if type(cache_file) is not caching.IndexDataCacheFile:  # pragma: no cover - other numba internals
            return
        shipped = os.path.join(SHIPPED_CACHE, fn.__module__.split(".")[0])
        if not _SEEDED_CLASS:
            _SEEDED_CLASS.append(_seeded_index_class(caching))
        cache_file._chained_shipped = shipped
        cache_file._chained_seeded = False
        cache_file.__class__ = _SEEDED_CLASS[0]  # (last: only once everything it reads is set)
    except Exception:  # pragma: no cover - depends on numba's internals
        return


def _seeded_index_class(caching):
    class _SeededIndex(caching.IndexDataCacheFile):
        """numba's index of one function's cache entries, which before its first read copies in the
        shipped entries it lacks (:func:`seed_index`)."""

        def _load_index(self):
            if not getattr(self, "_chained_seeded", True):
                self._chained_seeded = True
                try:
                    n = seed_index(self)
                    if n:
                        caching._cache_log("[cache] %d shipped entries seeded into %r", n, self._index_path)
                except Exception as exc:  # (a cache that cannot be seeded is compiled, as without one)
                    caching._cache_log("[cache] not seeded from the shipped cache: %r", exc)
            return super()._load_index()

    return _SeededIndex


#: The shipped data files are seeded under numbers from here on (this plus the shipped file's own
#: number): numba numbers its own entries from 1 up, so a process that saves a compiled entry into
#: the same folder meanwhile, without seeding, never writes a name a seeded entry uses.
SEEDED_NUMBERS = 1_000_000


def shipped_cache_enabled() -> bool:
    """Whether the shipped cache seeds cold caches: yes unless ``CHAINED_ENV_SHIPPED_CACHE`` is
    ``0``, ``false``, ``no`` or ``off``."""
    return os.environ.get("CHAINED_ENV_SHIPPED_CACHE", "1").strip().lower() not in ("0", "false", "no", "off")


def shipped_build_facts() -> dict:
    """What beyond numba's own checks the shipped machine code depends on and a process must share
    with the build (:mod:`chained_env.jitcache`'s manifest records them): numpy's and llvmlite's
    versions (numba's typing branches on numpy's; its cache key has neither) and whether numba
    used Intel's SVML (its code then calls SVML's symbols)."""
    import llvmlite

    return {"numpy": ".".join(np.__version__.split(".")[:2]), "llvmlite": llvmlite.__version__,
            "svml": bool(numba.config.USING_SVML)}


def read_index(path: str):
    """``(numba version, source stamp, {key: data file name})`` of a numba index file (``.nbi``: the
    version pickled first, then the stamp and entries, as numba's ``IndexDataCacheFile`` writes it)."""
    import pickle

    with open(path, "rb") as f:
        version = pickle.load(f)
        rest = f.read()
    return (version, *pickle.loads(rest))


def data_number(name: str) -> int:
    """The number of a numba data file's name (``<function>.py311.<number>.nbc``)."""
    return int(name.rsplit(".", 2)[-2])


@functools.lru_cache(maxsize=None)
def _shipped_manifest(path: str) -> dict | None:
    import json

    try:
        with open(os.path.join(path, "MANIFEST.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def seed_index(cache_file) -> int:
    """Copy into ``cache_file``'s directory (numba's ``IndexDataCacheFile`` of one compiled function)
    the shipped entries it does not have, and add them to its index; the number added.

    An entry is taken only where the shipped code is what this process would compile: the shipped
    index's numba version and source stamp (:func:`sources_stamp`: the same sources) equal the local
    ones, the build's numpy, llvmlite and SVML (:func:`shipped_build_facts`, in the manifest next to
    the package's folder) are this process's, and the entry's key names this process's target
    (numba's ``magic_tuple``: triple, CPU name and features); numba's exact match of the whole key
    then checks the signature and the function's bytecode as for any entry. The local index keeps
    its own entries (a missing or stale one counts as empty). A seeded data file is numbered
    :data:`SEEDED_NUMBERS` plus the shipped one's number (the same name in every process that seeds
    it, never one numba gives its own entries); an entry whose name is taken is skipped. Nothing is
    done unless :func:`shipped_cache_enabled`. Files are written as numba writes its own (a
    temporary file, then renamed), the data before the index that names it."""
    if not shipped_cache_enabled():
        return 0
    try:
        version, stamp, shipped = read_index(os.path.join(cache_file._chained_shipped, cache_file._index_name))
    except FileNotFoundError:
        return 0
    if version != cache_file._version or stamp != cache_file._source_stamp:
        return 0
    manifest = _shipped_manifest(os.path.dirname(cache_file._chained_shipped))
    if manifest is None or any(manifest.get(k) != v for k, v in shipped_build_facts().items()):
        return 0
    from numba.core import caching
    from numba.core.registry import cpu_target

    magic = cpu_target.target_context.codegen().magic_tuple()
    local = caching.IndexDataCacheFile._load_index(cache_file)  # (numba's own read: {} if missing or stale)
    used = set(local.values())
    todo = []
    for key, name in shipped.items():
        new = cache_file._data_name(SEEDED_NUMBERS + data_number(name))
        if key[1] == magic and key not in local and new not in used:
            todo.append((key, name, new))
    if not todo:
        return 0
    os.makedirs(cache_file._cache_path, exist_ok=True)
    for key, name, new in todo:
        with open(os.path.join(cache_file._chained_shipped, name), "rb") as f:
            data = f.read()
        with cache_file._open_for_write(cache_file._data_path(new)) as f:
            f.write(data)
        local[key] = new
    cache_file._save_index(local)
    return len(todo)


def where(cond, a, b):
    """``np.where(cond, a, b)`` in Python (arrays, or Python scalars for the one-env numpy path);
    in compiled code the two-way choice ``a if cond else b`` on scalars, which LLVM turns into a
    select (no branch), so that a loop over envs keeps vectorising. The same source serves both
    executors (:mod:`chained_env.model`)."""
    if type(cond) is bool or type(cond) is np.bool_:  # (one env on floats: model.step_one)
        return a if cond else b
    return np.where(cond, a, b)


if numba is not None:  # pragma: no cover - exercised when numba is installed
    from numba.extending import overload as _overload

    @_overload(where)
    def _where_scalar(cond, a, b):
        return lambda cond, a, b: a if cond else b


def static_tuple(a):
    """The entries of a 1-d array as a tuple. In compiled code, for a record's array field (whose
    length is part of its type), a tuple of that length: loop-invariant values in registers, not
    loads inside a loop (which LLVM must assume a store in the loop may change, and which stop the
    loop from vectorising), and a length that is a compile-time constant."""
    return tuple(a.tolist()) if isinstance(a, np.ndarray) else tuple(a)


if numba is not None:  # pragma: no cover - exercised when numba is installed
    from numba.core import types as _types

    @_overload(static_tuple)
    def _static_tuple_nested(a):
        if isinstance(a, _types.NestedArray) and a.ndim == 1:
            items = "".join(f"a[{i}], " for i in range(a.shape[0]))
            scope: dict = {}
            exec(f"def f(a):\n    return ({items})\n", scope)
            return scope["f"]
        return None


_NOALIAS = []


def noalias_options() -> dict:
    """``{"noalias": True}`` when this numba accepts it, else ``{}``.

    ``noalias`` is numba's own flag (its parallel gufuncs set it) marking array arguments as not
    overlapping; numba does not list it among the ``jit`` options, so it is mapped here (a
    process-wide addition of one option). Without it LLVM must check at run time that a loop's
    arrays do not overlap and, with many arrays, gives up vectorising. Only for functions whose
    array arguments never overlap."""
    if numba is None:
        return {}
    if not _NOALIAS:
        try:
            from numba.core import cpu, options

            if not isinstance(getattr(cpu.CPUTargetOptions, "noalias", None), options.TargetOptions.Mapping):
                cpu.CPUTargetOptions.noalias = options.TargetOptions.Mapping("noalias")
            _NOALIAS.append({"noalias": True})
        except Exception:  # pragma: no cover - depends on numba's internals
            _NOALIAS.append({})
    return dict(_NOALIAS[0])
