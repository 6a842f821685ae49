"""The batched tracking problem: one implementation behind the scalar and the vector env.

:class:`TrackingCore` holds the state of a batch of envs (batch shape ``()`` for the scalar env,
``(n,)`` for the vector env) and advances all of them with the shared kernels
(:func:`chained_env.dynamics.zoh_update`, :func:`step_cost`'s terms, :func:`observe`'s bounds).
Randomness is drawn per env, from that env's own generator, in the same order as a scalar env
would, so ``n`` scalar envs and one vector env seeded alike give the same rollouts, bitwise.

Speed comes from three facts, none of which changes the maths:

- Everything that depends on time only is tabulated once on the grid ``t = k dt``: the reference
  ``x_ref, u_ref`` and its (clipped, float32) part of the observation, and the disturbance
  moments of every period (:func:`chained_env.dynamics.zoh_moments`). For a sum of sines the table
  holds ``sin, cos`` of ``w t`` only; the moments are linear in ``sin, cos`` of ``w t + phase``
  (bilinear for ``P``) with coefficients computed once from ``zoh_moments`` itself, and an env's
  phases enter through ``cos(phase), sin(phase)``, computed at reset. So a step evaluates no
  transcendental function.
- The batched state is stored by component, ``X`` of shape ``(4, n)``, and the kernels are
  written on components with arithmetic only, so each numpy call works on a contiguous row.
- :class:`FastScalarCore` runs the *same* functions on Python floats for the scalar env (numpy
  costs microseconds per call on tiny arrays); IEEE arithmetic in the same order gives bitwise the
  same numbers as the batched path, which the tests check.
- With numba installed (the ``fast`` extra; ``backend="auto"``), :mod:`chained_env._fused` runs a
  tabulated step as one compiled loop over the envs, and the scalar core's step as one compiled
  call, both built from these same functions (:func:`chained_env.dynamics.zoh_update`,
  :func:`_outcome`); resets draw straight from each env's PCG64. Bitwise the same numbers again
  (tests/test_fused.py); ``backend="numpy"`` keeps the numpy/Python paths.

Disturbance families that cannot be tabulated (re-drawn signals such as Ornstein-Uhlenbeck noise),
grids longer than ``TABLE_ROWS_MAX`` and ``integrator="rk4"`` take the generic path: the
disturbance's own ``integrals``/``value`` through :func:`chained_env.dynamics.zoh_step`, every step.
"""

from __future__ import annotations

import math
import numbers
import operator
from typing import Any

import numpy as np

from .disturbances import Disturbance, SumOfSines, make_disturbance
from .dynamics import zoh_moments, zoh_step, zoh_update
from .params import EnvParams
from .references import make_reference

__all__ = [
    "TrackingCore",
    "FastScalarCore",
    "make_core",
    "RESET_OPTIONS",
    "OBS_NAMES",
    "OBS_INDEX",
    "observation_bounds",
    "observe",
    "step_cost",
    "check_action",
    "post_end_outputs",
    "POST_END_REWARD",
    "POST_END_WARNING",
    "TABLE_ROWS_MAX",
]

#: Observation layout; experts read it by name, so it is part of the public contract.
OBS_NAMES = ("e1", "e2", "e3", "e4", "x2_ref", "x4_ref", "u1_ref", "u2_ref", "t")
OBS_INDEX = {name: i for i, name in enumerate(OBS_NAMES)}
RESET_OPTIONS = ("x0", "e0")

#: Longest time grid that is tabulated (rows = (n_steps + 1) * substeps); beyond it, per-step evaluation.
TABLE_ROWS_MAX = 1 << 17
_CHUNK = 64  # grid rows the scalar fast path turns into Python floats at a time
_REASONS = np.array([None, "error_bound", "non_finite"], dtype=object)  # termination_reason by code
_TWO_PI = 2.0 * np.pi


def observation_bounds(params: EnvParams, reference) -> np.ndarray:
    """Upper bounds of the observation (float32); the lower bounds are ``-high`` except ``t >= 0``.

    The reference entries get 25% (plus 1) of headroom over their envelope on ``[0, horizon]``.
    """
    x_env, u_env = reference.envelope(params.horizon + params.dt)
    ref = np.array([x_env[1], x_env[3], u_env[0], u_env[1]]) * 1.25 + 1.0
    return np.concatenate([np.full(4, params.e_max), ref, [params.horizon + params.dt]]).astype(np.float32)


def observe(e, x_ref, u_ref, t, low, high, noise=None) -> np.ndarray:
    """Batched observation ``(..., 9)`` as float32, clipped into ``[low, high]``, never NaN.

    A non-finite error (a diverged plant) is observed as the bound of its sign.
    """
    e_obs = e if noise is None else e + noise
    batch = np.broadcast_shapes(e.shape[:-1], x_ref.shape[:-1], np.shape(t))
    t = np.asarray(t, dtype=np.float64)[..., None]
    parts = (e_obs, x_ref[..., 1:2], x_ref[..., 3:4], u_ref, t)
    obs = np.concatenate([np.broadcast_to(q, batch + q.shape[-1:]) for q in parts], axis=-1)
    obs = np.nan_to_num(obs, nan=high[0], posinf=high[0], neginf=-high[0])
    return np.clip(obs, low, high).astype(np.float32)


# -- the reward, written once on components (floats or arrays) ---------------------------------------
def _cost_constants(params: EnvParams) -> tuple[tuple[float, ...], tuple[float, ...], float, float]:
    """``(scales, w_e, w_u, w_r)`` folding the means and the normalisation of :func:`step_cost`."""
    p = params
    total = p.w_error + p.w_control + p.w_rate
    norm = sum(p.error_weights) * len(p.error_scales)
    w_e = tuple(p.w_error * w / (norm * total) for w in p.error_weights)
    return tuple(p.error_scales), w_e, p.w_control / (2.0 * total), p.w_rate / (8.0 * total)


def _error_terms(ae, scales):
    """``sum_s ae / (ae + s)`` for ``ae = |e_i|`` (a float, or an array of any shape), in the order of ``scales``.

    With four scales (the default) over one common denominator: one division instead of four (a
    division costs as much as the rest of a vector step's arithmetic per env). All terms are
    positive, so nothing cancels: a few ulps from the four-division sum, and no overflow for
    ``ae <= e_max <= 1e30`` (``EnvParams`` checks the bound).
    """
    if len(scales) == 4:
        s0, s1, s2, s3 = scales
        b0, b1, b2, b3 = ae + s0, ae + s1, ae + s2, ae + s3
        b01, b23 = b0 * b1, b2 * b3
        return ae * ((b0 + b1) * b23 + (b2 + b3) * b01) / (b01 * b23)
    f = ae / (ae + scales[0])
    for s in scales[1:]:
        f = f + ae / (ae + s)
    return f


def _error_terms_indexed(ae, scales):
    """:func:`_error_terms` for the compiled kernels: the same operations in the same order (so the
    same bits), the four scales read by index. numba types ``s0, s1, s2, s3 = scales`` for the
    tuple's real length even in the branch that does not run, so with one, three or five
    ``error_scales`` the kernels failed to compile (found by tests/test_fuzz.py)."""
    if len(scales) == 4:
        k = len(scales) - 4  # (a variable index: typed for any tuple length)
        s0, s1, s2, s3 = scales[k], scales[k + 1], scales[k + 2], scales[k + 3]
        b0, b1, b2, b3 = ae + s0, ae + s1, ae + s2, ae + s3
        b01, b23 = b0 * b1, b2 * b3
        return ae * ((b0 + b1) * b23 + (b2 + b3) * b01) / (b01 * b23)
    f = ae / (ae + scales[0])
    for i in range(1, len(scales)):
        f = f + ae / (ae + scales[i])
    return f


def _cost(f1, f2, f3, f4, r1, r2, da1, da2, w_e, w_u, w_r):
    """The per-step cost from the error terms ``f_i``, the ratios ``r = u/u_max`` and ``da = a - a_prev``."""
    c = f1 * w_e[0] + f2 * w_e[1] + f3 * w_e[2] + f4 * w_e[3] + (r1 * r1 + r2 * r2) * w_u
    if w_r:
        c = c + (da1 * da1 + da2 * da2) * w_r
    return c


def _errors(x1, x2, x3, x4, xr1, xr2, xr3, xr4, e_max):
    """``(e1, e2, e3, e4, ae1, ae2, ae3, ae4, ok)``: the errors, their sizes, and whether all
    ``|e_i| <= e_max`` (false for NaN). Floats or arrays alike."""
    e1, e2, e3, e4 = x1 - xr1, x2 - xr2, x3 - xr3, x4 - xr4
    ae1, ae2, ae3, ae4 = abs(e1), abs(e2), abs(e3), abs(e4)
    return e1, e2, e3, e4, ae1, ae2, ae3, ae4, (ae1 <= e_max) & (ae2 <= e_max) & (ae3 <= e_max) & (ae4 <= e_max)


def _outcome(x1, x2, x3, x4, xr1, xr2, xr3, xr4, a1, a2, ap1, ap2, e_max, costc):
    """``(e1, e2, e3, e4, ok, r)`` of a step that ended at ``x`` with reference ``x_ref``: the errors
    and the bound (:func:`_errors`), and the running reward ``r = -cost`` (the caller applies the
    termination rule where not ``ok``). Floats or arrays alike; the scalar, vector and compiled
    steps all call this one function."""
    scales, w_e, w_u, w_r = costc
    e1, e2, e3, e4, ae1, ae2, ae3, ae4, ok = _errors(x1, x2, x3, x4, xr1, xr2, xr3, xr4, e_max)
    f1, f2 = _error_terms(ae1, scales), _error_terms(ae2, scales)
    f3, f4 = _error_terms(ae3, scales), _error_terms(ae4, scales)
    return e1, e2, e3, e4, ok, -_cost(f1, f2, f3, f4, a1, a2, a1 - ap1, a2 - ap2, w_e, w_u, w_r)


def _observed_error(v, lo, hi):
    """One observed error of a row that broke the bound (a float): NaN to ``hi``, then clipped into
    ``[lo, hi]``, as :meth:`TrackingCore._error_obs` does on arrays (for the compiled steps)."""
    v = hi if math.isnan(v) else v
    v = lo if v < lo else v  # noqa: FURB136 (same as np.clip; one two-way choice per line, which LLVM
    return hi if v > hi else v  # noqa: FURB136  turns into selects where a nested one stays branches)


def step_cost(params: EnvParams, e, u, a, a_prev) -> np.ndarray:
    """Batched per-step cost in [0, 1]; the reward is its negative.

    ``cost = (w_error c_e + w_control c_u + w_rate c_du) / (w_error + w_control + w_rate)`` with
    ``c_e = sum_i w_i mean_s |e_i|/(|e_i| + s) / sum_i w_i`` (``w = error_weights``,
    ``s`` in ``error_scales``: multi-scale, bounded, informative from 1e-3 to 1e2),
    ``c_u = mean_j (u_j/u_max_j)^2`` and ``c_du = mean_j ((a_j - a_prev_j)/2)^2``, each in [0, 1].
    (The envs pass the clipped action for ``u/u_max``, which it is.)
    """
    scales, w_e, w_u, w_r = _cost_constants(params)
    f = _error_terms(np.abs(np.moveaxis(np.asarray(e, dtype=np.float64), -1, 0)), scales)
    r = np.moveaxis(np.asarray(u, dtype=np.float64) / np.asarray(params.u_max), -1, 0)
    da = np.moveaxis(np.asarray(a, dtype=np.float64) - np.asarray(a_prev, dtype=np.float64), -1, 0)
    return np.asarray(_cost(f[0], f[1], f[2], f[3], r[0], r[1], da[0], da[1], w_e, w_u, w_r))


#: Reward of a step taken after the episode ended (terminated or truncated) without ``reset()``:
#: cost 1, the worst, so that ignoring the end never pays (:func:`post_end_outputs`).
POST_END_REWARD = -1.0
POST_END_WARNING = (
    "step() called after the episode ended (terminated or truncated) without reset(): the env does "
    "not advance; it returns the terminal observation, flags and info again (u = 0) with reward -1 "
    "(cost 1) on every such step. Call reset() when terminated or truncated is True."
)


def post_end_outputs(final: tuple, out: tuple | None = None, rows: np.ndarray | None = None) -> tuple:
    """The outputs of a step taken after the episode ended without ``reset()``: the one rule of
    both envs (the scalar env on its own, the vector env's ``Disabled`` autoreset per env).

    The env does not advance. It returns the observation, ``terminated``, ``truncated`` and ``info``
    of the step that ended the episode (``final = (obs, terminated, truncated, info)``), with
    ``info["u"] = 0`` (no control is applied) and reward :data:`POST_END_REWARD` (cost 1).

    ``out is None``: a fresh ``(obs, reward, terminated, truncated, info)`` from ``final`` (one env,
    Python scalars). Else ``out`` is a batched step's outputs, whose entries at the env indices
    ``rows`` are overwritten from the batched ``final``; returns ``out``.
    """
    obs, terminated, truncated, info = final
    if out is None:
        info = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        info["u"] = np.zeros_like(info["u"])
        return obs.copy(), POST_END_REWARD, terminated, truncated, info
    o, reward, term, trunc, inf = out
    o[rows] = obs[rows]
    reward[rows] = POST_END_REWARD
    term[rows] = terminated[rows]
    trunc[rows] = truncated[rows]
    for k, v in info.items():
        inf[k][rows] = v[rows]
    inf["u"][rows] = 0.0
    return out


#: The action dtypes the compiled and float fast paths take as they are (native float32/float64;
#: compared by identity). Every other real dtype goes through :func:`check_action` (to float64).
_F32, _F64 = np.dtype(np.float32), np.dtype(np.float64)
_REAL_KINDS = frozenset("fiu")  # float, signed and unsigned int


def check_action(action, batch_shape: tuple[int, ...]) -> np.ndarray:
    """Validate and clip normalised actions to [-1, 1] in float64.

    Any real dtype is accepted (float16/32/64, longdouble, signed and unsigned ints, lists of
    numbers); complex, bool, string and object arrays raise ``TypeError``; a wrong shape or a
    non-finite entry raises ``ValueError``. Every message names the action.
    """
    a = action if type(action) is np.ndarray else _as_array(action)
    if a.dtype.kind not in _REAL_KINDS:
        raise TypeError(
            f"action must hold real numbers (a float or int array, or a list of numbers), got dtype {a.dtype}"
            + (" (the imaginary part would be dropped)" if a.dtype.kind == "c" else "")
        )
    want = tuple(batch_shape) + (2,)
    if a.shape != want:
        raise ValueError(f"action must have shape {want} (normalised u1, u2 in [-1, 1]), got shape {a.shape}")
    a = a.astype(np.float64)
    # min/max propagate NaN, so two reductions decide both "finite" and "needs clipping".
    lo, hi = (a.min(), a.max()) if a.size else (0.0, 0.0)
    if not (-np.inf < lo and hi < np.inf) and not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist() if a.size <= 8 else 'non-finite entries'}")
    if lo < -1.0 or hi > 1.0:
        np.clip(a, -1.0, 1.0, out=a)
    return a


def _as_array(action) -> np.ndarray:
    """``np.asarray(action)``, with the failures of odd inputs turned into the action's own errors."""
    try:
        a = np.asarray(action)
    except (TypeError, ValueError) as exc:  # ragged lists, objects numpy cannot read
        raise ValueError(f"action must be an array of shape (..., 2) of real numbers, got {action!r:.80} ({exc})") from None
    if a.dtype.kind == "O":  # e.g. Python ints beyond int64, Fractions: fine if all are real numbers
        flat = a.reshape(-1).tolist()
        if all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) for v in flat):
            a = np.array([float(v) for v in flat]).reshape(a.shape)
    return a


# -- tables on the time grid -------------------------------------------------------------------------
class _ReferenceTable:
    """``x_ref, u_ref`` (float64, ``(6, rows)``) and the observation's reference part (float32, ``(5, rows)``)
    at ``t = k dt``, ``k = 0 .. n_steps``; rows past the table are evaluated on demand."""

    def __init__(self, reference, dt: float, n_rows: int, low: np.ndarray, high: np.ndarray):
        self.reference, self.dt, self.low, self.high = reference, dt, low, high
        self.n_rows = n_rows if n_rows <= TABLE_ROWS_MAX else 0
        if self.n_rows:
            self.R, self.RO = self._evaluate(np.arange(self.n_rows))

    def _evaluate(self, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = k * self.dt
        x_ref, u_ref = self.reference.state(t), self.reference.control(t)
        ro = observe(np.zeros(t.shape + (4,)), x_ref, u_ref, t, self.low, self.high)[..., 4:]
        return np.ascontiguousarray(np.concatenate([x_ref, u_ref], axis=-1).T), np.ascontiguousarray(ro.T)

    def rows(self, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(R (6, m), RO (5, m))`` at the integer times ``k (m,)``."""
        if k.size and k.max() < self.n_rows:
            return self.R.take(k, axis=1), self.RO.take(k, axis=1)
        return self._evaluate(k)

    def step_rows(self, k: np.ndarray, ro_out: np.ndarray) -> np.ndarray:
        """``x_ref (4, m)`` at ``k``; the observation's reference rows are written into ``ro_out (5, m)``."""
        if k.max() < self.n_rows:
            np.take(self.RO, k, axis=1, out=ro_out)
            return self.R[:4].take(k, axis=1)
        R, ro_out[...] = self._evaluate(k)
        return R[:4]


def _is_deterministic(spec: Disturbance) -> bool:
    """Families without random parts return themselves from ``realize`` (and draw nothing)."""
    probe = np.random.Generator(np.random.PCG64(0))
    before = probe.bit_generator.state
    return spec.realize(probe) is spec and probe.bit_generator.state == before


class _DisturbanceTable:
    """The disturbance moments of every period on the time grid, as tables times per-env coefficients.

    Row ``r = k * substeps + j`` is the sub-period starting at ``t0 = k dt + j h``. The moments of a
    row are, for channel 1 then 2, ``(I, J, K, d(t0))``, then ``P`` (:func:`chained_env.dynamics.zoh_moments`).

    ``mode == "fixed"``: a deterministic disturbance, tabulated as it is: ``T (9, rows)``.
    ``mode == "phases"``: a :class:`SumOfSines` (random or fixed phases), ``d_i = sum_q A_iq sin(theta_iq)``
    with ``theta = w t + p``. Every moment is linear in ``(sin theta(t0), cos theta(t0))`` of each
    sinusoid (``P`` bilinear), with coefficients that depend on ``w h`` only: the moments at ``t0 = 0``
    of the phases pi/2 and 0, from the same :func:`~chained_env.dynamics.zoh_moments`. So the table
    holds ``sin(w t0), cos(w t0)`` on the grid (``T (4 ns, rows)``), an env's coefficients are
    ``cos p, sin p`` (``G (4 ns, m)``), and ``sin theta = S cos p + C sin p``,
    ``cos theta = C cos p - S sin p``: no transcendental function per step, four gathered rows.
    ``mode is None``: not tabulated (generic path).
    """

    def __init__(self, spec: Disturbance, dt: float, substeps: int, n_k: int, integrator: str):
        self.spec, self.dt, self.substeps = spec, dt, substeps
        self.h = dt / substeps
        rows = n_k * substeps
        self.mode = self.tabulable(spec, rows, integrator)
        if self.mode is None:
            return
        self.n_rows = rows
        t0 = (np.arange(n_k)[:, None] * dt + np.arange(substeps) * self.h).reshape(-1)
        if self.mode == "fixed":
            self.T = _grid_moments(spec, t0, self.h)
            return
        a, w = spec._a, spec._w
        self.ns = ns = a.shape[1]
        th = w[:, :, None] * t0  # (2, ns, rows)
        self.T = np.ascontiguousarray(np.stack([np.sin(th), np.cos(th)]).reshape(4 * ns, rows))
        zero = np.zeros(1)
        self.alpha = np.empty((2, ns, 4, 1))  # coefficient of sin theta in (I, J, K, d), per channel and sinusoid
        self.beta = np.empty((2, ns, 4, 1))  # coefficient of cos theta
        self.Q = np.empty((ns, ns, 4))  # P's coefficients of s1 s2, s1 c2, c1 s2, c1 c2
        half = np.pi / 2.0
        for q in range(ns):
            for r in range(ns):
                for i, (f1, f2) in enumerate(((half, half), (half, 0.0), (0.0, half), (0.0, 0.0))):
                    sig = SumOfSines(((a[0, q],), (a[1, r],)), ((w[0, q],), (w[1, r],)), ((f1,), (f2,)))
                    m = _grid_moments(sig, zero, self.h)[:, 0]
                    self.Q[q, r, i] = m[8]
                    if r == 0 and f2 == half:
                        (self.alpha if f1 == half else self.beta)[0, q, :, 0] = m[0:4]
                    if q == 0 and f1 == half:
                        (self.alpha if f2 == half else self.beta)[1, r, :, 0] = m[4:8]

    @staticmethod
    def tabulable(spec: Disturbance, rows: int, integrator: str) -> str | None:
        """The table mode for ``spec`` (``"fixed"``, ``"phases"``), or ``None`` for the generic path."""
        if integrator != "exact" or rows > TABLE_ROWS_MAX:
            return None
        if type(spec) is SumOfSines and not spec.batch_shape:  # random phases, or fixed ones
            return "phases"
        if spec.batch_shape:  # one parameter row per env, given up front: evaluated per env (generic)
            return None
        return "fixed" if _is_deterministic(spec) else None

    def coefficients(self, phase: np.ndarray) -> np.ndarray:
        """Per-env coefficients ``(4 ns, m)``: ``cos p`` then ``sin p`` of the phases ``(m, 2, ns)``."""
        cs = np.stack([np.cos(phase), np.sin(phase)])  # (2, m, 2, ns)
        return np.ascontiguousarray(cs.transpose(0, 2, 3, 1).reshape(4 * self.ns, phase.shape[0]))

    def combine(self, T: np.ndarray, G: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(M1 (4, m), M2 (4, m), P (m,))`` from table columns ``T (C, m)`` and coefficients ``G (4 ns, m)``.

        ``G`` broadcasts against ``T``'s columns, so it may be ``(4 ns, 1)`` (one env, many rows).
        """
        if self.mode == "fixed":
            return T[0:4], T[4:8], T[8]
        ns = self.ns
        S, C = T.reshape(2, 2, ns, -1)
        cp, sp = G.reshape(2, 2, ns, -1)
        s0 = S * cp + C * sp  # sin theta(t0), (channel, sinusoid, m)
        c0 = C * cp - S * sp
        lin = s0[:, 0, None] * self.alpha[:, 0] + c0[:, 0, None] * self.beta[:, 0]
        for q in range(1, ns):
            lin = lin + s0[:, q, None] * self.alpha[:, q] + c0[:, q, None] * self.beta[:, q]
        p = None
        for q in range(ns):
            s1, c1 = s0[0, q], c0[0, q]
            for r in range(ns):
                s2, c2 = s0[1, r], c0[1, r]
                qq = self.Q[q, r]
                term = s1 * (s2 * qq[0] + c2 * qq[1]) + c1 * (s2 * qq[2] + c2 * qq[3])
                p = term if p is None else p + term
        return lin[0], lin[1], p

    def rows(self, r: np.ndarray, G: np.ndarray | None):
        """Moments at grid rows ``r (m,)`` (all inside the table)."""
        return self.combine(self.T.take(r, axis=1), G)


def _grid_moments(sig, t0: np.ndarray, h: float) -> np.ndarray:
    """``(9, m)``: ``I1, J1, K1, d1, I2, J2, K2, d2, P`` of ``sig`` for sub-periods ``[t0, t0 + h]``."""
    with np.errstate(all="ignore"):  # a diverging user signal is the env's to report, not the table's
        i, j, k, p = zoh_moments(sig, t0, h)
        d = sig.value(t0)
    return np.stack([i[..., 0], j[..., 0], k[..., 0], d[..., 0], i[..., 1], j[..., 1], k[..., 1], d[..., 1], p])


def _sq_norm4(z0, z1, z2, z3):
    """``|z|^2`` of a 4-vector, summed left to right (floats or arrays alike). Not ``z.dot(z)``: BLAS
    may fuse or reorder it, which would make the initial states depend on the machine's BLAS."""
    return ((z0 * z0 + z1 * z1) + z2 * z2) + z3 * z3


def _radius_exponent(lo, span, u):
    """``log r = lo + span u`` of a log-uniform radius from a uniform ``u`` (floats or arrays; the
    compiled reset draws call it too)."""
    return lo + span * u


def _start(x0_ref, z, norm, r, scale):
    """Random initial state ``x0_ref + r (z / |z|) e0_scale``: floats or broadcastable arrays."""
    return x0_ref + r * (z / norm) * scale


class TrackingCore:
    """State and step of a batch of chained-form tracking envs (numpy, component-major).

    :param params: the env parameters (validated).
    :param batch_shape: ``()`` for one env, ``(n,)`` for ``n`` envs.
    :param backend: ``"auto"`` (default: numba when installed), ``"numba"`` or ``"numpy"``: how a
        batched, tabulated step runs (:mod:`chained_env._fused`; both give bitwise the same numbers).

    State: ``x`` (plant state, ``batch + (4,)``; a view of the component-major ``X (4, n)``),
    ``k`` (steps since reset), ``a_prev`` (last clipped actions), ``disturbance`` (the realised
    disturbance). With batch shape ``()`` the arrays have one row internally, and :meth:`step`
    returns Python scalars (float reward, bool flags, ``termination_reason`` ``None`` or a str).
    """

    def __init__(self, params: EnvParams, batch_shape: tuple[int, ...] = (), backend: str | None = "auto"):
        self.params = p = params
        self.batch_shape = tuple(int(v) for v in batch_shape)
        if len(self.batch_shape) > 1 or (self.batch_shape and self.batch_shape[0] < 1):
            raise ValueError(f"`batch_shape` must be () or (n,) with n >= 1, got {batch_shape!r}")
        self._single = self.batch_shape == ()
        self._n = n = 1 if self._single else self.batch_shape[0]
        self.reference = make_reference(p.reference)
        self.reference.check_feasible(p.horizon + p.dt, p.x2_ref_min)
        self.disturbance_spec = make_disturbance(p.disturbance)
        self.disturbance_bounds = self.disturbance_spec.bounds
        self.u_max = np.asarray(p.u_max)
        self.n_steps = p.n_steps
        high = observation_bounds(p, self.reference)
        low = -high
        low[-1] = 0.0
        self.obs_high, self.obs_low = high, low
        self._low, self._high = low.astype(np.float64), high.astype(np.float64)
        self._e_hi, self._e_lo = float(self._high[0]), float(self._low[0])  # the observed errors' bounds
        self._noise = np.asarray(p.obs_noise) if any(p.obs_noise) else None
        self.x0_ref = self.reference.state(0.0)

        self._ref = _ReferenceTable(self.reference, p.dt, self.n_steps + 1, self._low, self._high)
        self._dist = _DisturbanceTable(self.disturbance_spec, p.dt, p.substeps, self.n_steps + 1, p.integrator)
        self._costc = _cost_constants(p)
        h = p.dt / p.substeps
        self._hc = (h, 0.5 * h * h, h * h * h / 3.0)
        self._umax_col = self.u_max[:, None]
        phases = self._dist.mode == "phases"
        self._n_phase_draws = 2 * self._dist.ns if phases and self.disturbance_spec.phase is None else 0
        # Coefficients that no reset changes: the first table rows of an episode can be kept.
        self._fixed_coefficients = self._dist.mode == "fixed" or (phases and not self._n_phase_draws)
        self._log_e0_norm = tuple(float(v) for v in np.log(p.e0_norm))
        self._e0_scale = np.asarray(p.e0_scale)

        self.X = np.zeros((4, n))
        self._k = np.zeros(n, dtype=np.int64)
        self.A_prev = np.zeros((2, n))
        if self._dist.mode == "phases":
            self._phase = np.zeros((n, 2, self._dist.ns))
            if not self._n_phase_draws:
                self._phase[:] = self.disturbance_spec._p
            self._G = self._dist.coefficients(self._phase)
        else:
            self._phase = self._G = None
        self._realized: Disturbance | None = None  # generic path: the batched realisation
        self._realized_single: Disturbance | None = None
        from . import _fused

        self._numba = _fused.resolve_backend(backend) == "numba"  # (validates the argument)
        self._fused = None
        self._addr_keep = self._addrs = None
        self._k_bound = 0  # an upper bound of max(k) (the compiled step's table check)
        self.done_rows = np.zeros(0, dtype=np.int64)  # the envs whose episode the last step ended
        if self._numba and not self._single and self._dist.mode is not None and self._ref.n_rows and self._noise is None:
            self._fused = self._fused_constants()
            self._reset_kernels = (_fused.draw_resets, _fused.reset_fill)
        self.backend = "numba" if self._fused is not None else "numpy"

    def __getstate__(self) -> dict[str, Any]:
        # The compiled resets keep the raw memory addresses of the generators' PCG64 states; they
        # are valid for those objects in this process only. A copy or an unpickled core that kept
        # them drew from (and advanced) the original's generators, or from freed memory (a
        # segfault, found by tests/test_fuzz.py): drop them, they are looked up again.
        state = self.__dict__.copy()
        state["_addr_keep"] = state["_addrs"] = None
        return state

    # -- public state ----------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """Plant state, ``batch + (4,)`` (a view: do not write to it)."""
        return self.X[:, 0] if self._single else self.X.T

    @property
    def k(self):
        """Steps since reset (an int for the unbatched core)."""
        return int(self._k[0]) if self._single else self._k

    @property
    def a_prev(self) -> np.ndarray:
        """The last clipped actions, ``batch + (2,)``."""
        return self.A_prev[:, 0] if self._single else self.A_prev.T

    @property
    def disturbance(self) -> Disturbance | None:
        """The realised disturbance (batched over the envs for the vector core)."""
        mode = self._dist.mode
        if mode == "fixed":
            return self.disturbance_spec
        if mode == "phases":
            spec = self.disturbance_spec
            if spec.phase is not None:
                return spec
            if self._single:
                return SumOfSines(spec.amplitude, spec.omega, self._phase[0].copy())
            return SumOfSines(spec.amplitude, spec.omega, self._phase.copy(), self.batch_shape)
        return self._realized_single if self._single else self._realized

    def _batched_disturbance(self) -> Disturbance:
        if self._dist.mode == "phases" and self.disturbance_spec.phase is None:
            spec = self.disturbance_spec
            return SumOfSines(spec.amplitude, spec.omega, self._phase.copy(), (self._n,))
        return self.disturbance_spec if self._dist.mode is not None else self._realized

    # -- reset -----------------------------------------------------------------------------------
    def _resolve_start(self, options: dict[str, Any] | None) -> np.ndarray | None:
        """Validate reset options; the initial plant state they set, or ``None``."""
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"reset `options` must be a dict or None, got {type(options).__name__}")
        if not options:
            return None
        options = dict(options)
        unknown = sorted(set(options) - set(RESET_OPTIONS), key=repr)
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid: {list(RESET_OPTIONS)}")
        if "x0" in options and "e0" in options:
            raise ValueError("reset options `x0` and `e0` are exclusive: give one of them")
        for name in RESET_OPTIONS:
            if name in options:
                try:
                    v = np.asarray(options[name], dtype=np.float64)
                except (TypeError, ValueError):
                    v = None
                if v is None or v.shape != (4,) or not np.all(np.isfinite(v)):
                    raise ValueError(f"reset option `{name}` must be 4 finite numbers, got {options[name]!r}")
                e0 = v - self.x0_ref if name == "x0" else v
                if np.any(np.abs(e0) > self.params.e_max):
                    raise ValueError(
                        f"reset option `{name}` gives an initial error {e0.tolist()} outside the box "
                        f"|e_i| <= e_max = {self.params.e_max:g}; raise `e_max` or reduce it"
                    )
                return self.x0_ref + e0
        return None

    def _radius(self, u):
        """Log-uniform radius in ``e0_norm`` from uniforms ``u`` (as ``exp(rng.uniform(log lo, log hi))``)."""
        lo, hi = self._log_e0_norm
        return np.exp(_radius_exponent(lo, hi - lo, u))

    def initial_state(self, rng: np.random.Generator, options: dict[str, Any] | None) -> np.ndarray:
        """Draw (or read from ``options``) one env's initial plant state; validates the options."""
        start = self._resolve_start(options)
        if start is not None:
            return start
        if self.params.x0 is not None:
            return np.array(self.params.x0, dtype=np.float64)
        z = rng.standard_normal(4)
        return _start(self.x0_ref, z, math.sqrt(_sq_norm4(*z.tolist())), self._radius(rng.random()), self._e0_scale)

    def _draw_starts(self, rows, rngs, options):
        """Initial states ``(m, 4)``, phases ``(m, 2, ns)`` (or ``None``) and generic realisations for ``rows``.

        Per env, in this order: 4 standard normals and one uniform for the initial error (unless the
        start is fixed), then the disturbance's random parts. Uniforms are drawn as ``rng.random``,
        which is the same stream as ``rng.uniform(lo, hi) = lo + (hi - lo) * random()``; the phases
        and the radius come from one call.
        """
        p = self.params
        start = self._resolve_start(options)
        random_start = start is None and p.x0 is None
        n_uni = int(random_start) + self._n_phase_draws
        generic = self._dist.mode is None
        m = len(rows)
        z = np.empty((m, 4))
        w = np.empty((m, n_uni))
        realized = []
        for j, i in enumerate(rows):
            rng = rngs[i]
            if random_start:
                z[j] = rng.standard_normal(4)
            if n_uni:
                w[j] = rng.random(n_uni)
            if generic:
                realized.append(self.disturbance_spec.realize(rng))
        if start is not None:
            x0 = np.broadcast_to(start, (m, 4))
        elif random_start:
            norm = np.sqrt(_sq_norm4(z[:, 0], z[:, 1], z[:, 2], z[:, 3]))
            x0 = _start(self.x0_ref, z, norm[:, None], self._radius(w[:, :1]), self._e0_scale)
        else:
            x0 = np.broadcast_to(np.asarray(p.x0, dtype=np.float64), (m, 4))
        phase = (_TWO_PI * w[:, int(random_start):]).reshape(m, 2, -1) if self._n_phase_draws else None
        return x0, phase, realized

    def _state_addresses(self, rngs, rows) -> np.ndarray | None:
        """The PCG64 state addresses of ``rngs[rows]`` (kept while the generators are the same objects)."""
        keep = self._addr_keep
        if len(rows) == 0:
            return np.zeros(0, dtype=np.int64) if keep is not None else None
        if type(rngs) is tuple and rngs is keep:  # the vector env's (immutable) generators: nothing to check
            return self._addrs[rows]
        get = operator.itemgetter(*rows.tolist(), rows[0])  # always a tuple (C loops; compares by identity first)
        if keep is None or len(keep) != len(rngs) or get(rngs) != get(keep):
            from ._fused import state_addresses

            addrs = state_addresses(rngs)
            if addrs is None:
                return None
            # The tuple keeps the states alive (and is the vector env's own object when it passes one).
            self._addr_keep, self._addrs = (rngs if type(rngs) is tuple else tuple(rngs)), addrs
        return self._addrs[rows]

    def _reset_compiled(self, rows: np.ndarray, rngs) -> bool:
        """Random resets of ``rows`` in three compiled/numpy passes (draws, ``exp``/``cos``/``sin``, fill);
        ``False`` (nothing done) when the generators are not all PCG64. Same numbers as :meth:`_draw_starts`."""
        addrs = self._state_addresses(rngs, rows)
        if addrs is None:
            return False
        draw_resets, reset_fill = self._reset_kernels
        lo, hi = self._log_e0_norm
        z, w = draw_resets(addrs, 4, 1 + self._n_phase_draws, lo, hi - lo)
        rad = np.exp(w[0])  # (= self._radius of the uniforms: the kernel has made them exponents)
        ph = w[1:]
        if self._n_phase_draws:
            cp, sp = np.cos(ph), np.sin(ph)
            phase, G = self._phase, self._G
        else:
            cp = sp = ph
            phase, G = np.zeros((1, 1, 1)), np.zeros((1, 1))
        reset_fill(rows, z, rad, ph, cp, sp, self.x0_ref, self._e0_scale, self.X, self._k, self.A_prev, phase, G)
        return True

    def reset_rows(self, rows, rngs, options=None) -> None:
        """Reset the envs at ``rows`` (indices; ``None`` for the unbatched core) with their generators."""
        if self._single:
            rows, rngs = [0], [rngs]
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if self._fused is not None and not options and self.params.x0 is None and self._reset_compiled(rows, rngs):
            return
        x0, phase, realized = self._draw_starts(rows, rngs, options)
        self.X[:, rows] = x0.T
        self._k[rows] = 0
        self.A_prev[:, rows] = 0.0
        if phase is not None:
            self._phase[rows] = phase
            self._G[:, rows] = self._dist.coefficients(phase)
        if self._dist.mode is None:
            if self._single:
                self._realized_single = realized[0]
            self._realized = self.disturbance_spec.stack_rows(self._realized, rows, realized, (self._n,))

    # -- observe ---------------------------------------------------------------------------------
    def _draw_noise(self, rngs, rows: np.ndarray, draw) -> np.ndarray | None:
        """Observation noise ``(4, m)`` for ``rows``; only the envs in ``draw`` (indices) draw it."""
        if self._noise is None:
            return None
        noise = np.zeros((4, len(rows)))
        if self._single:
            rngs = [rngs]
        pos = {int(i): j for j, i in enumerate(rows)}
        for i in draw:
            noise[:, pos[int(i)]] = self._noise * rngs[i].standard_normal(4)
        return noise

    def _error_obs(self, E: np.ndarray, noise, cols=None) -> np.ndarray:
        """The observed errors: ``E (+ noise)``, NaN/inf to the bounds and clipped (as :func:`observe`)."""
        eo = E if noise is None else E + noise
        if cols is not None:
            eo = eo[:, cols]
        hi, lo = self._high[0], self._low[0]
        # = clip(nan_to_num(eo, nan=hi, posinf=hi, neginf=-hi), lo, hi), with lo = -hi
        return np.minimum(np.maximum(np.where(np.isnan(eo), hi, eo), lo), hi)

    def _observe_rows(self, rows, rngs, noise_rows=None):
        k = self._k if rows is None else self._k[rows]
        X = self.X if rows is None else self.X[:, rows]
        idx = np.arange(self._n) if rows is None else np.asarray(rows)
        R, RO = self._ref.rows(k)
        with np.errstate(all="ignore"):
            E = X - R[:4]
        noise = self._draw_noise(rngs, idx, idx if noise_rows is None else noise_rows)
        O = np.empty((9, len(k)), dtype=np.float32)
        O[:4] = self._error_obs(E, noise)
        O[4:] = RO
        info = {"t": k * self.params.dt, "x": X.T.copy(), "x_ref": R[:4].T, "e": E.T}
        return O.T, info

    def observe(self, rngs=None, noise_rows=None) -> tuple[np.ndarray, dict[str, Any]]:
        """Observation and info (``t, x, x_ref, e``) of the current state.

        With observation noise, only the envs in ``noise_rows`` (default: all) draw it, each from its
        own generator; the others are observed without noise (their rows are to be overwritten).
        """
        obs, info = self._observe_rows(None, rngs, noise_rows)
        if self._single:
            return obs[0], {k: (v[0] if k != "t" else float(v[0])) for k, v in info.items()}
        return obs, info

    def observe_rows(self, rows, rngs) -> tuple[np.ndarray, dict[str, Any]]:
        """Observation ``(m, 9)`` and info of the envs at ``rows`` only (each draws its own noise)."""
        return self._observe_rows(np.asarray(rows, dtype=np.int64), rngs)

    def disturbance_now(self) -> np.ndarray:
        """The disturbance at each env's current time, ``batch + (2,)``."""
        S = self.params.substeps
        if self._dist.mode is not None and self._k.max() * S < self._dist.n_rows:
            m1, m2, _ = self._dist.rows(self._k * S, self._G)
            D = np.stack([m1[3], m2[3]])
        else:
            D = self._batched_disturbance().value(self._k * self.params.dt).T
        return D[:, 0].copy() if self._single else D.T

    # -- step ------------------------------------------------------------------------------------
    def _advance(self, U: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(X_next (4, n), d (2, n))``: one control period with ``U (2, n)`` held, ``d`` at its start.

        Envs where ``active`` is false are computed from time 0 (their result is discarded), so a
        held env past the tables (ended at the horizon) does not send the others off them.
        """
        p = self.params
        S, k0, X = p.substeps, self._k, self.X
        if active is not None:
            k0 = np.where(active, k0, 0)
        if self._dist.mode is not None and (int(k0.max()) + 1) * S <= self._dist.n_rows:
            h, h2_2, h3_3 = self._hc
            x1, x2, x3, x4 = X
            u1, u2 = U
            base = k0 * S if S > 1 else k0
            for j in range(S):
                m1, m2, pp = self._dist.rows(base + j if j else base, self._G)
                if j == 0:
                    d = np.stack([m1[3], m2[3]])
                x1, x2, x3, x4 = zoh_update(
                    x1, x2, x3, x4, u1, u2, h, h2_2, h3_3, m1[0], m2[0], m1[1], m2[1], m1[2], m2[2], pp
                )
            return np.stack([x1, x2, x3, x4]), d
        dist = self._batched_disturbance()
        t0 = k0 * p.dt
        d = dist.value(t0).T
        return zoh_step(X.T, U.T, t0, p.dt, dist, S, p.integrator).T, d

    def _table_constants(self) -> tuple:
        """``(mode, G, alpha, beta, Q, costc)`` of the compiled steps (vector and scalar)."""
        d = self._dist
        if d.mode == "fixed":
            mode, G, alpha, beta, Q = 0, np.zeros((1, 1)), np.zeros((2, 1, 4, 1)), np.zeros((2, 1, 4, 1)), np.zeros((1, 1, 4))
        else:
            mode, G, alpha, beta, Q = 1, None, d.alpha, d.beta, d.Q
        scales, w_e, w_u, w_r = self._costc
        costc = (tuple(float(v) for v in scales), tuple(float(v) for v in w_e), float(w_u), float(w_r))
        return mode, G, alpha, beta, Q, costc

    def _fused_constants(self) -> tuple:
        """What :meth:`_step_fused` passes besides the state: the table constants, the kernel for this
        configuration, its scratch and the tables row-major."""
        from ._fused import vector_kernel

        mode, G, alpha, beta, Q, costc = self._table_constants()
        p, d = self.params, self._dist
        ones = np.ones(self._n, dtype=np.uint8)
        Tg = np.empty((d.T.shape[0], p.substeps * self._n))  # the kernel's scratch (each env's table columns)
        # The tables row-major for the kernel's gathers (an env reads a record, not a column of rows).
        Tr = np.ascontiguousarray(d.T.T)
        Rr = np.ascontiguousarray(np.concatenate([self._ref.R[:4], self._ref.RO.astype(np.float64)]).T)
        return (
            mode, G, alpha, beta, Q, costc, ones, float(p.dt), float(p.e_max),
            vector_kernel(mode, p.substeps, alpha.shape[1]), (self._e_lo, self._e_hi), Tg, Tr, Rr,
        )

    def _step_fused(self, action, active):
        """:meth:`step` as one compiled pass (:func:`chained_env._fused.vector_kernel`); ``None`` when
        it does not apply (action not a float array of the right shape, times past the tables)."""
        if not (type(action) is np.ndarray and action.dtype.kind == "f" and action.shape == (self._n, 2)):
            return None
        n, d, S = self._n, self._dist, self.params.substeps
        kmax = self._k_bound + 1  # an upper bound of the step counts after this step
        if kmax >= self._ref.n_rows or kmax * S > d.n_rows:
            self._k_bound = int(self._k.max())
            kmax = self._k_bound + 1
            if kmax >= self._ref.n_rows or kmax * S > d.n_rows:
                return None
        mode, G, alpha, beta, Q, costc, ones, dt, e_max, vector_step, e_bounds, Tg, Tr, Rr = self._fused
        if active is None:
            act = ones
        elif active.dtype == bool and active.flags.c_contiguous:
            act = active.view(np.uint8)
        else:
            act = np.ascontiguousarray(active, dtype=np.uint8)
        Xn, Kn, A = np.empty((4, n)), np.empty(n, dtype=np.int64), np.empty((2, n))
        # the outputs component-major, as the numpy path's (obs, x_ref, e, u, d: transposed views)
        O, reward = np.empty((9, n), dtype=np.float32), np.empty(n)
        terminated, truncated, why = np.empty(n, dtype=bool), np.empty(n, dtype=bool), np.empty(n, dtype=np.uint8)
        t, x, x_ref, e = np.empty(n), np.empty((4, n)), np.empty((4, n)), np.empty((4, n))
        u, dd, rows = np.empty((2, n)), np.empty((2, n)), np.empty(n, dtype=np.int64)
        bad_actions, ended, self._k_bound, n_done = vector_step(
            self.X, self._k, self.A_prev, np.ascontiguousarray(action, dtype=np.float64).reshape(-1), act, mode, S,
            Tr, Tg, self._G if G is None else G, alpha, beta, Q, Rr, self._hc, dt,
            self.u_max, e_max, e_bounds, self.n_steps, costc, Xn, Kn, A, O, reward, terminated, truncated, why, t, x,
            x_ref, e, u, dd, rows,
        )
        if bad_actions:
            self._k_bound = int(self._k.max())
            check_action(action, self.batch_shape)  # raises with the usual message
        # (the kernel has clipped the observed errors of the ended envs, and coded their reasons)
        reason = np.empty(n, dtype=object)  # all None
        self.done_rows = rows = rows[:n_done]
        if ended:
            reason[rows] = _REASONS[why[rows]]  # (None for the truncated)
        self.X, self._k, self.A_prev = Xn, Kn, A
        info = {"t": t, "x": x.T, "x_ref": x_ref.T, "e": e.T, "u": u.T, "d": dd.T, "termination_reason": reason}
        return O.T, reward, terminated, truncated, info

    def step(self, action, rngs=None, active=None, noise_rows=None):
        """Advance the envs by one period; returns ``obs, reward, terminated, truncated, info``.

        ``info`` has ``t, x, x_ref, e, u, d`` and ``termination_reason`` (object: ``None``,
        ``"error_bound"`` or ``"non_finite"``). Envs where the boolean array ``active`` is false keep
        their state and time (the vector env resets them just before, for a NextStep autoreset):
        their outputs are the reset observation, reward 0, no flags, ``u = 0`` and no reason.
        With observation noise, only the envs in ``noise_rows`` (indices; default all) draw it (the
        vector env's held, ended envs draw none: their outputs are replaced).
        """
        if self._fused is not None:
            out = self._step_fused(action, active)
            if out is not None:
                return out
        p = self.params
        n = self._n
        a = check_action(action, self.batch_shape)
        A = np.ascontiguousarray(a.reshape(n, 2).T)
        U = A * self._umax_col
        with np.errstate(all="ignore"):
            Xn, D = self._advance(U, active)
            if active is None:
                kn = self._k + 1
            else:
                Xn = np.where(active, Xn, self.X)
                kn = self._k + active
            O = np.empty((9, n), dtype=np.float32)
            x_ref = self._ref.step_rows(kn, O[4:])
            *e, ok, reward = _outcome(*Xn, *x_ref, A[0], A[1], self.A_prev[0], self.A_prev[1], p.e_max, self._costc)
            E = np.stack(e)
            all_ok = bool(ok.all())
        noise = self._draw_noise(rngs, np.arange(n), range(n) if noise_rows is None else noise_rows)
        if noise is None:
            with np.errstate(over="ignore"):  # rows beyond the bound overflow float32 here; redone below
                O[:4] = E
        else:
            O[:4] = self._error_obs(E, noise)
        truncated = kn >= self.n_steps
        reason = np.empty(n, dtype=object)  # all None
        if all_ok:
            terminated = np.zeros(n, dtype=bool)
        else:
            terminated = ~ok
            bad = np.flatnonzero(terminated)
            if noise is None:
                O[:4, bad] = self._error_obs(E, None, bad)
            # Ending never pays: the worst per-step cost (1) for this and every remaining step.
            reward[bad] = -(1.0 + self.n_steps - kn[bad])
            truncated[bad] = False
            reason[bad] = np.where(np.isfinite(Xn[:, bad]).all(axis=0), "error_bound", "non_finite")
        self.X, self._k = Xn, kn
        self._k_bound += 1  # (a step adds at most one to any k)
        self.A_prev = A if active is None else np.where(active, A, self.A_prev)
        info = {"t": kn * p.dt, "x": Xn.T.copy(), "x_ref": x_ref.T, "e": E.T, "u": U.T, "d": D.T, "termination_reason": reason}
        if active is not None and not active.all():  # held envs (just reset): as the compiled step reports them
            held = ~active
            info["u"][held] = 0.0  # (a view of this step's U)
            reason[held] = None
            reward[held] = 0.0
            terminated[held] = False
            truncated[held] = False
        obs = O.T
        self.done_rows = np.flatnonzero(terminated | truncated)
        if self._single:
            info = {k: v[0] for k, v in info.items()}
            info["t"] = float(info["t"])
            return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info
        return obs, reward, terminated, truncated, info


class FastScalarCore(TrackingCore):
    """One env on Python floats: the same tables and the same kernels as :class:`TrackingCore`.

    numpy spends about a microsecond per call on tiny arrays, which is most of a scalar step; this
    core runs :func:`chained_env.dynamics.zoh_update` and :func:`_outcome` on floats instead and
    reads the tables a chunk of rows at a time. Same IEEE operations in the same order: its outputs
    equal the batched core's bitwise (tests/test_speed_paths.py). With the numba backend (and no
    observation noise) a step is one call of :func:`chained_env._fused.scalar_step` on the full
    tables instead, again bitwise equal (tests/test_fused.py). Used by the scalar env whenever
    :func:`make_core` finds the configuration tabulated.
    """

    def __init__(self, params: EnvParams, backend: str | None = "auto"):
        super().__init__(params, (), backend)
        if self._dist.mode is None or not self._ref.n_rows:
            raise ValueError("FastScalarCore needs a tabulated configuration; use make_core(params)")
        p = self.params
        self._xs = (0.0, 0.0, 0.0, 0.0)
        self._kk = 0
        self._ap = (0.0, 0.0)
        self._gcol = None
        self._chunk = None  # compiled fill of moment rows (numba backend)
        self._sstep = None  # compiled step (chained_env._fused.scalar_step), numba backend without noise
        if self._numba:
            from . import _fused

            self.backend = "numba"
            d = self._dist
            self._chunk = _fused.moment_chunk
            if self._noise is None:
                self._sstep = _fused.scalar_step
                mode, G, alpha, beta, Q, costc = self._table_constants()
                self._gcol = G  # a placeholder for a fixed table (its combine ignores it); sines: set below
                self._s_tables = (mode, p.substeps, d.T, alpha, beta, Q, self._ref.R, self._ref.RO)
                fc = np.array([*self._hc, *(float(v) for v in p.u_max), float(p.e_max)])
                self._s_consts = (fc, self.n_steps, costc)
                # Steps from k < _s_klimit stay inside the tables (x_ref at k + 1, moments up to (k + 1) S).
                self._s_klimit = min(self._ref.n_rows - 1, d.n_rows // p.substeps)
        self._u1max, self._u2max = (float(v) for v in p.u_max)
        self._e_max, self._dt, self._S = p.e_max, p.dt, p.substeps
        self._scales = self._costc[0]
        self._x0_ref_f, self._e0_scale_f = self.x0_ref.tolist(), self._e0_scale.tolist()
        # Every episode starts at k = 0: keep those first chunks (the moments' only while they do
        # not depend on the env's coefficients).
        self._rchunk0 = self._ref_chunk(0)
        self._rc0, self._rchunk = 0, self._rchunk0
        if self._dist.mode == "phases":
            self._gcol = self._G  # (4 ns, 1); replaced at each reset when the phases are drawn
        self._mchunk0 = self._moment_chunk(0) if self._fixed_coefficients else None
        self._mc0, self._mchunk = (0, self._mchunk0) if self._mchunk0 else (-_CHUNK, [])

    @property
    def x(self) -> np.ndarray:
        return np.array(self._xs)

    @property
    def k(self) -> int:
        return self._kk

    @property
    def a_prev(self) -> np.ndarray:
        return np.array(self._ap)

    # -- tables as Python floats, a chunk at a time --------------------------------------------
    def _moment_chunk(self, r: int, length: int = _CHUNK) -> list:
        """Grid rows ``r .. r + length`` of the moments: lists ``[I1, J1, K1, d1, I2, J2, K2, d2, P]``."""
        d, p = self._dist, self.params
        if r < d.n_rows:  # never mix table rows with evaluated ones: the table's rounding is the batched core's
            length = min(length, d.n_rows - r)
        stop = r + length
        if stop <= d.n_rows and self._chunk is not None and d.mode == "phases":
            return self._chunk(1, d.T, r, stop - r, self._gcol, d.alpha, d.beta, d.Q).tolist()
        if stop <= d.n_rows:
            m1, m2, pp = d.combine(d.T[:, r:stop], self._gcol)
            M = np.concatenate([m1, m2, pp[None]])
        else:  # past the horizon (stepping on after truncation): evaluate, as the batched core does
            rows = np.arange(r, stop)
            t0 = (rows // p.substeps) * p.dt + (rows % p.substeps) * d.h
            M = _grid_moments(self.disturbance, t0, d.h)
        return M.T.tolist()

    def _ref_chunk(self, k: int) -> list:
        """Rows ``k .. k + _CHUNK`` of the reference: ``x_ref (4), u_ref (2)``, then the observation part (5)."""
        n = self._ref.n_rows
        R, RO = self._ref.rows(np.arange(k, k + (min(_CHUNK, n - k) if k < n else _CHUNK)))
        return np.concatenate([R, RO.astype(np.float64)]).T.tolist()

    def _ref_row(self, k: int) -> list:
        c = k - self._rc0
        if not 0 <= c < len(self._rchunk):
            self._rchunk, self._rc0, c = (self._rchunk0, 0, k) if k < len(self._rchunk0) else (self._ref_chunk(k), k, 0)
        return self._rchunk[c]

    def _moment_rows(self, k: int) -> tuple[list, int]:
        S = self._S
        r = k * S
        c = r - self._mc0
        if c < 0 or c + S > len(self._mchunk):
            if self._mchunk0 is not None and r + S <= len(self._mchunk0):
                self._mchunk, self._mc0, c = self._mchunk0, 0, r
            else:
                # Just after a reset, a short chunk: many episodes (random policies) end early.
                length = _CHUNK if r else max(S, _CHUNK // 4)
                self._mchunk, self._mc0, c = self._moment_chunk(r, length), r, 0
        return self._mchunk, c

    # -- reset / observe / step --------------------------------------------------------------------
    def reset_rows(self, rows, rngs, options=None) -> None:
        if options or self.params.x0 is not None:
            x0, phase, _ = self._draw_starts([0], [rngs], options)
            self._xs = tuple(x0[0].tolist())
        else:  # _draw_starts' random branch, on floats
            z = rngs.standard_normal(4)
            w = rngs.random(1 + self._n_phase_draws)
            norm = math.sqrt(_sq_norm4(*z.tolist()))
            r = float(self._radius(w[0]))
            self._xs = tuple(
                _start(x0, zi, norm, r, s) for x0, zi, s in zip(self._x0_ref_f, z.tolist(), self._e0_scale_f)
            )
            phase = (_TWO_PI * w[1:]).reshape(1, 2, -1) if self._n_phase_draws else None
        self._kk = 0
        self._ap = (0.0, 0.0)
        if phase is not None:
            self._phase = phase
            # = self._dist.coefficients(phase) for one env: cos p then sin p, channel-major
            ph = phase.reshape(-1)
            self._gcol = np.concatenate([np.cos(ph), np.sin(ph)])[:, None]
            self._mc0 = -_CHUNK  # the coefficients changed: refill

    def _ref_now(self, k: int) -> list:
        return self._rchunk[k - self._rc0] if 0 <= k - self._rc0 < len(self._rchunk) else self._ref_row(k)

    def _emit(self, k, ref, x1, x2, x3, x4, u1, u2, d1, d2, e1, e2, e3, e4, ok, rngs, noisy=True):
        """``obs, info`` at step count ``k`` (Python floats in, the batched core's rounding out)."""
        noise = None if self._noise is None or not noisy else (self._noise * rngs.standard_normal(4)).tolist()
        if ok and noise is None:
            # One buffer: the info arrays are views of it, the observation a float32 copy of its tail.
            buf = np.array((x1, x2, x3, x4, *ref[:4], u1, u2, d1, d2, e1, e2, e3, e4, *ref[6:11]))
            info = {"t": k * self._dt, "x": buf[0:4], "x_ref": buf[4:8], "e": buf[12:16], "u": buf[8:10], "d": buf[10:12]}
            return buf[12:21].astype(np.float32), info
        if ok:
            hi, lo = self._e_hi, self._e_lo
            eo = [min(max(e + z, lo), hi) for e, z in zip((e1, e2, e3, e4), noise)]
            obs = np.array((*eo, ref[6], ref[7], ref[8], ref[9], ref[10]), dtype=np.float32)
        else:
            with np.errstate(all="ignore"):
                eo = self._error_obs(np.array([[e1], [e2], [e3], [e4]]), None if noise is None else np.array(noise)[:, None])
            obs = np.concatenate([eo[:, 0], ref[6:]]).astype(np.float32)
        buf = np.array((x1, x2, x3, x4, ref[0], ref[1], ref[2], ref[3], e1, e2, e3, e4, u1, u2, d1, d2))
        info = {"t": k * self._dt, "x": buf[0:4], "x_ref": buf[4:8], "e": buf[8:12], "u": buf[12:14], "d": buf[14:16]}
        return obs, info

    def observe(self, rngs=None, noise_rows=None) -> tuple[np.ndarray, dict[str, Any]]:
        noisy = noise_rows is None or 0 in noise_rows
        k, (x1, x2, x3, x4) = self._kk, self._xs
        ref = self._ref_now(k)
        e1, e2, e3, e4, *_, ok = _errors(x1, x2, x3, x4, ref[0], ref[1], ref[2], ref[3], self._e_max)
        obs, info = self._emit(k, ref, x1, x2, x3, x4, 0.0, 0.0, 0.0, 0.0, e1, e2, e3, e4, ok, rngs, noisy)
        del info["u"], info["d"]
        return obs, info

    def observe_rows(self, rows, rngs):
        raise TypeError("observe_rows is for batched cores")

    def disturbance_now(self) -> np.ndarray:
        k = self._kk
        if self._sstep is not None and k < self._s_klimit:  # one row, not a chunk (the compiled step reads no chunks)
            mode, S, T, alpha, beta, Q, _, _ = self._s_tables
            m = self._chunk(mode, T, k * S, 1, self._gcol, alpha, beta, Q)[0]
            return np.array([m[3], m[7]])
        chunk, c = self._moment_rows(k)
        return np.array([chunk[c][3], chunk[c][7]])

    def _step_compiled(self, action):
        """:meth:`step` through :func:`chained_env._fused.scalar_step`; ``None`` when it does not apply."""
        k = self._kk
        if k >= self._s_klimit or not (
            type(action) is np.ndarray and action.shape == (2,) and (action.dtype is _F32 or action.dtype is _F64)
        ):
            return None
        x1, x2, x3, x4 = self._xs
        mode, S, T, alpha, beta, Q, R, RO = self._s_tables
        fc, n_steps, costc = self._s_consts
        buf = np.empty(24)  # x (4), x_ref (4), u (2), d (2), e (4), reference obs (5), reward, a1, a2
        code = self._sstep(
            action, x1, x2, x3, x4, k, self._ap[0], self._ap[1], mode, S, T, self._gcol, alpha, beta, Q, R, RO, fc, n_steps,
            costc, buf,
        )
        if code < 0:
            check_action(action, ())  # raises, with the usual message
        vals = buf.tolist()
        k += 1
        info = {"t": k * self._dt, "x": buf[0:4], "x_ref": buf[4:8], "e": buf[12:16], "u": buf[8:10], "d": buf[10:12]}
        if code:
            obs, terminated, truncated, reason = buf[12:21].astype(np.float32), False, k >= n_steps, None
        else:
            with np.errstate(all="ignore"):
                eo = self._error_obs(buf[12:16, None], None)
            obs = np.concatenate([eo[:, 0], buf[16:21]]).astype(np.float32)
            terminated, truncated = True, False
            reason = "error_bound" if np.isfinite(buf[0:4]).all() else "non_finite"
        info["termination_reason"] = reason
        self._xs, self._kk, self._ap = (vals[0], vals[1], vals[2], vals[3]), k, (vals[22], vals[23])
        return obs, vals[21], terminated, truncated, info

    def step(self, action, rngs=None, active=None, noise_rows=None):
        if self._sstep is not None:
            out = self._step_compiled(action)
            if out is not None:
                return out
        if type(action) is np.ndarray and action.shape == (2,) and (action.dtype is _F32 or action.dtype is _F64):
            a1, a2 = action.tolist()
            if not (math.isfinite(a1) and math.isfinite(a2)):
                check_action(action, ())  # raises, with the usual message
        else:
            a1, a2 = check_action(action, ()).tolist()
        # Conditional expressions, not min/max: this is the hot path of a scalar step.
        a1 = -1.0 if a1 < -1.0 else (1.0 if a1 > 1.0 else a1)  # noqa: FURB136
        a2 = -1.0 if a2 < -1.0 else (1.0 if a2 > 1.0 else a2)  # noqa: FURB136
        u1, u2 = a1 * self._u1max, a2 * self._u2max
        k = self._kk
        S = self._S
        chunk = self._mchunk
        c = k * S - self._mc0
        if c < 0 or c + S > len(chunk):
            chunk, c = self._moment_rows(k)
        h, h2_2, h3_3 = self._hc
        x1, x2, x3, x4 = self._xs
        m = chunk[c]
        d1, d2 = m[3], m[7]
        x1, x2, x3, x4 = zoh_update(x1, x2, x3, x4, u1, u2, h, h2_2, h3_3, m[0], m[4], m[1], m[5], m[2], m[6], m[8])
        for j in range(1, S):
            m = chunk[c + j]
            x1, x2, x3, x4 = zoh_update(x1, x2, x3, x4, u1, u2, h, h2_2, h3_3, m[0], m[4], m[1], m[5], m[2], m[6], m[8])
        k += 1
        ref = self._ref_now(k)
        e1, e2, e3, e4, ok, reward = _outcome(
            x1, x2, x3, x4, ref[0], ref[1], ref[2], ref[3], a1, a2, self._ap[0], self._ap[1], self._e_max, self._costc
        )
        obs, info = self._emit(k, ref, x1, x2, x3, x4, u1, u2, d1, d2, e1, e2, e3, e4, ok, rngs)
        if ok:
            terminated, truncated, reason = False, k >= self.n_steps, None
        else:
            # Ending never pays: the worst per-step cost (1) for this and every remaining step.
            reward, terminated, truncated = -(1.0 + self.n_steps - k), True, False
            reason = "error_bound" if all(map(math.isfinite, (x1, x2, x3, x4))) else "non_finite"
        info["termination_reason"] = reason
        self._xs, self._kk, self._ap = (x1, x2, x3, x4), k, (a1, a2)
        return obs, reward, terminated, truncated, info


def make_core(params: EnvParams, batch_shape: tuple[int, ...] = (), backend: str | None = "auto") -> TrackingCore:
    """The core for ``params``: :class:`FastScalarCore` for one env when the configuration is
    tabulated (exact integrator, tabulable disturbance, grid within ``TABLE_ROWS_MAX``), else
    :class:`TrackingCore`."""
    rows = (params.n_steps + 1) * params.substeps
    if tuple(batch_shape) == () and rows <= TABLE_ROWS_MAX and _DisturbanceTable.tabulable(
        make_disturbance(params.disturbance), rows, params.integrator
    ):
        return FastScalarCore(params, backend)
    return TrackingCore(params, batch_shape, backend)
