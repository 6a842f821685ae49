"""Control metrics of one rollout, from its times ``t``, errors ``e`` and applied controls ``u``.

Pure NumPy on the arrays an episode produces (``info["t"]``, ``info["e"]``, ``info["u"]``):

- ``t`` of shape ``(n+1,)``: sample times in s (reset, then after every step);
- ``e`` of shape ``(n+1, 4)``: the tracking errors ``x - x_ref`` at those times (true, not noisy);
- ``u`` of shape ``(n, 2)``: the physical control held over ``[t_k, t_{k+1}]`` (zero-order hold);
- ``rewards`` of shape ``(n,)`` (optional).

**The band.** A sample is *inside* when ``|e_i| <= eps_i`` for every component. The default band
(:func:`default_band`) is ``eps = (1e-2, 5e-2, 5e-2, 1e-1)`` at ``dt <= 1e-2`` s, scaled up in
proportion to ``dt`` above 1e-2 s, and never below the physical floor of a sampled loop: over one
period an unknown disturbance moves ``e2`` by up to ``d1max dt`` and ``e4`` by ``d2max dt``, which
no causal controller can undo, so ``eps2 >= d1max dt`` and ``eps4 >= d2max dt`` (declared bounds).

**Times.** Resolution is one sample (``dt``).

- ``settling_time``: the start of the final stay in the band, i.e. the sample after the last
  exit; 0 if the rollout never leaves it; ``inf`` if it ends outside the band (never settled) or
  was terminated.
- ``settling_time_sigma1``: the same for ``Sigma1 = (e1, e2)`` alone (the paper's Ts claim).
- ``first_entry_time``: the first sample inside the band (``inf`` if none).
- ``success``: not terminated, ``settling_time <= T`` (the fixed-time bound, ``T = 2 Ts`` = 5.06 s
  for the paper's gains) and still inside the band at the last sample.

**Errors** (on the Euclidean norm ``|e|`` over the four components; trapezoidal rule on the
samples): ``iae = int |e| dt``, ``ise = int |e|^2 dt``, ``itae = int t |e| dt``;
``rms_after_T = sqrt(mean_{t_k >= T} |e_k|^2)`` and per component ``rms_after_T_e1..e4``.
A terminated episode is charged as the env's reward charges it ("ending never pays"): when
``horizon`` is given, its last error (clipped at ``e_max`` if given) is held until the horizon.

**Control** (per input ``j = 1, 2``; exact for the zero-order hold): ``effort_l1_uj = int |u_j| dt``,
``effort_l2_uj = int u_j^2 dt``, ``peak_uj = max |u_j|``; chattering ``chatter_uj`` = mean
``|u_j[k+1] - u_j[k]|`` per step over the steps after ``T`` (steady-state chattering; over the whole
rollout if it ends before ``T``), and ``tv_rate_uj`` = total variation ``sum_k |du_j|`` per second
over the whole rollout. ``saturation_ratio``: the fraction of steps where some ``|u_j| >= u_max_j``
(to a relative 1e-9). ``episode_return = sum(rewards)`` (NaN without rewards).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "EPS_BASE",
    "DT_BASE",
    "METRICS",
    "RolloutMetrics",
    "default_band",
    "in_band",
    "settling_time",
    "first_entry_time",
    "summarize",
    "cvar",
    "CVAR_ALPHA",
]

#: The tail of :func:`cvar` the suite reports: the worst 10% of episodes.
CVAR_ALPHA = 0.1

#: Band half-widths for e1..e4 at ``dt <= DT_BASE``.
EPS_BASE = (1e-2, 5e-2, 5e-2, 1e-1)
#: The control period (s) up to which :data:`EPS_BASE` holds; above it the band grows like ``dt``.
DT_BASE = 1e-2


def default_band(dt: float, disturbance_bounds: tuple[float, float] = (1.0, 10.0)) -> np.ndarray:
    """The default band ``eps (4,)`` for a control period ``dt`` (s) and declared ``(d1max, d2max)``.

    ``eps = max(EPS_BASE * max(1, dt / DT_BASE), (0, d1max dt, 0, d2max dt))``. At the paper's
    bounds: ``(0.01, 0.05, 0.05, 0.1)`` for ``dt <= 0.01``, ``(0.05, 0.25, 0.25, 0.5)`` at 0.05.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"`dt` must be finite and > 0, got {dt!r}")
    d1, d2 = (float(b) for b in disturbance_bounds)
    scaled = np.asarray(EPS_BASE) * max(1.0, dt / DT_BASE)
    return np.maximum(scaled, np.array([0.0, d1 * dt, 0.0, d2 * dt]))


def in_band(e: np.ndarray, eps) -> np.ndarray:
    """Boolean ``(n+1,)``: every ``|e_i| <= eps_i`` (NaN counts as outside)."""
    with np.errstate(invalid="ignore"):
        return np.all(np.abs(e) <= np.asarray(eps), axis=-1)


def settling_time(t: np.ndarray, inside: np.ndarray) -> float:
    """Start of the final stay inside: ``t`` after the last outside sample; 0 if never out, inf if the last is out."""
    if inside.size == 0 or not inside[-1]:
        return math.inf
    outside = np.flatnonzero(~inside)
    return float(t[0] if outside.size == 0 else t[outside[-1] + 1])


def first_entry_time(t: np.ndarray, inside: np.ndarray) -> float:
    """First sample time inside the band, inf if none."""
    k = np.flatnonzero(inside)
    return float(t[k[0]]) if k.size else math.inf


@dataclass(frozen=True)
class RolloutMetrics:
    """All metrics of one rollout (see the module docstring for definitions). Times in s."""

    success: bool
    terminated: bool
    duration: float
    settling_time: float
    settling_time_sigma1: float
    first_entry_time: float
    iae: float
    ise: float
    itae: float
    rms_after_T: float
    rms_after_T_e1: float
    rms_after_T_e2: float
    rms_after_T_e3: float
    rms_after_T_e4: float
    effort_l1_u1: float
    effort_l1_u2: float
    effort_l2_u1: float
    effort_l2_u2: float
    peak_u1: float
    peak_u2: float
    chatter_u1: float
    chatter_u2: float
    tv_rate_u1: float
    tv_rate_u2: float
    saturation_ratio: float
    episode_return: float

    def as_dict(self) -> dict[str, float | bool]:
        return dataclasses.asdict(self)


#: Per metric: (short description with unit, which direction is better: "higher" or "lower").
METRICS: dict[str, tuple[str, str]] = {
    "success": ("settled by T and still in the band at the end (rate)", "higher"),
    "terminated": ("episode ended by the error bound or divergence (rate)", "lower"),
    "duration": ("episode length, s", "higher"),
    "settling_time": ("start of the final stay in the band, s (inf: never)", "lower"),
    "settling_time_sigma1": ("same for Sigma1 = (e1, e2), s", "lower"),
    "first_entry_time": ("first sample in the band, s (inf: never)", "lower"),
    "iae": ("int |e| dt", "lower"),
    "ise": ("int |e|^2 dt", "lower"),
    "itae": ("int t |e| dt", "lower"),
    "rms_after_T": ("RMS of |e| for t >= T", "lower"),
    "rms_after_T_e1": ("RMS of e1 for t >= T", "lower"),
    "rms_after_T_e2": ("RMS of e2 for t >= T", "lower"),
    "rms_after_T_e3": ("RMS of e3 for t >= T", "lower"),
    "rms_after_T_e4": ("RMS of e4 for t >= T", "lower"),
    "effort_l1_u1": ("int |u1| dt", "lower"),
    "effort_l1_u2": ("int |u2| dt", "lower"),
    "effort_l2_u1": ("int u1^2 dt", "lower"),
    "effort_l2_u2": ("int u2^2 dt", "lower"),
    "peak_u1": ("max |u1|", "lower"),
    "peak_u2": ("max |u2|", "lower"),
    "chatter_u1": ("mean |du1| per step after T", "lower"),
    "chatter_u2": ("mean |du2| per step after T", "lower"),
    "tv_rate_u1": ("total variation of u1 per s", "lower"),
    "tv_rate_u2": ("total variation of u2 per s", "lower"),
    "saturation_ratio": ("fraction of steps with a saturated input", "lower"),
    "episode_return": ("sum of rewards", "higher"),
}


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    if t.size < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def summarize(
    t,
    e,
    u,
    *,
    u_max,
    dt: float,
    T: float,
    rewards=None,
    eps=None,
    disturbance_bounds: tuple[float, float] = (1.0, 10.0),
    terminated: bool = False,
    horizon: float | None = None,
    e_max: float | None = None,
) -> RolloutMetrics:
    """Every metric of one rollout.

    :param t: sample times ``(n+1,)`` in s, increasing.
    :param e: errors at those times ``(n+1, 4)``.
    :param u: physical controls ``(n, 2)``, ``u[k]`` held over ``[t[k], t[k+1]]``.
    :param u_max: the env's physical bound per input (number or pair), > 0, for the saturation ratio.
    :param dt: the control period in s (sets the default band).
    :param T: the fixed-time bound in s (success, and the window of ``rms_after_T`` and chattering).
    :param rewards: per-step rewards ``(n,)`` or ``None``.
    :param eps: band half-widths (number or 4); ``None``: :func:`default_band(dt, disturbance_bounds)`.
    :param disturbance_bounds: declared ``(d1max, d2max)`` for the default band's floor.
    :param terminated: the episode ended by termination (error bound or divergence).
    :param horizon: episode length in s; with ``terminated``, the last error is held until it.
    :param e_max: clip ``|e|`` there for the integrals (non-finite errors count as ``e_max``).
    """
    t = np.asarray(t, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    n = u.shape[0]
    if t.ndim != 1 or e.shape != (t.size, 4) or u.shape != (t.size - 1, 2):
        raise ValueError(
            f"expected t (n+1,), e (n+1, 4), u (n, 2); got t {t.shape}, e {e.shape}, u {u.shape}"
        )
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("`t` must be strictly increasing")
    if rewards is not None:
        rewards = np.asarray(rewards, dtype=np.float64)
        if rewards.shape != (n,):
            raise ValueError(f"`rewards` must have shape ({n},) like u's steps, got {rewards.shape}")
    u_max = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (2,))
    if not (math.isfinite(T) and T >= 0):
        raise ValueError(f"`T` must be finite and >= 0, got {T!r}")
    eps = default_band(dt, disturbance_bounds) if eps is None else np.broadcast_to(np.asarray(eps, float), (4,))

    inside = in_band(e, eps)
    inside1 = in_band(e[:, :2], eps[:2])
    t_settle = math.inf if terminated else settling_time(t, inside)
    t_settle1 = math.inf if terminated else settling_time(t, inside1)
    t_entry = first_entry_time(t, inside)
    success = bool(not terminated and t_settle <= T + 1e-9 * max(1.0, T))

    # Error integrals on the (possibly extended) error series.
    ae = np.abs(e)
    bad = ~np.isfinite(ae)
    if e_max is not None:
        ae = np.minimum(np.where(bad, e_max, ae), e_max)
    else:
        ae = np.where(bad, np.inf, ae)
    te, tt = ae, t
    if terminated and horizon is not None and t[-1] < horizon:
        te, tt = np.vstack([ae, ae[-1:]]), np.append(t, horizon)
    with np.errstate(invalid="ignore", over="ignore"):
        norm = np.sqrt(np.sum(te * te, axis=-1))
        iae = _trapz(norm, tt)
        ise = _trapz(norm * norm, tt)
        itae = _trapz(tt * norm, tt)
        late = tt >= T - 1e-9
        if np.any(late):
            rms_c = np.sqrt(np.mean(te[late] ** 2, axis=0))
            rms = float(np.sqrt(np.sum(rms_c**2)))
        else:
            rms_c, rms = np.full(4, math.nan), math.nan

    h = np.diff(t)
    au = np.abs(u)
    effort1 = np.sum(au * h[:, None], axis=0) if n else np.zeros(2)
    effort2 = np.sum(u * u * h[:, None], axis=0) if n else np.zeros(2)
    peak = np.max(au, axis=0) if n else np.zeros(2)
    du = np.abs(np.diff(u, axis=0))  # (n-1, 2); du[k] is the change at t[k+1]
    if du.shape[0]:
        late_steps = t[1:-1] >= T - 1e-9
        chatter = np.mean(du[late_steps] if np.any(late_steps) else du, axis=0)
        tv_rate = np.sum(du, axis=0) / (t[-1] - t[0])
    else:
        chatter = tv_rate = np.zeros(2)
    sat = float(np.mean(np.any(au >= u_max * (1 - 1e-9), axis=-1))) if n else 0.0
    ret = float(np.sum(rewards)) if rewards is not None else math.nan

    return RolloutMetrics(
        success=success,
        terminated=bool(terminated),
        duration=float(t[-1] - t[0]),
        settling_time=t_settle,
        settling_time_sigma1=t_settle1,
        first_entry_time=t_entry,
        iae=iae,
        ise=ise,
        itae=itae,
        rms_after_T=rms,
        rms_after_T_e1=float(rms_c[0]),
        rms_after_T_e2=float(rms_c[1]),
        rms_after_T_e3=float(rms_c[2]),
        rms_after_T_e4=float(rms_c[3]),
        effort_l1_u1=float(effort1[0]),
        effort_l1_u2=float(effort1[1]),
        effort_l2_u1=float(effort2[0]),
        effort_l2_u2=float(effort2[1]),
        peak_u1=float(peak[0]),
        peak_u2=float(peak[1]),
        chatter_u1=float(chatter[0]),
        chatter_u2=float(chatter[1]),
        tv_rate_u1=float(tv_rate[0]),
        tv_rate_u2=float(tv_rate[1]),
        saturation_ratio=sat,
        episode_return=ret,
    )


def cvar(values, alpha: float = CVAR_ALPHA, higher_is_better: bool = False) -> float:
    """Conditional value at risk: the mean of the worst ``alpha`` fraction of ``values`` (at least one).

    The worst-case companion of a mean over seeds and disturbances (as safe-control-gym reports
    it): for an episode cost (``higher_is_better=False``), the mean of the largest
    ``ceil(alpha n)`` values; for a score (``True``), of the smallest. NaN are dropped; NaN if
    none is left.

    :param values: one number per episode.
    :param alpha: tail fraction in (0, 1].
    :param higher_is_better: the direction of ``values``.
    """
    if not (isinstance(alpha, (int, float)) and 0 < alpha <= 1):
        raise ValueError(f"`alpha` must be in (0, 1], got {alpha!r}")
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return math.nan
    k = max(1, int(math.ceil(alpha * v.size - 1e-9)))
    v = np.sort(v)
    tail = v[:k] if higher_is_better else v[::-1][:k]
    return float(np.mean(tail))
