"""The paper's fixed-time law, discretised implicitly: an expert that survives sampling.

Same continuous-time law as :class:`baselines.fixed_time.FixedTimeExpert` (Theorem 1, corrected;
symbols and equation numbers as there: errors ``e = x - x_ref`` (10), ``Sigma1 = (e1, e2)``,
``Sigma2 = (e3, zeta4)`` with ``zeta4 = e4 x2_ref`` (19)-(20), surfaces (14), ``Ts``, ``T`` (15)),

    s(a, b) = b + sig( sig(b)^2 + alpha1 a + beta1 sig(a)^3 )^(1/2)
    s' = -sig(alpha2 s + beta2 sig(s)^3)^(1/2) - 2 K Sign(s),   K = (alpha1 + 3 beta1 a^2)/2 + k

(``k1 = d1max`` for Sigma1, ``k2 = d2max |x2_ref|`` for Sigma2; the factor 2 is ``ds/db = 2`` on
the surface), but the set-valued ``Sign`` and the high-degree terms are evaluated at the *end*
of the control period instead of its start (implicit Euler, Acary & Brogliato 2010; Polyakov,
Efimov & Brogliato 2019). Scheme "I3" of ``IMPLICIT.md``, per control period ``[t, t + dt]``:

1. Exact one-step prediction of the errors with the input held, ``w = u + d_hat``, in error form
   (``R`` are the reference's increments over the period, from the known reference object)::

       e1+ = e1 + e2 dt + w1 dt^2/2 - J1                 J1 = R1 - x2_ref dt
       e2+ = e2 + w1 dt - R2
       e3+ = e3 + (e4 x2 + x4_ref e2) dt + (x4 w1 + x2 w2) dt^2/2 + w1 w2 dt^3/3 - J3
                                                         J3 = R3 - x4_ref x2_ref dt
       e4+ = e4 + w2 dt - R4

2. Both subsystems are then affine in their input: ``a = A + rho b`` with
   Sigma1: ``(a, b) = (e1+, e2+)``, ``rho = dt/2``;
   Sigma2: ``(a, b) = (e3+, e4+ x2_ref+)``, ``rho = max(0, (x2 dt/2 + w1 dt^2/3) / x2_ref+)``.
3. Target ``sigma = s+`` by one implicit-Euler step of the s-dynamics above
   (:func:`implicit_sign_target`): ``sigma = 0`` if ``|s| <= 2 K dt``, else ``sign(s) y`` with
   ``y + dt sqrt(alpha2 y + beta2 y^3) = |s| - 2 K dt``.
4. ``b`` solves ``s(A + rho b, b) = sigma`` (:func:`solve_surface`), i.e. the strictly increasing
   ``G(b) = b|b| + (b - sigma)|b - sigma| + alpha1 a + beta1 a^3 = 0``; then
   ``u1 = (b1 - e2 + R2)/dt - d1_hat`` and ``u2 = (b2/x2_ref+ - e4 + R4)/dt - d2_hat``.
   Sigma1 is solved first; Sigma2's prediction uses the (clipped) u1. Before ``Ts`` the first
   stage (``first_stage``): ``"cancel"`` (default) ``u2 = u2_first - d2_hat``; ``"literal"``
   ``u2 = u2_first`` (``u2_ref`` by default), as in the paper and the explicit law (the default
   before issue 13: slow in-bound disturbances drive e3 past the env's bound before Ts);
   ``"closed"`` Sigma2's law from t = 0 (diverges at large initial errors).
5. Optional one-step disturbance estimate (``estimate=True``): the previous period's mean
   disturbance read from the measured velocities,
   ``m1 = (x2_k - x2_{k-1} - u1_{k-1} dt)/dt``, ``m2`` likewise from x4 and u2, each clipped to its
   declared bound. Sigma1 uses ``d1_hat = m1``; Sigma2 uses ``d2_hat = 2 m2_k - m2_{k-1}``
   (``extrapolate_d2=True``: the disturbance in zeta4 coordinates, ``d2 x2_ref``, grows with the
   reference speed, and the plain mean lags it), clipped to ``d2max``.
6. Under measurement noise (``observer="kalman"``, chosen by ``"auto"`` when the declared
   ``obs_noise`` is not zero) the one-step estimate, which differentiates the noise, is replaced
   by a steady-state Kalman filter on the exact sampled model in error coordinates, with the
   disturbance and its rate as states (:func:`_kalman_gains`): the law then acts on the filtered
   errors and ``d_hat = d + d' dt/2``. The a priori state is the memory (:data:`KALMAN_FIELDS`).

The saturation ``|u_i| <= u_max_i`` is part of the solve (``saturation_aware=True``): ``G`` is
monotone, so clipping ``u1`` gives the reachable ``s1+`` closest to its target, and Sigma2 and the
estimate use the control actually applied. The memory (for the estimate) travels through
``predict``'s ``state`` and ``episode_start`` as in SB3's recurrent policies: one float64 row per
env, laid out as :data:`MEMORY_FIELDS`; ``None`` or ``episode_start[i]`` resets it.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import warnings
from typing import Any, NamedTuple

import numpy as np

from chained_env.jit import AVAILABLE, compiled, jitable, noalias_options, prange, resolve_backend
from chained_env.references import Reference

from .fixed_time import PAPER_GAINS, FixedTimeBase, Observation, observation_record
from .policy import EnvFacts, check_actions_finite, check_episode_start, unpack_obs
from .step_tables import StepTables

__all__ = [
    "DEFAULT_FIRST_STAGE", "FIRST_STAGES", "KALMAN_FIELDS", "LEGACY_OPTIONS", "MEMORY_FIELDS", "OBSERVERS",
    "PARALLEL_MIN_ROWS", "ImplicitConstants", "ImplicitFixedTimeExpert", "KalmanState", "Period", "implicit_sign_target",
    "solve_surface", "surface_exact", "thread_count",
]

#: ``u2`` before ``Ts``: ``"literal"`` (the paper: ``u2_first``, open loop), ``"cancel"`` (``u2_first``
#: minus the estimated disturbance, open loop), ``"closed"`` (Sigma2's implicit law from t = 0).
FIRST_STAGES = ("literal", "cancel", "closed")
#: The default first stage (issue 13: the literal one is terminated by in-bound slow disturbances).
DEFAULT_FIRST_STAGE = "cancel"
#: The disturbance estimators: ``"one_step"`` (the previous period's mean, read from the measured
#: velocities), ``"kalman"`` (:func:`_kalman_gains`), ``"auto"`` (Kalman when the declared
#: ``obs_noise`` is not zero, else one-step).
OBSERVERS = ("auto", "one_step", "kalman")
#: The options that rebuild the expert as it was before issue 13 (the shipped residual models were
#: trained on it): the paper's literal first stage, the one-step estimate whatever the noise.
LEGACY_OPTIONS = {"first_stage": "literal", "observer": "one_step"}
#: The Kalman observer's default bandwidth (rad/s): the disturbance model's jerk is ``dmax w^2``.
OBSERVER_BANDWIDTH = 12.0

#: Columns of the memory row: samples seen (0, 1, 2 = capped), previous plant x2 and x4, the
#: control applied over the previous period, and the previous (clipped) mean of d2.
MEMORY_FIELDS = ("n_seen", "x2", "x4", "u1", "u2", "m2")

#: Newton iterations of the two scalar solves, at most: a row stops once its step is at round-off,
#: and the loop once every row has (each row's result depends on its own iterates only).
TARGET_ITERS = 5
SURFACE_ITERS = 6


# -- records ---------------------------------------------------------------------------------------------
# The law below is written once, on these records, with operations that mean the same on float64
# arrays (the numpy executor: one entry per env, a column pass per operation), on floats, and on
# eight lanes of floats (the compiled executor: one loop over the envs, eight rows per pass, calling the
# same functions on :mod:`chained_env.lanes` values). Everything the compiled entry points call is
# in this package or the JIT toolkit (chained_env.jit, chained_env.lanes), which is what their
# on-disk cache is keyed on (:func:`chained_env.jit.sources_stamp`). The numpy executor makes its
# observation record with :func:`baselines.fixed_time.observation_record`.
class ImplicitConstants(NamedTuple):
    """One expert's configuration, as the compiled law takes it (an argument, not a global)."""

    alpha1: float
    alpha2: float
    beta1: float
    beta2: float
    d1max: float
    d2max: float
    dt: float
    u1max: float
    u2max: float
    Ts: float
    u2_first: float  # used when not u2_first_is_ref
    u2_first_is_ref: bool
    closed: bool  # first_stage == "closed": Sigma2's law from t = 0
    cancel: bool  # first_stage == "cancel": u2_first - d2_hat before Ts
    estimate: bool
    kalman: bool
    extrapolate_d2: bool
    saturation_aware: bool


@jitable(inline=True)
def _constants_from(v) -> ImplicitConstants:
    """:class:`ImplicitConstants` from its fields as a float64 vector (how the compiled call takes it:
    numba types an array argument in C, a record of 18 fields in Python, which costs more than the
    scalar law itself)."""
    return ImplicitConstants(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11] != 0.0,
                             v[12] != 0.0, v[13] != 0.0, v[14] != 0.0, v[15] != 0.0, v[16] != 0.0, v[17] != 0.0)


class Period(NamedTuple):
    """The reference over one control period ``[t, t + dt]``: the (snapped) time, ``x2_ref``,
    ``x4_ref`` at t, the increments ``R2``, ``R4`` and the drift terms ``J1``, ``J3`` of the module
    docstring. Floats or arrays; one row of the ``(M, 7)`` table :meth:`ImplicitFixedTimeExpert._periods` makes."""

    t: Any
    x2r: Any
    x4r: Any
    R2: Any
    R4: Any
    J1: Any
    J3: Any


class KalmanState(NamedTuple):
    """The observer's state (:data:`KALMAN_FIELDS` without ``n_seen``), in error coordinates."""

    e1: Any
    e2: Any
    d1: Any
    d1_rate: Any
    e3: Any
    e4: Any
    d2: Any
    d2_rate: Any


# -- primitives: numpy on arrays, their scalar meaning in compiled code ------------------------------------
def _select(cond, a, b):
    """``a`` where ``cond`` else ``b``."""
    return np.where(cond, a, b)


def _clip(x, lo, hi):
    """``np.clip`` (compiled: ``minimum(maximum(x, lo), hi)`` on floats; NaN stays NaN)."""
    return np.clip(x, lo, hi)


def _any(mask):
    """Whether any entry is true (compiled: the flag itself)."""
    return bool(np.any(mask))


def _all(mask):
    """Whether every entry is true (compiled: the flag itself)."""
    return bool(np.all(mask))


#: glibc's cube root (sysdeps/ieee754/dbl-64/s_cbrt.c): a polynomial start, one Halley step, and
#: exact scalings by 2^(k/3); written out so that compiled code runs it inline (no libm call) and
#: both executors agree bitwise even where numpy's cbrt is another algorithm (SIMD builds, other libms).
_CBRT2 = 1.2599210498948731648
_SQR_CBRT2 = 1.5874010519681994748
_CBRT_FACTOR = np.array([1.0 / _SQR_CBRT2, 1.0 / _CBRT2, 1.0, _CBRT2, _SQR_CBRT2])


@jitable(inline=True)
def _cbrt_poly(xm):
    return (0.354895765043919860 + ((1.50819193781584896 + ((-2.11499494167371287 + ((2.44693122563534430 + (
        (-1.83469277483613086 + (0.784932344976639262 - 0.145263899385486377 * xm) * xm) * xm)) * xm)) * xm)) * xm))


def _cbrt_glibc(x):
    """glibc's ``cbrt`` on arrays, in numpy (exact ``frexp``/``ldexp``, the same operations in the same order)."""
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(all="ignore"):
        xm, xe = np.frexp(np.abs(x))
        u = _cbrt_poly(xm)
        t2 = u * u * u
        rem = np.fmod(xe, 3)  # C's xe % 3 and xe / 3 (truncating)
        ym = u * (t2 + 2.0 * xm) / (2.0 * t2 + xm) * _CBRT_FACTOR[2 + rem]
        y = np.ldexp(np.where(x > 0.0, ym, -ym), (xe - rem) // 3)
        return np.where(np.isfinite(x) & (x != 0.0), y, x + x)


def _probe_cbrt() -> bool:
    """Whether numpy's ``cbrt`` is glibc's here (then the numpy executor uses it: faster)."""
    x = np.random.default_rng(0).standard_normal(4096) * 10.0 ** np.linspace(-300, 300, 4096)
    x[:5] = (0.0, -0.0, np.inf, 5e-324, -1e-310)
    a, b = np.cbrt(x), _cbrt_glibc(x)
    return bool(np.all((a == b) & (np.signbit(a) == np.signbit(b))))


_NP_CBRT_IS_GLIBC = _probe_cbrt()


def _cbrt(x):
    """The cube root both executors use: glibc's algorithm (numpy's ``np.cbrt`` where the probe
    finds it equal, else :func:`_cbrt_glibc`; compiled: the inline version below)."""
    return np.cbrt(x) if _NP_CBRT_IS_GLIBC else _cbrt_glibc(x)


def _sqrt(x):
    """``np.sqrt`` (compiled: LLVM's sqrt intrinsic, correctly rounded like libm's, and vectorisable)."""
    return np.sqrt(x)


def _falses(x):
    """``False`` in the shape of ``x``."""
    return np.zeros(np.shape(x), dtype=bool)


def _zeros(x):
    """``0.0`` in the shape of ``x``."""
    return np.zeros(np.shape(x))


if AVAILABLE:
    from numba.extending import overload

    from chained_env import lanes as _L

    def _on_lanes(*ts):
        """Whether a compiled call runs on eight rows at once (:mod:`chained_env.lanes`), not on floats."""
        return any(isinstance(t, (_L.F64x8, _L.Mask8)) for t in ts)

    # each primitive: its meaning on one float, and on eight lanes
    overload(_select)(lambda cond, a, b: (lambda cond, a, b: _L.select(cond, a, b)) if _on_lanes(cond, a, b)
                      else (lambda cond, a, b: a if cond else b))
    overload(_clip)(lambda x, lo, hi: (lambda x, lo, hi: np.minimum(np.maximum(x, lo), hi)))
    overload(_any)(lambda mask: (lambda mask: _L.any_lane(mask)) if _on_lanes(mask) else (lambda mask: mask))
    overload(_all)(lambda mask: (lambda mask: _L.all_lanes(mask)) if _on_lanes(mask) else (lambda mask: mask))
    overload(_falses)(lambda x: (lambda x: _L.falses_like(x)) if _on_lanes(x) else (lambda x: False))
    overload(_zeros)(lambda x: (lambda x: _L.zeros_like(x)) if _on_lanes(x) else (lambda x: 0.0))

    from numba.core import types as _nbtypes
    from numba.extending import intrinsic

    @intrinsic
    def _bits(typingctx, x):
        """The IEEE bits of a float64, as int64 (compiled only)."""
        def codegen(context, builder, sig, args):
            return builder.bitcast(args[0], context.get_value_type(_nbtypes.int64))
        return _nbtypes.int64(_nbtypes.float64), codegen

    @intrinsic
    def _from_bits(typingctx, b):
        """The float64 with IEEE bits ``b`` (compiled only)."""
        def codegen(context, builder, sig, args):
            return builder.bitcast(args[0], context.get_value_type(_nbtypes.float64))
        return _nbtypes.float64(_nbtypes.int64), codegen

    @jitable(inline=True)
    def _cbrt_split(x):
        """:func:`chained_env.lanes.cbrt_split` on a float: ``(xm, f, scale, special)``."""
        a = np.abs(x)
        special = not (a > 0.0 and a < np.inf)
        sub = a < 2.2250738585072014e-308  # subnormal: scale by 2^54 first (frexp's normalisation)
        a = a * 18014398509481984.0 if sub else a
        bits = _bits(a)
        xe = ((bits >> 52) & 0x7FF) - 1022 - (54 if sub else 0)
        xm = _from_bits((bits & 0x000FFFFFFFFFFFFF) | (1022 << 52))
        aq = np.abs(xe) // 3
        q = aq if xe >= 0 else -aq  # C's truncating xe / 3, and xe % 3
        rem = xe - 3 * q
        f = _SQR_CBRT2 if rem == 2 else (_CBRT2 if rem == 1 else (1.0 if rem == 0 else (
            1.0 / _CBRT2 if rem == -1 else 1.0 / _SQR_CBRT2)))
        return xm, f, _from_bits((q + 1023) << 52), special  # 2^q exactly (no subnormal result)

    @jitable(inline=True)
    def _cbrt_from(x, parts):
        """glibc's cbrt from :func:`_cbrt_split`'s parts: the polynomial start, one Halley step, the
        exact scalings (a float, or eight lanes at once)."""
        xm, f, scale, special = parts
        u = _cbrt_poly(xm)
        t2 = u * u * u
        ym = u * (t2 + 2.0 * xm) / (2.0 * t2 + xm) * f
        return _select(special, x + x, _select(x > 0.0, ym, -ym) * scale)

    overload(_cbrt, jit_options={"forceinline": True})(
        lambda x: (lambda x: _cbrt_from(x, _L.cbrt_split(x))) if _on_lanes(x) else (lambda x: _cbrt_from(x, _cbrt_split(x))))

    @intrinsic
    def _sqrt_intr(typingctx, x):
        def codegen(context, builder, sig, args):
            fn = builder.module.declare_intrinsic("llvm.sqrt", [args[0].type])
            return builder.call(fn, args)
        return _nbtypes.float64(_nbtypes.float64), codegen

    overload(_sqrt)(lambda x: (lambda x: _sqrt_intr(x)) if isinstance(x, _nbtypes.Float) else (
        (lambda x: np.sqrt(x)) if _on_lanes(x) else None))


@jitable(inline=True)
def _period(P) -> Period:
    """:class:`Period` from ``P`` indexable by field: a row of the period table, or its transpose."""
    return Period(P[0], P[1], P[2], P[3], P[4], P[5], P[6])


# -- the two scalar problems -------------------------------------------------------------------------------
@jitable(inline=True)
def _sig_half(z):
    """``sig(z)^(1/2)`` with ``sqrt`` (correctly rounded: batched and single results agree)."""
    return np.sign(z) * _sqrt(np.abs(z))


@jitable(inline=True)
def surface_exact(a, b, alpha1: float, beta1: float):
    """``s(a, b)`` of eq. (14), signed, with only ``+ - * sqrt`` (bit-identical across batch sizes)."""
    return b + _sig_half(b * np.abs(b) + a * (alpha1 + beta1 * a * a))


@jitable(inline=True)
def _target_step(z, r, dt, alpha2, beta2):
    """One Newton step of :func:`implicit_sign_target` (arrays or floats)."""
    z2 = z * z
    z4b = beta2 * (z2 * z2)
    q = _sqrt(alpha2 + z4b)
    # F'(z) >= dt sqrt(alpha2) > 0: no guard needed; the max keeps z >= 0 under round-off.
    return np.maximum(z - (z2 + dt * z * q - r) / (2.0 * z + dt * (q + 2.0 * z4b / q)), 0.0)


@jitable(inline=True)
def _at_roundoff(new, old):
    """Whether an iterate moved by at most 4 ulps (Newton at round-off); arrays or floats."""
    return np.abs(new - old) <= 8.9e-16 * np.abs(old)


@jitable(inline=True)
def _target_iter(z, done, r, dt, alpha2, beta2):
    """One Newton step of :func:`implicit_sign_target` where not ``done``: ``(z, done)``."""
    z_next = _target_step(z, r, dt, alpha2, beta2)
    done = done | _at_roundoff(z_next, z)
    return _select(done, z, z_next), done


@jitable(inline=True)
def _target(s, K, dt, alpha2, beta2, iters):
    """:func:`implicit_sign_target` on arrays (numpy) or floats (compiled). A row stops once its
    Newton step is at round-off, and the loop once every row has: each row's result depends on its
    own iterates only, so batched, single and compiled results agree bitwise."""
    r = np.abs(s) - 2.0 * K * dt
    pos = r > 0.0
    r = _select(pos, r, 0.0)
    done = r <= 0.0  # not pos (r is 0 there, and positive elsewhere)
    if _all(done):  # no row to solve (near the surface): skip the start's cube root
        return _zeros(r)
    sa, sb = _sqrt(alpha2), _sqrt(beta2)
    # Newton's start: the smallest of three upper bounds (glibc's cbrt on both executors: _cbrt).
    z = np.minimum(np.minimum(_sqrt(r), r / (dt * sa)), _cbrt(r / (dt * sb)))
    # Six iterations written out, then a loop for more (the same steps either way).
    if iters > 0 and not _all(done):
        z, done = _target_iter(z, done, r, dt, alpha2, beta2)
    if iters > 1 and not _all(done):
        z, done = _target_iter(z, done, r, dt, alpha2, beta2)
    if iters > 2 and not _all(done):
        z, done = _target_iter(z, done, r, dt, alpha2, beta2)
    if iters > 3 and not _all(done):
        z, done = _target_iter(z, done, r, dt, alpha2, beta2)
    if iters > 4 and not _all(done):
        z, done = _target_iter(z, done, r, dt, alpha2, beta2)
    if iters > 5 and not _all(done):
        z, done = _target_iter(z, done, r, dt, alpha2, beta2)
    for _ in range(6, iters):
        if not _all(done):
            z, done = _target_iter(z, done, r, dt, alpha2, beta2)
    return _select(pos, np.sign(s) * (z * z), 0.0)


def implicit_sign_target(
    s: np.ndarray, K: np.ndarray, dt: float, alpha2: float, beta2: float, iters: int = TARGET_ITERS
) -> np.ndarray:
    """One implicit-Euler step of ``s' = -sig(alpha2 s + beta2 sig(s)^3)^(1/2) - 2 K Sign(s)``.

    Returns ``sigma`` with ``sigma = s - dt (sig(alpha2 sigma + beta2 sig(sigma)^3)^(1/2) + 2 K v)``,
    ``v`` in ``Sign(sigma)``: ``0`` when ``|s| <= 2 K dt``, else ``sign(s) y`` with ``y > 0`` solving
    ``y + dt sqrt(alpha2 y + beta2 y^3) = r = |s| - 2 K dt``. Newton in ``z = sqrt(y)`` on
    ``F(z) = z^2 + dt z sqrt(alpha2 + beta2 z^4) - r`` (convex, increasing), from the smallest of
    three upper bounds, so the iterates decrease monotonically onto the root.

    :param s: surface values, any shape.
    :param K: gains ``K >= 0``, broadcastable to ``s``.
    :param dt: step in s, > 0.
    :param alpha2: gain > 0.
    :param beta2: gain > 0.
    :param iters: Newton iterations, >= 1.
    """
    s, K = np.asarray(s, dtype=np.float64), np.asarray(K, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _target(s, K, float(dt), float(alpha2), float(beta2), int(iters))


@jitable(inline=True)
def _closed_form_b(c, k, sigma):
    """Root of the piecewise quadratic ``b|b| + (b - sigma)|b - sigma| + k b + c = 0``, ``k >= 0``.

    With ``c = h(A)`` and ``k = rho h'(A)`` it is ``G`` with ``h`` linearised at ``A``: exact for
    ``rho = 0`` and accurate near the surface, where Newton then needs a step or two. Quadratic
    roots are taken in their cancellation-free form. Arrays (callers silence numpy's warnings) or
    floats.
    """
    sg = _select(sigma < 0.0, -1.0, 1.0)
    m, cc = sigma * sg, c * sg  # the odd symmetry (b, sigma, c) -> -(b, sigma, c) reduces to sigma >= 0
    m2 = m * m
    # b >= sigma: 2 b^2 + B b + C = 0, larger root (C <= -k sigma <= 0 there).
    B, C = k - 2.0 * m, m2 + cc
    q = _sqrt(np.maximum(B * B - 8.0 * C, 0.0))
    above = _select(B >= 0.0, -2.0 * C / (B + q), 0.25 * (q - B))
    # b <= 0: 2 b^2 - B' b + C' = 0, smaller root (C' <= 0 there).
    Bp, Cp = 2.0 * m + k, m2 - cc
    below = 2.0 * Cp / (Bp + _sqrt(np.maximum(Bp * Bp - 8.0 * Cp, 0.0)))
    # 0 <= b <= sigma: linear.
    middle = (m2 - cc) / (2.0 * m + k)
    b = _select(m2 + k * m + cc <= 0.0, above, _select(cc >= m2, below, middle))
    return sg * _select(np.isfinite(b), b, 0.0)


@jitable(inline=True)
def _h(a, alpha1, beta1):
    """``h(a) = alpha1 a + beta1 a^3`` as :func:`solve_surface` evaluates it."""
    return a * (alpha1 + beta1 * a * a)


@jitable(inline=True)
def _surface_start(A, rho, sigma, cb, alpha1, beta1):
    """``(b, lo, hi)``: :func:`solve_surface`'s bracket and its better start (arrays or floats)."""
    m_lo, m_hi = np.minimum(sigma, 0.0), np.maximum(sigma, 0.0)
    lo = m_lo - _sqrt(np.maximum(_h(A + rho * m_lo, alpha1, beta1), 0.0))
    hi = m_hi + _sqrt(np.maximum(-_h(A + rho * m_hi, alpha1, beta1), 0.0))
    # Two starts: the root with h linearised at A (exact for rho = 0) and the one where the cubic
    # dominates (cb). Both evaluations shrink the bracket; Newton starts from the one with the smaller |G|.
    c1 = _clip(_closed_form_b(_h(A, alpha1, beta1), rho * (alpha1 + 3.0 * beta1 * A * A), sigma), lo, hi)
    c2 = _select(rho > 0.0, (-cb - A) / rho, c1)
    c2 = _clip(_select(np.isfinite(c2), c2, c1), lo, hi)
    d = c1 - sigma
    g1 = c1 * np.abs(c1) + d * np.abs(d) + _h(A + rho * c1, alpha1, beta1)
    lo = _select(g1 < 0.0, np.maximum(lo, c1), lo)
    hi = _select(g1 > 0.0, np.minimum(hi, c1), hi)
    d = c2 - sigma
    g2 = c2 * np.abs(c2) + d * np.abs(d) + _h(A + rho * c2, alpha1, beta1)
    lo = _select(g2 < 0.0, np.maximum(lo, c2), lo)
    hi = _select(g2 > 0.0, np.minimum(hi, c2), hi)
    return _select(np.abs(g2) < np.abs(g1), c2, c1), lo, hi


@jitable(inline=True)
def _surface_step(b, lo, hi, A, rho, sigma, alpha1, beta1):
    """One safeguarded Newton step of :func:`solve_surface`: ``(b_next, lo, hi)`` (arrays or floats)."""
    a = rho * b + A
    d = b - sigma
    ab, ad = np.abs(b), np.abs(d)
    a2 = a * a
    g = b * ab + d * ad + a * (alpha1 + beta1 * a2)
    dg = 2.0 * (ab + ad) + rho * (alpha1 + 3.0 * beta1 * a2)
    neg = g < 0.0
    lo = _select(neg, b, lo)
    hi = _select(neg, hi, b)
    # A Newton step that leaves the bracket (or is NaN: dg = 0 at a double root at 0) falls back
    # to bisection; at a root, g = 0 and the step stays put.
    step = b - g / dg
    return _select((step >= lo) & (step <= hi), step, 0.5 * (lo + hi)), lo, hi


@jitable(inline=True)
def _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1):
    """One step of :func:`solve_surface` where not ``done``: ``(b, lo, hi, done)``."""
    b_next, lo, hi = _surface_step(b, lo, hi, A, rho, sigma, alpha1, beta1)
    done = done | _at_roundoff(b_next, b)
    return _select(done, b, b_next), lo, hi, done


@jitable(inline=True)
def _surface(A, rho, sigma, alpha1, beta1, iters):
    """:func:`solve_surface` on arrays (numpy, broadcast) or floats (compiled); rows stop as in :func:`_target`."""
    # The second start's cbrt: a = A + rho b small, a = -cbrt(P(b)/beta1) at b = -A/rho.
    b0 = _select(rho > 0.0, -A / rho, 0.0)
    d0 = b0 - sigma
    cb = _cbrt((b0 * np.abs(b0) + d0 * np.abs(d0)) / beta1)
    b, lo, hi = _surface_start(A, rho, sigma, cb, alpha1, beta1)
    done = _falses(b)
    # as in _target: six iterations written out, then a loop for more
    if iters > 0 and not _all(done):
        b, lo, hi, done = _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1)
    if iters > 1 and not _all(done):
        b, lo, hi, done = _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1)
    if iters > 2 and not _all(done):
        b, lo, hi, done = _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1)
    if iters > 3 and not _all(done):
        b, lo, hi, done = _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1)
    if iters > 4 and not _all(done):
        b, lo, hi, done = _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1)
    if iters > 5 and not _all(done):
        b, lo, hi, done = _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1)
    for _ in range(6, iters):
        if not _all(done):
            b, lo, hi, done = _surface_iter(b, lo, hi, done, A, rho, sigma, alpha1, beta1)
    return b


def solve_surface(
    A: np.ndarray, rho: np.ndarray, sigma: np.ndarray, alpha1: float, beta1: float, iters: int = SURFACE_ITERS
) -> np.ndarray:
    """``b`` with ``s(A + rho b, b) = sigma``, ``rho >= 0``: the input that puts the surface on target.

    Equivalent to ``G(b) = b|b| + (b - sigma)|b - sigma| + h(A + rho b) = 0`` with
    ``h(a) = alpha1 a + beta1 a^3``; ``G`` is C^1 and strictly increasing,
    ``G'(b) = 2|b| + 2|b - sigma| + rho (alpha1 + 3 beta1 a^2)``. Safeguarded Newton: the bracket
    ``[min(sigma, 0) - sqrt(max(0, h(A + rho min(sigma, 0)))), max(sigma, 0) + sqrt(max(0, -h(A + rho max(sigma, 0))))]``
    holds the root, the start is the closed-form root for ``rho = 0`` (clipped into it), each
    iterate shrinks the bracket, and a Newton step that leaves it is replaced by bisection.

    :param A: input-free part of the predicted ``a``, any shape.
    :param rho: ``da/db >= 0``, broadcastable.
    :param sigma: target surface value, broadcastable.
    :param alpha1: gain > 0.
    :param beta1: gain > 0.
    :param iters: Newton iterations, >= 1.
    """
    A, rho, sigma = (np.asarray(v, dtype=np.float64) for v in (A, rho, sigma))
    shape = np.broadcast_shapes(A.shape, rho.shape, sigma.shape)
    if A.shape != shape:  # the iterates take the shape of A by broadcasting
        A = A + np.zeros(shape)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _surface(A, rho, sigma, float(alpha1), float(beta1), int(iters))


# -- the solves alone, compiled row by row (for tests: the same functions as the law's) ---------------------
def _target_rows_py(s, K, dt, alpha2, beta2, iters, out):
    """``out[i] = implicit_sign_target(s[i], K[i], ...)``, one compiled row at a time."""
    for i in range(out.shape[0]):
        out[i] = _target(s[i], K[i], dt, alpha2, beta2, iters)


def _surface_rows_py(A, rho, sigma, alpha1, beta1, iters, out):
    """``out[i] = solve_surface(A[i], rho[i], sigma[i], ...)``, one compiled row at a time."""
    for i in range(out.shape[0]):
        out[i] = _surface(A[i], rho[i], sigma[i], alpha1, beta1, iters)


_SOLVERS = None


def _compiled_solvers():
    """``(target_rows, surface_rows)``, compiled (made on first use; ``None`` without numba)."""
    global _SOLVERS
    if _SOLVERS is None and AVAILABLE:
        _SOLVERS = (compiled(_target_rows_py), compiled(_surface_rows_py))
    return _SOLVERS


def _own_rows(*arrays):
    """The arrays broadcast to one 1-D shape, as owned, writeable, contiguous float64 copies where needed."""
    arrays = [np.asarray(v, dtype=np.float64) for v in arrays]
    shape = np.broadcast_shapes(*(v.shape for v in arrays))
    return [np.ascontiguousarray(v) if v.shape == shape else np.broadcast_to(v, shape).copy() for v in arrays]


def _solve_target(solvers, s, K, dt, alpha2, beta2):
    """:func:`implicit_sign_target` on 1-D rows, compiled when ``solvers`` (bitwise the same)."""
    if solvers is None:
        return implicit_sign_target(s, K, dt, alpha2, beta2)
    s, K = _own_rows(s, K)
    out = np.empty(s.shape)
    solvers[0](s, K, float(dt), float(alpha2), float(beta2), TARGET_ITERS, out)
    return out


def _solve_surface(solvers, A, rho, sigma, alpha1, beta1):
    """:func:`solve_surface` on 1-D rows, compiled when ``solvers`` (bitwise the same)."""
    if solvers is None:
        return solve_surface(A, rho, sigma, alpha1, beta1)
    A, rho, sigma = _own_rows(A, rho, sigma)
    out = np.empty(A.shape)
    solvers[1](A, rho, sigma, float(alpha1), float(beta1), SURFACE_ITERS, out)
    return out


# -- the Kalman observer (disturbance as a state, steady-state gains) --------------------------------
#: Columns of the Kalman observer's memory row: samples seen, then the *predicted* (a priori) state
#: for the coming sample, in error coordinates: Sigma1 ``(e1, e2, d1, d1')``, Sigma2 ``(e3, e4, d2, d2')``.
KALMAN_FIELDS = ("n_seen", "e1", "e2", "d1", "d1_rate", "e3", "e4", "d2", "d2_rate")


def _riccati_gain(F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray, iters: int = 20000) -> np.ndarray:
    """Steady-state Kalman gain (filter form, ``x = x- + K (y - H x-)``) by iterating the Riccati equation."""
    P = Q.copy()
    K = np.zeros((F.shape[0], H.shape[0]))
    for _ in range(iters):
        Pm = F @ P @ F.T + Q
        S = H @ Pm @ H.T + R
        K_new = Pm @ H.T @ np.linalg.inv(S)
        P = (np.eye(F.shape[0]) - K_new @ H) @ Pm
        P = 0.5 * (P + P.T)
        if np.allclose(K_new, K, rtol=1e-13, atol=0.0):
            K = K_new
            break
        K = K_new
    return K, P


def _kalman_gains(dt: float, noise: np.ndarray, d1max: float, d2max: float, bandwidth: float) -> np.ndarray:
    """The observer's constant gains, one flat float64 array (see :func:`_observer_correct`): a
    copy of :func:`_kalman_gains_of`'s, computed once per process for each set of arguments (the
    Riccati iterations take about 40 ms, and every expert on one env asks for the same gains)."""
    key = tuple(np.asarray(noise, dtype=np.float64).reshape(-1).tolist())
    return _kalman_gains_of(float(dt), key, float(d1max), float(d2max), float(bandwidth)).copy()


@functools.lru_cache(maxsize=64)
def _kalman_gains_of(dt: float, noise: tuple, d1max: float, d2max: float, bandwidth: float) -> np.ndarray:
    """The observer's constant gains, one flat float64 array (see :func:`_observer_correct`).

    Sigma1: state ``(e1, e2, d1, d1')``, measured ``(e1, e2)``; Sigma2: ``(e4, d2, d2')``, measured
    ``e4``. The disturbance is a doubly integrated white jerk of intensity ``dmax bandwidth^2`` per
    channel (a sine of amplitude ``dmax`` at ``bandwidth`` rad/s has that second derivative),
    piecewise constant over a period; the measurement noise is the declared ``obs_noise`` (floored
    at 1e-9 so that a zero never makes the innovation covariance singular). ``e3`` gets the scalar
    gain of a random walk whose per-period step is the ``e3`` prediction's own uncertainty, ``x2``
    (at a typical speed of 10) times the ``e4`` estimate's standard deviation times ``dt``.
    """
    r = np.maximum(np.asarray(noise, dtype=np.float64), 1e-9) ** 2
    F1 = np.array([[1.0, dt, dt**2 / 2, dt**3 / 6], [0, 1, dt, dt**2 / 2], [0, 0, 1, dt], [0, 0, 0, 1]])
    g1 = np.array([dt**4 / 24, dt**3 / 6, dt**2 / 2, dt])
    K1, _ = _riccati_gain(F1, np.eye(2, 4), (d1max * bandwidth**2) ** 2 * np.outer(g1, g1) + 1e-30 * np.eye(4),
                          np.diag(r[:2]))
    F2 = np.array([[1.0, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]])
    g2 = np.array([dt**3 / 6, dt**2 / 2, dt])
    K2, P2 = _riccati_gain(F2, np.eye(1, 3), (d2max * bandwidth**2) ** 2 * np.outer(g2, g2) + 1e-30 * np.eye(3),
                           np.array([[r[3]]]))
    q3 = (10.0 * math.sqrt(P2[0, 0]) * dt) ** 2 + 1e-30
    p3 = 0.5 * (q3 + math.sqrt(q3 * q3 + 4.0 * q3 * r[2]))  # a priori variance of the scalar random walk
    L3 = p3 / (p3 + r[2])
    return np.concatenate([K1.reshape(-1), K2.reshape(-1), [L3]])


@jitable(inline=True)
def _kalman_correct(z, o, K) -> KalmanState:
    """Measurement update ``z + K (y - H z)`` of the observer, ``y`` the measured errors of the
    observation ``o``; ``K``: :func:`_kalman_gains` (floats or arrays)."""
    n1 = o.e1 - z.e1
    n2 = o.e2 - z.e2
    n4 = o.e4 - z.e4
    return KalmanState(
        z.e1 + (K[0] * n1 + K[1] * n2),
        z.e2 + (K[2] * n1 + K[3] * n2),
        z.d1 + (K[4] * n1 + K[5] * n2),
        z.d1_rate + (K[6] * n1 + K[7] * n2),
        z.e3 + K[11] * (o.e3 - z.e3),
        z.e4 + K[8] * n4,
        z.d2 + K[9] * n4,
        z.d2_rate + K[10] * n4,
    )


@jitable(inline=True)
def _kalman_predict(z, u1, u2, p, dt) -> KalmanState:
    """Time update: the a priori state at the next sample from the corrected ``z``, the applied
    controls ``u1``, ``u2`` and the reference terms ``p`` (:class:`Period`) of the period, as in the
    law's prediction (the disturbance held at its estimated mean over it)."""
    dt2 = dt * dt
    w1 = u1 + (z.d1 + z.d1_rate * (0.5 * dt))
    w2 = u2 + (z.d2 + z.d2_rate * (0.5 * dt))
    x2, x4 = z.e2 + p.x2r, z.e4 + p.x4r
    return KalmanState(
        z.e1 + z.e2 * dt + (u1 + z.d1) * (0.5 * dt2) + z.d1_rate * (dt2 * dt / 6.0) - p.J1,
        z.e2 + (u1 + z.d1) * dt + z.d1_rate * (0.5 * dt2) - p.R2,
        z.d1 + z.d1_rate * dt,
        z.d1_rate,
        z.e3 + (z.e4 * x2 + p.x4r * z.e2) * dt + (x4 * w1 + x2 * w2) * (0.5 * dt2) + w1 * w2 * (dt2 * dt / 3.0) - p.J3,
        z.e4 + (u2 + z.d2) * dt + z.d2_rate * (0.5 * dt2) - p.R4,
        z.d2 + z.d2_rate * dt,
        z.d2_rate,
    )


def _observer_correct(Z, Y, K, out):
    """Measurement update on columns: ``out = Z + K (Y - H Z)``, ``Z (8, ...)`` the a priori state
    (:data:`KALMAN_FIELDS` without ``n_seen``), ``Y (4, ...)`` the measured errors (:func:`_kalman_correct`)."""
    y = Observation(Y[0], Y[1], Y[2], Y[3], None, None, None, None, None)
    out[:] = np.stack(np.broadcast_arrays(*_kalman_correct(KalmanState(*Z[:8]), y, K)))


def _observer_predict(Z, U, P, dt, out):
    """Time update on columns (:func:`_kalman_predict`): ``Z (8, ...)`` corrected, ``U (2, ...)`` the
    applied controls, ``P = (x2_ref, x4_ref, R2, R4, J1, J3)`` the period's reference terms."""
    p = Period(None, P[0], P[1], P[2], P[3], P[4], P[5])
    out[:] = np.stack(np.broadcast_arrays(*_kalman_predict(KalmanState(*Z[:8]), U[0], U[1], p, float(dt))))


# -- the law ---------------------------------------------------------------------------------------------
@jitable(inline=True)
def _implicit_law(c, K, o, p, m):
    """``(u1, u2, memory)`` of :class:`ImplicitFixedTimeExpert` (scheme of the module docstring):
    the controls and the new memory, nine values (:data:`KALMAN_FIELDS`, or :data:`MEMORY_FIELDS`
    in the first six; unused without the estimate).

    :param c: :class:`ImplicitConstants`.
    :param K: the Kalman gains (:func:`_kalman_gains`; unused without the observer).
    :param o: the :class:`~baselines.fixed_time.Observation`.
    :param p: the :class:`Period`.
    :param m: the memory (:data:`MEMORY_FIELDS` or :data:`KALMAN_FIELDS`), indexable by field,
        already reset where an episode starts.
    """
    dt = c.dt
    a1, a2, b1, b2 = c.alpha1, c.alpha2, c.beta1, c.beta2
    e1, e2, e3, e4 = o.e1, o.e2, o.e3, o.e4
    zero = _zeros(e1)
    x2, x4 = e2 + p.x2r, e4 + p.x4r
    z = KalmanState(zero, zero, zero, zero, zero, zero, zero, zero)
    m2 = zero
    if c.kalman:
        # Correct the stored prediction with the measurement (the first sample initialises it:
        # errors as measured, no disturbance), then act on the estimates.
        sk = m[0] >= 1.0
        z = KalmanState(_select(sk, m[1], e1), _select(sk, m[2], e2), _select(sk, m[3], 0.0), _select(sk, m[4], 0.0),
                        _select(sk, m[5], e3), _select(sk, m[6], e4), _select(sk, m[7], 0.0), _select(sk, m[8], 0.0))
        z = _kalman_correct(z, o, K)
        e1, e2, e3, e4 = z.e1, z.e2, z.e3, z.e4
        x2, x4 = e2 + p.x2r, e4 + p.x4r
        d1_hat = _clip(z.d1 + z.d1_rate * (0.5 * dt), -c.d1max, c.d1max)
        d2_hat = _clip(z.d2 + z.d2_rate * (0.5 * dt), -c.d2max, c.d2max)
    elif c.estimate:
        seen = m[0]
        m1 = _clip((x2 - m[1] - m[3] * dt) / dt, -c.d1max, c.d1max)
        m2 = _clip((x4 - m[2] - m[4] * dt) / dt, -c.d2max, c.d2max)
        m1 = _select(seen >= 1.0, m1, 0.0)
        m2 = _select(seen >= 1.0, m2, 0.0)
        d1_hat = m1
        if c.extrapolate_d2:
            d2_hat = _select(seen >= 2.0, _clip(2.0 * m2 - m[5], -c.d2max, c.d2max), m2)
        else:
            d2_hat = m2
    else:
        d1_hat = zero
        d2_hat = zero

    # Sigma1: (a, b) = (e1+, e2+), a = A1 + (dt/2) b.
    s1 = surface_exact(e1, e2, a1, b1)
    K1 = 0.5 * (a1 + 3.0 * b1 * e1 * e1) + c.d1max
    sigma1 = _target(s1, K1, dt, a2, b2, TARGET_ITERS)
    A1 = e1 + 0.5 * (e2 + p.R2) * dt - p.J1
    b1_ = _surface(A1, 0.5 * dt, sigma1, a1, b1, SURFACE_ITERS)
    u1 = (b1_ - e2 + p.R2) / dt - d1_hat
    if c.saturation_aware:
        u1 = _clip(u1, -c.u1max, c.u1max)

    late = (p.t >= c.Ts) | c.closed
    if _any(late):  # before Ts (all rows), Sigma2 is open loop: skip its solve
        # Sigma2: (a, b) = (e3+, zeta4+), a = A2 + rho2 b, with the applied u1.
        w1 = u1 + d1_hat
        x2r_next = p.x2r + p.R2
        q = 0.5 * x2 * dt + w1 * (dt * dt / 3.0)
        rho2 = np.maximum(q / x2r_next, 0.0)
        A2 = e3 + (e4 * x2 + p.x4r * e2) * dt + (0.5 * dt * dt) * x4 * w1 - p.J3 + (p.R4 - e4) * q
        s2 = surface_exact(e3, e4 * p.x2r, a1, b1)
        K2 = 0.5 * (a1 + 3.0 * b1 * e3 * e3) + c.d2max * np.abs(p.x2r)
        sigma2 = _target(s2, K2, dt, a2, b2, TARGET_ITERS)
        b2_ = _surface(A2, rho2, sigma2, a1, b1, SURFACE_ITERS)
        u2_late = (b2_ / x2r_next - e4 + p.R4) / dt - d2_hat
    else:
        u2_late = zero
    u2_early = o.u2r if c.u2_first_is_ref else c.u2_first
    if c.cancel:
        u2_early = u2_early - d2_hat
    u2 = _select(late, u2_late, u2_early)
    if c.saturation_aware:
        u2 = _clip(u2, -c.u2max, c.u2max)

    # The memory (unused without the estimate): what the env applies, the estimate's inputs or the
    # observer's prediction, in nine slots (the caller keeps the policy's own width).
    ap1, ap2 = _clip(u1, -c.u1max, c.u1max), _clip(u2, -c.u2max, c.u2max)
    zp = _kalman_predict(z, ap1, ap2, p, dt) if c.kalman else z
    memory = (np.minimum(m[0] + 1.0, 2.0), _select(c.kalman, zp.e1, x2), _select(c.kalman, zp.e2, x4),
              _select(c.kalman, zp.d1, ap1), _select(c.kalman, zp.d1_rate, ap2), _select(c.kalman, zp.e3, m2),
              zp.e4, zp.d2, zp.d2_rate)
    return u1, u2, memory


@jitable(inline=True)
def _gather(a, rows, k):
    """Column ``k`` of the eight rows ``rows`` of ``a`` as lanes (compiled only)."""
    return _pack(a[rows[0], k], a[rows[1], k], a[rows[2], k], a[rows[3], k], a[rows[4], k], a[rows[5], k],
                 a[rows[6], k], a[rows[7], k])


@jitable(inline=True)
def _store(out, i, k, values):
    """Row ``i + k`` of the outputs ``out = (u, memory, action)`` from lane ``k`` of
    ``values = (u1, u2, a1, a2, memory)`` (the memory's first ``memory.shape[1]`` slots, written out:
    a tuple indexed by a loop variable costs a stack copy per row)."""
    u_out, mem_out, act = out
    u1, u2, a1, a2, new = values
    u_out[i + k, 0], u_out[i + k, 1] = _lane(u1, k), _lane(u2, k)
    act[i + k, 0], act[i + k, 1] = _lane(a1, k), _lane(a2, k)
    w = mem_out.shape[1]
    if w > 0:
        mem_out[i + k, 0] = _lane(new[0], k)
    if w > 1:
        mem_out[i + k, 1] = _lane(new[1], k)
    if w > 2:
        mem_out[i + k, 2] = _lane(new[2], k)
    if w > 3:
        mem_out[i + k, 3] = _lane(new[3], k)
    if w > 4:
        mem_out[i + k, 4] = _lane(new[4], k)
    if w > 5:
        mem_out[i + k, 5] = _lane(new[5], k)
    if w > 6:
        mem_out[i + k, 6] = _lane(new[6], k)
    if w > 7:
        mem_out[i + k, 7] = _lane(new[7], k)
    if w > 8:
        mem_out[i + k, 8] = _lane(new[8], k)


@jitable(inline=True)
def _law_block(c, K, obs, P, mem, start, out, i):
    """Rows ``i`` to ``i + 7`` of :func:`_implicit_rows_py` (fewer at the end of the batch)."""
    n = obs.shape[0]
    w = mem.shape[1] - 1
    j = (i, min(i + 1, n - 1), min(i + 2, n - 1), min(i + 3, n - 1), min(i + 4, n - 1), min(i + 5, n - 1),
         min(i + 6, n - 1), min(i + 7, n - 1))
    fresh = _pack_mask(start[j[0]], start[j[1]], start[j[2]], start[j[3]], start[j[4]], start[j[5]], start[j[6]],
                       start[j[7]])
    sm, sp = mem.shape[0] > 1, P.shape[0] > 1  # False: one row shared by all
    r = (j[0] * sm, j[1] * sm, j[2] * sm, j[3] * sm, j[4] * sm, j[5] * sm, j[6] * sm, j[7] * sm)
    m = (_select(fresh, 0.0, _gather(mem, r, 0)), _select(fresh, 0.0, _gather(mem, r, min(1, w))),
         _select(fresh, 0.0, _gather(mem, r, min(2, w))), _select(fresh, 0.0, _gather(mem, r, min(3, w))),
         _select(fresh, 0.0, _gather(mem, r, min(4, w))), _select(fresh, 0.0, _gather(mem, r, min(5, w))),
         _select(fresh, 0.0, _gather(mem, r, min(6, w))), _select(fresh, 0.0, _gather(mem, r, min(7, w))),
         _select(fresh, 0.0, _gather(mem, r, min(8, w))))
    o = Observation(_gather(obs, j, 0), _gather(obs, j, 1), _gather(obs, j, 2), _gather(obs, j, 3),
                    _gather(obs, j, 4), _gather(obs, j, 5), _gather(obs, j, 6), _gather(obs, j, 7),
                    _gather(obs, j, 8))
    q = (j[0] * sp, j[1] * sp, j[2] * sp, j[3] * sp, j[4] * sp, j[5] * sp, j[6] * sp, j[7] * sp)
    p = Period(_gather(P, q, 0), _gather(P, q, 1), _gather(P, q, 2), _gather(P, q, 3), _gather(P, q, 4),
               _gather(P, q, 5), _gather(P, q, 6))
    u1, u2, new = _implicit_law(c, K, o, p, m)
    a1, a2 = _clip(u1 / c.u1max, -1.0, 1.0), _clip(u2 / c.u2max, -1.0, 1.0)
    values = (u1, u2, a1, a2, new)
    if i + GROUP <= n:  # (constant lane numbers: the extracts without a loop)
        _store(out, i, 0, values)
        _store(out, i, 1, values)
        _store(out, i, 2, values)
        _store(out, i, 3, values)
        _store(out, i, 4, values)
        _store(out, i, 5, values)
        _store(out, i, 6, values)
        _store(out, i, 7, values)
    else:
        for k in range(n - i):
            _store(out, i, k, values)
    return not _all((a1 == a1) & (a2 == a2))  # a NaN action (spare lanes repeat a real row)


def _implicit_rows_py(cv, K, inputs, out, groups):
    """The batched law, compiled whole: for the groups of eight rows ``groups[0] <= b < groups[1]``
    (rows ``8 b`` to ``8 b + 7``, fewer at the end) of ``inputs = (obs, P, mem, start)``, ``obs
    (N, >= 9)`` float32 or float64, :func:`_implicit_law` on every row ``i`` with the constants
    ``cv`` (:func:`_constants_from`), the period ``P[i]`` and the memory ``mem[i]`` (either may be
    one row shared by all), reset where ``start[i]``; writes, in ``out = (u_out, mem_out, act)``,
    ``u_out[i]``, the first ``mem_out.shape[1]`` of the nine memory slots to ``mem_out[i]`` and the
    action ``act[i] = clip(u / u_max, -1, 1)``; returns whether any action is NaN.

    :data:`GROUP` = 8 rows at a time (:func:`_law_block`): the law runs on :mod:`chained_env.lanes`
    values, each operation on eight rows at once (two AVX2 instructions, whose independent halves
    fill each other's latency), and a solve's early exit waits for all eight (each row's result
    depends on its own iterates only, so the bits are those of one row at a time). A last group of
    fewer than eight repeats its last row in the spare lanes, which are not written. The loop makes
    no calls: every piece of the law is inlined (``jitable(inline=True)``). One row at a time (LLVM
    declines to vectorise the solves' loops) took about 3.5x as long at N = 4096 (1.43 ms a call),
    four rows at a time about 15% longer than eight. The arrays never overlap (the outputs are
    fresh), so it is compiled ``noalias``; and without reference counting (``_nrt=False``; nothing
    here allocates): with it, every group paid twelve calls, two atomic increments and two
    decrements of each output array, about 15% of the kernel."""
    obs, P, mem, start = inputs
    c = _constants_from(cv)
    nan = False
    for b in range(groups[0], groups[1]):
        nan |= _law_block(c, K, obs, P, mem, start, out, GROUP * b)
    return nan


def _implicit_rows_parallel_py(cv, K, inputs, out, chunk):
    """:func:`_implicit_rows_py` on all the groups of eight rows of ``inputs``, in chunks of ``chunk``
    groups shared between numba's threads (compiled ``parallel=True``; each chunk one call of the
    one-thread kernel, which pays no reference counting inside): bitwise the same outputs, rows
    being independent."""
    n_groups = (inputs[0].shape[0] + GROUP - 1) // GROUP
    nan = 0
    for k in prange((n_groups + chunk - 1) // chunk):
        nan += int(_ROWS(cv, K, inputs, out, (k * chunk, min(n_groups, (k + 1) * chunk))))
    return nan > 0


#: Rows per pass of the compiled law (:data:`chained_env.lanes.WIDTH`).
GROUP = 8
#: Batches of at least this many observations may run on numba's threads (``threads``): a parallel
#: launch costs a few microseconds, a row about 0.1 us.
PARALLEL_MIN_ROWS = 1024
PARALLEL_CHUNK = 32  # groups of eight rows per chunk of the parallel loop

_ROWS = None
_PARALLEL_ROWS = None
_PARALLEL_LOCK = threading.Lock()  # one parallel launch at a time (numba's workqueue layer is not thread-safe)
_FORKED = [False]  # a forked child: one thread (GNU OpenMP's pool does not survive fork)
_PARALLEL_BROKEN = [False]  # the parallel law failed to compile or launch here: one thread
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=lambda: _FORKED.__setitem__(0, True))
if AVAILABLE:
    from chained_env.lanes import lane as _lane, pack as _pack, pack_mask as _pack_mask

    assert GROUP == _L.WIDTH, (GROUP, _L.WIDTH)  # (_law_block and _gather spell the rows out)


def _compiled_rows():
    """The compiled batched law (made on first use; loaded from numba's disk cache when warm)."""
    global _ROWS
    if _ROWS is None:
        _ROWS = compiled(_implicit_rows_py, _nrt=False, **noalias_options())
    return _ROWS


def _compiled_parallel_rows():
    """The compiled batched law on numba's threads (made on first use; cached on disk like the other)."""
    global _PARALLEL_ROWS
    if _PARALLEL_ROWS is None:
        _compiled_rows()  # (the parallel law calls it, by its global name)
        _PARALLEL_ROWS = compiled(_implicit_rows_parallel_py, parallel=True, **noalias_options())
    return _PARALLEL_ROWS


def _env_cap() -> int | None:
    """The smallest of ``CHAINED_ENV_THREADS`` and ``OMP_NUM_THREADS`` that is set to a positive int
    (numba's own count ignores ``OMP_NUM_THREADS``; who sets it to 1 to keep a process on one core
    means this law too), else ``None``."""
    caps = [int(v) for v in (os.environ.get(k, "") for k in ("CHAINED_ENV_THREADS", "OMP_NUM_THREADS"))
            if v.isdigit() and int(v) > 0]
    return min(caps) if caps else None


def thread_count(threads: int | None) -> int:
    """How many threads the compiled law uses on a batch of :data:`PARALLEL_MIN_ROWS` rows or more,
    for the ``threads`` option (:class:`ImplicitFixedTimeExpert`): ``None`` numba's count
    (``numba.get_num_threads()``: ``NUMBA_NUM_THREADS``, ``numba.set_num_threads``); an int, at most
    that many (and at most ``NUMBA_NUM_THREADS``); either capped by ``CHAINED_ENV_THREADS`` and
    ``OMP_NUM_THREADS`` when set. 1 without numba, in a forked child, or after the parallel law
    failed in this process."""
    if not AVAILABLE or _FORKED[0] or _PARALLEL_BROKEN[0] or threads == 1:
        return 1
    cap = _env_cap()
    if cap == 1:
        return 1
    import numba

    k = numba.get_num_threads() if threads is None else min(threads, numba.config.NUMBA_NUM_THREADS)
    return max(1, min(k, cap) if cap else k)


def _run_rows(threads, args) -> bool:
    """One call of the compiled law on ``args = (cv, K, inputs, out)`` (:func:`_implicit_rows_py`'s
    but the groups): on :func:`thread_count` threads when the batch has at least
    :data:`PARALLEL_MIN_ROWS` rows and that count is above one, else on one. One parallel launch
    at a time: a second thread asking meanwhile runs on its own thread. If the parallel law cannot
    compile or launch (a threading layer missing), it warns once and this process runs the law on
    one thread from then on (the same bits)."""
    n = args[2][0].shape[0]
    if n >= PARALLEL_MIN_ROWS and threads != 1 and _PARALLEL_LOCK.acquire(blocking=False):
        try:
            return _run_parallel(threads, args)
        except Exception as exc:  # (a threading layer that cannot start, a failed compile)
            nan = _one_thread(args)  # (an error of the arguments themselves raises here)
            _PARALLEL_BROKEN[0] = True
            warnings.warn(f"the implicit expert's parallel law failed ({type(exc).__name__}: {exc}); "
                          "running it on one thread in this process", RuntimeWarning, stacklevel=4)
            return nan
        finally:
            _PARALLEL_LOCK.release()
    return _one_thread(args)


def _one_thread(args) -> bool:
    """The one-thread kernel on ``args = (cv, K, inputs, out)`` (:func:`_implicit_rows_py`'s), all the groups."""
    return _compiled_rows()(*args, (0, (args[2][0].shape[0] + GROUP - 1) // GROUP))


def _run_parallel(threads, args) -> bool:
    """:func:`_run_rows` on :func:`thread_count` threads (one if that is 1), numba's settings restored."""
    want = thread_count(threads)  # (asking numba starts its threading layer)
    if want <= 1:
        return _one_thread(args)
    import numba

    have = numba.get_num_threads()
    # chunks of PARALLEL_CHUNK groups handed out one by one as threads free up (a busy core gets
    # fewer), not in halves
    chunk = numba.set_parallel_chunksize(1)
    if want != have:
        numba.set_num_threads(want)
    try:
        return _compiled_parallel_rows()(*args, PARALLEL_CHUNK)
    finally:
        numba.set_parallel_chunksize(chunk)
        if want != have:
            numba.set_num_threads(have)


_LAST_PERIOD: list = [None]  # ((reference, dt, snap_time, t, sign of t), (1, 7) table) of the last _shared_period
#: Steps per table of shared periods (:meth:`ImplicitFixedTimeExpert._period_at_step`); the last four
#: tables are kept (:class:`baselines.step_tables.StepTables`, keyed on ``dt``).
PERIOD_BLOCK = 64
_PERIODS = StepTables(PERIOD_BLOCK)
_PERIOD_BLOCKS: list = _PERIODS.tables  # ((reference, dt, first step, times, table), ...), newest first
_PERIOD_FAILED: list = _PERIODS.failed  # [(reference, dt, first step) of the last table that could not be had]
_NO_GAINS = np.zeros(12)
_FRESH_ROW = np.zeros((1, 1))  # the memory of rows that all start afresh


class ImplicitFixedTimeExpert(FixedTimeBase):
    """Theorem 1's law (corrected), discretised implicitly; see the module docstring for the scheme.

    No divergence and no chattering when sampled at RL control periods: the sign terms act at the
    end of the period, on an exact one-step prediction, so the sampled loop reaches the surface
    without crossing it. Same ``predict``/``for_env`` as :class:`FixedTimeExpert`; ``for_env``
    hands it ``dt``, ``u_max``, the disturbance bounds and the reference.

    :param alpha1: gain > 0 (paper: 20).
    :param alpha2: gain > 0 (paper: 10).
    :param beta1: gain > 0 (paper: 20).
    :param beta2: gain > 0 (paper: 10).
    :param d1max: declared bound of ``|d1|``, >= 0: the Sigma1 gain ``k1`` and the estimate's clip.
    :param d2max: declared bound of ``|d2|``, >= 0: ``k2 = d2max |x2_ref|`` and the estimate's clip.
    :param dt: the env's control period in s, in (0, 1]; the scheme predicts over it.
    :param u_max: the env's physical bound per input, > 0 (action scaling, and the clip of the
        saturation-aware solve).
    :param reference: the env's :class:`~chained_env.references.Reference`, for the reference's
        exact increments over the period. ``None``: predict the reference with ``u_ref`` held
        over the period (exact for piecewise-constant ``u_ref``, O(dt^2) otherwise).
    :param estimate: use the one-step disturbance estimate (memory through ``state``). Off: the
        prediction assumes ``d = 0`` and the policy is memoryless (``state`` stays ``None``).
    :param extrapolate_d2: Sigma2 uses the linear extrapolation ``2 m2_k - m2_{k-1}`` of the mean
        disturbance instead of ``m2_k`` (keeps e3 in band on long horizons; Sigma1 keeps the plain
        mean, which is more robust at large ``dt``).
    :param saturation_aware: clip each input to ``u_max`` inside the solve (so Sigma2's prediction
        and the memory use the control actually applied). Off: return the unclipped solution (the
        memory still records ``clip(u, -u_max, u_max)``, which is what the env applies).
    :param cancel_first_stage: the older switch of the first stage: ``True`` is
        ``first_stage="cancel"``, ``False`` is ``"literal"``; ``None`` leaves it to ``first_stage``.
    :param first_stage: ``u2`` before ``Ts`` (:data:`FIRST_STAGES`): ``"cancel"`` (default when
        neither is given: ``u2_first - d2_hat``, open loop without the estimated disturbance),
        ``"literal"`` (the paper's ``u2_first``), ``"closed"`` (Sigma2's implicit law from t = 0).
    :param observer: the disturbance estimator (:data:`OBSERVERS`): ``"one_step"``, ``"kalman"``,
        or ``"auto"`` (Kalman when ``obs_noise`` is not zero). Ignored without ``estimate``.
    :param obs_noise: the sensor's noise std on the observed e1..e4 (number or 4, >= 0; ``for_env``:
        the env's declared ``obs_noise``): the Kalman filter's measurement covariance.
    :param observer_bandwidth: rad/s, > 0: the Kalman filter's disturbance model, a white jerk of
        intensity ``dmax * bandwidth^2`` (see :func:`_kalman_gains`).
    :param u2_first: ``u2`` for ``t < Ts``; ``None`` = ``u2_ref`` (the natural general choice).
    :param Ts: switching time in s, >= 0; ``None`` = eq. (15) (2.530 s with the paper's gains).
    :param snap_time: the observed ``t`` is float32; snap it to the nearest multiple of ``dt`` when
        within ``0.1 dt`` (the env's clock is ``k dt``), recovering the float64 time for the
        reference.
    :param backend: ``"auto"`` (numba when installed), ``"numba"`` or ``"numpy"``: how the law
        runs (compiled whole, eight rows per SIMD pass, or as numpy passes); bitwise the same actions.
    :param threads: numba threads for a batch of at least :data:`PARALLEL_MIN_ROWS` observations
        (numba backend; :func:`thread_count`): ``None`` (default) as many as numba uses
        (``numba.get_num_threads()``: ``NUMBA_NUM_THREADS`` or ``numba.set_num_threads``); an int >= 1,
        at most that many; either capped by the environment's ``CHAINED_ENV_THREADS`` and
        ``OMP_NUM_THREADS`` when set; ``1``, one thread.
        Bitwise the same actions whatever the number; smaller batches and forked child processes
        always run on one thread. The first parallel call compiles (or loads) a second kernel.
    """

    def __init__(
        self,
        *,
        alpha1: float = PAPER_GAINS["alpha1"],
        alpha2: float = PAPER_GAINS["alpha2"],
        beta1: float = PAPER_GAINS["beta1"],
        beta2: float = PAPER_GAINS["beta2"],
        d1max: float = 1.0,
        d2max: float = 10.0,
        dt: float = 1e-2,
        u_max: float | tuple[float, float] = (1e4, 1e4),
        reference: Reference | None = None,
        estimate: bool = True,
        extrapolate_d2: bool = True,
        saturation_aware: bool = True,
        cancel_first_stage: bool | None = None,
        first_stage: str | None = None,
        observer: str = "auto",
        obs_noise: float | tuple[float, float, float, float] = 0.0,
        observer_bandwidth: float = OBSERVER_BANDWIDTH,
        u2_first: float | None = None,
        Ts: float | None = None,
        snap_time: bool = True,
        backend: str = "auto",
        threads: int | None = None,
    ):
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and 0 < dt <= 1):
            raise ValueError(f"`dt` must be a number in (0, 1] s, got {dt!r}")
        if reference is not None and not isinstance(reference, Reference):
            raise ValueError(f"`reference` must be a chained_env Reference or None, got {reference!r}")
        gains = {"alpha1": alpha1, "alpha2": alpha2, "beta1": beta1, "beta2": beta2}
        super().__init__(gains, d1max, d2max, u_max, u2_first, Ts)
        self.dt = float(dt)
        self.reference = reference
        self.estimate = bool(estimate)
        self.extrapolate_d2 = bool(extrapolate_d2)
        self.saturation_aware = bool(saturation_aware)
        if first_stage is None:
            first_stage = "cancel" if cancel_first_stage else ("literal" if cancel_first_stage is False else DEFAULT_FIRST_STAGE)
        elif cancel_first_stage is not None and (first_stage == "cancel") != bool(cancel_first_stage):
            raise ValueError(
                f"`cancel_first_stage={cancel_first_stage!r}` contradicts `first_stage={first_stage!r}` (give one of them)"
            )
        if first_stage not in FIRST_STAGES:
            raise ValueError(f"`first_stage` must be one of {FIRST_STAGES}, got {first_stage!r}")
        self.first_stage = first_stage
        self.cancel_first_stage = first_stage == "cancel"
        if observer not in OBSERVERS:
            raise ValueError(f"`observer` must be one of {OBSERVERS}, got {observer!r}")
        try:
            noise = np.broadcast_to(np.asarray(obs_noise, dtype=np.float64).reshape(-1), (4,)).copy()
        except ValueError:
            raise ValueError(f"`obs_noise` must be a number or 4 numbers >= 0, got {obs_noise!r}") from None
        if not (np.all(np.isfinite(noise)) and np.all(noise >= 0)):
            raise ValueError(f"`obs_noise` must be a number or 4 finite numbers >= 0, got {obs_noise!r}")
        if not (isinstance(observer_bandwidth, (int, float)) and math.isfinite(observer_bandwidth) and observer_bandwidth > 0):
            raise ValueError(f"`observer_bandwidth` must be a finite number > 0 (rad/s), got {observer_bandwidth!r}")
        self.obs_noise = tuple(float(v) for v in noise)
        self.observer_bandwidth = float(observer_bandwidth)
        if observer == "auto":
            observer = "kalman" if np.any(noise > 0) else "one_step"
        self.observer = observer if self.estimate else "none"
        self._kalman = _kalman_gains(self.dt, noise, self.d1max, self.d2max, self.observer_bandwidth) if self.observer == "kalman" else None
        self.snap_time = bool(snap_time)
        self.backend = resolve_backend(backend)
        if threads is not None and not (isinstance(threads, (int, np.integer)) and not isinstance(threads, bool) and threads >= 1):
            raise ValueError(f"`threads` must be None or an int >= 1, got {threads!r}")
        self.threads = None if threads is None else int(threads)
        g = self.gains
        #: The law's constants (:class:`ImplicitConstants`), an argument of the compiled law.
        self.constants = ImplicitConstants(
            g["alpha1"], g["alpha2"], g["beta1"], g["beta2"], self.d1max, self.d2max, self.dt,
            float(self.u_max[0]), float(self.u_max[1]), self._Ts, 1.0 if self.u2_first is None else self.u2_first,
            self.u2_first is None, first_stage == "closed", first_stage == "cancel", self.estimate,
            self.observer == "kalman", self.extrapolate_d2, self.saturation_aware,
        )
        self._constant_vector = np.array([float(v) for v in self.constants])

    @classmethod
    def _from_facts(cls, facts: EnvFacts) -> dict[str, Any]:
        return {**super()._from_facts(facts), "dt": facts.dt, "reference": facts.reference, "obs_noise": facts.obs_noise}

    @property
    def memory_fields(self) -> tuple[str, ...]:
        """Columns of this policy's memory row: :data:`MEMORY_FIELDS` (one-step estimate) or
        :data:`KALMAN_FIELDS` (Kalman observer)."""
        return KALMAN_FIELDS if self.observer == "kalman" else MEMORY_FIELDS

    # -- memory ----------------------------------------------------------------------------------
    def initial_state(self, n: int) -> np.ndarray:
        """A fresh memory for ``n`` envs (what ``state=None`` means)."""
        return np.zeros((n, len(self.memory_fields)))

    def _memory(self, state, episode_start, n: int) -> np.ndarray:
        """The memory rows for ``n`` observations, reset where ``episode_start``."""
        if state is None:
            return self.initial_state(n)
        mem = self._checked_state(state, n)
        if episode_start is not None:
            start = np.broadcast_to(episode_start, (n,))
            mem = np.where(start[:, None], 0.0, mem)
        return mem

    def _checked_state(self, state, n: int) -> np.ndarray:
        mem = np.asarray(state, dtype=np.float64)
        width = len(self.memory_fields)
        if mem.shape != (n, width):
            raise ValueError(
                f"`state` must be None or the array this policy returned, shape ({n}, {width}) "
                f"for {n} observation(s), got shape {mem.shape}"
            )
        return mem

    # -- the law ---------------------------------------------------------------------------------
    def _reference_increments(self, o):
        """Reference at ``t`` and its increments ``R`` over ``[t, t + dt]``, all float64 ``(N,)``."""
        dt = self.dt
        t = o["t"]
        if self.snap_time:
            k = np.rint(t / dt)
            t = np.where(np.abs(t / dt - k) < 0.1, k * dt, t)
        if self.reference is not None:
            # Vector envs step in lockstep: evaluate the reference once when every row shares t.
            tt = t[:1] if t.size > 1 and np.all(t == t[0]) else t
            xr = np.broadcast_to(self.reference.state(np.stack([tt, tt + dt], axis=-1)), t.shape + (2, 4))
            x2r, x4r = xr[:, 0, 1], xr[:, 0, 3]
            R = xr[:, 1] - xr[:, 0]
            R1, R2, R3, R4 = R[:, 0], R[:, 1], R[:, 2], R[:, 3]
            J1 = R1 - x2r * dt
            J3 = R3 - x4r * x2r * dt
        else:
            x2r, x4r, u1r, u2r = o["x2_ref"], o["x4_ref"], o["u1_ref"], o["u2_ref"]
            R2, R4 = u1r * dt, u2r * dt
            J1 = 0.5 * u1r * dt * dt
            J3 = 0.5 * (x4r * u1r + x2r * u2r) * dt * dt + u1r * u2r * dt**3 / 3.0
        return t, x2r, x4r, R2, R4, J1, J3

    def _periods(self, obs) -> np.ndarray:
        """The :class:`Period` table of a batch ``obs (N, >= 9)``: ``(1, 7)`` when the rows share it
        (a vector env in lockstep, with the reference object), else ``(N, 7)``."""
        t = obs[:, 8]
        if self.reference is not None and (t.shape[0] == 1 or (t[0] == t[-1] and (t == t[0]).all())):
            return self._shared_period(float(t[0]))
        else:
            terms = self._reference_increments(unpack_obs(np.asarray(obs, dtype=np.float64)))
        return np.stack(np.broadcast_arrays(*terms), axis=1)

    def _shared_period(self, t: float) -> np.ndarray:
        """:meth:`_reference_increments` for one time ``t``, on floats, as a ``(1, 7)`` table (the
        same operations; one evaluation of the reference at ``[t, t + dt]``). The last table is
        kept (callers must not write to it) for the next expert asking with the same reference object, ``dt``,
        ``snap_time`` and ``t``: in lockstep, the experts of a step (a policy, residual bases,
        safety nets) all ask for the same period."""
        key = (self.reference, self.dt, self.snap_time, t, math.copysign(1.0, t))  # (-0.0 == 0.0, but not its table)
        last = _LAST_PERIOD[0]
        if last is not None and last[0][0] is key[0] and last[0][1:] == key[1:]:
            return last[1]
        table = self._compute_shared_period(t)  # (callers only read it)
        _LAST_PERIOD[0] = (key, table)
        return table

    def _compute_shared_period(self, t: float) -> np.ndarray:
        dt = self.dt
        if self.snap_time:
            k = float(np.rint(t / dt))
            if abs(t / dt - k) < 0.1:
                # (k >= +0.0 only: a table's times are +0.0 upwards, the step alone keeps t = -0.0's sign)
                row = self._period_at_step(int(k)) if math.copysign(1.0, k) > 0 and k < 2.0**52 else None
                if row is not None:
                    return row
                t = k * dt
        x = self.reference.state(np.array([[t, t + dt]]))[0]
        x2r, x4r = float(x[0, 1]), float(x[0, 3])
        R1, R2, R3, R4 = (float(x[1, j] - x[0, j]) for j in range(4))
        return np.array([[t, x2r, x4r, R2, R4, R1 - x2r * dt, R3 - x4r * x2r * dt]])

    def _period_at_step(self, k: int) -> np.ndarray | None:
        """The ``(1, 7)`` period table at the snapped time ``k dt`` (``0 <= k < 2^52``), from a table
        of :data:`PERIOD_BLOCK` steps from ``k`` evaluated at once (kept for the next steps; one
        evaluation of the reference on a tiny array costs about as much as on a block of them), or
        ``None`` where the step is to be evaluated alone, as before (:class:`baselines.step_tables.StepTables`:
        a reference that is not a frozen dataclass; a block that raises, meets a floating-point
        event numpy's settings do not ignore, beyond a generated reference's table say, or is not
        finite: the step alone then raises or warns exactly as it did).

        The same operations, element by element, as for one time: the same bits."""
        ref, dt = self.reference, self.dt

        def finish(T, x):
            x2r, x4r = x[:, 0, 1], x[:, 0, 3]
            R = x[:, 1] - x[:, 0]
            # (left writeable, as every period table is: a read-only one is another type to numba, and
            # the law would be compiled a second time for it)
            return np.stack([T, x2r, x4r, R[:, 1], R[:, 3], R[:, 0] - x2r * dt, R[:, 2] - x4r * x2r * dt], axis=1)

        return _PERIODS.row(
            ref, dt, k,
            times=lambda k0: np.arange(k0, k0 + PERIOD_BLOCK, dtype=np.float64) * dt,  # (each k dt exactly as a float's)
            evaluate=lambda T: np.asarray(ref.state(np.stack([T, T + dt], axis=-1)), dtype=np.float64),
            shape=(PERIOD_BLOCK, 2, 4), finish=finish)

    def _run(self, obs, state, episode_start):
        """``(u, new state, action, nan)`` of a batch ``obs (N, >= 9)``: one compiled call (numba,
        ``nan``: whether an action is NaN), or the same law on numpy columns (``nan`` is ``None``)."""
        n = obs.shape[0]
        P = self._periods(obs)
        width = len(self.memory_fields) if self.estimate else 0
        K = self._kalman if self._kalman is not None else _NO_GAINS
        if self.backend == "numba":
            if state is None or not self.estimate:
                mem, start = _FRESH_ROW, np.ones(n, dtype=bool)
            else:
                mem = np.ascontiguousarray(self._checked_state(state, n))
                start = np.zeros(n, dtype=bool) if episode_start is None else np.broadcast_to(episode_start, (n,)).astype(bool)
            u, action, new = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, width))  # the policy's own memory width
            nan = _run_rows(self.threads, (self._constant_vector, K, (obs, P, mem, start), (u, new, action)))
            return u, (new if self.estimate else None), action, nan
        new = np.empty((n, 9))  # all nine memory slots; the policy's own width is returned
        mem = self._memory(state, episode_start, n) if self.estimate else np.zeros((n, 1))
        obs = np.asarray(obs, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u1, u2, memory = _implicit_law(self.constants, K, observation_record(obs.T), _period(P.T), mem.T)
            if self.estimate:
                for j in range(width):
                    new[:, j] = memory[j]
            u = np.stack(np.broadcast_arrays(u1, u2), axis=-1)
            action = np.clip(u / self.u_max, -1.0, 1.0)
        return u, (np.ascontiguousarray(new[:, :width]) if self.estimate else None), action, None

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = observation
        if self._compiled_batch(obs):
            batch = obs.reshape(-1, obs.shape[-1])
            start = check_episode_start(episode_start, batch.shape[0])
            _, new, a, nan = self._run(batch, state, start)
            if nan is not False:  # (the compiled law says; the numpy one is checked)
                check_actions_finite(a, obs)
            return (a[0] if obs.ndim == 1 else a), new
        return super().predict(observation, state, episode_start, deterministic)

    def control(self, obs, state=None, episode_start=None):
        return self._run(obs, state, episode_start)[:2]
