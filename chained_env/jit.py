"""The project's public JIT toolkit: one place that knows whether numba is there and how to compile.

Everything compiled in chained_env and baselines goes through this module, so that

- import never fails: without numba, :data:`AVAILABLE` is false, :func:`compiled` returns
  ``None`` and callers run their numpy path;
- compiled functions are cached on disk (``cache=True``): a fresh process with a warm cache loads
  machine code instead of compiling it. For that, compiled functions take every constant as an
  argument (no module globals bound per configuration);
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
    "AVAILABLE", "BACKENDS", "compiled", "jitable", "noalias_options", "prange", "resolve_backend", "sources_stamp",
    "static_tuple", "where",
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
    return backend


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
    return numba.njit(**opts)(fn)


_KEYED: set = set()  # functions compiled with the package-keyed cache
_TOOLKIT_FILES = tuple(os.path.join(os.path.dirname(os.path.abspath(__file__)), f) for f in ("jit.py", "lanes.py"))
_LOCATOR: list = []


def sources_stamp(py_file: str) -> str:
    """A hash of every ``.py`` file of the package that holds ``py_file`` and of the toolkit (this module
    and :mod:`chained_env.lanes`, whose code generators compiled functions use): the cache key of
    :func:`compiled`; re-read when a file's size or time changes."""
    pkg = os.path.dirname(os.path.abspath(py_file))
    files = sorted({os.path.join(pkg, f) for f in os.listdir(pkg) if f.endswith(".py")} | set(_TOOLKIT_FILES))
    h = hashlib.sha256()
    for f in files:
        st = os.stat(f)
        h.update(f.encode())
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

        impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl
        classes = impl._locator_classes
        classes[:0] = [_KeyedUserDir, _KeyedInTree]
        _LOCATOR.append(True)
    except Exception:  # pragma: no cover - depends on numba's internals
        _LOCATOR.append(False)
    return _LOCATOR[0]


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
