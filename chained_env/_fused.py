"""Optional compiled (numba) paths of the tabulated envs: the vector step as one loop over the envs,
the scalar step as one call, the resets' draws and fill, and :func:`compile_with` for the experts.

The numpy path of :meth:`chained_env.core.TrackingCore.step` runs every operation as its own pass
over ``n`` envs (about fifty of them). Here the same step is one compiled loop that calls the
*same* kernel functions, compiled from their own source: :func:`chained_env.dynamics.zoh_update`
(the exact zero-order-hold step) and ``chained_env.core._outcome`` (the errors, the error-bound
test and the reward, through ``_error_terms`` (as ``_error_terms_indexed``, the same operations) and ``_cost``). What is written here is the loop,
the table lookups and the sum-of-sines recombination of
``chained_env.core._DisturbanceTable.combine`` for one env and one row, with the same IEEE
operations in the same order, so all paths give bitwise the same numbers (tests/test_fused.py).
numba compiles without ``fastmath``: no reassociation, no fused multiply-add.

The vector step is shaped so that LLVM vectorises its arithmetic loop (SIMD lanes do the same IEEE
operations, so the numbers do not change; tests/test_fused.py checks the packed divisions are
there): the gathers at each env's own time index run in a loop of their own, every choice in the
arithmetic loop is a two-way one (a select, not a branch), its outputs are component-major rows
(as the numpy path's), the trip counts and the table mode are compile-time constants of a kernel
made per configuration (:func:`vector_kernel`), and its array arguments are marked ``noalias``.

Import never fails: without numba, :data:`AVAILABLE` is false and everything runs on numpy.
``backend="numpy"`` on an env, or ``CHAINED_ENV_BACKEND=numpy`` in the environment, forces the
numpy path (for comparisons and debugging).
"""

from __future__ import annotations

import os

import numpy as np

from .core import (
    _TWO_PI, _cost, _error_terms_indexed, _errors, _observed_error, _outcome, _radius_exponent, _sq_norm4, _start,
)
from .dynamics import zoh_update

__all__ = [
    "AVAILABLE", "BACKENDS", "compile_with", "draw_resets", "moment_chunk", "reset_fill", "resolve_backend",
    "scalar_step", "state_addresses", "vector_kernel",
]

from .jit import AVAILABLE, BACKENDS, resolve_backend  # noqa: E402  (the public home of these)

if AVAILABLE:  # pragma: no cover
    import numba
else:  # pragma: no cover
    numba = None


def _sin_cos_py(T, G, r, i, c, q, ns):
    """``(sin, cos)`` of ``theta = w t0 + phase`` of sinusoid ``q`` of channel ``c`` at table row ``r``, env ``i``."""
    sv, cv = T[c * ns + q, r], T[(2 + c) * ns + q, r]
    cp, sp = G[c * ns + q, i], G[(2 + c) * ns + q, i]
    return sv * cp + cv * sp, cv * cp - sv * sp


def _moments_py(mode, T, r, G, i, alpha, beta, Q):
    """The moments ``I1, J1, K1, d1, I2, J2, K2, d2, P`` of table row ``r`` for env ``i`` (column of ``G``).

    ``_DisturbanceTable.combine`` for one env and one row: the same operations in the same order
    (``sin, cos`` of each sinusoid are recomputed where needed rather than stored: cheaper than a
    round trip through memory).
    """
    if (_MODE if _MODE >= 0 else mode) == 0:
        return T[0, r], T[1, r], T[2, r], T[3, r], T[4, r], T[5, r], T[6, r], T[7, r], T[8, r]
    ns = _NS if _NS else alpha.shape[1]
    sa, ca = _sin_cos(T, G, r, i, 0, 0, ns)
    i1 = sa * alpha[0, 0, 0, 0] + ca * beta[0, 0, 0, 0]
    j1 = sa * alpha[0, 0, 1, 0] + ca * beta[0, 0, 1, 0]
    k1 = sa * alpha[0, 0, 2, 0] + ca * beta[0, 0, 2, 0]
    d1 = sa * alpha[0, 0, 3, 0] + ca * beta[0, 0, 3, 0]
    sb, cb = _sin_cos(T, G, r, i, 1, 0, ns)
    i2 = sb * alpha[1, 0, 0, 0] + cb * beta[1, 0, 0, 0]
    j2 = sb * alpha[1, 0, 1, 0] + cb * beta[1, 0, 1, 0]
    k2 = sb * alpha[1, 0, 2, 0] + cb * beta[1, 0, 2, 0]
    d2 = sb * alpha[1, 0, 3, 0] + cb * beta[1, 0, 3, 0]
    p = sa * (sb * Q[0, 0, 0] + cb * Q[0, 0, 1]) + ca * (sb * Q[0, 0, 2] + cb * Q[0, 0, 3])
    for q in range(1, ns):
        sa, ca = _sin_cos(T, G, r, i, 0, q, ns)
        sb, cb = _sin_cos(T, G, r, i, 1, q, ns)
        i1 = i1 + sa * alpha[0, q, 0, 0] + ca * beta[0, q, 0, 0]
        j1 = j1 + sa * alpha[0, q, 1, 0] + ca * beta[0, q, 1, 0]
        k1 = k1 + sa * alpha[0, q, 2, 0] + ca * beta[0, q, 2, 0]
        d1 = d1 + sa * alpha[0, q, 3, 0] + ca * beta[0, q, 3, 0]
        i2 = i2 + sb * alpha[1, q, 0, 0] + cb * beta[1, q, 0, 0]
        j2 = j2 + sb * alpha[1, q, 1, 0] + cb * beta[1, q, 1, 0]
        k2 = k2 + sb * alpha[1, q, 2, 0] + cb * beta[1, q, 2, 0]
        d2 = d2 + sb * alpha[1, q, 3, 0] + cb * beta[1, q, 3, 0]
    if ns > 1:  # P's double sum, in combine's order (q outer, r inner; the (0, 0) term is above)
        p0 = p
        for q in range(ns):
            sa, ca = _sin_cos(T, G, r, i, 0, q, ns)
            for rr in range(ns):
                if q == 0 and rr == 0:
                    p = p0
                    continue
                sb, cb = _sin_cos(T, G, r, i, 1, rr, ns)
                p = p + (sa * (sb * Q[q, rr, 0] + cb * Q[q, rr, 1]) + ca * (sb * Q[q, rr, 2] + cb * Q[q, rr, 3]))
    return i1, j1, k1, d1, i2, j2, k2, d2, p


_sin_cos = _sin_cos_py  # plain Python until compiled below (the kernels can run uncompiled, for debugging)
_moments = _moments_py


def _chunk_py(mode, T, r0, G, alpha, beta, Q, out):
    """``out[j] = _moments(row r0 + j)`` for env 0 of ``G``: the scalar core's table chunks."""
    for j in range(out.shape[0]):
        m = _moments(mode, T, r0 + j, G, 0, alpha, beta, Q)
        for c in range(9):
            out[j, c] = m[c]


_S = 0  # compile-time constants (bound by :func:`_vector_kernel`; 0: read them from the arguments)
_NS = 0
_MODE = -1  # (-1: from the argument)


def _step_py(
    X, K, A_prev, action, active, mode, S, Tr, Tg, G, alpha, beta, Q, Rr, hc, dt, u_max, e_max, e_bounds, n_steps,
    costc, Xn, Kn, A_out, O, reward, term_out, trunc_out, why_out, t_out, x_out, xr_out, e_out, u_out, d_out, done_rows,
):
    """One step of every env (the loop that numba compiles; callable as plain Python for debugging).

    ``mode``: 0 = fixed table ``T (9, rows)``, 1 = sum of sines (``T (4 ns, rows)``, ``G (4 ns, n)``,
    ``alpha, beta (2, ns, 4, 1)``, ``Q (ns, ns, 4)``), given row-major as ``Tr = T.T``; ``Rr (rows, 9)``
    holds the reference's ``R[:4]`` and ``RO`` (float32 values, exact as float64) row by row (an
    env's gathers then read two records rather than thirteen rows). ``active[i] == 0`` holds env
    ``i`` (autoreset).
    Reads ``X (4, n), K, A_prev (2, n)`` and the actions ``action (2 n)`` (flat, env-major) and writes
    the next state to ``Xn, Kn, A_out`` (so a rejected action changes nothing), the outputs to the
    rest, all component-major as the numpy path's (``O (9, n)`` the observation, ``x_out, xr_out,
    e_out (4, n)``, ``u_out, d_out (2, n)``; ``terminated`` where the error bound is broken;
    ``truncated`` where ``kn >= n_steps`` and not terminated; ``why_out`` 0, 1, 2 for no termination,
    ``"error_bound"``, ``"non_finite"``; ``done_rows[:n_done]`` the envs terminated or truncated).
    Returns ``(bad_actions, ended, k_max, n_done)``: the number of non-finite actions (if any, the
    outputs are not to be used), of terminated envs, the largest new step count, and the number of
    ended episodes. ``Tg (T rows, S n)`` is scratch.

    Shaped for LLVM's loop vectoriser. A first loop gathers what each env reads at its own time index
    (the disturbance table's columns into ``Tg``, the reference's into ``xr_out`` and ``O[4:]``);
    the arithmetic loop then reads and writes only rows indexed by the env (contiguous, no row
    strides for the dependence analysis to doubt). It has no early exits: every env computes every
    value and two-way choices pick among them (held envs compute a step and keep their state), and
    with the trip counts ``S`` and ``ns`` and the ``mode`` bound at compile time (``_S``, ``_NS``,
    ``_MODE``: :func:`vector_kernel`) its inner loops unroll away. Picking among computed values
    changes no value, and vector lanes do the same IEEE operations (no fastmath, so no reassociation
    and no fused multiply-add): the numbers are those of the numpy path, bitwise.
    """
    n = X.shape[1]
    S = _S if _S else S
    h, h2_2, h3_3 = hc
    lo, hi = e_bounds
    u1max, u2max = u_max[0], u_max[1]
    nt = (9 if _MODE == 0 else 4 * _NS) if _MODE >= 0 and _NS else Tg.shape[0]
    bad_actions = 0
    ended = 0
    k_max = 0
    for i in range(n):  # the gathers
        k0 = K[i]
        kn = k0 + (active[i] != 0)
        for s in range(S):
            for c in range(nt):
                Tg[c, s * n + i] = Tr[k0 * S + s, c]
        for c in range(4):
            xr_out[c, i] = Rr[kn, c]
        for m in range(5):
            O[4 + m, i] = Rr[kn, 4 + m]
        Kn[i] = kn
        t_out[i] = kn * dt
        k_max = max(k_max, kn)
    for i in range(n):  # the arithmetic (every choice a two-way one, `&` not `and`: selects, not branches)
        a1 = np.float64(action[2 * i])
        a2 = np.float64(action[2 * i + 1])
        bad_actions += not (np.isfinite(a1) & np.isfinite(a2))
        a1 = -1.0 if a1 < -1.0 else a1  # noqa: FURB136 (the clip of the scalar core)
        a1 = 1.0 if a1 > 1.0 else a1  # noqa: FURB136
        a2 = -1.0 if a2 < -1.0 else a2  # noqa: FURB136
        a2 = 1.0 if a2 > 1.0 else a2  # noqa: FURB136
        u1 = a1 * u1max
        u2 = a2 * u2max
        go = active[i] != 0
        x1, x2, x3, x4 = X[0, i], X[1, i], X[2, i], X[3, i]
        y1, y2, y3, y4 = x1, x2, x3, x4
        dd1 = dd2 = 0.0
        for s in range(S):  # (the column index is unsigned: no negative-index wraparound to analyse)
            i1, j1, k1, d1, i2, j2, k2, d2, p = _moments(mode, Tg, np.uint64(s * n + i), G, i, alpha, beta, Q)
            if s == 0:
                dd1, dd2 = d1, d2
            y1, y2, y3, y4 = zoh_update(y1, y2, y3, y4, u1, u2, h, h2_2, h3_3, i1, i2, j1, j2, k1, k2, p)
        x1 = y1 if go else x1
        x2 = y2 if go else x2
        x3 = y3 if go else x3
        x4 = y4 if go else x4
        kn = Kn[i]
        xr1, xr2, xr3, xr4 = xr_out[0, i], xr_out[1, i], xr_out[2, i], xr_out[3, i]
        e1, e2, e3, e4, ok, rew = _outcome(x1, x2, x3, x4, xr1, xr2, xr3, xr4, a1, a2, A_prev[0, i], A_prev[1, i], e_max, costc)
        # held (just reset): the step reports the reset observation, reward 0, no flags
        term = go & (not ok)
        ended += term
        term_out[i] = term
        trunc_out[i] = go & ok & (kn >= n_steps)
        rew = rew if ok else -(1.0 + n_steps - kn)  # ending never pays (as the numpy path)
        reward[i] = rew if go else 0.0
        why = 1 if np.isfinite(x1) & np.isfinite(x2) & np.isfinite(x3) & np.isfinite(x4) else 2
        why_out[i] = why if term else 0
        # beyond the bound, the observation's errors are clipped (NaN to the upper bound)
        o1, o2 = _observed_error(e1, lo, hi), _observed_error(e2, lo, hi)
        o3, o4 = _observed_error(e3, lo, hi), _observed_error(e4, lo, hi)
        O[0, i] = e1 if ok else o1
        O[1, i] = e2 if ok else o2
        O[2, i] = e3 if ok else o3
        O[3, i] = e4 if ok else o4
        Xn[0, i], Xn[1, i], Xn[2, i], Xn[3, i] = x1, x2, x3, x4
        x_out[0, i], x_out[1, i], x_out[2, i], x_out[3, i] = x1, x2, x3, x4
        e_out[0, i], e_out[1, i], e_out[2, i], e_out[3, i] = e1, e2, e3, e4
        d_out[0, i], d_out[1, i] = dd1, dd2
        u_out[0, i] = u1 if go else 0.0
        u_out[1, i] = u2 if go else 0.0
        A_out[0, i] = a1 if go else A_prev[0, i]
        A_out[1, i] = a2 if go else A_prev[1, i]
    n_done = 0
    for i in range(n):  # the envs whose episode ended, in order
        if term_out[i] | trunc_out[i]:
            done_rows[n_done] = i
            n_done += 1
    return bad_actions, ended, k_max, n_done


def _scalar_step_py(action, x1, x2, x3, x4, k0, ap1, ap2, mode, S, T, G, alpha, beta, Q, R, RO, fc, n_steps, costc, buf):
    """One env's step for the scalar core, into ``buf (24,)``: ``x (4), x_ref (4), u (2), d (2), e (4)``,
    the observation's reference part (5, float32 values), the reward and the clipped action
    (``fc = (h, h2_2, h3_3, u1max, u2max, e_max)``). :func:`_step_py`'s operations for one env,
    without its arrays (a call costs what its arguments cost to pass). Returns ``-1`` for a
    non-finite action (nothing written), else ``ok`` as 1 or 0.
    """
    a1 = np.float64(action[0])
    a2 = np.float64(action[1])
    if not (np.isfinite(a1) and np.isfinite(a2)):
        return -1
    a1 = -1.0 if a1 < -1.0 else (1.0 if a1 > 1.0 else a1)  # noqa: FURB136 (as the scalar core)
    a2 = -1.0 if a2 < -1.0 else (1.0 if a2 > 1.0 else a2)  # noqa: FURB136
    u1 = a1 * fc[3]
    u2 = a2 * fc[4]
    d1 = d2 = 0.0
    for j in range(S):
        i1, j1, k1, dj1, i2, j2, k2, dj2, p = _moments(mode, T, k0 * S + j, G, 0, alpha, beta, Q)
        if j == 0:
            d1, d2 = dj1, dj2
        x1, x2, x3, x4 = zoh_update(x1, x2, x3, x4, u1, u2, fc[0], fc[1], fc[2], i1, i2, j1, j2, k1, k2, p)
    kn = k0 + 1
    xr1, xr2, xr3, xr4 = R[0, kn], R[1, kn], R[2, kn], R[3, kn]
    e1, e2, e3, e4, ok, rew = _outcome(x1, x2, x3, x4, xr1, xr2, xr3, xr4, a1, a2, ap1, ap2, fc[5], costc)
    buf[0], buf[1], buf[2], buf[3] = x1, x2, x3, x4
    buf[4], buf[5], buf[6], buf[7] = xr1, xr2, xr3, xr4
    buf[8], buf[9], buf[10], buf[11] = u1, u2, d1, d2
    buf[12], buf[13], buf[14], buf[15] = e1, e2, e3, e4
    for m in range(5):
        buf[16 + m] = RO[m, kn]
    buf[21] = rew if ok else -(1.0 + n_steps - kn)
    buf[22], buf[23] = a1, a2
    return 1 if ok else 0


if AVAILABLE:
    _jit = numba.njit(cache=False, nogil=True, error_model="numpy")
    _inline = numba.njit(nogil=True, error_model="numpy", inline="always")

    _noalias_cache = []

    def _noalias_jit():
        """(Made at the first kernel's creation, not at import: the probe compiles, and a numpy-backend
        process should not start LLVM.) ``njit`` that marks the array arguments ``noalias`` (numba's own flag, which its parallel
        gufuncs set; this numba does not list it among the ``jit`` options, so it is mapped here).
        Without it, LLVM must check at run time that none of the step's 28 arrays overlap, and with
        that many pairs it gives up on vectorising. The step's arrays never overlap: all but the
        (read-only) actions are the core's own, and the ones written are fresh or scratch. Falls
        back to plain ``njit`` (slower, same numbers) if numba's internals differ."""
        if _noalias_cache:
            return _noalias_cache[0]
        try:
            from numba.core import cpu, options

            if not isinstance(getattr(cpu.CPUTargetOptions, "noalias", None), options.TargetOptions.Mapping):
                cpu.CPUTargetOptions.noalias = options.TargetOptions.Mapping("noalias")
            jit = numba.njit(cache=False, nogil=True, error_model="numpy", noalias=True)
            jit(lambda a: a)(np.zeros(1))  # (the options are checked when compiling)
        except Exception:  # pragma: no cover - depends on numba's internals
            jit = _jit
        _noalias_cache.append(jit)
        return jit

    def compile_with(fn, inline: bool = False, jit=None, **kernels):
        """``fn`` compiled (by ``jit``, default plain ``njit``) with the global names in ``kernels``
        bound to compiled functions (or constants): the same source as the numpy path, with its
        callees swapped for their compiled selves."""
        rebound = type(fn)(fn.__code__, {**fn.__globals__, **kernels}, fn.__name__, fn.__defaults__)
        return (_inline if inline else (jit or _jit))(rebound)

    inline_jit = _inline

    _moments = compile_with(_moments_py, inline=True, _sin_cos=_inline(_sin_cos_py))
    _chunk_jit = compile_with(_chunk_py, _moments=_moments)
    _outcome_c = compile_with(
        _outcome, inline=True, _errors=_inline(_errors), _error_terms=_inline(_error_terms_indexed),
        _cost=_inline(_cost),
    )
    _kernels = {
        "zoh_update": _inline(zoh_update), "_outcome": _outcome_c, "_moments": _moments,
        "_observed_error": _inline(_observed_error),
    }
    _step_kernels = {}

    def _vector_kernel(mode: int, S: int, ns: int):
        """The kernel with ``(mode, S, ns)`` fixed; ``(-1, 0, 0)``: the generic one (made once each)."""
        kern = _step_kernels.get((mode, S, ns))
        if kern is None:
            consts = {} if mode < 0 else {"_S": S, "_NS": ns, "_MODE": mode}
            mom = compile_with(_moments_py, inline=True, _sin_cos=_inline(_sin_cos_py), **consts)
            kern = _step_kernels[(mode, S, ns)] = compile_with(
                _step_py, jit=_noalias_jit(), **{**_kernels, "_moments": mom, **consts}
            )
        return kern

    scalar_step = compile_with(_scalar_step_py, **_kernels)
else:  # pragma: no cover
    _vector_kernel = scalar_step = compile_with = inline_jit = None


_MAX_UNROLL = 8  # substeps x sinusoids per channel up to which a config gets its own kernel


def vector_kernel(mode: int, S: int, ns: int):
    """The compiled step for table ``mode``, ``S`` substeps and ``ns`` sinusoids per channel: up to
    ``S * ns = 8``, a kernel with these fixed at compile time (its inner loops unroll and its loop
    over the envs vectorises; a few seconds of compilation at first use of each triple), beyond,
    the generic kernel. The same source and the same numbers either way."""
    if S * ns <= _MAX_UNROLL:
        return _vector_kernel(int(mode), int(S), int(ns))
    return _vector_kernel(-1, 0, 0)


def moment_chunk(mode, T, r0, length, G, alpha, beta, Q) -> np.ndarray:
    """``(length, 9)`` moments of table rows ``r0 ..`` for the one env of ``G (4 ns, 1)`` (see :func:`_chunk_py`)."""
    out = np.empty((length, 9))
    _chunk_jit(mode, T, r0, G, alpha, beta, Q, out)
    return out


# -- reset draws, straight from each env's PCG64 ------------------------------------------------------
# A reset draws, per env and from that env's own generator, ``standard_normal(4)`` then
# ``random(k)``. In Python that is two generator calls per env (about 1.5 us with the loop); here it
# is one compiled loop over the envs that calls the bit generator's own C functions on each env's
# state (numpy's documented ctypes interface, ``BitGenerator.ctypes``): ``random()`` is
# ``next_double``, and ``standard_normal()`` is numpy's ziggurat (``random_standard_normal`` in
# numpy/random/src/distributions/distributions.c) on ``next_uint64``, with its tables as numba
# ships them for its own bitwise-compatible ``np.random.Generator`` support. The generators'
# states advance exactly as the Python calls would advance them (tests/test_fused.py compares
# the streams, the ziggurat's rare branches included).
def state_addresses(rngs) -> np.ndarray | None:
    """The PCG64 state addresses of ``rngs`` (``int64``), or ``None`` if one is not a PCG64."""
    if not AVAILABLE or not all(type(r.bit_generator) is np.random.PCG64 for r in rngs):
        return None
    return np.array([r.bit_generator.ctypes.state_address for r in rngs], dtype=np.int64)


def _normal_py(state):
    """numpy's ``random_standard_normal`` (ziggurat, 256 layers) on one PCG64 state."""
    while True:
        r = _next_uint64(state)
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
                xx = -_NOR_INV_R * np.log1p(-_next_double(state))
                yy = -np.log1p(-_next_double(state))
                if yy + yy > xx * xx:
                    return -(_NOR_R + xx) if (rabs >> 8) & 0x1 else _NOR_R + xx
        elif (_FI[idx - 1] - _FI[idx]) * _next_double(state) + _FI[idx] < np.exp(-0.5 * x * x):
            return x


def _draw_py(addrs, z, w, lo, span):
    """Env ``j``: ``z[j] = standard_normal(z.shape[1])``, then ``w[:, j] = random(w.shape[0])``, from
    state ``addrs[j]``, with ``w[0, j]`` made the radius' exponent ``lo + span u`` and the rest the
    phases ``2 pi u`` (as ``TrackingCore._radius`` and ``_draw_starts`` compute them; ``w`` is
    component-major so that numpy's ``exp``/``cos``/``sin`` then run on contiguous rows).

    The states first: prefetched, all of them, before any draw (a reset's state is cold: last
    touched an episode ago), so their cache misses overlap instead of coming one after another.
    """
    m = addrs.shape[0]
    for j in range(m):
        _prefetch(addrs[j], 0)
    for j in range(m):
        _prefetch(addrs[j], 1)
    for j in range(m):
        st = addrs[j]
        for c in range(z.shape[1]):
            z[j, c] = _normal(st)
        for c in range(w.shape[0]):
            u = _next_double(st)
            w[c, j] = _radius_exponent(lo, span, u) if c == 0 else _TWO_PI * u


def _prefetch(addr, level):
    """Prefetch (a hint; it cannot fault) the PCG64 state at ``addr`` (``level`` 0: numpy's
    ``pcg64_state``, in the bit generator object) or the 128-bit state its first field points to
    (``level`` 1). No-op in plain Python."""


def _reset_fill_py(rows, z, rad, ph, cp, sp, x0_ref, scale, X, K, A_prev, phase, G):
    """Write the resets of ``rows`` into the batched state: ``x0 = x0_ref + r (z / |z|) scale`` (as
    ``chained_env.core._start``, ``|z|`` summed as ``_sq_norm4``), ``k = 0``, ``a_prev = 0``, and the
    phases with their ``cos``/``sin`` (computed by numpy, ``(2 ns, m)``) laid out as
    ``_DisturbanceTable.coefficients``. ``ph`` has no columns when the phases are not drawn."""
    n_ph = ph.shape[0]
    ns = n_ph // 2
    for j in range(rows.shape[0]):
        i = rows[j]
        norm = np.sqrt(_sq_norm4(z[j, 0], z[j, 1], z[j, 2], z[j, 3]))
        r = rad[j]
        for c in range(4):
            X[c, i] = _start(x0_ref[c], z[j, c], norm, r, scale[c])
        K[i] = 0
        A_prev[0, i] = 0.0
        A_prev[1, i] = 0.0
        for c in range(n_ph):
            phase[i, c // ns, c % ns] = ph[c, j]
            G[c, i] = cp[c, j]
            G[n_ph + c, i] = sp[c, j]


if AVAILABLE:
    from numba.np.random import _constants as _zc

    _KI, _WI, _FI = (np.ascontiguousarray(a) for a in (_zc.ki_double, _zc.wi_double, _zc.fi_double))
    _NOR_R, _NOR_INV_R = float(_zc.ziggurat_nor_r), float(_zc.ziggurat_nor_inv_r)
    _PROBE = np.random.PCG64(0)  # kept alive with its ctypes interface
    _next_uint64, _next_double = _PROBE.ctypes.next_uint64, _PROBE.ctypes.next_double  # the same C functions for every PCG64
    _normal = _jit(_normal_py)

    from llvmlite import ir as _ir
    from numba.core import cgutils
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _prefetch_c(typingctx, addr, level):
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

    _draw_jit = compile_with(_draw_py, _normal=_normal, _prefetch=_prefetch_c, _radius_exponent=_inline(_radius_exponent))
    reset_fill = compile_with(_reset_fill_py, _sq_norm4=_inline(_sq_norm4), _start=_inline(_start))
else:  # pragma: no cover
    reset_fill = None


def draw_resets(addrs: np.ndarray, n_normal: int, n_uniform: int, lo: float, span: float) -> tuple[np.ndarray, np.ndarray]:
    """``(z (m, n_normal), w (n_uniform, m))`` drawn from the generators at ``addrs``, ``w[0]`` as the
    radius' exponent and ``w[1:]`` as phases (see :func:`_draw_py`)."""
    z, w = np.empty((len(addrs), n_normal)), np.empty((n_uniform, len(addrs)))
    _draw_jit(addrs, z, w, lo, span)
    return z, w
