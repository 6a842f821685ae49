"""Optional compiled (numba) paths of the tabulated envs: the vector step as one loop over the envs,
the scalar step as one call, the resets' draws and fill, and :func:`compile_with` for the experts.

The numpy path of :meth:`chained_env.core.TrackingCore.step` runs every operation as its own pass
over ``n`` envs (about fifty of them). Here the same step is one compiled loop that calls the
*same* kernel functions, compiled from their own source: :func:`chained_env.dynamics.zoh_update`
(the exact zero-order-hold step) and ``chained_env.core._outcome`` (the errors, the error-bound
test and the reward, through ``_error_terms`` and ``_cost``). What is written here is the loop,
the table lookups and the sum-of-sines recombination of
``chained_env.core._DisturbanceTable.combine`` for one env and one row, with the same IEEE
operations in the same order, so all paths give bitwise the same numbers (tests/test_fused.py).
numba compiles without ``fastmath``: no reassociation, no fused multiply-add.

Import never fails: without numba, :data:`AVAILABLE` is false and everything runs on numpy.
``backend="numpy"`` on an env, or ``CHAINED_ENV_BACKEND=numpy`` in the environment, forces the
numpy path (for comparisons and debugging).
"""

from __future__ import annotations

import os

import numpy as np

from .core import _cost, _error_terms, _errors, _observed_error, _outcome, _sq_norm4, _start
from .dynamics import zoh_update

__all__ = [
    "AVAILABLE", "BACKENDS", "compile_with", "draw_resets", "moment_chunk", "reset_fill", "resolve_backend",
    "scalar_step", "state_addresses", "vector_step",
]

BACKENDS = ("auto", "numba", "numpy")

try:  # pragma: no cover - exercised by whichever of the two the environment has
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover
    numba = None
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
    if mode == 0:
        return T[0, r], T[1, r], T[2, r], T[3, r], T[4, r], T[5, r], T[6, r], T[7, r], T[8, r]
    ns = alpha.shape[1]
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


def _step_py(
    X, K, A_prev, action, active, mode, S, T, G, alpha, beta, Q, R, RO, hc, dt, u_max, e_max, e_bounds, n_steps, costc,
    Xn, Kn, A_out, obs, reward, term_out, trunc_out, why_out, t_out, x_out, xr_out, e_out, u_out, d_out,
):
    """One step of every env (the loop that numba compiles; callable as plain Python for debugging).

    ``mode``: 0 = fixed table ``T (9, rows)``, 1 = sum of sines (``T (4 ns, rows)``, ``G (4 ns, n)``,
    ``alpha, beta (2, ns, 4, 1)``, ``Q (ns, ns, 4)``). ``active[i] == 0`` holds env ``i`` (autoreset).
    Reads ``X (4, n), K, A_prev (2, n)`` and writes the next ones to ``Xn, Kn, A_out`` (so a rejected
    action changes nothing), the outputs to the rest (``terminated`` where the error bound is
    broken; ``truncated`` where ``kn >= n_steps`` and not terminated; ``why_out`` 0, 1, 2 for no
    termination, ``"error_bound"``, ``"non_finite"``). Returns ``(bad_actions,
    ended, k_max)``: the number of non-finite actions (if any, the outputs are not to be used), of
    terminated envs, and the largest new step count.
    """
    n = X.shape[1]
    h, h2_2, h3_3 = hc
    u1max, u2max = u_max[0], u_max[1]
    bad_actions = 0
    ended = 0
    k_max = 0
    for i in range(n):
        a1 = np.float64(action[i, 0])
        a2 = np.float64(action[i, 1])
        if not (np.isfinite(a1) and np.isfinite(a2)):
            bad_actions += 1
            continue
        a1 = -1.0 if a1 < -1.0 else (1.0 if a1 > 1.0 else a1)  # noqa: FURB136 (as the scalar core)
        a2 = -1.0 if a2 < -1.0 else (1.0 if a2 > 1.0 else a2)  # noqa: FURB136
        u1 = a1 * u1max
        u2 = a2 * u2max
        k0 = K[i]
        x1, x2, x3, x4 = X[0, i], X[1, i], X[2, i], X[3, i]
        go = active[i] != 0
        for j in range(S):
            r = k0 * S + j
            i1, j1, k1, d1, i2, j2, k2, d2, p = _moments(mode, T, r, G, i, alpha, beta, Q)
            if j == 0:
                d_out[i, 0] = d1
                d_out[i, 1] = d2
                if not go:
                    break
            x1, x2, x3, x4 = zoh_update(x1, x2, x3, x4, u1, u2, h, h2_2, h3_3, i1, i2, j1, j2, k1, k2, p)
        kn = k0 + 1 if go else k0
        Xn[0, i], Xn[1, i], Xn[2, i], Xn[3, i] = x1, x2, x3, x4
        xr1, xr2, xr3, xr4 = R[0, kn], R[1, kn], R[2, kn], R[3, kn]
        e1, e2, e3, e4, ok, rew = _outcome(x1, x2, x3, x4, xr1, xr2, xr3, xr4, a1, a2, A_prev[0, i], A_prev[1, i], e_max, costc)
        k_max = max(k_max, kn)
        if not go:  # held (just reset): the step reports the reset observation, reward 0, no flags
            term_out[i] = trunc_out[i] = False
            reward[i] = 0.0
            why_out[i] = 0
        else:
            term_out[i] = not ok
            trunc_out[i] = ok and kn >= n_steps
            ended += not ok
            reward[i] = rew if ok else -(1.0 + n_steps - kn)  # ending never pays (as the numpy path)
            if ok:
                why_out[i] = 0
            else:
                why_out[i] = 1 if np.isfinite(x1) and np.isfinite(x2) and np.isfinite(x3) and np.isfinite(x4) else 2
        if ok:
            obs[i, 0], obs[i, 1], obs[i, 2], obs[i, 3] = e1, e2, e3, e4
        else:  # beyond the bound, the observation's errors are clipped (NaN to the upper bound)
            lo, hi = e_bounds
            obs[i, 0], obs[i, 1] = _observed_error(e1, lo, hi), _observed_error(e2, lo, hi)
            obs[i, 2], obs[i, 3] = _observed_error(e3, lo, hi), _observed_error(e4, lo, hi)
        for m in range(5):
            obs[i, 4 + m] = RO[m, kn]
        Kn[i] = kn
        t_out[i] = kn * dt
        x_out[i, 0], x_out[i, 1], x_out[i, 2], x_out[i, 3] = x1, x2, x3, x4
        xr_out[i, 0], xr_out[i, 1], xr_out[i, 2], xr_out[i, 3] = xr1, xr2, xr3, xr4
        e_out[i, 0], e_out[i, 1], e_out[i, 2], e_out[i, 3] = e1, e2, e3, e4
        u_out[i, 0], u_out[i, 1] = (u1, u2) if go else (0.0, 0.0)
        if go:
            A_out[0, i], A_out[1, i] = a1, a2
        else:
            A_out[0, i], A_out[1, i] = A_prev[0, i], A_prev[1, i]
    return bad_actions, ended, k_max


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

    def compile_with(fn, inline: bool = False, **kernels):
        """``fn`` compiled with the global names in ``kernels`` bound to compiled functions: the same
        source as the numpy path, with its callees swapped for their compiled selves."""
        rebound = type(fn)(fn.__code__, {**fn.__globals__, **kernels}, fn.__name__, fn.__defaults__)
        return (_inline if inline else _jit)(rebound)

    inline_jit = _inline

    _moments = compile_with(_moments_py, inline=True, _sin_cos=_inline(_sin_cos_py))
    _chunk_jit = compile_with(_chunk_py, _moments=_moments)
    _outcome_c = compile_with(
        _outcome, inline=True, _errors=_inline(_errors), _error_terms=_inline(_error_terms), _cost=_inline(_cost)
    )
    _kernels = {
        "zoh_update": _inline(zoh_update), "_outcome": _outcome_c, "_moments": _moments,
        "_observed_error": _inline(_observed_error),
    }
    _step_jit = compile_with(_step_py, **_kernels)
    scalar_step = compile_with(_scalar_step_py, **_kernels)
else:  # pragma: no cover
    _step_jit = scalar_step = compile_with = inline_jit = None


def vector_step(*args):
    """Run the compiled step (see :func:`_step_py` for the arguments)."""
    return _step_jit(*args)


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


def _draw_py(addrs, z, w):
    """Row ``j``: ``z[j] = standard_normal(z.shape[1])``, then ``w[j] = random(w.shape[1])``, from state ``addrs[j]``."""
    for j in range(addrs.shape[0]):
        st = addrs[j]
        for c in range(z.shape[1]):
            z[j, c] = _normal(st)
        for c in range(w.shape[1]):
            w[j, c] = _next_double(st)


def _reset_fill_py(rows, z, rad, ph, cp, sp, x0_ref, scale, X, K, A_prev, phase, G):
    """Write the resets of ``rows`` into the batched state: ``x0 = x0_ref + r (z / |z|) scale`` (as
    ``chained_env.core._start``, ``|z|`` summed as ``_sq_norm4``), ``k = 0``, ``a_prev = 0``, and the
    phases with their ``cos``/``sin`` (computed by numpy, ``(m, 2 ns)``) laid out as
    ``_DisturbanceTable.coefficients``. ``ph`` has no columns when the phases are not drawn."""
    n_ph = ph.shape[1]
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
            phase[i, c // ns, c % ns] = ph[j, c]
            G[c, i] = cp[j, c]
            G[n_ph + c, i] = sp[j, c]


if AVAILABLE:
    from numba.np.random import _constants as _zc

    _KI, _WI, _FI = (np.ascontiguousarray(a) for a in (_zc.ki_double, _zc.wi_double, _zc.fi_double))
    _NOR_R, _NOR_INV_R = float(_zc.ziggurat_nor_r), float(_zc.ziggurat_nor_inv_r)
    _PROBE = np.random.PCG64(0)  # kept alive with its ctypes interface
    _next_uint64, _next_double = _PROBE.ctypes.next_uint64, _PROBE.ctypes.next_double  # the same C functions for every PCG64
    _normal = _jit(_normal_py)
    _draw_jit = compile_with(_draw_py, _normal=_normal)
    reset_fill = compile_with(_reset_fill_py, _sq_norm4=_inline(_sq_norm4), _start=_inline(_start))
else:  # pragma: no cover
    reset_fill = None


def draw_resets(addrs: np.ndarray, n_normal: int, n_uniform: int) -> tuple[np.ndarray, np.ndarray]:
    """``(z (m, n_normal), w (m, n_uniform))`` drawn from the generators at ``addrs`` (see above)."""
    z, w = np.empty((len(addrs), n_normal)), np.empty((len(addrs), n_uniform))
    _draw_jit(addrs, z, w)
    return z, w
