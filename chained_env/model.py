"""The model: named records, and the one per-env step function both executors run.

gymnax-style (/work/shared/STYLE.md): the configuration is a frozen record of constants
(:class:`Consts`) and one flat table array (reference and disturbance tables, laid out by
:class:`Consts`' offsets); the state is a record of arrays (:class:`State`); one step of one env is
:func:`env_step` (:func:`advance`, the exact zero-order hold over the substeps, then :func:`finish`:
the action clip, the outcome, the cost with the "ending never pays" rule, the reason code and the
observed-error clip), returning one named record (:class:`EnvOut`). Two executors run that one
function:

- :func:`step_rows` (numpy): the function once, on rows of all the envs at once (arrays), or
  :func:`step_one` for one env, on Python floats;
- :data:`step_envs` (numba): a gather loop, then a compiled, SIMD-vectorised loop over the envs
  (:func:`_arith_py`) calling it on scalars (cached on disk).

The scalar env is the ``n = 1`` case of whichever executor its backend picks. Every piece here is
written with arithmetic and :func:`chained_env.jit.where` only, so it runs on floats, on arrays and
compiled, with IEEE operations in the same order: the executors agree bitwise (tests/test_fused.py).

Symbols: ``x1..x4`` the plant state (paper eq. 5), ``x_ref`` the reference (eq. 6),
``e = x - x_ref`` (eq. 10); the moments ``I, J, K, P`` of :mod:`chained_env.dynamics`.

The compiled entry points' cache is keyed on every source file of the package
(:func:`chained_env.jit.compiled`; tests/test_model.py), so an edit to a callee in another file,
such as the reset's draws in :mod:`chained_env._rng`, invalidates it too.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ._rng import _TWO_PI
from .jit import AVAILABLE, compiled, jitable, noalias_options, static_tuple, where

if AVAILABLE:
    from ._rng import _next_double, _normal, _prefetch_states

__all__ = [
    "Consts", "State", "Out", "EnvOut", "OUT_ROWS", "env_step", "advance", "finish", "zoh_update", "step_rows", "step_one",
    "step_envs", "reset_envs", "libm", "consts_record", "REASONS",
]

#: ``termination_reason`` by reason code (:attr:`EnvOut.why`).
REASONS = ("", "error_bound", "non_finite")  # (a str always: one type per info key)


# -- records -------------------------------------------------------------------------------------------
class Consts(NamedTuple):
    """The constants of one configuration (one record per env family; see :func:`consts_record`).

    Offsets index the flat table array ``tabs``: the disturbance table row-major from ``off_T``
    (``n_T`` rows of ``C`` columns: sub-period ``r = k S + j``; env ``i``'s from ``off_T + i env_T``,
    ``env_T = 0`` where all envs read one table), the sum-of-sines coefficients
    ``alpha, beta (2, ns, 4)`` and ``Q (ns, ns, 4)`` from ``off_alpha, off_beta, off_Q``, the
    reference row-major from ``off_R`` (``n_R`` rows of 9: ``x_ref (4)``, then the observation's
    reference part ``x2_ref, x4_ref, u1_ref, u2_ref, t`` as float32 values).
    ``tag_S, tag_ns, tag_mode`` are empty here; in the compiled record they are arrays of length
    ``S``, ``ns`` and ``mode + 1`` (part of its type), so a compiled kernel has the counts as
    compile-time constants (:func:`consts_record`).
    """

    dt: float  # control period (s)
    h: float  # sub-period dt / S
    h2_2: float  # h^2 / 2
    h3_3: float  # h^3 / 3
    u_max: tuple  # (u1_max, u2_max)
    e_max: float  # termination bound on |e_i|
    e_lo: float  # observed-error bounds (float32 values)
    e_hi: float
    n_steps: int  # steps to the horizon
    scales: tuple  # the reward's error scales
    w_e: tuple  # per-error weights of the cost (normalisation folded in)
    w_u: float  # control weight (folded)
    w_r: float  # action-rate weight (folded)
    mode: int  # 0: fixed table (C = 9 moments); 1: sum of sines (C = 4 ns: sin, cos of w t)
    S: int  # substeps
    ns: int  # sinusoids per channel (mode 1)
    C: int  # disturbance-table columns
    off_T: int
    n_T: int
    env_T: int  # entries between two envs' disturbance tables: 0 (one table for all), or n_T C (one per env)
    off_alpha: int
    off_beta: int
    off_Q: int
    off_R: int
    n_R: int
    tag_S: tuple = ()
    tag_ns: tuple = ()
    tag_mode: tuple = ()


def consts_record(c: Consts, static: bool):
    """``c`` as a numpy structured array of one record, for the compiled executor.

    ``static``: the counts ``S``, ``ns`` and ``mode`` also as the lengths of the ``tag_*`` fields, so
    that the compiled kernel for this record's dtype has them as constants (its inner loops unroll
    and its loop over the envs vectorises); each such dtype compiles (and caches) its own kernel.
    """
    fields, values = [], []
    for name, v in zip(Consts._fields, c):
        if name.startswith("tag_"):
            count = {"tag_S": c.S, "tag_ns": c.ns, "tag_mode": c.mode + 1}[name] if static else 0
            fields.append((name, np.int8, (count,)))
            values.append(np.zeros(count, dtype=np.int8))
        elif isinstance(v, tuple):
            fields.append((name, np.float64, (len(v),)))
            values.append(np.array(v, dtype=np.float64))
        elif isinstance(v, (int, np.integer)) and not isinstance(v, bool):
            fields.append((name, np.int64))
            values.append(v)
        else:
            fields.append((name, np.float64))
            values.append(float(v))
    rec = np.zeros(1, dtype=np.dtype(fields, align=True))
    for name, v in zip(Consts._fields, values):
        rec[name][0] = v
    return rec


_TUPLE_FIELDS = ("u_max", "scales", "w_e", "tag_S", "tag_ns", "tag_mode")


def _make_unpack():
    """``unpack_consts(r)``: the :class:`Consts` of a compiled record (one element of
    :func:`consts_record`) as a record of scalars and fixed-length tuples, built once before a
    compiled loop (its fields are then values, not loads from memory inside the loop)."""
    args = ", ".join(f"static_tuple(r.{f})" if f in _TUPLE_FIELDS else f"r.{f}" for f in Consts._fields)
    scope = {"Consts": Consts, "static_tuple": static_tuple}
    exec(f"def unpack_consts(r):\n    return Consts({args})\n", scope)
    fn = scope["unpack_consts"]
    fn.__doc__ = _make_unpack.__doc__.split("``: ", 1)[1]
    return jitable(fn)


unpack_consts = _make_unpack()


class State(NamedTuple):
    """The batched state, component-major views of two blocks (``block (6 + 4 ns, n)`` float64 and
    ``ints (3, n)`` int64, what the executors take): plant state ``X (4, n)``, last clipped
    actions ``A_prev (2, n)``, the sum-of-sines coefficients ``G (4 ns, n)`` (``cos p`` then ``sin p``
    of the phases; no rows for a fixed table), the step counts ``K (n,)``; ``ints[1]`` and
    ``ints[2]`` are scratch (the envs whose episode the last compiled step ended, and those of them
    that terminated)."""

    block: np.ndarray
    ints: np.ndarray
    X: np.ndarray
    A_prev: np.ndarray
    G: np.ndarray
    K: np.ndarray

    @classmethod
    def empty(cls, n: int, g_rows: int) -> State:
        block = np.zeros((6 + g_rows, n))
        ints = np.zeros((3, n), dtype=np.int64)
        return cls(block, ints, block[0:4], block[4:6], block[6:], ints[0])


# Rows of the float64 output block (the named views of :class:`Out`).
OUT_T, OUT_X, OUT_XREF, OUT_E, OUT_U, OUT_D, OUT_REWARD = 0, 1, 5, 9, 13, 15, 17
OUT_ROWS = 18


class Out(NamedTuple):
    """One step's outputs for ``n`` envs: views of three blocks (what the executors write),
    ``f (18, n)`` float64, ``obs (9, n)`` float32 and ``flags (3, n)`` uint8."""

    f: np.ndarray
    obs: np.ndarray
    flags: np.ndarray
    t: np.ndarray
    x: np.ndarray
    x_ref: np.ndarray
    e: np.ndarray
    u: np.ndarray
    d: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray  # bool views of flags[0], flags[1]
    truncated: np.ndarray
    why: np.ndarray  # reason codes (REASONS)
    single: tuple = ()  # n = 1: the one env's 1-d views (obs, x, x_ref, e, u, d), made once

    @classmethod
    def empty(cls, n: int) -> Out:
        f = np.empty((OUT_ROWS, n))
        obs = np.empty((9, n), dtype=np.float32)
        flags = np.empty((3, n), dtype=np.uint8)
        single = ()
        if n == 1:
            single = (obs[:, 0], f[OUT_X:OUT_X + 4, 0], f[OUT_XREF:OUT_XREF + 4, 0], f[OUT_E:OUT_E + 4, 0],
                      f[OUT_U:OUT_U + 2, 0], f[OUT_D:OUT_D + 2, 0])
        return cls(
            f, obs, flags, f[OUT_T], f[OUT_X:OUT_X + 4], f[OUT_XREF:OUT_XREF + 4], f[OUT_E:OUT_E + 4],
            f[OUT_U:OUT_U + 2], f[OUT_D:OUT_D + 2], f[OUT_REWARD], flags[0].view(np.bool_), flags[1].view(np.bool_),
            flags[2], single,
        )


class EnvOut(NamedTuple):
    """What :func:`env_step` returns for one env (scalars; rows of arrays in the numpy executor)."""

    x: tuple  # state after the step (x1..x4)
    e: tuple  # tracking error x - x_ref after the step
    obs_e: tuple  # the observed errors (clipped where the bound is broken, or with noise)
    u: tuple  # the physical control applied (0 for a held env)
    d: tuple  # the disturbance at the step's start
    a_prev: tuple  # the clipped action (kept as the next step's a_prev)
    reward: float
    terminated: bool
    truncated: bool
    why: int  # 0, 1 (error_bound), 2 (non_finite): REASONS


# -- the equations (floats, arrays, compiled alike) -------------------------------------------------
@jitable
def zoh_update(x, u, hc, m):
    """One exact zero-order-hold period given the disturbance moments of the period.

    :param x: ``(x1, x2, x3, x4)`` at the start of the period (floats or broadcastable arrays).
    :param u: ``(u1, u2)`` held over the period.
    :param hc: ``(h, h^2/2, h^3/3)``.
    :param m: the moments ``(I1, I2, J1, J2, K1, K2, P)`` (:func:`chained_env.dynamics.zoh_moments`).
    :return: ``(x1, x2, x3, x4)`` at the end; bitwise the same for floats and arrays.
    """
    x1, x2, x3, x4 = x
    u1, u2 = u
    h, h2_2, h3_3 = hc
    i1, i2, j1, j2, k1, k2, p = m
    x3_new = x3 + (x4 * x2 * h + (x4 * u1 + x2 * u2) * h2_2 + u1 * u2 * h3_3) + (
        x2 * j2 + x4 * j1 + u1 * k2 + u2 * k1 + p
    )
    return x1 + x2 * h + u1 * h2_2 + j1, x2 + u1 * h + i1, x3_new, x4 + u2 * h + i2


@jitable
def error_terms(ae, scales):
    """``sum_s ae / (ae + s)`` for ``ae = |e_i|``, in the order of ``scales``.

    With four scales (the default) over one common denominator: one division instead of four. All
    terms are positive, so nothing cancels (a few ulps from the four-division sum), and no overflow
    for ``ae <= e_max <= 1e30``. Scales are read by index (numba types a tuple unpacking for the
    real length even in a branch that does not run).
    """
    if len(scales) == 4:
        k = len(scales) - 4
        s0, s1, s2, s3 = scales[k], scales[k + 1], scales[k + 2], scales[k + 3]
        b0, b1, b2, b3 = ae + s0, ae + s1, ae + s2, ae + s3
        b01, b23 = b0 * b1, b2 * b3
        return ae * ((b0 + b1) * b23 + (b2 + b3) * b01) / (b01 * b23)
    f = ae / (ae + scales[0])
    for i in range(1, len(scales)):
        f = f + ae / (ae + scales[i])
    return f


@jitable
def cost(f, r, da, w):
    """The per-step cost from the error terms ``f (4)``, the ratios ``r = u/u_max (2)``, the action
    changes ``da (2)`` and the folded weights ``w = (w_e (4), w_u, w_r)``."""
    w_e, w_u, w_r = w
    c = f[0] * w_e[0] + f[1] * w_e[1] + f[2] * w_e[2] + f[3] * w_e[3] + (r[0] * r[0] + r[1] * r[1]) * w_u
    # No branch on w_r (a branch stops the loop over envs from vectorising): with w_r = 0 this adds
    # +0.0 to c >= 0, which changes no bit (da is finite: clipped actions).
    return c + (da[0] * da[0] + da[1] * da[1]) * w_r


@jitable
def clip_observed(v, lo, hi):
    """An observed error: NaN to ``hi``, then clipped into ``[lo, hi]`` (two-way choices only)."""
    v = where(v != v, hi, v)
    v = where(v < lo, lo, v)
    return where(v > hi, hi, v)


@jitable
def _sin_cos(T, s, idx, blk, j, ns2):
    """``(sin, cos)`` of ``theta = w t0 + phase`` of sinusoid ``j`` (channel-major) from the gathered
    table ``T[s]`` at column(s) ``idx[0]`` and the coefficients of env(s) ``idx[1]`` (state-block
    rows from 6, :class:`State`)."""
    col, gi = idx
    sv, cv = T[s, j, col], T[s, ns2 + j, col]
    cp, sp = blk[6 + j, gi], blk[6 + ns2 + j, gi]
    return sv * cp + cv * sp, cv * cp - sv * sp


@jitable
def _counts(c):
    """``(mode, S, ns)``: compile-time constants in a static compiled record, else the fields."""
    mode = len(c.tag_mode) - 1 if len(c.tag_mode) else c.mode
    S = len(c.tag_S) if len(c.tag_S) else c.S
    ns = len(c.tag_ns) if len(c.tag_ns) else c.ns
    return mode, S, ns


@jitable(inline=True)
def moments(c, tabs, T, s, idx, blk):
    """The moments ``I1, J1, K1, d1, I2, J2, K2, d2, P`` of sub-period ``s`` from the gathered table
    ``T (S, C, m)`` at column(s) ``idx[0]``, for env(s) ``idx[1]`` of the state block ``blk``: a fixed
    table as it is, a sum of sines recombined from ``sin, cos`` of ``w t0`` and the env's
    ``cos p, sin p`` (the same operations, in the same order, as the coefficients were derived
    with). (Arrays are passed as arguments, never in tuples or as views: in compiled code either
    costs reference counting in the loop, which stops it from vectorising.)"""
    col = idx[0]
    mode, S, ns = _counts(c)
    if mode == 0:
        return (T[s, 0, col], T[s, 1, col], T[s, 2, col], T[s, 3, col], T[s, 4, col], T[s, 5, col], T[s, 6, col],
                T[s, 7, col], T[s, 8, col])
    ns2 = 2 * ns
    oa, ob, oq = c.off_alpha, c.off_beta, c.off_Q
    sa, ca = _sin_cos(T, s, idx, blk, 0, ns2)
    i1 = sa * tabs[oa + 0] + ca * tabs[ob + 0]
    j1 = sa * tabs[oa + 1] + ca * tabs[ob + 1]
    k1 = sa * tabs[oa + 2] + ca * tabs[ob + 2]
    d1 = sa * tabs[oa + 3] + ca * tabs[ob + 3]
    sb, cb = _sin_cos(T, s, idx, blk, ns, ns2)
    o2 = ns * 4  # channel 2's coefficients
    i2 = sb * tabs[oa + o2] + cb * tabs[ob + o2]
    j2 = sb * tabs[oa + o2 + 1] + cb * tabs[ob + o2 + 1]
    k2 = sb * tabs[oa + o2 + 2] + cb * tabs[ob + o2 + 2]
    d2 = sb * tabs[oa + o2 + 3] + cb * tabs[ob + o2 + 3]
    p = sa * (sb * tabs[oq] + cb * tabs[oq + 1]) + ca * (sb * tabs[oq + 2] + cb * tabs[oq + 3])
    for q in range(1, ns):
        sa, ca = _sin_cos(T, s, idx, blk, q, ns2)
        sb, cb = _sin_cos(T, s, idx, blk, ns + q, ns2)
        a1, a2 = oa + q * 4, oa + o2 + q * 4
        b1, b2 = ob + q * 4, ob + o2 + q * 4
        i1 = i1 + sa * tabs[a1] + ca * tabs[b1]
        j1 = j1 + sa * tabs[a1 + 1] + ca * tabs[b1 + 1]
        k1 = k1 + sa * tabs[a1 + 2] + ca * tabs[b1 + 2]
        d1 = d1 + sa * tabs[a1 + 3] + ca * tabs[b1 + 3]
        i2 = i2 + sb * tabs[a2] + cb * tabs[b2]
        j2 = j2 + sb * tabs[a2 + 1] + cb * tabs[b2 + 1]
        k2 = k2 + sb * tabs[a2 + 2] + cb * tabs[b2 + 2]
        d2 = d2 + sb * tabs[a2 + 3] + cb * tabs[b2 + 3]
    if ns > 1:  # P's double sum, q outer and r inner (the (0, 0) term is above)
        p0 = p
        for q in range(ns):
            sa, ca = _sin_cos(T, s, idx, blk, q, ns2)
            for r in range(ns):
                if q == 0 and r == 0:
                    p = p0
                    continue
                sb, cb = _sin_cos(T, s, idx, blk, ns + r, ns2)
                o = oq + (q * ns + r) * 4
                p = p + (sa * (sb * tabs[o] + cb * tabs[o + 1]) + ca * (sb * tabs[o + 2] + cb * tabs[o + 3]))
    return i1, j1, k1, d1, i2, j2, k2, d2, p


@jitable
def clip_action(a):
    """The normalised action clipped into [-1, 1] (finite inputs)."""
    a1, a2 = a
    a1 = where(a1 < -1.0, -1.0, a1)
    a1 = where(a1 > 1.0, 1.0, a1)
    a2 = where(a2 < -1.0, -1.0, a2)
    a2 = where(a2 > 1.0, 1.0, a2)
    return a1, a2


@jitable(inline=True)
def advance(c, tabs, T, idx, blk, x, u):
    """``(x (4), d (2))``: the state after one control period with ``u`` held (exact zero-order hold
    over the substeps, the moments from the gathered table ``T``, see :func:`moments`) and the
    disturbance at the period's start."""
    mode, S, ns = _counts(c)
    hc = (c.h, c.h2_2, c.h3_3)
    d1 = d2 = 0.0 * x[0]
    for s in range(S):
        i1, j1, k1, dj1, i2, j2, k2, dj2, p = moments(c, tabs, T, s, idx, blk)
        if s == 0:
            d1, d2 = dj1, dj2
        x = zoh_update(x, u, hc, (i1, i2, j1, j2, k1, k2, p))
    return x, (d1, d2)


@jitable(inline=True)
def finish(c, x, y, d, act, xr, kn, go, noise):
    """Everything of a step after the plant: one env's (or rows') :class:`EnvOut`.

    :param x: the state before the step; ``y`` after it (kept only where ``go``: a held env, just
        reset, reports its reset observation, reward 0, no flags, ``u = 0``).
    :param d: the disturbance at the step's start.
    :param act: ``(a, a_prev, u)``: the clipped action, the previous one, the control ``u_max a``.
    :param xr: ``x_ref`` at the new step count ``kn``.
    :param noise: ``(noisy, z)``: whether observation noise ``z (4)`` is added to the observed errors.

    The error bound: terminated where some ``|e_i| > e_max`` (or NaN). Ending never pays: a
    terminated step costs 1 for itself and for every step left to the horizon. The observed errors
    are ``e`` where the bound holds (and no noise), else ``e + z`` with NaN to the upper bound and
    clipped into the observation box (``z = 0`` without noise: ``e + 0`` differs from ``e`` only for
    ``e = -0``, which is within the bound).
    """
    a, ap, u = act
    x1 = where(go, y[0], x[0])
    x2 = where(go, y[1], x[1])
    x3 = where(go, y[2], x[2])
    x4 = where(go, y[3], x[3])
    e1, e2, e3, e4 = x1 - xr[0], x2 - xr[1], x3 - xr[2], x4 - xr[3]
    ae1, ae2, ae3, ae4 = abs(e1), abs(e2), abs(e3), abs(e4)
    e_max = c.e_max
    ok = (ae1 <= e_max) & (ae2 <= e_max) & (ae3 <= e_max) & (ae4 <= e_max)
    f = (error_terms(ae1, c.scales), error_terms(ae2, c.scales), error_terms(ae3, c.scales), error_terms(ae4, c.scales))
    rew = -cost(f, a, (a[0] - ap[0], a[1] - ap[1]), (c.w_e, c.w_u, c.w_r))
    rew = where(ok, rew, -(1.0 + c.n_steps - kn))
    # (``ok ^ True`` is "not ok" and ``v - v == 0`` "v is finite" alike for Python bools and floats,
    # arrays and compiled scalars: no numpy call on a float in the one-env path, model.step_one)
    term = go & (ok ^ True)
    trunc = go & ok & (kn >= c.n_steps)
    finite = (x1 - x1 == 0.0) & (x2 - x2 == 0.0) & (x3 - x3 == 0.0) & (x4 - x4 == 0.0)
    why = where(term, where(finite, 1, 2), 0)
    lo, hi = c.e_lo, c.e_hi
    noisy, z = noise
    c1, c2 = clip_observed(e1 + z[0], lo, hi), clip_observed(e2 + z[1], lo, hi)
    c3, c4 = clip_observed(e3 + z[2], lo, hi), clip_observed(e4 + z[3], lo, hi)
    o1, o2 = where(noisy, c1, where(ok, e1, c1)), where(noisy, c2, where(ok, e2, c2))
    o3, o4 = where(noisy, c3, where(ok, e3, c3)), where(noisy, c4, where(ok, e4, c4))
    return EnvOut(
        (x1, x2, x3, x4), (e1, e2, e3, e4), (o1, o2, o3, o4),
        (where(go, u[0], 0.0), where(go, u[1], 0.0)), d,
        (where(go, a[0], ap[0]), where(go, a[1], ap[1])),
        where(go, rew, 0.0), term, trunc, why,
    )


@jitable(inline=True)
def env_step(c, tabs, T, blk, idx, x, act, ref, go, noise):
    """One env's step (the model): clip the action, advance the plant (:func:`advance`), then
    :func:`finish`. ``T, blk, idx``: its gathered tables and state block (:func:`moments`);
    ``act = (a, a_prev)``: the action and the previous clipped one; ``ref = (x_ref, kn)``: the
    reference at the new step count ``kn``; see :func:`finish` for the rest. Returns an
    :class:`EnvOut`."""
    a, ap = act
    xr, kn = ref
    a = clip_action(a)
    u = (a[0] * c.u_max[0], a[1] * c.u_max[1])
    y, d = advance(c, tabs, T, idx, blk, x, u)
    return finish(c, x, y, d, (a, ap, u), xr, kn, go, noise)


# -- executor 1: numpy over rows ---------------------------------------------------------------------
NO_NOISE = (False, (0.0, 0.0, 0.0, 0.0))  # finish's noise argument without noise

def gather_rows(c: Consts, tabs: np.ndarray, k0: np.ndarray, kn: np.ndarray):
    """``(T (S, C, m), R (9, m))``: the disturbance-table rows each env ``i`` (of all ``m``, in order)
    reads at its own step count ``k0[i]`` (from its own table where there is one per env) and the
    reference rows at ``kn`` (all inside the tables)."""
    S, C = c.S, c.C
    r = k0[None, :] * S + np.arange(S)[:, None]  # (S, m)
    if c.env_T:
        r = r + (np.arange(k0.shape[0]) * (c.env_T // C))[None, :]  # (env i's table: env_T / C rows on)
    T = tabs[c.off_T + r[:, None, :] * C + np.arange(C)[None, :, None]]
    R = tabs[c.off_R + kn[None, :] * 9 + np.arange(9)[:, None]]
    return T, R


def store_rows(st: State, out: Out, res: EnvOut, i) -> None:
    """Write one :class:`EnvOut` into the state and the output record at env(s) ``i``."""
    for j in range(4):
        st.X[j, i] = res.x[j]
        out.x[j, i] = res.x[j]
        out.e[j, i] = res.e[j]
        out.obs[j, i] = res.obs_e[j]
    for j in range(2):
        st.A_prev[j, i] = res.a_prev[j]
        out.u[j, i] = res.u[j]
        out.d[j, i] = res.d[j]
    out.reward[i] = res.reward
    out.terminated[i] = res.terminated
    out.truncated[i] = res.truncated
    out.why[i] = res.why


def step_rows(c: Consts, tabs: np.ndarray, st: State, A: np.ndarray, active, out: Out, noise=NO_NOISE) -> None:
    """The numpy executor: :func:`env_step` once on the rows of all envs (tables gathered with numpy).

    ``A (2, n)``: the validated, clipped actions; ``active``: ``None`` or a bool array (held envs
    where false); ``noise``: as :func:`finish` takes it. Writes the state in place and ``out``; all
    step counts must stay inside the tables.
    """
    go = True if active is None else active
    k0 = st.K
    kn = k0 + 1 if active is None else k0 + active
    T, R = gather_rows(c, tabs, k0, kn)
    out.t[:] = kn * c.dt
    out.x_ref[:] = R[:4]
    out.obs[4:] = R[4:]
    x = (st.X[0], st.X[1], st.X[2], st.X[3])
    ap = (st.A_prev[0], st.A_prev[1])
    with np.errstate(all="ignore"):
        act = ((A[0], A[1]), ap)
        res = env_step(c, tabs, T, st.block, (slice(None), slice(None)), x, act, ((R[0], R[1], R[2], R[3]), kn), go, noise)
    st.K[:] = kn
    store_rows(st, out, res, slice(None))


def step_one(c: Consts, tabs: list, st: State, a: tuple, go: bool, out: Out, noise=NO_NOISE) -> None:
    """The numpy executor for one env: :func:`env_step` once on Python floats (the one-env numpy
    path: a step on 1-element arrays costs a numpy call per operation, about 15x more).

    ``tabs``: the flat tables as a list (``tabs.tolist()``); ``a``: the validated, clipped action
    ``(a1, a2)``; ``go``: false for a held env (just reset: it reports its reset observation);
    ``noise``: as :func:`finish` takes it, with floats. The gathered table rows and the
    coefficient rows are dicts keyed like the arrays they stand for (``T[s, ch, 0]``,
    ``block[r, 0]``), so :func:`moments` reads them unchanged. The same IEEE operations in the same
    order as on arrays: the numbers are bitwise those of :func:`step_rows` (tests/test_fused.py)."""
    S, C = c.S, c.C
    k0 = int(st.K[0])
    kn = k0 + 1 if go else k0
    base = c.off_T + k0 * S * C
    T = {(s, ch, 0): tabs[base + s * C + ch] for s in range(S) for ch in range(C)}
    blk = {(6 + m, 0): v for m, v in enumerate(st.block[6:, 0].tolist())}
    rb = c.off_R + kn * 9
    R = tabs[rb:rb + 9]
    x = tuple(st.X[:, 0].tolist())
    ap = tuple(st.A_prev[:, 0].tolist())
    res = env_step(c, tabs, T, blk, (0, 0), x, (a, ap), ((R[0], R[1], R[2], R[3]), kn), go, noise)
    out.t[0] = kn * c.dt
    out.x_ref[:, 0] = R[:4]
    out.obs[4:, 0] = R[4:]
    st.K[0] = kn
    store_rows(st, out, res, 0)


# -- executor 2: numba, one loop over the envs --------------------------------------------------------
def _arith_py(c, tabs, Tg, block, inputs, rows):
    """The arithmetic loop of :func:`_step_envs_py`: :func:`env_step` for every env.

    ``inputs = (x_ref rows (4), k, action, active)`` are only read, as are ``Tg`` (the gathered
    tables) and ``block`` (for the sum-of-sines coefficient rows, from 6); ``rows`` holds, each as
    its own 1-d array, every row written (or read and written): ``x (4), a_prev (2)`` of the state,
    then the outputs ``x, e, obs_e (4 each), u, d (2 each)``, reward, terminated, truncated, reason.

    Why a function of its own: compiled with every array argument marked ``noalias``, separate row
    arrays tell LLVM that no row overlaps another (rows of one 2-d block would need a run-time
    overlap check for every pair, more than LLVM's limit: the loop stayed scalar), and without
    reference counting (``_nrt=False``; nothing here allocates), no call to NRT is left in the loop
    for the vectoriser to give up on. The loop then runs 4 envs per AVX2 instruction.
    """
    X1, X2, X3, X4, A1, A2, FX1, FX2, FX3, FX4, E1, E2, E3, E4, O1, O2, O3, O4, U1, U2, D1, D2, R, TE, TR, WH = rows
    (R1, R2, R3, R4), k, action, active = inputs
    for v in range(np.uint64(k.shape[0])):  # (unsigned index: no wraparound to analyse)
        x = (X1[v], X2[v], X3[v], X4[v])
        a1, a2 = np.float64(action[2 * v]), np.float64(action[2 * v + 1])  # (float32 or float64 actions)
        act = ((a1, a2), (A1[v], A2[v]))
        res = env_step(c, tabs, Tg, block, (v, v), x, act, ((R1[v], R2[v], R3[v], R4[v]), k[v]), active[v] != 0, NO_NOISE)
        # (tuple entries by constant indices: a loop index into a tuple compiles to a switch)
        x1, x2, x3, x4 = res.x
        X1[v], X2[v], X3[v], X4[v] = x1, x2, x3, x4
        FX1[v], FX2[v], FX3[v], FX4[v] = x1, x2, x3, x4
        E1[v], E2[v], E3[v], E4[v] = res.e
        O1[v], O2[v], O3[v], O4[v] = res.obs_e
        A1[v], A2[v] = res.a_prev
        U1[v], U2[v] = res.u
        D1[v], D2[v] = res.d
        R[v] = res.reward
        TE[v] = res.terminated
        TR[v] = res.truncated
        WH[v] = res.why


def _step_envs_py(cst, tabs, block, ints, action, active, f, obs, flags, Tg):
    """The compiled executor: one step of every env (callable as plain Python for debugging).

    ``cst``: the :func:`consts_record`; ``block, ints``: the :class:`State` blocks (written in
    place); ``action (2 n)`` float64 or float32 (read as float64: exact), env-major; ``active (n)``
    uint8 (0: held); ``f, obs, flags``: the :class:`Out` blocks; ``Tg (S, C, n)`` scratch.
    Returns ``(bad_actions, n_term, k_max, n_done)``; with ``bad_actions`` (non-finite entries)
    nothing is written. ``ints[1, :n_done]`` are the envs whose episode ended, ``ints[2, :n_term]``
    those of them that terminated.

    Shaped for LLVM's loop vectoriser: the constants are unpacked into values first
    (:func:`unpack_consts`); the gathers at each env's own step count run in a loop of their own
    (unsigned indices: no negative-index wraparound code);
    the arithmetic loop (:func:`_arith_py`, a function of its own for its ``noalias`` row
    arguments) reads and writes only entries indexed by the env, and every choice in it is a
    two-way one (selects, not branches); with the counts static in ``cst``'s type
    (:func:`consts_record`) its inner loops unroll away. Lanes do the same IEEE operations, so the
    numbers equal the numpy executor's bitwise. Compiled without reference counting
    (``_nrt=False``): it only indexes and slices the arrays it is given.
    """
    c = unpack_consts(cst[0])
    n = block.shape[1]
    mode, S, ns = _counts(c)
    C = 9 if mode == 0 else 4 * ns
    bad = 0
    for i in range(2 * n):
        bad += action[i] - action[i] != 0.0  # (not finite: NaN or inf)
    if bad:
        return bad, 0, 0, 0
    k_max = 0
    dt, off_T, off_R, env_T = c.dt, c.off_T, c.off_R, c.env_T
    for i in range(n):  # the gathers (unsigned indices: all inside the tables, no wraparound)
        k0 = ints[0, i]
        kn = k0 + (active[i] != 0)
        for s in range(S):
            base = np.uint64(off_T + i * env_T + (k0 * S + s) * C)
            for ch in range(C):
                Tg[s, ch, i] = tabs[base + np.uint64(ch)]
        rb = np.uint64(off_R + kn * 9)
        for m in range(4):
            f[OUT_XREF + m, i] = tabs[rb + np.uint64(m)]
        for m in range(5):
            obs[4 + m, i] = tabs[rb + np.uint64(4 + m)]
        f[OUT_T, i] = kn * dt
        ints[0, i] = kn
        k_max = max(k_max, kn)
    ended = 0
    rows = (  # every row the arithmetic writes (or reads and writes) as its own array
        block[0], block[1], block[2], block[3], block[4], block[5],
        f[OUT_X], f[OUT_X + 1], f[OUT_X + 2], f[OUT_X + 3], f[OUT_E], f[OUT_E + 1], f[OUT_E + 2], f[OUT_E + 3],
        obs[0], obs[1], obs[2], obs[3], f[OUT_U], f[OUT_U + 1], f[OUT_D], f[OUT_D + 1], f[OUT_REWARD],
        flags[0], flags[1], flags[2],
    )
    xr = (f[OUT_XREF], f[OUT_XREF + 1], f[OUT_XREF + 2], f[OUT_XREF + 3])
    step_arith(c, tabs, Tg, block, (xr, ints[0], action, active), rows)
    n_done = 0
    for i in range(n):  # the envs whose episode ended, in order, and those that terminated
        if flags[0, i] | flags[1, i]:
            ints[1, n_done] = i
            n_done += 1
            if flags[0, i]:
                ints[2, ended] = i
                ended += 1
    return bad, ended, k_max, n_done


def _reset_envs_py(addrs, rows, draw, start, block, ints, phase, fns):
    """The random resets of the envs ``rows``, each from its own PCG64 state ``addrs[j]``
    (:mod:`chained_env._rng`, the same stream as the generator's Python calls): ``z =
    standard_normal(4)``, then ``random(1 + n_ph)``: the radius ``r = exp(lo + span u0)`` and the
    phases ``2 pi u``. Writes ``x0 = x0_ref + r (z / |z|) scale`` (``|z|^2`` summed left to right),
    ``k = 0``, ``a_prev = 0``, the phases and their ``cos``/``sin`` (the C library's ``exp``, ``cos``,
    ``sin``, as the numpy path calls them, :func:`libm`). ``draw = (lo, span, n_ph)``, ``start =
    (x0_ref (4), scale (4))``, ``fns``: :data:`chained_env._rng.FUNCTIONS`. The states are
    prefetched first, all of them (a reset's state was last touched an episode ago), so their cache
    misses overlap."""
    lo, span, n_ph = draw
    x0_ref, scale = start
    ns = max(n_ph // 2, 1)
    _prefetch_states(addrs)
    for j in range(rows.shape[0]):
        st, i = addrs[j], rows[j]
        z0, z1, z2, z3 = _normal(st, fns), _normal(st, fns), _normal(st, fns), _normal(st, fns)
        rad = math.exp(lo + span * _next_double(fns[1], st))
        norm = np.sqrt(sq_norm4(z0, z1, z2, z3))
        block[0, i] = start_state(x0_ref[0], z0, norm, rad, scale[0])
        block[1, i] = start_state(x0_ref[1], z1, norm, rad, scale[1])
        block[2, i] = start_state(x0_ref[2], z2, norm, rad, scale[2])
        block[3, i] = start_state(x0_ref[3], z3, norm, rad, scale[3])
        ints[0, i] = 0
        block[4, i] = 0.0
        block[5, i] = 0.0
        for q in range(n_ph):
            p = _TWO_PI * _next_double(fns[1], st)
            phase[i, q // ns, q % ns] = p
            block[6 + q, i] = math.cos(p)
            block[6 + n_ph + q, i] = math.sin(p)


def libm(fn, x):
    """``fn`` (``math.exp``, ``math.cos``, ``math.sin``) on a float or on every entry of an array:
    the C library's functions, which compiled code calls too (:func:`_reset_envs_py`), so the two
    executors' resets agree bitwise on every machine (numpy's own SIMD versions, in its AVX-512
    builds, may round differently)."""
    if isinstance(x, float):
        return fn(x)
    x = np.asarray(x, dtype=np.float64)
    return np.fromiter(map(fn, x.ravel().tolist()), dtype=np.float64, count=x.size).reshape(x.shape)


@jitable
def sq_norm4(z0, z1, z2, z3):
    """``|z|^2`` of a 4-vector, summed left to right (floats or arrays). Not ``z.dot(z)``: BLAS may
    fuse or reorder it, which would make the initial states depend on the machine's BLAS."""
    return ((z0 * z0 + z1 * z1) + z2 * z2) + z3 * z3


@jitable
def start_state(x0_ref, z, norm, r, scale):
    """Random initial state ``x0_ref + r (z / |z|) e0_scale``: floats or broadcastable arrays."""
    return x0_ref + r * (z / norm) * scale


if AVAILABLE:
    step_arith = compiled(_arith_py, cache=True, _nrt=False, **noalias_options())
    step_envs = compiled(_step_envs_py, cache=True, _nrt=False, **noalias_options())
    reset_envs = compiled(_reset_envs_py, cache=True)
else:  # pragma: no cover
    step_arith = step_envs = reset_envs = None
