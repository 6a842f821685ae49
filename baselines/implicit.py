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

import math
from typing import Any

import numpy as np

from chained_env.references import Reference

from .fixed_time import PAPER_GAINS, FixedTimeBase
from .policy import EnvFacts, unpack_obs

__all__ = [
    "DEFAULT_FIRST_STAGE", "FIRST_STAGES", "KALMAN_FIELDS", "LEGACY_OPTIONS", "MEMORY_FIELDS", "OBSERVERS",
    "ImplicitFixedTimeExpert", "implicit_sign_target", "solve_surface",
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


def _sig_half(z: np.ndarray) -> np.ndarray:
    """``sig(z)^(1/2)`` with ``sqrt`` (correctly rounded: batched and single results agree)."""
    return np.sign(z) * np.sqrt(np.abs(z))


def surface_exact(a: np.ndarray, b: np.ndarray, alpha1: float, beta1: float) -> np.ndarray:
    """``s(a, b)`` of eq. (14), signed, with only ``+ - * sqrt`` (bit-identical across batch sizes)."""
    return b + _sig_half(b * np.abs(b) + a * (alpha1 + beta1 * a * a))


def _where(cond, a, b):
    """``a`` where ``cond`` else ``b`` (numpy; the compiled solvers bind a scalar version)."""
    return np.where(cond, a, b)


def _clip(x, lo, hi):
    """``np.clip`` (the compiled solvers bind ``minimum(maximum(x, lo), hi)`` on floats)."""
    return np.clip(x, lo, hi)


def _target_prelude(s, K, dt: float, alpha2: float, beta2: float):
    """``(r, pos, z0)`` of :func:`implicit_sign_target`: ``r = |s| - 2 K dt`` (0 where not positive),
    where it is positive, and Newton's start, the smallest of three upper bounds. numpy on both
    backends (its ``cbrt``, whose last bit may depend on the CPU's numpy build, is computed once)."""
    r = np.abs(s) - 2.0 * K * dt
    pos = r > 0.0
    r = np.where(pos, r, 0.0)
    sa, sb = math.sqrt(alpha2), math.sqrt(beta2)
    return r, pos, np.minimum(np.minimum(np.sqrt(r), r / (dt * sa)), np.cbrt(r / (dt * sb)))


def _target_step(z, r, dt, alpha2, beta2):
    """One Newton step of :func:`implicit_sign_target` (arrays or floats)."""
    z2 = z * z
    z4b = beta2 * (z2 * z2)
    q = np.sqrt(alpha2 + z4b)
    # F'(z) >= dt sqrt(alpha2) > 0: no guard needed; the max keeps z >= 0 under round-off.
    return np.maximum(z - (z2 + dt * z * q - r) / (2.0 * z + dt * (q + 2.0 * z4b / q)), 0.0)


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
    r, pos, z = _target_prelude(s, K, dt, alpha2, beta2)
    done = ~pos
    for _ in range(iters):
        z_next = _target_step(z, r, dt, alpha2, beta2)
        done = _converged(z_next, z, done)  # rows at round-off keep their value (see solve_surface)
        z = np.where(done, z, z_next)
        if done.all():
            break
    return np.where(pos, np.sign(s) * (z * z), 0.0)


def _at_roundoff(new, old):
    """Whether an iterate moved by at most 4 ulps (Newton at round-off); arrays or floats."""
    return np.abs(new - old) <= 8.9e-16 * np.abs(old)


def _converged(new, old, done):
    """Rows already done, or at round-off (:func:`_at_roundoff`)."""
    return done | _at_roundoff(new, old)


def _closed_form_b(c, k, sigma):
    """Root of the piecewise quadratic ``b|b| + (b - sigma)|b - sigma| + k b + c = 0``, ``k >= 0``.

    With ``c = h(A)`` and ``k = rho h'(A)`` it is ``G`` with ``h`` linearised at ``A``: exact for
    ``rho = 0`` and accurate near the surface, where Newton then needs a step or two. Quadratic
    roots are taken in their cancellation-free form. Arrays (callers silence numpy's warnings) or
    floats.
    """
    sg = _where(sigma < 0.0, -1.0, 1.0)
    m, cc = sigma * sg, c * sg  # the odd symmetry (b, sigma, c) -> -(b, sigma, c) reduces to sigma >= 0
    m2 = m * m
    # b >= sigma: 2 b^2 + B b + C = 0, larger root (C <= -k sigma <= 0 there).
    B, C = k - 2.0 * m, m2 + cc
    q = np.sqrt(np.maximum(B * B - 8.0 * C, 0.0))
    above = _where(B >= 0.0, -2.0 * C / (B + q), 0.25 * (q - B))
    # b <= 0: 2 b^2 - B' b + C' = 0, smaller root (C' <= 0 there).
    Bp, Cp = 2.0 * m + k, m2 - cc
    below = 2.0 * Cp / (Bp + np.sqrt(np.maximum(Bp * Bp - 8.0 * Cp, 0.0)))
    # 0 <= b <= sigma: linear.
    middle = (m2 - cc) / (2.0 * m + k)
    b = _where(m2 + k * m + cc <= 0.0, above, _where(cc >= m2, below, middle))
    return sg * _where(np.isfinite(b), b, 0.0)


def _h(a, alpha1, beta1):
    """``h(a) = alpha1 a + beta1 a^3`` as :func:`solve_surface` evaluates it."""
    return a * (alpha1 + beta1 * a * a)


def _surface_cbrt(A, rho, sigma, beta1):
    """``cbrt`` of :func:`solve_surface`'s second start (numpy on both backends, as in
    :func:`_target_prelude`): ``a = A + rho b`` small, ``a = -cbrt(P(b)/beta1)`` at ``b = -A/rho``."""
    b0 = np.where(rho > 0.0, -A / rho, 0.0)
    d0 = b0 - sigma
    return np.cbrt((b0 * np.abs(b0) + d0 * np.abs(d0)) / beta1)


def _surface_start(A, rho, sigma, cb, alpha1, beta1):
    """``(b, lo, hi)``: :func:`solve_surface`'s bracket and its better start (arrays or floats)."""
    m_lo, m_hi = np.minimum(sigma, 0.0), np.maximum(sigma, 0.0)
    lo = m_lo - np.sqrt(np.maximum(_h(A + rho * m_lo, alpha1, beta1), 0.0))
    hi = m_hi + np.sqrt(np.maximum(-_h(A + rho * m_hi, alpha1, beta1), 0.0))
    # Two starts: the root with h linearised at A (exact for rho = 0) and the one where the cubic
    # dominates (cb). Both evaluations shrink the bracket; Newton starts from the one with the smaller |G|.
    c1 = _clip(_closed_form_b(_h(A, alpha1, beta1), rho * (alpha1 + 3.0 * beta1 * A * A), sigma), lo, hi)
    c2 = _where(rho > 0.0, (-cb - A) / rho, c1)
    c2 = _clip(_where(np.isfinite(c2), c2, c1), lo, hi)
    d = c1 - sigma
    g1 = c1 * np.abs(c1) + d * np.abs(d) + _h(A + rho * c1, alpha1, beta1)
    lo = _where(g1 < 0.0, np.maximum(lo, c1), lo)
    hi = _where(g1 > 0.0, np.minimum(hi, c1), hi)
    d = c2 - sigma
    g2 = c2 * np.abs(c2) + d * np.abs(d) + _h(A + rho * c2, alpha1, beta1)
    lo = _where(g2 < 0.0, np.maximum(lo, c2), lo)
    hi = _where(g2 > 0.0, np.minimum(hi, c2), hi)
    return _where(np.abs(g2) < np.abs(g1), c2, c1), lo, hi


def _surface_step(b, lo, hi, A, rho, sigma, alpha1, beta1):
    """One safeguarded Newton step of :func:`solve_surface`: ``(b_next, lo, hi)`` (arrays or floats)."""
    a = rho * b + A
    d = b - sigma
    ab, ad = np.abs(b), np.abs(d)
    a2 = a * a
    g = b * ab + d * ad + a * (alpha1 + beta1 * a2)
    dg = 2.0 * (ab + ad) + rho * (alpha1 + 3.0 * beta1 * a2)
    neg = g < 0.0
    lo = _where(neg, b, lo)
    hi = _where(neg, hi, b)
    # A Newton step that leaves the bracket (or is NaN: dg = 0 at a double root at 0) falls back
    # to bisection; at a root, g = 0 and the step stays put.
    step = b - g / dg
    return _where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi)), lo, hi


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
        b, lo, hi = _surface_start(A, rho, sigma, _surface_cbrt(A, rho, sigma, beta1), alpha1, beta1)
        done = np.zeros(b.shape, dtype=bool)
        for _ in range(iters):
            b_next, lo, hi = _surface_step(b, lo, hi, A, rho, sigma, alpha1, beta1)
            # A row whose Newton step has reached round-off is frozen; the loop stops when all are.
            # Each row's result depends on its own iterates only, so batched and single solves agree
            # (and the compiled solver, which runs row by row, agrees bitwise).
            done = _converged(b_next, b, done)
            b = np.where(done, b, b_next)
            if done.all():
                break
    return b


# -- compiled solvers (numba; the same step functions, row by row) -----------------------------------
def _target_rows_py(s, r, pos, z0, dt, alpha2, beta2, iters, out):
    """:func:`implicit_sign_target` after its prelude, one row at a time (each row stops where the
    batched loop would freeze it)."""
    for i in range(out.shape[0]):
        if not pos[i]:
            out[i] = 0.0
            continue
        z = z0[i]
        for _ in range(iters):
            z_next = _target_step(z, r[i], dt, alpha2, beta2)
            if _at_roundoff(z_next, z):
                break
            z = z_next
        out[i] = np.sign(s[i]) * (z * z)


def _surface_rows_py(A, rho, sigma, cb, alpha1, beta1, iters, out):
    """:func:`solve_surface` after its ``cbrt``, one row at a time."""
    for i in range(out.shape[0]):
        a, p, sg = A[i], rho[i], sigma[i]
        b, lo, hi = _surface_start(a, p, sg, cb[i], alpha1, beta1)
        for _ in range(iters):
            b_next, lo, hi = _surface_step(b, lo, hi, a, p, sg, alpha1, beta1)
            if _at_roundoff(b_next, b):
                break
            b = b_next
        out[i] = b


def _scalar_where(cond, a, b):
    return a if cond else b


def _scalar_clip(x, lo, hi):
    return np.minimum(np.maximum(x, lo), hi)


_SOLVERS = None


def _compiled_solvers():
    """``(target_rows, surface_rows)`` compiled from the step functions above (built on first use;
    ``None`` without numba)."""
    global _SOLVERS
    if _SOLVERS is None:
        from chained_env import jit as _fused

        if not _fused.AVAILABLE:
            return None
        jit, compile_with = _fused.inline_jit, _fused.compile_with
        where_c, clip_c = jit(_scalar_where), jit(_scalar_clip)
        step_t = compile_with(_target_step, inline=True)
        closed = compile_with(_closed_form_b, inline=True, _where=where_c)
        h_c, at_c = jit(_h), jit(_at_roundoff)
        start_s = compile_with(_surface_start, inline=True, _where=where_c, _clip=clip_c, _closed_form_b=closed, _h=h_c)
        step_s = compile_with(_surface_step, inline=True, _where=where_c)
        _SOLVERS = (
            compile_with(_target_rows_py, _target_step=step_t, _at_roundoff=at_c),
            compile_with(_surface_rows_py, _surface_start=start_s, _surface_step=step_s, _at_roundoff=at_c),
        )
    return _SOLVERS


def _solve_target(solvers, s, K, dt, alpha2, beta2):
    """:func:`implicit_sign_target` on 1-D rows, compiled when ``solvers`` (bitwise the same)."""
    if solvers is None:
        return implicit_sign_target(s, K, dt, alpha2, beta2)
    s = np.ascontiguousarray(s, dtype=np.float64)
    r, pos, z0 = _target_prelude(s, K, dt, alpha2, beta2)
    out = np.empty(s.shape)
    solvers[0](s, np.ascontiguousarray(r), np.ascontiguousarray(pos), np.ascontiguousarray(z0), dt, alpha2, beta2, TARGET_ITERS, out)
    return out


def _solve_surface(solvers, A, rho, sigma, alpha1, beta1):
    """:func:`solve_surface` on 1-D rows, compiled when ``solvers`` (bitwise the same)."""
    if solvers is None:
        return solve_surface(A, rho, sigma, alpha1, beta1)
    A, rho, sigma = (np.asarray(v, dtype=np.float64) for v in (A, rho, sigma))
    shape = np.broadcast_shapes(A.shape, rho.shape, sigma.shape)
    # Own, writeable, contiguous rows (a broadcast view would be none of these).
    A, rho, sigma = (np.ascontiguousarray(v) if v.shape == shape else np.broadcast_to(v, shape).copy() for v in (A, rho, sigma))
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        cb = _surface_cbrt(A, rho, sigma, beta1)
    out = np.empty(A.shape)
    solvers[1](A, rho, sigma, cb, alpha1, beta1, SURFACE_ITERS, out)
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


def _observer_correct(Z, Y, K, out):
    """Measurement update of the observer: ``out = Z + K (Y - H Z)``, field by field.

    ``Z (8, ...)``: the a priori state (:data:`KALMAN_FIELDS` without ``n_seen``); ``Y (4, ...)``:
    the measured errors; ``K``: :func:`_kalman_gains`. Columns (numpy) or one env (compiled rows)."""
    n1 = Y[0] - Z[0]
    n2 = Y[1] - Z[1]
    for j in range(4):
        out[j] = Z[j] + (K[2 * j] * n1 + K[2 * j + 1] * n2)
    out[4] = Z[4] + K[11] * (Y[2] - Z[4])
    n4 = Y[3] - Z[5]
    for j in range(3):
        out[5 + j] = Z[5 + j] + K[8 + j] * n4


def _observer_predict(Z, U, P, dt, out):
    """Time update: the a priori state at the next sample from the corrected ``Z (8, ...)``, the
    applied controls ``U (2, ...)`` and the reference terms ``P = (x2_ref, x4_ref, R2, R4, J1, J3)``
    of the period (as in the law's prediction; the disturbance held at its estimated mean over it)."""
    e1, e2, d1, v1, e3, e4, d2, v2 = Z[0], Z[1], Z[2], Z[3], Z[4], Z[5], Z[6], Z[7]
    x2r, x4r, R2, R4, J1, J3 = P[0], P[1], P[2], P[3], P[4], P[5]
    dt2 = dt * dt
    w1 = U[0] + (d1 + v1 * (0.5 * dt))
    w2 = U[1] + (d2 + v2 * (0.5 * dt))
    x2, x4 = e2 + x2r, e4 + x4r
    out[0] = e1 + e2 * dt + (U[0] + d1) * (0.5 * dt2) + v1 * (dt2 * dt / 6.0) - J1
    out[1] = e2 + (U[0] + d1) * dt + v1 * (0.5 * dt2) - R2
    out[2] = d1 + v1 * dt
    out[3] = v1
    out[4] = e3 + (e4 * x2 + x4r * e2) * dt + (x4 * w1 + x2 * w2) * (0.5 * dt2) + w1 * w2 * (dt2 * dt / 3.0) - J3
    out[5] = e4 + (U[1] + d2) * dt + v2 * (0.5 * dt2) - R4
    out[6] = d2 + v2 * dt
    out[7] = v2


def _observer_rows_py(Z, Y, K, out):
    """:func:`_observer_correct` one env (column) at a time: the compiled twin of the numpy pass."""
    for i in range(Z.shape[1]):
        _observer_correct(Z[:, i], Y[:, i], K, out[:, i])


def _observer_predict_rows_py(Z, U, P, dt, out):
    """:func:`_observer_predict` one env (column) at a time."""
    for i in range(Z.shape[1]):
        _observer_predict(Z[:, i], U[:, i], P[:, i], dt, out[:, i])


_OBSERVER = None


def _compiled_observer():
    """``(correct_rows, predict_rows)`` compiled from :func:`_observer_correct` and
    :func:`_observer_predict` (``None`` without numba)."""
    global _OBSERVER
    if _OBSERVER is None:
        from chained_env import jit as _fused

        if not _fused.AVAILABLE:
            return None
        compile_with = _fused.compile_with
        corr = compile_with(_observer_correct, inline=True)
        pred = compile_with(_observer_predict, inline=True)
        _OBSERVER = (
            compile_with(_observer_rows_py, _observer_correct=corr),
            compile_with(_observer_predict_rows_py, _observer_predict=pred),
        )
    return _OBSERVER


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
    :param backend: ``"auto"`` (numba when installed), ``"numba"`` or ``"numpy"``: how the two
        Newton solves run (row by row, compiled, or as numpy passes); bitwise the same actions.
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
        from chained_env.jit import resolve_backend

        self.backend = resolve_backend(backend)
        self._solvers = _compiled_solvers() if self.backend == "numba" else None
        self._observer_rows = _compiled_observer() if self.backend == "numba" and self._kalman is not None else None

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
        if state is None:
            return self.initial_state(n)
        mem = np.asarray(state, dtype=np.float64)
        width = len(self.memory_fields)
        if mem.shape != (n, width):
            raise ValueError(
                f"`state` must be None or the array this policy returned, shape ({n}, {width}) "
                f"for {n} observation(s), got shape {mem.shape}"
            )
        if episode_start is not None:
            start = np.broadcast_to(episode_start, (n,))
            mem = np.where(start[:, None], 0.0, mem)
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

    def control(self, obs, state=None, episode_start=None):
        n = obs.shape[0]
        o = unpack_obs(obs)
        g = self.gains
        a1, a2, b1, b2 = g["alpha1"], g["alpha2"], g["beta1"], g["beta2"]
        dt = self.dt
        e1, e2, e3, e4 = o["e1"], o["e2"], o["e3"], o["e4"]
        t, x2r, x4r, R2, R4, J1, J3 = self._reference_increments(o)
        x2, x4 = e2 + x2r, e4 + x4r

        mem = self._memory(state, episode_start, n) if self.estimate else None
        if self.observer == "kalman":
            # Correct the stored prediction with the measurement (the first sample initialises it:
            # errors as measured, no disturbance), then act on the estimates.
            Y = np.stack([e1, e2, e3, e4])
            Z = np.where(mem[:, 0] >= 1, mem[:, 1:].T, np.concatenate([Y[:2], np.zeros((2, n)), Y[2:], np.zeros((2, n))]))
            Z = np.ascontiguousarray(Z)
            Zc = np.empty_like(Z)
            if self._observer_rows is None:
                _observer_correct(Z, Y, self._kalman, Zc)
            else:
                self._observer_rows[0](Z, np.ascontiguousarray(Y), self._kalman, Zc)
            e1, e2, e3, e4 = Zc[0], Zc[1], Zc[4], Zc[5]
            x2, x4 = e2 + x2r, e4 + x4r
            d1_hat = np.clip(Zc[2] + Zc[3] * (0.5 * dt), -self.d1max, self.d1max)
            d2_hat = np.clip(Zc[6] + Zc[7] * (0.5 * dt), -self.d2max, self.d2max)
        elif self.estimate:
            seen = mem[:, 0]
            m1 = np.clip((x2 - mem[:, 1] - mem[:, 3] * dt) / dt, -self.d1max, self.d1max)
            m2 = np.clip((x4 - mem[:, 2] - mem[:, 4] * dt) / dt, -self.d2max, self.d2max)
            m1 = np.where(seen >= 1, m1, 0.0)
            m2 = np.where(seen >= 1, m2, 0.0)
            d1_hat = m1
            if self.extrapolate_d2:
                d2_hat = np.where(seen >= 2, np.clip(2.0 * m2 - mem[:, 5], -self.d2max, self.d2max), m2)
            else:
                d2_hat = m2
        else:
            d1_hat = d2_hat = np.zeros(n)

        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # Sigma1: (a, b) = (e1+, e2+), a = A1 + (dt/2) b.
            s1 = surface_exact(e1, e2, a1, b1)
            K1 = 0.5 * (a1 + 3.0 * b1 * e1 * e1) + self.d1max
            sigma1 = _solve_target(self._solvers, s1, K1, dt, a2, b2)
            A1 = e1 + 0.5 * (e2 + R2) * dt - J1
            b1_ = _solve_surface(self._solvers, A1, 0.5 * dt, sigma1, a1, b1)
            u1 = (b1_ - e2 + R2) / dt - d1_hat
            if self.saturation_aware:
                u1 = np.clip(u1, -self.u_max[0], self.u_max[0])

        late = t >= self._Ts if self.first_stage != "closed" else np.ones(n, dtype=bool)
        if np.any(late):  # before Ts (all rows), Sigma2 is open loop: skip its solve
            # Sigma2: (a, b) = (e3+, zeta4+), a = A2 + rho2 b, with the applied u1.
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                w1 = u1 + d1_hat
                x2r_next = x2r + R2
                q = 0.5 * x2 * dt + w1 * (dt * dt / 3.0)
                rho2 = np.maximum(q / x2r_next, 0.0)
                A2 = e3 + (e4 * x2 + x4r * e2) * dt + (0.5 * dt * dt) * x4 * w1 - J3 + (R4 - e4) * q
                s2 = surface_exact(e3, e4 * x2r, a1, b1)
                K2 = 0.5 * (a1 + 3.0 * b1 * e3 * e3) + self.d2max * np.abs(x2r)
                sigma2 = _solve_target(self._solvers, s2, K2, dt, a2, b2)
                b2_ = _solve_surface(self._solvers, A2, rho2, sigma2, a1, b1)
                u2_late = (b2_ / x2r_next - e4 + R4) / dt - d2_hat
        else:
            u2_late = 0.0

        u2_early = o["u2_ref"] if self.u2_first is None else np.full(n, self.u2_first)
        if self.cancel_first_stage:
            u2_early = u2_early - d2_hat
        u2 = np.where(late, u2_late, u2_early)
        if self.saturation_aware:
            u2 = np.clip(u2, -self.u_max[1], self.u_max[1])
        u = np.stack([u1, u2], axis=-1)
        if not self.estimate:
            return u, None
        applied = np.clip(u, -self.u_max, self.u_max)
        if self.observer == "kalman":
            U = np.ascontiguousarray(applied.T)
            Pr = np.ascontiguousarray(np.stack(np.broadcast_arrays(x2r, x4r, R2, R4, J1, J3)))
            Zp = np.empty_like(Zc)
            if self._observer_rows is None:
                _observer_predict(Zc, U, Pr, dt, Zp)
            else:
                self._observer_rows[1](Zc, U, Pr, dt, Zp)
            return u, np.concatenate([np.minimum(mem[:, :1] + 1.0, 2.0), Zp.T], axis=1)
        new = np.stack([np.minimum(mem[:, 0] + 1.0, 2.0), x2, x4, applied[:, 0], applied[:, 1], m2], axis=-1)
        return u, new
