"""The NMPC of :mod:`baselines.nmpc`, solved without CasADi: condensed Gauss-Newton SQP in numba.

:class:`CondensedNMPC` poses the very same problem as :class:`~baselines.nmpc.NonlinearMPC` (the
sampled model, the weights relative to the bands and to ``u_max``, the input bounds, the implicit
expert's one-step disturbance estimate held over the horizon, the warm start from the shifted
previous solution, the fallbacks and the statistics: it *is* a ``NonlinearMPC``, with another
solver) and solves it by **single-shooting condensing**, since the initial state is fixed and the
states are free:

1. simulate the guess ``U`` from the measured ``x`` with the exact sampled model;
2. linearise the model along it (``A_k``, ``B_k``), condense the states away
   (``dX = S dU``, ``S`` the block lower-triangular sensitivities) and form the Gauss-Newton
   quadratic model of the (least-squares) cost in ``dU``: a box-constrained QP in ``2 N`` variables
   (``|U| <= u_max`` is the only constraint);
3. solve that QP exactly with a primal active-set method (Cholesky of the free block, ``<= 20``
   variables at N = 10), take the full step, repeat up to ``max_iter`` times or until the step is
   below ``tol`` (in units of ``u_scale``).

A fixed point of the iteration is a KKT point of the same NLP (the Gauss-Newton Hessian changes the
path, not the stationarity conditions), so with enough iterations it gives NonlinearMPC's solution
(``nmpc_condensed``, ``max_iter=200``: tested against FATROP). With ``max_iter=1`` and
``real_time_iteration=True`` it is a **real-time iteration** (Diehl's RTI: one linearisation and one QP per control period, from the
previous solution shifted), a different controller near fast transients: ``nmpc_rti``. No
line search: a full Gauss-Newton step per period, as in RTI.

Everything runs in one compiled function per solve (:func:`chained_env.jit.compiled`); numba is
required. The memory row keeps NonlinearMPC's layout (the multiple-shooting vector
``[X_0, U_0, ..., X_N]``; the multipliers, which this solver does not use, are stored as zeros).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from chained_env.jit import compiled, jitable

from .nmpc import HEAD_FIELDS, NonlinearMPC

__all__ = ["CondensedNMPC", "condensed_solve"]


@jitable
def _simulate(x0, U, d, dt, X):
    h2, h3 = dt * dt / 2.0, dt**3 / 3.0
    X[0, :] = x0
    for k in range(U.shape[0]):
        x1, x2, x3, x4 = X[k, 0], X[k, 1], X[k, 2], X[k, 3]
        w1, w2 = U[k, 0] + d[0], U[k, 1] + d[1]
        X[k + 1, 0] = x1 + x2 * dt + w1 * h2
        X[k + 1, 1] = x2 + w1 * dt
        X[k + 1, 2] = x3 + x4 * x2 * dt + (x4 * w1 + x2 * w2) * h2 + w1 * w2 * h3
        X[k + 1, 3] = x4 + w2 * dt


@jitable
def _box_qp(H, g, lo, hi, x, max_steps):
    """``min 0.5 y'Hy + g'y, lo <= y <= hi`` (H positive definite) by a primal active set, from
    ``x`` (clipped); returns the number of steps, -1 if it ran out of them."""
    n = g.shape[0]
    state = np.zeros(n, dtype=np.int64)  # -1 at lo, +1 at hi, 0 free
    for i in range(n):
        if x[i] <= lo[i]:
            x[i], state[i] = lo[i], -1
        elif x[i] >= hi[i]:
            x[i], state[i] = hi[i], 1
    free = np.empty(n, dtype=np.int64)
    L = np.empty((n, n))
    rhs = np.empty(n)
    y = np.empty(n)
    for step in range(max_steps):
        m = 0
        for i in range(n):
            if state[i] == 0:
                free[m] = i
                m += 1
        # The free block's minimiser with the active ones fixed: H_FF y = -(g_F + H_FA x_A).
        for a in range(m):
            i = free[a]
            s = -g[i]
            for j in range(n):
                if state[j] != 0:
                    s -= H[i, j] * x[j]
            rhs[a] = s
        for a in range(m):
            for b in range(a + 1):
                s = H[free[a], free[b]]
                for c in range(b):
                    s -= L[a, c] * L[b, c]
                if a == b:
                    if s <= 0.0:
                        return -1
                    L[a, a] = math.sqrt(s)
                else:
                    L[a, b] = s / L[b, b]
        for a in range(m):
            s = rhs[a]
            for c in range(a):
                s -= L[a, c] * y[c]
            y[a] = s / L[a, a]
        for a in range(m - 1, -1, -1):
            s = y[a]
            for c in range(a + 1, m):
                s -= L[c, a] * y[c]
            y[a] = s / L[a, a]
        # Step towards it, stopping at the first bound in the way.
        alpha, block, side = 1.0, -1, 0
        for a in range(m):
            i = free[a]
            p = y[a] - x[i]
            if p < 0.0 and x[i] + p < lo[i]:
                t = (lo[i] - x[i]) / p
                if t < alpha:
                    alpha, block, side = t, i, -1
            elif p > 0.0 and x[i] + p > hi[i]:
                t = (hi[i] - x[i]) / p
                if t < alpha:
                    alpha, block, side = t, i, 1
        for a in range(m):
            i = free[a]
            x[i] += alpha * (y[a] - x[i])
        if block >= 0:
            state[block] = side
            x[block] = lo[block] if side < 0 else hi[block]
            continue
        # The minimiser on this face: release the active bound whose multiplier has the wrong sign.
        worst, release = 0.0, -1
        for i in range(n):
            if state[i] != 0:
                gi = g[i]
                for j in range(n):
                    gi += H[i, j] * x[j]
                v = gi * state[i]  # > 0: the gradient pushes the variable back inside
                if v > worst:
                    worst, release = v, i
        if release < 0:
            return step + 1
        state[release] = 0
    return -1


def _condensed_solve_py(x0, xr, ur, d, u_prev, U, X, weights, settings):
    """Gauss-Newton SQP on the condensed problem, in place on ``U (N, 2)`` (the guess on entry) and
    ``X (N+1, 4)`` (its trajectory on exit); returns ``(iterations, ok, converged)``: ``ok`` is false when a QP
    failed or a result is not finite; ``converged`` whether the last step was below ``tol``).

    :param weights: ``(wq, wr, wrr, q_terminal)``: the state, input and input-rate weights, the terminal factor.
    :param settings: ``(bound, u_scale, dt, max_iter, tol)``: the input bounds and scales, the period, the
        iteration cap and the step tolerance."""
    wq, wr, wrr, q_terminal = weights
    bound, u_scale, dt, max_iter, tol = settings
    N = U.shape[0]
    n = 2 * N
    h2, h3 = dt * dt / 2.0, dt**3 / 3.0
    S = np.zeros((4, n))
    H = np.empty((n, n))
    g = np.empty(n)
    lo = np.empty(n)
    hi = np.empty(n)
    y = np.empty(n)
    it = 0
    converged = False
    for it in range(1, max_iter + 1):
        _simulate(x0, U, d, dt, X)
        H[:, :] = 0.0
        g[:] = 0.0
        S[:, :] = 0.0
        for k in range(N):
            # S_{k+1} = A_k S_k + B_k E_k, in units of u_scale.
            x2, x4 = X[k, 1], X[k, 3]
            w1, w2 = U[k, 0] + d[0], U[k, 1] + d[1]
            a02, a21, a23 = dt, x4 * dt + w2 * h2, x2 * dt + w1 * h2
            for c in range(2 * k):
                s0, s1, s2, s3 = S[0, c], S[1, c], S[2, c], S[3, c]
                S[0, c] = s0 + a02 * s1
                S[2, c] = s2 + a21 * s1 + a23 * s3
            b = ((h2, 0.0), (dt, 0.0), (x4 * h2 + w2 * h3, x2 * h2 + w1 * h3), (0.0, dt))
            for j in range(2):
                for i in range(4):
                    S[i, 2 * k + j] = b[i][j] * u_scale[j]
            wk = q_terminal if k == N - 1 else 1.0
            m = 2 * k + 2
            for i in range(4):
                wi = wq[i] * wk
                ri = wi * (X[k + 1, i] - xr[k + 1, i])
                for a in range(m):
                    sa = S[i, a]
                    if sa == 0.0:
                        continue
                    g[a] += sa * ri
                    for c in range(a + 1):
                        H[a, c] += wi * sa * S[i, c]
        for k in range(N):
            for j in range(2):
                a = 2 * k + j
                s = u_scale[j]
                H[a, a] += wr[j] * s * s
                g[a] += wr[j] * s * (U[k, j] - ur[k, j])
                if wrr[j] > 0.0:
                    prev = u_prev[j] if k == 0 else U[k - 1, j]
                    H[a, a] += wrr[j] * s * s
                    g[a] += wrr[j] * s * (U[k, j] - prev)
                    if k > 0:
                        H[a, a - 2] -= wrr[j] * s * s
                        H[a - 2, a - 2] += wrr[j] * s * s
                        g[a - 2] -= wrr[j] * s * (U[k, j] - prev)
                lo[a] = (-bound[j] - U[k, j]) / s
                hi[a] = (bound[j] - U[k, j]) / s
                y[a] = 0.0
        for a in range(n):
            for c in range(a):
                H[c, a] = H[a, c]
        if _box_qp(H, g, lo, hi, y, 10 * n + 10) < 0:
            return it, False, False
        step = 0.0
        for k in range(N):
            for j in range(2):
                U[k, j] += y[2 * k + j] * u_scale[j]
                step = max(step, abs(y[2 * k + j]))
        if not math.isfinite(step):
            return it, False, False
        if step < tol:
            converged = True
            break
    _simulate(x0, U, d, dt, X)
    for k in range(N + 1):
        for i in range(4):
            if not math.isfinite(X[k, i]):
                return it, False, False
    return it, True, converged


_SOLVE = compiled(_condensed_solve_py)


def condensed_solve(*args):
    """:func:`_condensed_solve_py`, compiled (``RuntimeError`` without numba: the solver needs it)."""
    if _SOLVE is None:
        raise RuntimeError("CondensedNMPC needs numba: pip install 'chained-env[fast]'")
    return _SOLVE(*args)


class CondensedNMPC(NonlinearMPC):
    """:class:`~baselines.nmpc.NonlinearMPC`'s problem, solved by condensed Gauss-Newton SQP in numba
    (see the module docstring). ``max_iter``: SQP iterations per control period; ``tol``: the step,
    in units of ``u_scale``, below which it has converged. A solve that has not converged within
    ``max_iter`` is a failure and falls back, as with NonlinearMPC's solvers, unless
    ``real_time_iteration`` (then ``max_iter=1`` is Diehl's RTI: the one step is applied).
    ``solver`` and ``solver_options`` are not used (``solver`` reads ``"condensed"``)."""

    def __init__(self, *, max_iter: int = 200, tol: float = 1e-9, real_time_iteration: bool = False, **kwargs: Any):
        kwargs.pop("solver", None)
        kwargs.pop("solver_options", None)
        super().__init__(max_iter=max_iter, tol=tol, **kwargs)
        self.solver = "condensed"
        self.real_time_iteration = bool(real_time_iteration)
        #: SQP iterations of each solve.
        self.iterations: list[int] = []

    def _build(self) -> None:
        if _SOLVE is None:
            raise RuntimeError("CondensedNMPC needs numba: pip install 'chained-env[fast]'")
        N, dt = self.horizon, self.dt
        self.nz, self.ng = 6 * N + 4, 4 * (N + 1)
        self.np_ = 4 + 4 * (N + 1) + 2 * N + 4
        self._wq = self.q / self.band**2
        self._wr = self.r / self.u_scale**2
        self._wrr = self.r_rate / self.u_scale**2
        self._bound = np.where(self.u_max >= 1e19, np.inf, self.u_max)
        lbz = np.full(self.nz, -np.inf)
        ubz = np.full(self.nz, np.inf)
        for k in range(N):
            i = 6 * k + 4
            lbz[i : i + 2], ubz[i : i + 2] = -self._bound, self._bound
        self._lbz, self._ubz = lbz, ubz
        self._zero_g = np.zeros(self.ng)
        self.memory_width = len(HEAD_FIELDS) + 2 * self.nz + self.ng
        h2, h3 = dt * dt / 2.0, dt**3 / 3.0

        def F(x, w):  # the sampled model (NonlinearMPC's _F), for a reference held from the observation
            x1, x2, x3, x4 = (float(v) for v in np.ravel(x))
            w1, w2 = (float(v) for v in np.ravel(w))
            return np.array([x1 + x2 * dt + w1 * h2, x2 + w1 * dt,
                             x3 + x4 * x2 * dt + (x4 * w1 + x2 * w2) * h2 + w1 * w2 * h3, x4 + w2 * dt])

        self._F = F

    def _solve(self, p: np.ndarray, z0: np.ndarray, lam_x0: np.ndarray, lam_g0: np.ndarray):
        N = self.horizon
        x0 = p[:4]
        xr = p[4 : 4 + 4 * (N + 1)].reshape(4, N + 1, order="F").T.copy()
        o = 4 + 4 * (N + 1)
        ur = p[o : o + 2 * N].reshape(2, N, order="F").T.copy()
        d, u_prev = p[o + 2 * N : o + 2 * N + 2].copy(), p[o + 2 * N + 2 : o + 2 * N + 4].copy()
        U = z0[: 6 * N].reshape(N, 6)[:, 4:6].copy()
        U = np.clip(U, -self._bound, self._bound)
        X = np.empty((N + 1, 4))
        try:
            it, ok, converged = condensed_solve(
                x0.copy(), xr, ur, d, u_prev, U, X, (self._wq, self._wr, self._wrr, float(self.q_terminal)),
                (self._bound, self.u_scale, float(self.dt), int(self.max_iter), float(self.tol)))
        except Exception:  # noqa: BLE001 - never end an episode: fall back
            return None, None, None, False
        self.iterations.append(int(it))
        z = np.concatenate([np.concatenate([X[:N], U], axis=1).ravel(), X[N]])
        # Not converged within max_iter: a failure (as for NonlinearMPC's solvers), except for the
        # real-time iteration, whose point is to stop there.
        ok = bool(ok) and (bool(converged) or self.real_time_iteration) and bool(np.all(np.isfinite(z)))
        return z, np.zeros(self.nz), np.zeros(self.ng), ok
