"""The plant: the disturbed chained form (paper eq. 5), n = 4, two inputs.

    x1' = x2
    x2' = u1 + d1(t)
    x3' = x4 * x2
    x4' = u2 + d2(t)

All kernels work on arrays of shape ``(..., 4)`` (state), ``(..., 2)`` (input) and ``(...)``
(time), so the scalar env, the vector env, the experts' predictions and the tests share them.

Zero-order hold, integrator ``"exact"`` (the default). Over a period ``[t, t + h]`` with ``u``
held, write ``I(tau)``, ``J(tau)`` for the first and second integrals of ``d`` from ``t``
(:meth:`chained_env.disturbances.Signal.integrals`). Then, exactly,

    x2(t+tau) = x2 + u1 tau + I1(tau)        x1(t+h) = x1 + x2 h + u1 h^2/2 + J1(h)
    x4(t+tau) = x4 + u2 tau + I2(tau)
    x3(t+h)   = x3 + x4 x2 h + (x4 u1 + x2 u2) h^2/2 + u1 u2 h^3/3                (no d: exact)
                   + int_0^h [I2 (x2 + u1 s) + I1 (x4 + u2 s) + I1 I2] ds        (8-node Gauss)

Only the disturbance coupling of x3 is a quadrature; for the closed-form disturbances the error
is at round-off for ``omega h`` up to about 2. Integrator ``"rk4"``: classical Runge-Kutta on
``d(t)`` itself, for comparison. ``substeps`` splits ``h`` into equal parts for either one
(useful for disturbances that are not smooth within a period).
"""

from __future__ import annotations

import numpy as np

from .disturbances import GL_NODES, GL_WEIGHTS, Signal

__all__ = ["rhs", "zoh_step", "INTEGRATORS"]

INTEGRATORS = ("exact", "rk4")


def rhs(x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``dx/dt`` of eq. (5) for state ``x (..., 4)``, input ``u (..., 2)``, disturbance ``d (..., 2)``."""
    x2, x4 = x[..., 1], x[..., 3]
    w = u + d
    return np.stack([x2, w[..., 0], x4 * x2, w[..., 1]], axis=-1)


def _exact_step(x, u, t, h, d: Signal):
    x1, x2, x3, x4 = np.moveaxis(x, -1, 0)
    u1, u2 = np.moveaxis(u, -1, 0)
    h = np.broadcast_to(h, np.broadcast_shapes(np.shape(t), np.shape(h)))
    # One call gives I at the Gauss nodes and I, J at the end of the period.
    taus = np.concatenate([h[..., None] * GL_NODES, h[..., None]], axis=-1)
    i_all, j_all = d.integrals(np.asarray(t, dtype=float)[..., None], taus)
    i_nodes, i_end, j_end = i_all[..., :-1, :], i_all[..., -1, :], j_all[..., -1, :]
    s = taus[..., :-1]
    i1, i2 = i_nodes[..., 0], i_nodes[..., 1]
    coupling = h * np.sum(
        GL_WEIGHTS * (i2 * (x2[..., None] + u1[..., None] * s) + i1 * (x4[..., None] + u2[..., None] * s) + i1 * i2),
        axis=-1,
    )
    h2 = h * h
    x1n = x1 + x2 * h + 0.5 * u1 * h2 + j_end[..., 0]
    x2n = x2 + u1 * h + i_end[..., 0]
    x3n = x3 + x4 * x2 * h + 0.5 * (x4 * u1 + x2 * u2) * h2 + u1 * u2 * h2 * h / 3.0 + coupling
    x4n = x4 + u2 * h + i_end[..., 1]
    return np.stack([x1n, x2n, x3n, x4n], axis=-1)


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
