"""Reset draws straight from each env's PCG64, compiled (and cached on disk).

A reset draws, per env and from that env's own generator, ``standard_normal(4)`` then
``random(k)``. In Python that is two generator calls per env; here it is one compiled loop over the
envs that calls the bit generator's own C functions on each env's state (numpy's documented ctypes
interface, ``BitGenerator.ctypes``): ``random()`` is ``next_double``, and ``standard_normal()`` is
numpy's ziggurat (``random_standard_normal`` in numpy/random/src/distributions/distributions.c) on
``next_uint64``, with its tables as numba ships them for its own bitwise-compatible
``np.random.Generator`` support. The generators' states advance exactly as the Python calls would
(tests/test_fused.py compares the streams, the ziggurat's rare branches included).

The C functions' addresses are *arguments* (:data:`FUNCTIONS`), called through a small intrinsic:
a compiled function that embedded them would hold a process's addresses and could not be cached.
The env's resets call these draws inside :func:`chained_env.model.reset_envs`; :func:`draw_resets`
runs them alone (tests/test_fused.py compares its streams with the generators' own calls).
"""

from __future__ import annotations

import ctypes

import numpy as np

from .jit import AVAILABLE, compiled

__all__ = ["FUNCTIONS", "draw_resets", "state_addresses"]

_TWO_PI = 2.0 * np.pi


def state_addresses(rngs) -> np.ndarray | None:
    """The PCG64 state addresses of ``rngs`` (``int64``), or ``None`` if one is not a PCG64."""
    if not AVAILABLE or not all(type(r.bit_generator) is np.random.PCG64 for r in rngs):
        return None
    return np.array([r.bit_generator.ctypes.state_address for r in rngs], dtype=np.int64)


def _normal_py(state, fns):
    """numpy's ``random_standard_normal`` (ziggurat, 256 layers) on one PCG64 state."""
    while True:
        r = _next_uint64(fns[0], state)
        idx = r & 0xFF
        r >>= 8
        sign = r & 0x1
        rabs = (r >> 1) & 0x000FFFFFFFFFFFFF
        x = rabs * _WI[idx]
        if sign & 0x1:
            x = -x
        if rabs < _KI[idx]:
            return x  # 99.3% of the draws
        if idx == 0:
            while True:
                xx = -_NOR_INV_R * np.log1p(-_next_double(fns[1], state))
                yy = -np.log1p(-_next_double(fns[1], state))
                if yy + yy > xx * xx:
                    return -(_NOR_R + xx) if (rabs >> 8) & 0x1 else _NOR_R + xx
        elif (_FI[idx - 1] - _FI[idx]) * _next_double(fns[1], state) + _FI[idx] < np.exp(-0.5 * x * x):
            return x


def _prefetch_states_py(addrs):
    """Prefetch every generator state at ``addrs`` (the struct, then what its first field points
    to), all before the draws, so that their cache misses overlap."""
    for j in range(addrs.shape[0]):
        _prefetch(addrs[j], 0)
    for j in range(addrs.shape[0]):
        _prefetch(addrs[j], 1)


def _draw_py(addrs, z, w, lohi, fns):
    """Env ``j``: ``z[j] = standard_normal(z.shape[1])``, then ``w[:, j] = random(w.shape[0])``, from
    state ``addrs[j]``, with ``w[0, j]`` made the radius' exponent ``lo + span u`` (``lohi = (lo,
    span)``) and the rest the phases ``2 pi u`` (``w`` component-major, for numpy's ``exp``/``cos``/
    ``sin`` on contiguous rows). The states are prefetched first, all of them (a reset's state was
    last touched an episode ago), so their cache misses overlap."""
    lo, span = lohi
    _prefetch_states(addrs)
    for j in range(addrs.shape[0]):
        st = addrs[j]
        for c in range(z.shape[1]):
            z[j, c] = _normal(st, fns)
        for c in range(w.shape[0]):
            u = _next_double(fns[1], st)
            w[c, j] = lo + span * u if c == 0 else _TWO_PI * u


FUNCTIONS = None  # (next_uint64, next_double) addresses of numpy's PCG64, when numba is there
if AVAILABLE:  # pragma: no cover - exercised when numba is installed
    from llvmlite import ir as _ir
    from numba.core import cgutils
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic
    from numba.extending import register_jitable as _register_jitable
    from numba.np.random import _constants as _zc

    _KI, _WI, _FI = (np.ascontiguousarray(a) for a in (_zc.ki_double, _zc.wi_double, _zc.fi_double))
    _NOR_R, _NOR_INV_R = float(_zc.ziggurat_nor_r), float(_zc.ziggurat_nor_inv_r)
    _PROBE = np.random.PCG64(0)  # kept alive with its ctypes interface (the functions are shared by all PCG64s)
    FUNCTIONS = tuple(ctypes.cast(f, ctypes.c_void_p).value for f in (_PROBE.ctypes.next_uint64, _PROBE.ctypes.next_double))

    def _caller(ret):
        @_intrinsic
        def call(typingctx, fn, state):
            def codegen(context, builder, signature, args):
                p8 = _ir.IntType(8).as_pointer()
                fnty = _ir.FunctionType(context.get_value_type(signature.return_type), [p8])
                f = builder.inttoptr(args[0], fnty.as_pointer())
                return builder.call(f, [builder.inttoptr(args[1], p8)])

            return ret(_types.int64, _types.int64), codegen

        return call

    _next_uint64 = _caller(_types.uint64)
    _next_double = _caller(_types.float64)

    @_intrinsic
    def _prefetch(typingctx, addr, level):
        def codegen(context, builder, signature, args):
            p8 = _ir.IntType(8).as_pointer()
            ptr = builder.inttoptr(args[0], p8)
            if signature.args[1].literal_value == 1:  # the first field of the struct at addr: a pointer
                ptr = builder.load(builder.bitcast(ptr, p8.as_pointer()))
            i32 = _ir.IntType(32)
            fnty = _ir.FunctionType(_ir.VoidType(), [p8, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
            builder.call(fn, [ptr, i32(0), i32(3), i32(1)])  # read, keep in all levels, data
            return context.get_dummy_value()

        if not isinstance(level, _types.IntegerLiteral):
            return None
        return _types.void(_types.int64, level), codegen

    _normal = _register_jitable(_normal_py)
    _prefetch_states = _register_jitable(_prefetch_states_py)
    _draw = compiled(_draw_py, cache=True)
else:  # pragma: no cover
    _draw = None


def draw_resets(addrs: np.ndarray, n_normal: int, n_uniform: int, lo: float, span: float) -> tuple[np.ndarray, np.ndarray]:
    """``(z (m, n_normal), w (n_uniform, m))`` drawn from the generators at ``addrs``, ``w[0]`` as the
    radius' exponent and ``w[1:]`` as phases (see :func:`_draw_py`): the draws of
    :func:`chained_env.model.reset_envs` on their own, to check their streams."""
    z, w = np.empty((len(addrs), n_normal)), np.empty((n_uniform, len(addrs)))
    _draw(addrs, z, w, (float(lo), float(span)), FUNCTIONS)
    return z, w
