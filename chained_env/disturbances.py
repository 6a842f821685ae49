"""Two-channel time signals and the disturbance families of the benchmark.

A :class:`Signal` is a function of time with two channels, ``value(t) -> (..., 2)``, plus the two
integrals that an exact zero-order-hold step needs (see :mod:`chained_env.dynamics`):

    I(t0, tau) = int_0^tau v(t0 + s) ds                       (..., 2)
    J(t0, tau) = int_0^tau I(t0, s) ds = int_0^tau (tau - s) v(t0 + s) ds

The base class computes both by Gauss-Legendre quadrature of ``value`` (accurate for smooth
signals); families with closed forms override :meth:`Signal.integrals`.

A :class:`Disturbance` is a signal with declared bounds ``(d1max, d2max)`` (Assumption 1 of the
paper, eq. 8). The bounds are what a controller is allowed to know; the signal itself is not.
Randomised families are *specifications*: :meth:`Disturbance.realize` draws their random parts
(phases) from the env's RNG at reset and returns a concrete disturbance. A realised disturbance
may carry a batch of parameters, one per env, for the vector env: its batch dimensions are the
leading dimensions of ``t``.

Paper (Section V): ``d1 = sin(20 t)``, ``d2 = 10 cos(10 t)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Signal",
    "Disturbance",
    "ZeroDisturbance",
    "ConstantDisturbance",
    "SumOfSines",
    "CallableDisturbance",
    "paper_disturbance",
    "random_phase_disturbance",
    "make_disturbance",
    "DISTURBANCES",
]

# Gauss-Legendre rule on [0, 1]; 8 nodes integrate the smooth signals used here to round-off
# over one control period (error ~ (omega*dt)^17 / 1e17).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
GL_NODES = 0.5 * (_GL_X + 1.0)
GL_WEIGHTS = 0.5 * _GL_W


class Signal:
    """A two-channel function of time with the integrals a zero-order-hold step needs."""

    #: shape of the parameter batch carried by a realised signal; ``()`` when unbatched.
    batch_shape: tuple[int, ...] = ()

    def value(self, t: np.ndarray | float) -> np.ndarray:
        """Return the signal at times ``t`` (any shape ``S``) as an array ``S + (2,)``."""
        raise NotImplementedError

    def integrals(self, t0, tau) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(I, J)``, each ``S + (2,)``, for ``S`` the broadcast shape of ``t0`` and ``tau``.

        ``I = int_0^tau v(t0+s) ds`` and ``J = int_0^tau (tau-s) v(t0+s) ds`` (Cauchy's formula for
        the double integral). Default: 8-node Gauss-Legendre quadrature of :meth:`value`.
        """
        t0 = np.asarray(t0, dtype=np.float64)
        tau = np.asarray(tau, dtype=np.float64)
        t0, tau = np.broadcast_arrays(t0, tau)
        s = tau[..., None] * GL_NODES  # S + (q,)
        v = self.value(t0[..., None] + s)  # S + (q, 2)
        w = GL_WEIGHTS[:, None]
        i = tau[..., None] * np.sum(w * v, axis=-2)
        j = (tau**2)[..., None] * np.sum((w * (1.0 - GL_NODES)[:, None]) * v, axis=-2)
        return i, j

    def _batched(self, p: np.ndarray, t: np.ndarray, trailing: int) -> np.ndarray:
        """Reshape a parameter ``batch_shape + tail`` so that it broadcasts against ``t``.

        ``t`` has the batch dimensions first, then any extra ones (quadrature nodes, ...).
        """
        nb = len(self.batch_shape)
        extra = t.ndim - nb
        if extra < 0:
            raise ValueError(
                f"time array of shape {t.shape} has fewer dimensions than the disturbance "
                f"batch {self.batch_shape}"
            )
        return p.reshape(p.shape[:nb] + (1,) * extra + p.shape[nb : nb + trailing])


@dataclass(frozen=True)
class Disturbance(Signal):
    """A signal with declared bounds: ``|d1(t)| <= d1max``, ``|d2(t)| <= d2max`` (paper eq. 8)."""

    @property
    def bounds(self) -> tuple[float, float]:
        """The declared ``(d1max, d2max)``: what a controller may know of the disturbance."""
        raise NotImplementedError

    def realize(self, rng: np.random.Generator, batch_shape: tuple[int, ...] = ()) -> "Disturbance":
        """Draw the random parts of this family; deterministic families return themselves."""
        return self

    def stack_rows(self, current, rows, realized: list, batch_shape: tuple[int, ...]) -> "Disturbance":
        """Batch of realised disturbances: ``current`` (or ``None``) with ``rows`` replaced by ``realized``.

        Deterministic families have nothing per env and return themselves.
        """
        return self


@dataclass(frozen=True)
class ZeroDisturbance(Disturbance):
    """``d = 0``."""

    @property
    def bounds(self) -> tuple[float, float]:
        return (0.0, 0.0)

    def value(self, t):
        return np.zeros(np.shape(t) + (2,))

    def integrals(self, t0, tau):
        z = np.zeros(np.broadcast_shapes(np.shape(t0), np.shape(tau)) + (2,))
        return z, z


@dataclass(frozen=True)
class ConstantDisturbance(Disturbance):
    """``d = (c1, c2)``, constant. Bounds ``(|c1|, |c2|)``."""

    c: tuple[float, float] = (0.5, 5.0)

    def __post_init__(self):
        c = tuple(float(v) for v in np.broadcast_to(np.asarray(self.c, dtype=float), (2,)))
        if not all(np.isfinite(c)):
            raise ValueError(f"ConstantDisturbance `c` must be finite, got {self.c!r}")
        object.__setattr__(self, "c", c)

    @property
    def bounds(self):
        return (abs(self.c[0]), abs(self.c[1]))

    def value(self, t):
        return np.broadcast_to(np.asarray(self.c), np.shape(t) + (2,)).copy()

    def integrals(self, t0, tau):
        tau = np.broadcast_to(np.asarray(tau, dtype=float), np.broadcast_shapes(np.shape(t0), np.shape(tau)))
        c = np.asarray(self.c)
        return tau[..., None] * c, 0.5 * (tau**2)[..., None] * c


@dataclass(frozen=True)
class SumOfSines(Disturbance):
    """``d_i(t) = sum_k A_ik sin(omega_ik t + phi_ik)`` for ``i = 1, 2``. Bounds ``sum_k |A_ik|``.

    :param amplitude: ``A``, shape ``(2, k)`` (one row per channel).
    :param omega: angular frequencies in rad/s, shape ``(2, k)``.
    :param phase: phases in rad, shape ``(2, k)``, or ``None`` to draw each uniformly in
        ``[0, 2 pi)`` from the env's RNG at every reset.
    """

    amplitude: tuple = ((1.0,), (10.0,))
    omega: tuple = ((20.0,), (10.0,))
    phase: tuple | np.ndarray | None = None
    batch_shape: tuple[int, ...] = field(default=(), compare=False)

    def __post_init__(self):
        a = np.asarray(self.amplitude, dtype=float)
        w = np.asarray(self.omega, dtype=float)
        if a.ndim != 2 or a.shape[0] != 2 or a.shape != w.shape:
            raise ValueError(
                "SumOfSines `amplitude` and `omega` must both have shape (2, k); "
                f"got {a.shape} and {w.shape}"
            )
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(w))):
            raise ValueError("SumOfSines `amplitude` and `omega` must be finite")
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_w", w)
        if self.phase is not None:
            p = np.asarray(self.phase, dtype=float)
            if p.shape[-2:] != a.shape or p.shape[:-2] != tuple(self.batch_shape):
                raise ValueError(
                    f"SumOfSines `phase` must have shape {tuple(self.batch_shape) + a.shape}, got {p.shape}"
                )
            object.__setattr__(self, "_p", p)

    @property
    def bounds(self):
        b = np.sum(np.abs(self._a), axis=1)
        return (float(b[0]), float(b[1]))

    @property
    def randomized(self) -> bool:
        return self.phase is None

    def realize(self, rng, batch_shape=()):
        if self.phase is not None:
            return self
        phase = rng.uniform(0.0, 2.0 * np.pi, size=tuple(batch_shape) + self._a.shape)
        return SumOfSines(self.amplitude, self.omega, phase, tuple(batch_shape))

    def stack_rows(self, current, rows, realized, batch_shape):
        if self.phase is not None:
            return self
        if current is None or current.batch_shape != tuple(batch_shape):
            phase = np.zeros(tuple(batch_shape) + self._a.shape)
        else:
            phase = current._p.copy()
        if len(rows):
            phase[np.asarray(rows)] = np.stack([r._p for r in realized])
        return SumOfSines(self.amplitude, self.omega, phase, tuple(batch_shape))

    def _check_realized(self):
        if self.phase is None:
            raise RuntimeError("SumOfSines with random phases must be realised with `realize(rng)` first")

    def value(self, t):
        self._check_realized()
        t = np.asarray(t, dtype=float)
        arg = t[..., None, None] * self._w + self._batched(self._p, t, 2)
        return np.sum(self._a * np.sin(arg), axis=-1)

    def integrals(self, t0, tau):
        self._check_realized()
        t0 = np.asarray(t0, dtype=float)
        tau = np.asarray(tau, dtype=float)
        t0, tau = np.broadcast_arrays(t0, tau)
        p = self._batched(self._p, t0, 2)
        w = self._w
        a = self._a
        th0 = t0[..., None, None] * w + p
        wt = tau[..., None, None] * w
        s0, c0 = np.sin(th0), np.cos(th0)
        sw, cw = np.sin(wt), np.cos(wt)
        # int_0^tau sin(th0 + w s) ds = (cos th0 - cos(th0 + w tau)) / w = (s0 sin w tau + c0 (1 - cos w tau)) / w, with
        # 1 - cos(w tau) = 2 sin^2(w tau / 2) to avoid cancellation at small w tau.
        one_m_cw = 2.0 * np.sin(0.5 * wt) ** 2
        i = (s0 * sw + c0 * one_m_cw) / w
        # int_0^tau (tau - s) sin(th0 + w s) ds = (tau cos th0 - (sin(th0 + w tau) - sin th0)/w) / w
        #   = (c0 (w tau - sin w tau) + s0 (1 - cos w tau)) / w^2
        j = (c0 * _x_minus_sin(wt) + s0 * one_m_cw) / w**2
        return np.sum(a * i, axis=-1), np.sum(a * j, axis=-1)


def _x_minus_sin(x: np.ndarray) -> np.ndarray:
    """``x - sin(x)`` without cancellation for small ``|x|`` (series below 0.1)."""
    x2 = x * x
    series = x * x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0)))
    return np.where(np.abs(x) < 0.1, series, x - np.sin(x))


@dataclass(frozen=True)
class CallableDisturbance(Disturbance):
    """A user disturbance ``fn(t) -> (d1, d2)`` with declared bounds ``(d1max, d2max)``.

    ``fn`` should accept an array of times and return an array ``shape(t) + (2,)``; a scalar
    function is vectorised (slower). Integrals use Gauss-Legendre quadrature, so ``fn`` should be
    smooth over a control period, or the env's ``substeps`` raised. Declared bounds are not checked
    against ``fn``: a disturbance beyond its declared bound is a legitimate robustness scenario.
    For pickling (and so for subprocess vector envs), ``fn`` must be a module-level function.
    """

    fn: Callable = None  # type: ignore[assignment]
    declared_bounds: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        if not callable(self.fn):
            raise ValueError(f"CallableDisturbance `fn` must be callable, got {self.fn!r}")
        b = np.asarray(self.declared_bounds, dtype=float)
        if b.shape != (2,) or not np.all(np.isfinite(b)) or np.any(b < 0):
            raise ValueError(
                "CallableDisturbance `declared_bounds` must be two finite numbers >= 0, "
                f"got {self.declared_bounds!r}"
            )
        object.__setattr__(self, "declared_bounds", (float(b[0]), float(b[1])))

    @property
    def bounds(self):
        return self.declared_bounds

    def value(self, t):
        t = np.asarray(t, dtype=float)
        try:
            v = np.asarray(self.fn(t), dtype=float)
            if v.shape != t.shape + (2,):
                raise ValueError
        except Exception:
            v = np.array([np.asarray(self.fn(float(s)), dtype=float) for s in t.ravel()]).reshape(t.shape + (2,))
        return v


def paper_disturbance() -> SumOfSines:
    """Section V: ``d1 = sin(20 t)``, ``d2 = 10 cos(10 t)`` (bounds 1 and 10)."""
    return SumOfSines(((1.0,), (10.0,)), ((20.0,), (10.0,)), ((0.0,), (np.pi / 2,)))


def random_phase_disturbance() -> SumOfSines:
    """The paper's amplitudes and frequencies with both phases drawn at every reset."""
    return SumOfSines(((1.0,), (10.0,)), ((20.0,), (10.0,)), None)


DISTURBANCES: dict[str, Callable[[], Disturbance]] = {
    "paper": paper_disturbance,
    "random_phase": random_phase_disturbance,
    "zero": ZeroDisturbance,
}


def make_disturbance(spec: str | Disturbance) -> Disturbance:
    """Return a disturbance from a registered name (see ``DISTURBANCES``) or pass one through."""
    if isinstance(spec, Disturbance):
        return spec
    if isinstance(spec, str) and spec in DISTURBANCES:
        return DISTURBANCES[spec]()
    raise ValueError(
        f"`disturbance` must be a Disturbance or one of {sorted(DISTURBANCES)}, got {spec!r}"
    )

