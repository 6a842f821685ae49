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
  transcendental function. A disturbance with parameters per env (square waves with random
  offsets, listed in-bound cases, scaled random-phase sines, a batch of parameters given up front)
  gets one table per env, made at its reset from its realisation by the same
  functions on the same times as the generic path evaluates it per step (the same bits; up to
  ``PER_ENV_TABLE_MAX`` entries for the batch).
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

Other disturbance families (user-defined ones, Ornstein-Uhlenbeck noise on its own grid), per-env
tables beyond ``PER_ENV_TABLE_MAX``, grids longer than ``TABLE_ROWS_MAX`` and ``integrator="rk4"``
take the generic path: the
disturbance's own ``integrals``/``value`` through :func:`chained_env.dynamics.zoh_step`, every step.
"""

from __future__ import annotations

import functools
import math
import numbers
import operator
import sys
from typing import Any

import numpy as np

from . import _rng, model
from .disturbances import (
    CasesDisturbance,
    Disturbance,
    InBoundDisturbance,
    ScaledDisturbance,
    SquareWave,
    SumOfSines,
    make_disturbance,
)
from .dynamics import zoh_moments, zoh_step
from .jit import resolve_backend
from .model import (
    OUT_REWARD, OUT_T, REASONS, Consts, Out, State, consts_record, cost, error_terms, finish, sq_norm4, start_state, step_one,
    step_rows, store_rows,
)
from .params import EnvParams
from .references import make_reference

__all__ = [
    "TrackingCore",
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
#: Most entries of the disturbance tables of a batch with one table per env (envs x rows x 9 moments,
#: 32 MB); a larger batch evaluates its disturbance per step (the generic path).
PER_ENV_TABLE_MAX = 1 << 22
#: (env, row) pairs evaluated at a time when a per-env table is made (its temporaries: about 16 MB).
TABLE_CHUNK = 2048
_MAX_UNROLL = 8  # substeps x sinusoids per channel up to which a configuration gets its own compiled kernel
REASON_CODE_DTYPE = np.int8  # the vector env's termination_reason: codes into REASONS (a number: one dtype in every env)
_NO_ROWS = np.zeros(0, dtype=np.int64)
_NO_PHASE = np.zeros((1, 1, 1))  # the compiled reset's phase argument without phases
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


# -- the reward ---------------------------------------------------------------------------------------
def _cost_constants(params: EnvParams) -> tuple[tuple[float, ...], tuple[float, ...], float, float]:
    """``(scales, w_e, w_u, w_r)`` folding the means and the normalisation of :func:`step_cost`."""
    p = params
    total = p.w_error + p.w_control + p.w_rate
    norm = sum(p.error_weights) * len(p.error_scales)
    w_e = tuple(p.w_error * w / (norm * total) for w in p.error_weights)
    return tuple(float(v) for v in p.error_scales), w_e, p.w_control / (2.0 * total), p.w_rate / (8.0 * total)


def step_cost(params: EnvParams, e, u, a, a_prev) -> np.ndarray:
    """Batched per-step cost in [0, 1]; the reward is its negative.

    ``cost = (w_error c_e + w_control c_u + w_rate c_du) / (w_error + w_control + w_rate)`` with
    ``c_e = sum_i w_i mean_s |e_i|/(|e_i| + s) / sum_i w_i`` (``w = error_weights``,
    ``s`` in ``error_scales``: multi-scale, bounded, informative from 1e-3 to 1e2),
    ``c_u = mean_j (u_j/u_max_j)^2`` and ``c_du = mean_j ((a_j - a_prev_j)/2)^2``, each in [0, 1].
    (The envs pass the clipped action for ``u/u_max``, which it is.)
    """
    scales, w_e, w_u, w_r = _cost_constants(params)
    f = error_terms(np.abs(np.moveaxis(np.asarray(e, dtype=np.float64), -1, 0)), scales)
    r = np.moveaxis(np.asarray(u, dtype=np.float64) / np.asarray(params.u_max), -1, 0)
    da = np.moveaxis(np.asarray(a, dtype=np.float64) - np.asarray(a_prev, dtype=np.float64), -1, 0)
    return np.asarray(cost(f, r, da, (w_e, w_u, w_r)))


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
    if a.size == 2:  # one env: on Python floats (two numpy reductions cost more than the rest)
        a1, a2 = a.ravel().tolist()  # (shape (2,) or (1, 2))
        if not (math.isfinite(a1) and math.isfinite(a2)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        if not (-1.0 <= a1 <= 1.0 and -1.0 <= a2 <= 1.0):
            np.clip(a, -1.0, 1.0, out=a)
        return a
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
    ``mode == "per_env"``: a disturbance with parameters per env (drawn at each reset, or given
    for every env up front; :func:`_per_env_family`): one fixed table per env, ``9`` moments on
    the grid, made from the env's realisation by the same functions and on the same times as the
    generic path evaluates it per step, so the same numbers (:meth:`tables`; the core holds them).
    ``mode is None``: not tabulated (generic path).
    """

    def __init__(self, spec: Disturbance, dt: float, substeps: int, n_k: int, integrator: str, n_envs: int = 1):
        self.spec, self.dt, self.substeps = spec, dt, substeps
        self.h = dt / substeps
        self._kept: dict[int, tuple] = {}  # (mode "per_env": a listed case's table, by the case)
        rows = n_k * substeps
        self.mode = self.tabulable(spec, rows, integrator, n_envs)
        if self.mode is None:
            return
        self.n_rows = rows
        t0 = (np.arange(n_k)[:, None] * dt + np.arange(substeps) * self.h).reshape(-1)
        if self.mode == "fixed":
            self.T = _grid_moments(spec, t0, self.h)
            return
        if self.mode == "per_env":
            self.t0 = t0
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
    def tabulable(spec: Disturbance, rows: int, integrator: str, n_envs: int = 1) -> str | None:
        """The table mode for ``spec`` (``"fixed"``, ``"phases"``, ``"per_env"``) in a batch of
        ``n_envs``, or ``None`` for the generic path."""
        if integrator != "exact" or rows > TABLE_ROWS_MAX:
            return None
        if type(spec) is SumOfSines and not spec.batch_shape:  # random phases, or fixed ones
            return "phases"
        if not spec.batch_shape and _is_deterministic(spec):
            return "fixed"
        batch = tuple(spec.batch_shape)
        given = batch == (n_envs,) and _is_deterministic(spec)  # (a batch of parameters given up front)
        if _per_env_family(spec) and (batch == () or given) and n_envs * rows * 9 <= PER_ENV_TABLE_MAX:
            return "per_env"
        return None

    def tables(self, spec: Disturbance) -> np.ndarray:
        """``(rows, 9)`` (or ``batch + (rows, 9)`` for a spec with a batch of parameters): the
        moments of a realised per-env disturbance on the grid (mode ``"per_env"``). Evaluated in
        chunks of rows (:data:`TABLE_CHUNK` (env, row) pairs at a time: the quadrature's temporaries
        of an in-bound family are about 8 kB a pair); every moment is elementwise in time, so the
        same bits as one call. A realisation met before (a listed case of :class:`CasesDisturbance`
        is one of a few objects) gets its table again from a cache of this table's."""
        cache = self._kept
        key = id(spec)
        if key in cache and cache[key][0] is spec:
            return cache[key][1]
        batch = tuple(spec.batch_shape)
        out = np.empty(batch + (self.n_rows, 9))
        step = max(1, TABLE_CHUNK // max(1, int(np.prod(batch))))
        for a in range(0, self.n_rows, step):
            t0 = np.broadcast_to(self.t0[a:a + step], batch + self.t0[a:a + step].shape)
            out[..., a:a + step, :] = np.moveaxis(_grid_moments(spec, t0, self.h), 0, -1)
        if isinstance(self.spec, CasesDisturbance) and len(cache) < 64:
            cache[key] = (spec, out)
        return out

    def coefficients(self, phase: np.ndarray) -> np.ndarray:
        """Per-env coefficients ``(4 ns, m)``: ``cos p`` then ``sin p`` of the phases ``(m, 2, ns)``."""
        cs = np.stack([model.libm(math.cos, phase), model.libm(math.sin, phase)])  # (2, m, 2, ns)
        return np.ascontiguousarray(cs.transpose(0, 2, 3, 1).reshape(4 * self.ns, phase.shape[0]))

def _per_env_family(spec: Disturbance) -> bool:
    """Families whose realisation is a function of time with parameters per env, which
    ``_DisturbanceTable``'s ``"per_env"`` mode tabulates: square waves (closed-form integrals: about
    4 ms a table of 1,001 rows), the listed cases of :class:`CasesDisturbance` (each case's table
    made once), sums of sines with phases per env (given up front, or scaled: about 6 ms), a batch
    of in-bound parameters given up front, and scalings of them. In-bound families drawn at every
    reset are not: their quadrature costs about 60 ms a table, more than stepping them generically
    for an episode that ends early (a training env's autoreset would pay it at every reset)."""
    if type(spec) is ScaledDisturbance:
        return type(spec.base) is SumOfSines or _per_env_family(spec.base)
    if type(spec) in (SumOfSines, InBoundDisturbance):
        return bool(spec.batch_shape)
    return type(spec) in (SquareWave, CasesDisturbance)


def _grid_moments(sig, t0: np.ndarray, h: float) -> np.ndarray:
    """``(9, m)``: ``I1, J1, K1, d1, I2, J2, K2, d2, P`` of ``sig`` for sub-periods ``[t0, t0 + h]``."""
    with np.errstate(all="ignore"):  # a diverging user signal is the env's to report, not the table's
        i, j, k, p = zoh_moments(sig, t0, h)
        d = sig.value(t0)
    return np.stack([i[..., 0], j[..., 0], k[..., 0], d[..., 0], i[..., 1], j[..., 1], k[..., 1], d[..., 1], p])




class _Recycler:
    """Output buffers handed out again only once no caller holds them (nor any view of them).

    A step's returned arrays are views of a few blocks; a block comes back into use when its
    reference count is what it was when made (only this pool holds it). So returned arrays are
    never overwritten while anyone holds them, and a loop that drops last step's outputs gets them
    back without allocating (fresh memory costs page faults on every step: at N = 4096 more than
    the compiled step itself)."""

    def __init__(self, make, keep: int = 4):
        self._make, self._keep, self._items = make, keep, []

    def __getstate__(self):  # a copy starts with buffers of its own (the caller may hold the original's)
        return {"_make": self._make, "_keep": self._keep, "_items": []}

    @staticmethod
    def _refs(owners) -> tuple[int, ...]:
        return tuple(map(sys.getrefcount, owners))

    def take(self):
        for item, owners, base in self._items:
            if self._refs(owners) == base:
                return item
        item, owners = self._make()
        if len(self._items) < self._keep:
            self._items.append((item, owners, self._refs(owners)))
        return item


class TrackingCore:
    """State and step of a batch of chained-form tracking envs, on the model of :mod:`chained_env.model`.

    :param params: the env parameters (validated).
    :param batch_shape: ``()`` for one env, ``(n,)`` for ``n`` envs.
    :param backend: ``"auto"`` (default: numba when installed), ``"numba"`` or ``"numpy"``: which
        executor runs a tabulated step (:func:`chained_env.model.step_envs` or
        :func:`chained_env.model.step_rows`; bitwise the same numbers).

    State: ``x`` (plant state, ``batch + (4,)``; a view of the component-major ``X (4, n)``),
    ``k`` (steps since reset), ``a_prev`` (last clipped actions), ``disturbance`` (the realised
    disturbance). With batch shape ``()`` the arrays have one row internally, and :meth:`step`
    returns Python scalars (float reward, bool flags, ``termination_reason`` a str, ``""`` unless terminated).
    """

    def __init__(self, params: EnvParams, batch_shape: tuple[int, ...] = (), backend: str | None = "auto"):
        self.params = p = params
        self.batch_shape = tuple(int(v) for v in batch_shape)
        if len(self.batch_shape) > 1 or (self.batch_shape and self.batch_shape[0] < 1):
            raise ValueError(f"`batch_shape` must be () or (n,) with n >= 1, got {batch_shape!r}")
        numba_wanted = resolve_backend(backend) == "numba"  # (validates the argument)
        self._single = self.batch_shape == ()
        self._action_shape = self.batch_shape + (2,)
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
        self._noise = np.asarray(p.obs_noise) if any(p.obs_noise) else None
        self.x0_ref = self.reference.state(0.0)

        self._ref = _ReferenceTable(self.reference, p.dt, self.n_steps + 1, self._low, self._high)
        self._dist = d = _DisturbanceTable(self.disturbance_spec, p.dt, p.substeps, self.n_steps + 1, p.integrator, n)
        self._umax_col = self.u_max[:, None]
        phases = d.mode == "phases"
        self._n_phase_draws = 2 * d.ns if phases and self.disturbance_spec.phase is None else 0
        self._log_e0_norm = tuple(float(v) for v in np.log(p.e0_norm))
        self._e0_scale = np.asarray(p.e0_scale)
        self.tabulated = d.mode is not None and bool(self._ref.n_rows)
        self.consts, self._tabs = self._model_constants()
        self._tabs_list = None  # (the tables as a list of floats, for one env on numpy: made when first used)

        self._state = st = State.empty(n, 4 * d.ns if phases else 0)
        self.X, self.A_prev, self._k = st.X, st.A_prev, st.K  # views of the state blocks (updated in place)
        if phases:
            self._phase = np.zeros((n, 2, d.ns))
            if not self._n_phase_draws:
                self._phase[:] = self.disturbance_spec._p
            self._G = st.G
            self._G[:] = d.coefficients(self._phase)
        else:
            self._phase = self._G = None
        self._realized: Disturbance | None = None  # generic path: the batched realisation
        self._realized_single: Disturbance | None = None
        self._addr_keep = self._addrs = None
        self._k_bound = 0  # an upper bound of max(k) (the tables' bound check)
        self.done_rows = np.zeros(0, dtype=np.int64)  # the envs whose episode the last step ended
        self._outs = _Recycler(functools.partial(_out_and_owners, n))
        self._reasons = _Recycler(functools.partial(_reason_and_owner, n))
        self._kernel = None
        if numba_wanted and self.tabulated and self._noise is None and model.step_envs is not None:
            self._kernel = model.step_envs
            self._rec = consts_record(self.consts, static=p.substeps * max(self.consts.ns, 1) <= _MAX_UNROLL)
            self._Tg = np.empty((p.substeps, self.consts.C, n))  # the kernel's scratch (each env's table rows)
            self._ones = np.ones(n, dtype=np.uint8)
            self._zeros_u8 = np.zeros(n, dtype=np.uint8)
            self._zero_actions = np.zeros(2 * n)
        self.backend = "numba" if self._kernel is not None else "numpy"

    def _model_constants(self) -> tuple[Consts, np.ndarray]:
        """The :class:`chained_env.model.Consts` of this configuration and its flat tables."""
        p, d, ref = self.params, self._dist, self._ref
        scales, w_e, w_u, w_r = _cost_constants(p)
        h = p.dt / p.substeps
        parts, offsets = [], {}

        def put(name, a):
            offsets[name] = sum(x.size for x in parts)
            parts.append(np.ascontiguousarray(a, dtype=np.float64).reshape(-1))

        mode, ns, C, n_T, n_R, env_T = -1, 0, 0, 0, 0, 0
        if self.tabulated:
            mode = 1 if d.mode == "phases" else 0
            ns = 0 if mode == 0 else d.ns
            if d.mode == "per_env":  # one table per env: zeros until its reset (or the spec's batch, now)
                C, n_T = 9, d.n_rows
                env_T = n_T * C
                spec = self.disturbance_spec
                put("T", d.tables(spec) if spec.batch_shape else np.zeros((self._n, n_T, C)))
            else:
                C, n_T = d.T.shape
                put("T", d.T.T)
            put("alpha", d.alpha[..., 0] if mode else np.zeros(0))
            put("beta", d.beta[..., 0] if mode else np.zeros(0))
            put("Q", d.Q if mode else np.zeros(0))
            put("R", np.concatenate([ref.R[:4], ref.RO.astype(np.float64)]).T)
            n_R = ref.n_rows
        consts = Consts(
            dt=float(p.dt), h=h, h2_2=0.5 * h * h, h3_3=h * h * h / 3.0, u_max=tuple(float(v) for v in p.u_max),
            e_max=float(p.e_max), e_lo=float(self._low[0]), e_hi=float(self._high[0]), n_steps=int(self.n_steps),
            scales=scales, w_e=tuple(float(v) for v in w_e), w_u=float(w_u), w_r=float(w_r), mode=mode, S=int(p.substeps),
            ns=ns, C=int(C), off_T=offsets.get("T", 0), n_T=int(n_T), env_T=int(env_T), off_alpha=offsets.get("alpha", 0),
            off_beta=offsets.get("beta", 0), off_Q=offsets.get("Q", 0), off_R=offsets.get("R", 0), n_R=int(n_R),
        )
        return consts, (np.concatenate(parts) if parts else np.zeros(0))

    def __getstate__(self) -> dict[str, Any]:
        # The compiled resets keep the raw memory addresses of the generators' PCG64 states; they
        # are valid for those objects in this process only. A copy or an unpickled core that kept
        # them drew from (and advanced) the original's generators, or from freed memory (a
        # segfault, found by tests/test_fuzz.py): drop them, they are looked up again. The output
        # pools hold what a copy's caller may still use: a copy starts with its own.
        state = self.__dict__.copy()
        state["_addr_keep"] = state["_addrs"] = None
        state["_tabs_list"] = None  # (made again when used)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update({"_tabs_list": None, **state})
        # Pickle and deepcopy copy views as separate arrays: rebuild the views on the copied blocks.
        block, ints = self._state.block, self._state.ints
        self._state = st = State(block, ints, block[0:4], block[4:6], block[6:], ints[0])
        self.X, self.A_prev, self._k = st.X, st.A_prev, st.K
        if self._G is not None:
            self._G = st.G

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
        return self._realized if self._dist.mode in (None, "per_env") else self.disturbance_spec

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
        return model.libm(math.exp, lo + (hi - lo) * u)

    def initial_state(self, rng: np.random.Generator, options: dict[str, Any] | None) -> np.ndarray:
        """Draw (or read from ``options``) one env's initial plant state; validates the options."""
        start = self._resolve_start(options)
        if start is not None:
            return start
        if self.params.x0 is not None:
            return np.array(self.params.x0, dtype=np.float64)
        z = rng.standard_normal(4)
        return start_state(self.x0_ref, z, math.sqrt(sq_norm4(*z.tolist())), self._radius(rng.random()), self._e0_scale)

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
        generic = self._dist.mode in (None, "per_env")  # (realised per env)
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
            norm = np.sqrt(sq_norm4(z[:, 0], z[:, 1], z[:, 2], z[:, 3]))
            x0 = start_state(self.x0_ref, z, norm[:, None], self._radius(w[:, :1]), self._e0_scale)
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
            addrs = _rng.state_addresses(rngs)
            if addrs is None:
                return None
            # The tuple keeps the states alive (and is the vector env's own object when it passes one).
            self._addr_keep, self._addrs = (rngs if type(rngs) is tuple else tuple(rngs)), addrs
        return self._addrs[rows]

    def _reset_compiled(self, rows: np.ndarray, rngs) -> bool:
        """Random resets of ``rows`` in one compiled call (:func:`chained_env.model.reset_envs`: the
        draws, ``exp``/``cos``/``sin`` and the fill); ``False`` (nothing done) when the generators are
        not all PCG64. Same numbers as :meth:`_draw_starts`."""
        addrs = self._state_addresses(rngs, rows)
        if addrs is None:
            return False
        lo, hi = self._log_e0_norm
        st = self._state
        phase = self._phase if self._n_phase_draws else _NO_PHASE
        model.reset_envs(addrs, rows, (lo, hi - lo, self._n_phase_draws), (self.x0_ref, self._e0_scale), st.block,
                         st.ints, phase, _rng.FUNCTIONS)
        return True

    def reset_rows(self, rows, rngs, options=None) -> None:
        """Reset the envs at ``rows`` (indices; ``None`` for the unbatched core) with their generators."""
        if self._single:
            rows, rngs = [0], [rngs]
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if (
            self._kernel is not None and len(rows) and not options and self.params.x0 is None
            and self._reset_compiled(rows, rngs)
        ):
            if self._dist.mode == "per_env":  # (each env's draws: its start's, then its disturbance's, as below)
                self._set_realized(rows, [self.disturbance_spec.realize(rngs[i]) for i in rows])
            return
        x0, phase, realized = self._draw_starts(rows, rngs, options)
        self.X[:, rows] = x0.T
        self._k[rows] = 0
        self.A_prev[:, rows] = 0.0
        if phase is not None:
            self._phase[rows] = phase
            self._G[:, rows] = self._dist.coefficients(phase)
        if self._dist.mode in (None, "per_env"):
            self._set_realized(rows, realized)

    def _set_realized(self, rows: np.ndarray, realized: list) -> None:
        """Keep the disturbances realised for ``rows`` (and, one table per env, tabulate each)."""
        if self._single:
            self._realized_single = realized[0]
        spec = self.disturbance_spec
        self._realized = spec.stack_rows(self._realized, rows, realized, (self._n,))
        if self._dist.mode == "per_env" and not spec.batch_shape:  # (a batch given up front is tabulated once)
            c = self.consts
            tables = self._tabs[c.off_T:c.off_T + self._n * c.env_T].reshape(self._n, c.n_T, c.C)
            for i, r in zip(rows.tolist(), realized):
                tables[i] = self._dist.tables(r)
            self._tabs_list = None  # (the one-env numpy path's copy of the tables: made again)

    # -- observe ---------------------------------------------------------------------------------
    def _draw_noise(self, rngs, draw) -> np.ndarray | None:
        """Observation noise ``(4, n)``; only the envs in ``draw`` (indices) draw it."""
        if self._noise is None:
            return None
        noise = np.zeros((4, self._n))
        if self._single:
            rngs = [rngs]
        for i in draw:
            noise[:, int(i)] = self._noise * rngs[i].standard_normal(4)
        return noise

    def observe(self, rngs=None, noise_rows=None) -> tuple[np.ndarray, dict[str, Any]]:
        """Observation and info of the current state: a step that holds every env (so the same
        function computes it): ``t, x, x_ref, e``, ``u = 0``, ``d`` (the disturbance now) and
        ``termination_reason`` ``""``.

        With observation noise, only the envs in ``noise_rows`` (default: all) draw it, each from its
        own generator; the others are observed without noise (their rows are to be overwritten).
        """
        out = None
        if self._kernel is not None and self._in_tables(self._zeros_u8):
            out = self._run_kernel(self._zero_actions, self._zeros_u8)[0]
        if out is None:
            out = self._run_numpy(np.zeros((2, self._n)), np.zeros(self._n, dtype=bool), rngs, noise_rows)
        self.done_rows = np.zeros(0, dtype=np.int64)
        return self._outputs(out, _NO_ROWS)[0::4]

    def observe_rows(self, rows, rngs) -> tuple[np.ndarray, dict[str, Any]]:
        """Observation ``(m, 9)`` and info of the envs at ``rows`` only (each draws its own noise)."""
        rows = np.asarray(rows, dtype=np.int64)
        obs, info = self.observe(rngs, rows)
        return obs[rows], {k: v[rows] for k, v in info.items() if k in ("t", "x", "x_ref", "e")}

    def disturbance_now(self) -> np.ndarray:
        """The disturbance at each env's current time, ``batch + (2,)``."""
        return self.observe(None, ())[1]["d"].copy()  # (drawing no noise)

    # -- step ------------------------------------------------------------------------------------
    def _in_tables(self, active=None) -> bool:
        """Whether this step reads inside the tables: every env's disturbance rows at its step count,
        and the reference at its new one (held envs keep theirs). ``_k_bound`` is refreshed when near."""
        S = self.params.substeps
        kmax = self._k_bound + 1
        if kmax < self._ref.n_rows and kmax * S <= self._dist.n_rows:
            return True
        self._k_bound = k0 = int(self._k.max())
        kn = k0 + 1 if active is None else int((self._k + active).max())
        return kn < self._ref.n_rows and (k0 + 1) * S <= self._dist.n_rows

    def _run_kernel(self, flat: np.ndarray, act: np.ndarray):
        """One compiled step (:func:`chained_env.model.step_envs`); ``(out, n_done, n_term)`` (the
        numbers of envs that ended and terminated, in ``ints[1]`` and ``ints[2]``), ``out`` ``None``
        on a non-finite action (nothing changed)."""
        out = self._outs.take()
        st = self._state
        bad, n_term, k_max, n_done = self._kernel(self._rec, self._tabs, st.block, st.ints, flat, act, out.f, out.obs, out.flags, self._Tg)
        if bad:
            return None, 0, 0
        self._k_bound = k_max
        return out, n_done, n_term

    def _run_numpy(self, A: np.ndarray, active, rngs, noise_rows) -> Out:
        """One step with numpy (:func:`chained_env.model.step_rows` inside the tables, else the
        generic plant :func:`chained_env.dynamics.zoh_step` and :func:`chained_env.model.finish`)."""
        p, n, st = self.params, self._n, self._state
        out = self._outs.take()
        noise = self._draw_noise(rngs, range(n) if noise_rows is None else noise_rows)
        nz = model.NO_NOISE if noise is None else (True, (noise[0], noise[1], noise[2], noise[3]))
        held = active is not None and not active.any()
        if self.tabulated and self._in_tables(active):
            if self._single:  # one env: the model on Python floats (a numpy call per operation costs ~15x)
                if self._tabs_list is None:
                    self._tabs_list = self._tabs.tolist()
                nz1 = nz if noise is None else (True, tuple(float(v[0]) for v in nz[1]))
                go = active is None or bool(active[0])
                step_one(self.consts, self._tabs_list, st, (float(A[0, 0]), float(A[1, 0])), go, out, nz1)
                self._k_bound = int(self._k[0])
            else:
                step_rows(self.consts, self._tabs, st, A, active, out, nz)
                self._k_bound = int(self._k.max())
            return out
        k0 = self._k
        kn = k0 + 1 if active is None else k0 + active
        U = A * self._umax_col
        dist = self._batched_disturbance()
        with np.errstate(all="ignore"):
            t0 = k0 * p.dt
            D = dist.value(t0).T
            Y = self.X if held else zoh_step(self.X.T, U.T, t0, p.dt, dist, p.substeps, p.integrator).T
            R, RO = self._ref.rows(kn)
            go = True if active is None else active
            x = (self.X[0], self.X[1], self.X[2], self.X[3])
            res = finish(self.consts, x, tuple(Y), (D[0], D[1]), ((A[0], A[1]), (self.A_prev[0], self.A_prev[1]), (U[0], U[1])),
                         (R[0], R[1], R[2], R[3]), kn, go, nz)
        out.t[:] = kn * p.dt
        out.x_ref[:] = R[:4]
        out.obs[4:] = RO
        self._k[:] = kn
        store_rows(st, out, res, slice(None))
        self._k_bound = int(self._k.max())
        return out

    def _reason_array(self, out: Out, rows: np.ndarray) -> np.ndarray:
        """``termination_reason`` of a batch: codes into :data:`REASONS` (``0`` but where terminated), from a
        pool. ``rows``: the envs that terminated (each has a reason code)."""
        slot = self._reasons.take()  # [array, the rows it holds a reason at]
        reason, old = slot
        if len(old):
            reason[old] = 0
        if len(rows):
            reason[rows] = out.flags[2].take(rows)
        slot[1] = rows.copy()  # (rows may be scratch)
        return reason

    def _outputs(self, out: Out, term_rows: np.ndarray):
        """The returned ``obs, reward, terminated, truncated, info`` (new views of ``out``'s blocks);
        ``term_rows``: the envs that terminated (their ``termination_reason``)."""
        f, flags = out.f, out.flags
        if self._single:
            obs, x, x_ref, e, u, d = out.single
            term, trunc, why = flags.ravel().tolist()
            info = {"t": f.item(OUT_T), "x": x, "x_ref": x_ref, "e": e, "u": u, "d": d, "termination_reason": REASONS[why]}
            return obs, f.item(OUT_REWARD), term != 0, trunc != 0, info
        reason = self._reason_array(out, term_rows)
        info = {
            "t": f[OUT_T], "x": f[1:5].T, "x_ref": f[5:9].T, "e": f[9:13].T, "u": f[13:15].T, "d": f[15:17].T,
            "termination_reason": reason,
        }
        return out.obs.T, f[OUT_REWARD], flags[0].view(np.bool_), flags[1].view(np.bool_), info

    def step(self, action, rngs=None, active=None, noise_rows=None):
        """Advance the envs by one period; returns ``obs, reward, terminated, truncated, info``.

        ``info`` has ``t, x, x_ref, e, u, d`` and ``termination_reason`` (one env: a str, ``""``,
        ``"error_bound"`` or ``"non_finite"``; a batch: their codes 0, 1, 2 into :data:`REASONS`, int8). Envs where the boolean array ``active`` is false keep
        their state and time (the vector env resets them just before, for a NextStep autoreset):
        their outputs are the reset observation, reward 0, no flags, ``u = 0`` and no reason.
        With observation noise, only the envs in ``noise_rows`` (indices; default all) draw it (the
        vector env's held, ended envs draw none: their outputs are replaced).
        The returned arrays are views of buffers that are reused only once nothing refers to them.
        """
        if self._kernel is not None and type(action) is np.ndarray and action.dtype.kind == "f" and self._in_tables(active):
            if action.shape == self._action_shape:
                flat = action if action.dtype is _F64 or action.dtype is _F32 else action.astype(np.float64)
                flat = flat.reshape(-1) if flat.flags.c_contiguous else np.ascontiguousarray(flat).reshape(-1)
                if active is None:
                    act = self._ones
                elif active.dtype == bool and active.flags.c_contiguous:
                    act = active.view(np.uint8)
                else:
                    act = np.ascontiguousarray(active, dtype=np.uint8)
                out, n_done, n_term = self._run_kernel(flat, act)
                if out is None:
                    check_action(action, self.batch_shape)  # raises with the usual message
                if not self._single:
                    self.done_rows = self._state.ints[1, :n_done].copy()
                return self._outputs(out, self._state.ints[2, :n_term])
        a = check_action(action, self.batch_shape)
        A = np.ascontiguousarray(a.reshape(self._n, 2).T)
        out = self._run_numpy(A, active, rngs, noise_rows)
        if self._single:
            return self._outputs(out, _NO_ROWS)
        self.done_rows = np.flatnonzero(out.flags[0] | out.flags[1])
        return self._outputs(out, np.flatnonzero(out.flags[0]))


def _out_and_owners(n: int):
    out = Out.empty(n)
    return out, (out.f, out.obs, out.flags, *out.single)  # (a caller may hold any of the views)


def _reason_and_owner(n: int):
    reason = np.zeros(n, dtype=REASON_CODE_DTYPE)
    return [reason, np.zeros(0, dtype=np.int64)], (reason,)


def make_core(params: EnvParams, batch_shape: tuple[int, ...] = (), backend: str | None = "auto") -> TrackingCore:
    """The core for ``params`` (one env: batch shape ``()``): the same :class:`TrackingCore` for every
    batch size, on the compiled executor when numba is there and the configuration is tabulated."""
    return TrackingCore(params, batch_shape, backend)
