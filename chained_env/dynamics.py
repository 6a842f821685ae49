"""The plant: the disturbed chained form (paper eq. 5), n = 4, two inputs.

    x1' = x2
    x2' = u1 + d1(t)
    x3' = x4 * x2
    x4' = u2 + d2(t)

All public kernels work on arrays of shape ``(..., 4)`` (state), ``(..., 2)`` (input) and ``(...)``
(time), so the scalar env, the vector env, the experts' predictions and the tests share them.

Zero-order hold, integrator ``"exact"`` (the default). Over a period ``[t, t + h]`` with ``u``
held, write ``I(s)``, ``J(s)`` for the first and second integrals of ``d`` from ``t``
(:meth:`chained_env.disturbances.Signal.integrals`). Then, exactly,

    x2(t+s) = x2 + u1 s + I1(s)              x1(t+h) = x1 + x2 h + u1 h^2/2 + J1(h)
    x4(t+s) = x4 + u2 s + I2(s)
    x3(t+h) = x3 + x4 x2 h + (x4 u1 + x2 u2) h^2/2 + u1 u2 h^3/3                 (no d: exact)
                 + x2 J2(h) + x4 J1(h) + u1 K2 + u2 K1 + P                       (the coupling)

with the disturbance *moments* of the period (:func:`zoh_moments`)

    K_i = int_0^h s I_i(s) ds,     P = int_0^h I1(s) I2(s) ds.

``I, J`` at ``h`` are the signal's own (closed forms for the built-in families); ``K`` and ``P``
are 8-node Gauss-Legendre quadratures of the exact ``I`` (round-off for ``omega h`` up to about 2).
The state update given the moments, :func:`zoh_update`, uses arithmetic only, so the very same
function advances Python floats (the scalar env's fast path) and numpy arrays (the vector env):
the equations are written once. Integrator ``"rk4"``: classical Runge-Kutta on ``d(t)`` itself,
for comparison. ``substeps`` splits ``h`` into equal parts for either one (useful for disturbances
that are not smooth within a period).
"""

from __future__ import annotations

import numpy as np

from .disturbances import GL_NODES, GL_WEIGHTS, Signal
from .model import zoh_update  # the one state update (with the model, whose compiled step calls it)

__all__ = ["rhs", "zoh_step", "zoh_update", "zoh_moments", "INTEGRATORS"]

INTEGRATORS = ("exact", "rk4")


def rhs(x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``dx/dt`` of eq. (5) for state ``x (..., 4)``, input ``u (..., 2)``, disturbance ``d (..., 2)``."""
    x2, x4 = x[..., 1], x[..., 3]
    w = u + d
    return np.stack([x2, w[..., 0], x4 * x2, w[..., 1]], axis=-1)


def zoh_moments(d: Signal, t0, h) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Disturbance moments of the period ``[t0, t0 + h]``: ``(I, J, K, P)``.

    ``I = I(h)``, ``J = J(h)`` and ``K = int_0^h s I(s) ds`` have shape ``S + (2,)``,
    ``P = int_0^h I1(s) I2(s) ds`` has shape ``S``, for ``S`` the broadcast shape of ``t0`` and
    ``h``. One call of ``d.integrals`` serves all of them (8 Gauss nodes plus the end point).
    """
    t0 = np.asarray(t0, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    t0, h = np.broadcast_arrays(t0, h)
    taus = np.concatenate([h[..., None] * GL_NODES, h[..., None]], axis=-1)
    i_all, j_all = d.integrals(t0[..., None], taus)
    i_nodes = i_all[..., :-1, :]
    s = taus[..., :-1]
    k = h[..., None] * np.sum((GL_WEIGHTS * s)[..., None] * i_nodes, axis=-2)
    p = h * np.sum(GL_WEIGHTS * (i_nodes[..., 0] * i_nodes[..., 1]), axis=-1)
    return i_all[..., -1, :], j_all[..., -1, :], k, p


def _exact_step(x, u, t, h, d: Signal):
    x1, x2, x3, x4 = np.moveaxis(x, -1, 0)
    u1, u2 = np.moveaxis(u, -1, 0)
    i, j, k, p = zoh_moments(d, t, h)
    h = np.broadcast_to(h, p.shape)
    new = zoh_update(
        (x1, x2, x3, x4), (u1, u2), (h, 0.5 * h * h, h * h * h / 3.0),
        (i[..., 0], i[..., 1], j[..., 0], j[..., 1], k[..., 0], k[..., 1], p),
    )
    return np.stack(np.broadcast_arrays(*new), axis=-1)


def _rk4_step(x, u, t, h, d: Signal):
    hh = np.asarray(h)[..., None]
    k1 = rhs(x, u, d.value(t))
    k2 = rhs(x + 0.5 * hh * k1, u, d.value(t + 0.5 * h))
    k3 = rhs(x + 0.5 * hh * k2, u, d.value(t + 0.5 * h))
    k4 = rhs(x + hh * k3, u, d.value(t + h))
    return x + hh / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def zoh_step(
    x: np.ndarray,
    u: np.ndarray,
    t: np.ndarray | float,
    dt: np.ndarray | float,
    disturbance: Signal,
    substeps: int = 1,
    integrator: str = "exact",
) -> np.ndarray:
    """Advance ``x`` from ``t`` to ``t + dt`` with ``u`` held constant (zero-order hold).

    :param x: state, shape ``(..., 4)``, float64.
    :param u: input held over the period, shape ``(..., 2)``.
    :param t: start time(s) in s, broadcastable to ``x.shape[:-1]``.
    :param dt: period(s) in s, > 0 (an array serves references evaluated at several offsets).
    :param disturbance: the signal added to ``u`` (a realised disturbance, or a reference input).
    :param substeps: equal sub-periods, >= 1.
    :param integrator: ``"exact"`` (closed forms plus Gauss quadrature) or ``"rk4"``.
    :return: the state at ``t + dt``, shape ``(..., 4)``.
    """
    step = _exact_step if integrator == "exact" else _rk4_step
    if integrator not in INTEGRATORS:
        raise ValueError(f"`integrator` must be one of {INTEGRATORS}, got {integrator!r}")
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    h = np.asarray(dt, dtype=np.float64) / substeps
    for k in range(substeps):
        x = step(x, u, t + k * h, h, disturbance)
    return x
