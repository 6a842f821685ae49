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

import os

__all__ = ["AVAILABLE", "BACKENDS", "compiled", "jitable", "resolve_backend"]

BACKENDS = ("auto", "numba", "numpy")

try:  # pragma: no cover - exercised by whichever of the two the environment has
    import numba
    from numba.extending import register_jitable as _register_jitable

    AVAILABLE = True
except ImportError:  # pragma: no cover
    numba = None
    _register_jitable = None
    AVAILABLE = False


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
    return backend


def jitable(fn):
    """``fn`` unchanged as a Python function, and callable from compiled code (inlined by LLVM).

    Without numba it is just ``fn``."""
    return fn if _register_jitable is None else _register_jitable(fn)


def compiled(fn, *, cache: bool = True, **options):
    """``fn`` compiled in nopython mode (``error_model="numpy"``, no fastmath: IEEE operations in
    source order, so results equal the numpy path bitwise), cached on disk unless ``cache=False``;
    ``None`` without numba."""
    if numba is None:
        return None
    opts = {"cache": cache, "nogil": True, "error_model": "numpy", **options}
    return numba.njit(**opts)(fn)
