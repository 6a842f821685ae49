"""Environment parameters: one frozen dataclass, the only place a default is written.

``EnvParams()`` is the RL default (``ChainedTracking-v0``); :meth:`EnvParams.paper` is the
paper's Section V (``ChainedTrackingPaper-v0``). Both accept any field as a keyword override, and
so does ``gym.make(id, **kwargs)``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import warnings
from dataclasses import dataclass

import numpy as np

from .disturbances import DISTURBANCES, Disturbance
from .dynamics import INTEGRATORS
from .references import REFERENCES, Reference

__all__ = ["EnvParams", "PRESETS"]


def _real(value) -> float | None:
    """``value`` as a Python float if it is one real number (Python or numpy scalar, or a 0-d real
    array; not a bool), else ``None``. numpy scalars are normalised so that no float32 or int
    arithmetic reaches the env."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "fiu":
        value = value[()]
    if isinstance(value, np.floating) and value.dtype.itemsize < 8:
        # float16/float32: the shortest decimal that rounds to it (np.float32(0.01) is read as 0.01,
        # not 0.009999999776, which would add a step to a 5 s horizon)
        return float(str(value)) if np.isfinite(value) else float(value)
    if isinstance(value, numbers.Real):
        return float(value)
    return None


def _floats(value) -> np.ndarray:
    """``value`` as a float64 array if it holds real numbers only (no bools, strings, complex or
    other objects); ``ValueError`` otherwise (the caller names the parameter)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a ragged or complex input is an error, not a warning
        try:
            arr = np.asarray(value)
            if arr.dtype.kind == "O":
                arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, Warning):
            raise ValueError from None
    if arr.dtype.kind not in "fiu":
        raise ValueError
    return arr.astype(np.float64)


def _vector(name: str, value, n: int, positive: bool) -> tuple[float, ...]:
    """Validate a number or ``n`` numbers; return ``n`` floats."""
    try:
        arr = _floats(value)
        if arr.ndim > 1 or arr.size not in (1, n):
            raise ValueError
        arr = np.broadcast_to(arr.reshape(-1), (n,))
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a number or {n} numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)) or np.any(arr < 0) or (positive and np.any(arr == 0)):
        raise ValueError(f"`{name}` must be finite and in {'(0' if positive else '[0'}, inf), got {value!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class EnvParams:
    """Parameters of :class:`chained_env.ChainedTrackingEnv`. Units: s, and the plant's own.

    :param dt: control period in s, in (0, 1]; the action is held over it (zero-order hold).
    :param horizon: episode length in s (truncation), >= dt. Holds for any ``dt``.
    :param u_max: physical bound per input, a number or a pair ``(u1_max, u2_max)``, > 0. The
        action ``a`` in [-1, 1]^2 maps to ``u = u_max * a``.
    :param e_max: termination when any ``|e_i| > e_max``, in (0, 1e30] (float32 observations); also the observation bound on ``e``.
    :param reference: a name in ``chained_env.references.REFERENCES`` or a ``Reference``.
    :param disturbance: a name in ``chained_env.disturbances.DISTURBANCES`` or a ``Disturbance``.
    :param x0: fixed initial plant state (4 numbers), or ``None`` to draw the initial *error*.
    :param e0_scale: per-component scale of the random initial error (4 numbers > 0).
    :param e0_norm: ``(lo, hi)``: the random initial error is ``r * (v * e0_scale)`` with ``v``
        uniform on the unit sphere of R^4 and ``r`` log-uniform in ``[lo, hi]``, 0 < lo <= hi.
    :param integrator: ``"exact"`` (closed forms plus Gauss quadrature) or ``"rk4"``.
    :param substeps: integrator sub-periods per control period, an int >= 1.
    :param obs_noise: std of Gaussian noise added to the observed errors (number or 4), >= 0.
        The plant, ``info`` and the reward use the true errors.
    :param error_scales: the reward's error scales ``s``; each ``|e_i|/(|e_i| + s)`` is averaged.
    :param error_weights: the reward's per-component weights on ``e1..e4``, >= 0, not all 0.
    :param w_error: weight of the error cost, >= 0.
    :param w_control: weight of the control cost ``mean((u/u_max)^2)``, >= 0.
    :param w_rate: weight of the action-rate cost ``mean(((a - a_prev)/2)^2)``, >= 0.
    :param x2_ref_min: Assumption 2 tolerance: the reference must keep ``|x2_ref| >= x2_ref_min``
        over the horizon, > 0.
    """

    dt: float = 1e-2
    horizon: float = 10.0
    u_max: float | tuple[float, float] = (50.0, 2500.0)
    e_max: float = 100.0
    reference: str | Reference = "paper"
    disturbance: str | Disturbance = "random_phase"
    x0: tuple[float, float, float, float] | None = None
    e0_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    e0_norm: tuple[float, float] = (0.01, 0.5)
    integrator: str = "exact"
    substeps: int = 1
    obs_noise: float | tuple[float, float, float, float] = 0.0
    error_scales: tuple[float, ...] = (0.01, 0.1, 1.0, 10.0)
    error_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    w_error: float = 1.0
    w_control: float = 0.1
    w_rate: float = 0.0
    x2_ref_min: float = 0.1

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        dt, horizon = _real(self.dt), _real(self.horizon)
        if dt is None or not (math.isfinite(dt) and 0 < dt <= 1):
            raise ValueError(f"`dt` must be a number in (0, 1] s, got {self.dt!r}")
        set_("dt", dt)
        if horizon is None or not (math.isfinite(horizon) and horizon >= dt):
            raise ValueError(f"`horizon` must be finite and >= dt = {dt} s, got {self.horizon!r}")
        set_("horizon", horizon)
        set_("u_max", _vector("u_max", self.u_max, 2, positive=True))
        e_max = _real(self.e_max)
        if e_max is None or not (math.isfinite(e_max) and 0 < e_max <= 1e30):
            raise ValueError(f"`e_max` must be a number in (0, 1e30] (a float32 observation bound), got {self.e_max!r}")
        set_("e_max", e_max)
        if not isinstance(self.reference, Reference) and not (
            isinstance(self.reference, str) and self.reference in REFERENCES
        ):
            raise ValueError(
                f"`reference` must be a Reference or one of {sorted(REFERENCES)}, got {self.reference!r}"
            )
        if not isinstance(self.disturbance, Disturbance) and not (
            isinstance(self.disturbance, str) and self.disturbance in DISTURBANCES
        ):
            raise ValueError(
                f"`disturbance` must be a Disturbance or one of {sorted(DISTURBANCES)}, got {self.disturbance!r}"
            )
        if self.x0 is not None:
            try:
                x0 = _floats(self.x0)
            except ValueError:
                x0 = None
            if x0 is None or x0.shape != (4,) or not np.all(np.isfinite(x0)):
                raise ValueError(f"`x0` must be None or 4 finite numbers, got {self.x0!r}")
            set_("x0", tuple(float(v) for v in x0))
        set_("e0_scale", _vector("e0_scale", self.e0_scale, 4, positive=True))
        try:
            lo_hi = _floats(self.e0_norm)
        except ValueError:
            lo_hi = np.zeros(0)
        if lo_hi.shape != (2,) or not np.all(np.isfinite(lo_hi)) or not (0 < lo_hi[0] <= lo_hi[1]):
            raise ValueError(f"`e0_norm` must be (lo, hi) with 0 < lo <= hi, got {self.e0_norm!r}")
        set_("e0_norm", (float(lo_hi[0]), float(lo_hi[1])))
        if not isinstance(self.integrator, str) or self.integrator not in INTEGRATORS:
            raise ValueError(f"`integrator` must be one of {INTEGRATORS}, got {self.integrator!r}")
        set_("integrator", str(self.integrator))
        if not (isinstance(self.substeps, (int, np.integer)) and not isinstance(self.substeps, bool) and self.substeps >= 1):
            raise ValueError(f"`substeps` must be an int >= 1, got {self.substeps!r}")
        set_("substeps", int(self.substeps))
        set_("obs_noise", _vector("obs_noise", self.obs_noise, 4, positive=False))
        try:
            scales = np.atleast_1d(_floats(self.error_scales))
        except ValueError:
            scales = np.zeros(0)
        if scales.ndim != 1 or scales.size == 0 or not np.all(np.isfinite(scales)) or np.any(scales <= 0):
            raise ValueError(f"`error_scales` must be one or more finite numbers > 0, got {self.error_scales!r}")
        set_("error_scales", tuple(float(v) for v in scales))
        set_("error_weights", _vector("error_weights", self.error_weights, 4, positive=False))
        if sum(self.error_weights) == 0:
            raise ValueError("`error_weights` must not all be 0")
        for name in ("w_error", "w_control", "w_rate"):
            v = _real(getattr(self, name))
            if v is None or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"`{name}` must be a finite number >= 0, got {getattr(self, name)!r}")
            set_(name, v)
        if self.w_error + self.w_control + self.w_rate == 0:
            raise ValueError("`w_error`, `w_control` and `w_rate` must not all be 0")
        x2_ref_min = _real(self.x2_ref_min)
        if x2_ref_min is None or not (math.isfinite(x2_ref_min) and x2_ref_min > 0):
            raise ValueError(f"`x2_ref_min` must be a finite number > 0, got {self.x2_ref_min!r}")
        set_("x2_ref_min", x2_ref_min)

    @property
    def n_steps(self) -> int:
        """Control periods per episode: ``ceil(horizon / dt)`` (to a relative 1e-9)."""
        return int(math.ceil(self.horizon / self.dt * (1 - 1e-9)))

    @classmethod
    def paper(cls, **overrides) -> "EnvParams":
        """Section V of the paper: ``x(0) = [10, 1, 3, 1]``, ``d = (sin 20t, 10 cos 10t)``, dt = 1e-3 s.

        ``u_max`` is wide enough for the explicit expert's peak (|u1| about 8.3e3 at t = 0), and
        ``e_max = 1e3`` for its first sampled overshoot.
        """
        return cls.from_kwargs(**{**PRESETS["paper"], **overrides})

    @classmethod
    def from_kwargs(cls, **kwargs) -> "EnvParams":
        """Like the constructor, but an unknown keyword's ``TypeError`` lists the valid ones. Its
        message starts as Python's own does (``EnvParams() got an unexpected keyword argument
        'frameskip'``), so libraries that read it to drop a keyword they offer to every env
        (TorchRL's ``GymEnv`` and ``frameskip``) keep working."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = [k for k in kwargs if k not in names]
        if unknown:
            more = f" (and {', '.join(map(repr, unknown[1:]))})" if unknown[1:] else ""
            raise TypeError(
                f"{cls.__name__}() got an unexpected keyword argument {unknown[0]!r}{more} for the chained-form env; "
                f"valid: {', '.join(sorted(names))}"
            )
        return cls(**kwargs)


PRESETS: dict[str, dict] = {
    # The RL default is the dataclass default itself.
    "default": {},
    "paper": {
        "dt": 1e-3,
        "u_max": (1e4, 1e4),
        # The explicit law's first sampled step moves e2 by about 8.3e3 * dt (83 at dt = 1e-2):
        # a box of 100 would call that divergence.
        "e_max": 1e3,
        "disturbance": "paper",
        "x0": (10.0, 1.0, 3.0, 1.0),
    },
}
