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
        sw = np.sin(wt)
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



# -- Families for the scenario suite (shapes and sizes never seen in training) ------------------------
def _stack_param(current: np.ndarray | None, rows, new: list[np.ndarray], batch_shape, tail) -> np.ndarray:
    """A per-env parameter array ``batch_shape + tail``: ``current`` with ``rows`` replaced by ``new``."""
    batch_shape = tuple(batch_shape)
    out = np.zeros(batch_shape + tuple(tail)) if current is None or current.shape[: len(batch_shape)] != batch_shape else current.copy()
    if len(rows):
        out[np.asarray(rows)] = np.stack(new)
    return out


@dataclass(frozen=True)
class ScaledDisturbance(Disturbance):
    """``factor * base``, with the *declared* bounds kept at the base's: beyond the design bound.

    A controller tuned on the declared ``(d1max, d2max)`` meets a disturbance ``factor`` times larger
    (``factor = 2, 5`` in the suite). ``base`` may be randomised; it is realised as usual.

    :param base: the disturbance to scale (a ``Disturbance`` or a registered name).
    :param factor: the amplitude factor, finite and >= 0.
    """

    base: Disturbance | str = "random_phase"
    factor: float = 2.0

    def __post_init__(self):
        object.__setattr__(self, "base", make_disturbance(self.base))
        if not (isinstance(self.factor, (int, float)) and np.isfinite(self.factor) and self.factor >= 0):
            raise ValueError(f"ScaledDisturbance `factor` must be a finite number >= 0, got {self.factor!r}")

    @property
    def batch_shape(self):  # type: ignore[override]
        return self.base.batch_shape

    @property
    def bounds(self):
        return self.base.bounds

    def realize(self, rng, batch_shape=()):
        realized = self.base.realize(rng, batch_shape)
        return self if realized is self.base else ScaledDisturbance(realized, self.factor)

    def stack_rows(self, current, rows, realized, batch_shape):
        base_current = None if current is None else current.base
        stacked = self.base.stack_rows(base_current, rows, [r.base for r in realized], batch_shape)
        return self if stacked is self.base else ScaledDisturbance(stacked, self.factor)

    def value(self, t):
        return self.factor * self.base.value(t)

    def integrals(self, t0, tau):
        i, j = self.base.integrals(t0, tau)
        return self.factor * i, self.factor * j


def _tri(f):
    """``int_0^f sq``, ``f`` in [0, 1), for the unit square wave ``sq = +1`` on [0, 1/2), -1 on [1/2, 1)."""
    return np.where(f < 0.5, f, 1.0 - f)


def _tri_int(f):
    """``int_0^f _tri``, ``f`` in [0, 1); ``1/4`` over a whole period."""
    return np.where(f < 0.5, 0.5 * f * f, 0.125 + (f - 0.5) - 0.5 * (f * f - 0.25))


@dataclass(frozen=True)
class SquareWave(Disturbance):
    """``d_i(t) = A_i sq((t + offset_i) / P_i)``, ``sq = +1`` on the first half-period, -1 on the second.

    Bounds ``|A_i|``. Exact integrals (a triangle wave and its integral, in closed form), so the
    zero-order-hold step is exact for x1, x2, x4; the x3 coupling is a quadrature of a function with a
    kink at each switch: raise the env's ``substeps`` for more accuracy there.

    :param amplitude: ``(A1, A2)``.
    :param period: ``(P1, P2)`` in s, > 0. Default: the paper's sines' periods (2 pi/20, 2 pi/10).
    :param offset: time offsets in s, shape ``batch + (2,)``, or ``None`` to draw each uniformly in
        ``[0, P_i)`` from the env's RNG at every reset.
    """

    amplitude: tuple[float, float] = (1.0, 10.0)
    period: tuple[float, float] = (2 * np.pi / 20.0, 2 * np.pi / 10.0)
    offset: tuple | np.ndarray | None = None
    batch_shape: tuple[int, ...] = field(default=(), compare=False)

    def __post_init__(self):
        a = np.broadcast_to(np.asarray(self.amplitude, dtype=float), (2,))
        p = np.broadcast_to(np.asarray(self.period, dtype=float), (2,))
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(p)) and np.all(p > 0)):
            raise ValueError(f"SquareWave needs finite amplitudes and periods > 0, got {self.amplitude!r}, {self.period!r}")
        object.__setattr__(self, "_a", a.copy())
        object.__setattr__(self, "_P", p.copy())
        if self.offset is not None:
            off = np.asarray(self.offset, dtype=float)
            if off.shape != tuple(self.batch_shape) + (2,) or not np.all(np.isfinite(off)):
                raise ValueError(f"SquareWave `offset` must be finite with shape {tuple(self.batch_shape) + (2,)}, got {off.shape}")
            object.__setattr__(self, "_off", off)

    @property
    def bounds(self):
        return (float(abs(self._a[0])), float(abs(self._a[1])))

    def realize(self, rng, batch_shape=()):
        if self.offset is not None:
            return self
        off = rng.uniform(0.0, 1.0, size=tuple(batch_shape) + (2,)) * self._P
        return SquareWave(tuple(self._a), tuple(self._P), off, tuple(batch_shape))

    def stack_rows(self, current, rows, realized, batch_shape):
        if self.offset is not None:
            return self
        off = _stack_param(None if current is None else current._off, rows, [r._off for r in realized], batch_shape, (2,))
        return SquareWave(tuple(self._a), tuple(self._P), off, tuple(batch_shape))

    def _phase(self, t):
        if self.offset is None:
            raise RuntimeError("SquareWave with a random offset must be realised with `realize(rng)` first")
        t = np.asarray(t, dtype=float)
        return (t[..., None] + self._batched(self._off, t, 1)) / self._P

    def value(self, t):
        f = np.mod(self._phase(t), 1.0)
        return self._a * np.where(f < 0.5, 1.0, -1.0)

    def integrals(self, t0, tau):
        t0, tau = np.broadcast_arrays(np.asarray(t0, dtype=float), np.asarray(tau, dtype=float))
        x0 = self._phase(t0)
        x1 = x0 + tau[..., None] / self._P
        n0, n1 = np.floor(x0), np.floor(x1)
        f0, f1 = x0 - n0, x1 - n1
        a, p = self._a, self._P
        # With F(t) = int_0^t d: I = F(t0 + tau) - F(t0), J = int_0^tau (F(t0 + s) - F(t0)) ds.
        i = a * p * (_tri(f1) - _tri(f0))
        j = a * p * p * (0.25 * (n1 - n0) + _tri_int(f1) - _tri_int(f0)) - a * p * tau[..., None] * _tri(f0)
        return i, j


@dataclass(frozen=True)
class Chirp(Disturbance):
    """Linear chirps: ``d_i(t) = A_i sin(phi_i + psi_i(t))``, frequency swept from ``f0_i`` to ``f1_i`` Hz.

    ``psi_i(t) = 2 pi (f0_i t + (f1_i - f0_i) t^2 / (2 t_sweep))`` up to ``t_sweep``, then the
    frequency stays at ``f1_i`` (phase continuous). The default sweeps 1 Hz to 10 Hz (d1) and 5 Hz
    (d2), around the paper's 3.2 Hz and 1.6 Hz; much slower components at the bound defeat any
    controller whose Sigma2 is open-loop until Ts, as the paper's is. Bounds ``|A_i|``. Integrals by composite
    Gauss-Legendre quadrature, one 8-node rule per radian of the fastest phase (round-off accuracy).

    :param amplitude: ``(A1, A2)``.
    :param f0: start frequencies in Hz, >= 0.
    :param f1: end frequencies in Hz, >= 0.
    :param t_sweep: sweep duration in s, > 0.
    :param phase: ``batch + (2,)`` phases in rad, or ``None`` to draw them in ``[0, 2 pi)`` at every reset.
    """

    amplitude: tuple[float, float] = (1.0, 10.0)
    f0: tuple[float, float] = (1.0, 1.0)
    f1: tuple[float, float] = (10.0, 5.0)
    t_sweep: float = 10.0
    phase: tuple | np.ndarray | None = None
    batch_shape: tuple[int, ...] = field(default=(), compare=False)

    def __post_init__(self):
        arrs = {k: np.broadcast_to(np.asarray(getattr(self, k), dtype=float), (2,)).copy() for k in ("amplitude", "f0", "f1")}
        if not all(np.all(np.isfinite(v)) for v in arrs.values()) or np.any(arrs["f0"] < 0) or np.any(arrs["f1"] < 0):
            raise ValueError(f"Chirp needs finite amplitudes and frequencies >= 0, got {self!r}")
        if not (np.isfinite(self.t_sweep) and self.t_sweep > 0):
            raise ValueError(f"Chirp `t_sweep` must be finite and > 0, got {self.t_sweep!r}")
        object.__setattr__(self, "_a", arrs["amplitude"])
        object.__setattr__(self, "_f0", arrs["f0"])
        object.__setattr__(self, "_f1", arrs["f1"])
        if self.phase is not None:
            p = np.asarray(self.phase, dtype=float)
            if p.shape != tuple(self.batch_shape) + (2,):
                raise ValueError(f"Chirp `phase` must have shape {tuple(self.batch_shape) + (2,)}, got {p.shape}")
            object.__setattr__(self, "_p", p)

    @property
    def bounds(self):
        return (float(abs(self._a[0])), float(abs(self._a[1])))

    def _rebuild(self, phase, batch_shape):
        return Chirp(tuple(self._a), tuple(self._f0), tuple(self._f1), self.t_sweep, phase, tuple(batch_shape))

    def realize(self, rng, batch_shape=()):
        if self.phase is not None:
            return self
        return self._rebuild(rng.uniform(0.0, 2 * np.pi, size=tuple(batch_shape) + (2,)), batch_shape)

    def stack_rows(self, current, rows, realized, batch_shape):
        if self.phase is not None:
            return self
        return self._rebuild(_stack_param(None if current is None else current._p, rows, [r._p for r in realized], batch_shape, (2,)), batch_shape)

    def value(self, t):
        if self.phase is None:
            raise RuntimeError("Chirp with random phases must be realised with `realize(rng)` first")
        t = np.asarray(t, dtype=float)[..., None]
        ts = np.minimum(t, self.t_sweep)
        k = (self._f1 - self._f0) / self.t_sweep
        psi = 2 * np.pi * (self._f0 * ts + 0.5 * k * ts * ts + self._f1 * (t - ts))
        return self._a * np.sin(psi + self._batched(self._p, t[..., 0], 1))

    def integrals(self, t0, tau):
        t0, tau = np.broadcast_arrays(np.asarray(t0, dtype=float), np.asarray(tau, dtype=float))
        w_max = 2 * np.pi * float(max(np.max(self._f0), np.max(self._f1)))
        m = max(1, int(np.ceil(w_max * float(np.max(np.abs(tau), initial=0.0)))))
        h = tau / m
        i = j = 0.0
        for k in range(m):
            # Piece [a, a + h], a = k h: contributes I_k and J_k + (tau - a - h) I_k to J(tau).
            ik, jk = super().integrals(t0 + k * h, h)
            i = i + ik
            j = j + jk + ((m - k - 1) * h)[..., None] * ik
        return i, j


@dataclass(frozen=True)
class OrnsteinUhlenbeck(Disturbance):
    """Coloured noise: an Ornstein-Uhlenbeck process per channel, realised at every reset.

    At reset, the process is sampled exactly on the grid ``t_k = k grid`` over ``[0, t_max]``
    (stationary start, ``d_{k+1} = rho d_k + std sqrt(1 - rho^2) xi_k``, ``rho = exp(-grid/tau)``),
    clipped to ``+-clip`` and joined linearly between grid points. The integrals of a piecewise
    linear signal are exact (cumulative tables). Bounds = ``clip`` (so Assumption 1 holds; the
    shape is what is new).

    :param std: stationary standard deviation per channel, >= 0.
    :param tau: correlation time per channel in s, > 0.
    :param clip: the declared bound and clipping level per channel, > 0 (default: 2 std, the paper's bounds).
    :param grid: sampling grid in s, > 0.
    :param t_max: the realisation covers ``[0, t_max]`` s; beyond it ``ValueError``.
    """

    std: tuple[float, float] = (0.5, 5.0)
    tau: tuple[float, float] = (0.1, 0.1)
    clip: tuple[float, float] = (1.0, 10.0)
    grid: float = 1e-2
    t_max: float = 30.0
    table: np.ndarray | None = field(default=None, repr=False, compare=False)
    batch_shape: tuple[int, ...] = field(default=(), compare=False)

    def __post_init__(self):
        std, tau, clip = (np.broadcast_to(np.asarray(getattr(self, k), dtype=float), (2,)).copy() for k in ("std", "tau", "clip"))
        if not (np.all(np.isfinite(std)) and np.all(std >= 0) and np.all(tau > 0) and np.all(np.isfinite(tau))
                and np.all(clip > 0) and np.all(np.isfinite(clip))):
            raise ValueError(f"OrnsteinUhlenbeck needs std >= 0, tau > 0 and clip > 0 (finite), got {std}, {tau}, {clip}")
        if not (np.isfinite(self.grid) and self.grid > 0 and np.isfinite(self.t_max) and self.t_max >= self.grid):
            raise ValueError(f"OrnsteinUhlenbeck needs 0 < grid <= t_max, got grid={self.grid!r}, t_max={self.t_max!r}")
        object.__setattr__(self, "_std", std)
        object.__setattr__(self, "_tau", tau)
        object.__setattr__(self, "_clip", clip)
        object.__setattr__(self, "_n", int(np.ceil(self.t_max / self.grid)))

    @property
    def bounds(self):
        return (float(self._clip[0]), float(self._clip[1]))

    def _tables(self, v: np.ndarray) -> np.ndarray:
        """``(..., K+1, 3, 2)``: value, ``F = int d`` and ``G = int F`` at the grid points."""
        g = self.grid
        f = np.concatenate([np.zeros_like(v[..., :1, :]), np.cumsum(0.5 * g * (v[..., 1:, :] + v[..., :-1, :]), axis=-2)], axis=-2)
        dg = g * f[..., :-1, :] + g * g * (v[..., :-1, :] / 3.0 + v[..., 1:, :] / 6.0)
        gg = np.concatenate([np.zeros_like(v[..., :1, :]), np.cumsum(dg, axis=-2)], axis=-2)
        return np.stack([v, f, gg], axis=-2)

    def realize(self, rng, batch_shape=()):
        if self.table is not None:
            return self
        shape = tuple(batch_shape)
        rho = np.exp(-self.grid / self._tau)
        xi = rng.standard_normal(size=shape + (self._n + 1, 2))
        v = np.empty_like(xi)
        v[..., 0, :] = self._std * xi[..., 0, :]
        kick = self._std * np.sqrt(1.0 - rho * rho)
        for k in range(self._n):
            v[..., k + 1, :] = rho * v[..., k, :] + kick * xi[..., k + 1, :]
        v = np.clip(v, -self._clip, self._clip)
        return self._rebuild(self._tables(v), shape)

    def _rebuild(self, table, batch_shape):
        return OrnsteinUhlenbeck(tuple(self._std), tuple(self._tau), tuple(self._clip), self.grid, self.t_max, table, tuple(batch_shape))

    def stack_rows(self, current, rows, realized, batch_shape):
        if self.table is not None:
            return self
        cur = None if current is None else current.table
        return self._rebuild(_stack_param(cur, rows, [r.table for r in realized], batch_shape, (self._n + 1, 3, 2)), batch_shape)

    def _at(self, t):
        """``(v, F, G)`` at times ``t``, each ``shape(t) + (2,)``."""
        if self.table is None:
            raise RuntimeError("OrnsteinUhlenbeck must be realised with `realize(rng)` first")
        t = np.asarray(t, dtype=float)
        if np.any(t < 0) or np.any(t > self.t_max * (1 + 1e-12)) or not np.all(np.isfinite(t)):
            raise ValueError(f"OrnsteinUhlenbeck is realised on [0, {self.t_max}] s (its `t_max`); asked for t outside it")
        x = t / self.grid
        k = np.minimum(np.floor(x).astype(np.int64), self._n - 1)
        s = (x - k)[..., None]
        nb = len(self.batch_shape)
        if nb == 0:
            rows = self.table[k]  # shape(t) + (3, 2)
            nxt = self.table[k + 1]
        else:
            b = int(np.prod(self.batch_shape))
            flat = self.table.reshape((b,) + self.table.shape[nb:])
            kk = k.reshape(b, -1)
            idx = np.arange(b)[:, None]
            rows = flat[idx, kk].reshape(k.shape + (3, 2))
            nxt = flat[idx, kk + 1].reshape(k.shape + (3, 2))
        v0, f0, g0 = rows[..., 0, :], rows[..., 1, :], rows[..., 2, :]
        dv = nxt[..., 0, :] - v0
        g = self.grid
        v = v0 + dv * s
        f = f0 + g * (v0 * s + 0.5 * dv * s * s)
        gg = g0 + g * f0 * s + g * g * (0.5 * v0 * s * s + dv * s**3 / 6.0)
        return v, f, gg

    def value(self, t):
        return self._at(t)[0]

    def integrals(self, t0, tau):
        t0, tau = np.broadcast_arrays(np.asarray(t0, dtype=float), np.asarray(tau, dtype=float))
        _, f0, g0 = self._at(t0)
        _, f1, g1 = self._at(t0 + tau)
        return f1 - f0, g1 - g0 - tau[..., None] * f0


def other_sines_disturbance() -> SumOfSines:
    """Sums of sines at frequencies other than the paper's (7 and 31 rad/s; 3 and 17 rad/s), same bounds."""
    return SumOfSines(((0.5, 0.5), (5.0, 5.0)), ((7.0, 31.0), (3.0, 17.0)), None)


DISTURBANCES.update(
    {
        "random_phase_x2": lambda: ScaledDisturbance("random_phase", 2.0),
        "random_phase_x5": lambda: ScaledDisturbance("random_phase", 5.0),
        "paper_x2": lambda: ScaledDisturbance("paper", 2.0),
        "paper_x5": lambda: ScaledDisturbance("paper", 5.0),
        "square": SquareWave,
        "chirp": Chirp,
        "ou": OrnsteinUhlenbeck,
        "sines_other": other_sines_disturbance,
    }
)
__all__ += ["family_selector", "ScaledDisturbance", "SquareWave", "Chirp", "OrnsteinUhlenbeck", "other_sines_disturbance"]


# -- In-bound families, parametrised for the worst-case search (baselines.worst_case) ---------------
#: The families of :class:`InBoundDisturbance`, in the order of their index (the selector).
INBOUND_FAMILIES = ("constant", "step", "sines", "bang_bang", "drift")
#: Parameters per channel: the family selector, then five numbers in [0, 1] (each family reads the
#: first few; see :class:`InBoundDisturbance`).
INBOUND_PARAMS = 6


def _inbound_unit(u: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The unit-bounded signal of parameters ``u (..., 6)`` at times ``t (...)``: values in [-1, 1]."""
    kind = np.clip(np.floor(u[..., 0] * len(INBOUND_FAMILIES)), 0, len(INBOUND_FAMILIES) - 1)
    p = [u[..., j] for j in range(1, INBOUND_PARAMS)]
    const = 2.0 * p[0] - 1.0
    step = np.where(t < 10.0 * p[2], 2.0 * p[0] - 1.0, 2.0 * p[1] - 1.0)
    a = p[0]
    w_lo = 0.05 * 40.0 ** p[1]  # 0.05 .. 2 rad/s
    w_hi = 2.0 * 30.0 ** p[2]  # 2 .. 60 rad/s
    sines = a * np.sin(w_lo * t + 2.0 * np.pi * p[3]) + (1.0 - a) * np.sin(w_hi * t + 2.0 * np.pi * p[4])
    period = 0.05 * 200.0 ** p[0]  # 0.05 .. 10 s
    frac = np.mod(t / period + p[2], 1.0)
    bang = np.where(frac < p[1], 1.0, -1.0)
    drift = np.clip(2.0 * p[0] - 1.0 + (2.0 * p[1] - 1.0) * 0.5 * np.maximum(t - 10.0 * p[2], 0.0), -1.0, 1.0)
    return np.select([kind == 0, kind == 1, kind == 2, kind == 3], [const, step, sines, bang], drift)


def family_selector(family: str) -> float:
    """The selector value (first parameter) of a named family: the middle of its interval."""
    return (INBOUND_FAMILIES.index(family) + 0.5) / len(INBOUND_FAMILIES)


@dataclass(frozen=True)
class InBoundDisturbance(Disturbance):
    """A disturbance that stays inside its declared bounds by construction: ``|d_i(t)| <= dmax_i``.

    Each channel is ``dmax_i * f(t; u_i)`` with ``u_i`` six numbers in [0, 1]: ``u_i[0]`` selects
    the family (:data:`INBOUND_FAMILIES`, five equal intervals), the others shape it (``c(x) = 2x - 1``):

    - ``constant``: ``c(u1)``;
    - ``step``: ``c(u1)`` until ``t = 10 u3`` s, then ``c(u2)``;
    - ``sines``: ``u1 sin(w_lo t + 2 pi u4) + (1 - u1) sin(w_hi t + 2 pi u5)``, ``w_lo = 0.05 * 40^u2``
      (0.05 to 2 rad/s), ``w_hi = 2 * 30^u3`` (2 to 60 rad/s);
    - ``bang_bang``: ``+1`` for the fraction ``u2`` of each period ``P = 0.05 * 200^u1`` s (0.05 to
      10 s), ``-1`` for the rest, phase ``u3`` of a period;
    - ``drift``: a slowly drifting bias ``clip(c(u1) + c(u2) (t - 10 u3)_+ / 2, -1, 1)`` (rates up
      to half the range per second, starting at ``10 u3`` s).

    The steps and switches are integrated by the base class's quadrature (a switch inside a control
    period is smoothed over it; the signal stays in its bounds).

    :param params: ``u``, shape ``(2, 6)`` or ``batch + (2, 6)`` (one row per env of a vector env),
        entries in [0, 1]; ``None``: drawn uniformly from the env's RNG at every reset (random
        in-bound disturbances, any family).
    :param dmax: the declared bounds ``(d1max, d2max)``, >= 0 (the RL default's).
    :param family: with ``params=None``: draw within this family only (a name of
        :data:`INBOUND_FAMILIES`), or ``None`` for any.
    """

    params: tuple | np.ndarray | None = None
    dmax: tuple[float, float] = (1.0, 10.0)
    family: str | None = None
    batch_shape: tuple[int, ...] = field(default=(), compare=False)

    def __post_init__(self):
        dm = np.asarray(self.dmax, dtype=float)
        if dm.shape != (2,) or not np.all(np.isfinite(dm)) or np.any(dm < 0):
            raise ValueError(f"InBoundDisturbance `dmax` must be two finite numbers >= 0, got {self.dmax!r}")
        object.__setattr__(self, "dmax", (float(dm[0]), float(dm[1])))
        if self.family is not None and self.family not in INBOUND_FAMILIES:
            raise ValueError(f"InBoundDisturbance `family` must be None or one of {INBOUND_FAMILIES}, got {self.family!r}")
        if self.params is not None:
            u = np.asarray(self.params, dtype=float)
            want = tuple(self.batch_shape) + (2, INBOUND_PARAMS)
            if u.shape != want or not np.all(np.isfinite(u)) or np.any(u < 0) or np.any(u > 1):
                raise ValueError(f"InBoundDisturbance `params` must have shape {want} with entries in [0, 1], got shape {u.shape}")
            object.__setattr__(self, "_u", u)

    @property
    def bounds(self):
        return self.dmax

    def _draw(self, rng) -> np.ndarray:
        u = rng.random((2, INBOUND_PARAMS))
        if self.family is not None:
            u[:, 0] = family_selector(self.family)
        return u

    def realize(self, rng, batch_shape=()):
        if self.params is not None:
            return self
        shape = tuple(batch_shape)
        u = np.stack([self._draw(rng) for _ in range(int(np.prod(shape)))]).reshape(shape + (2, INBOUND_PARAMS))
        return InBoundDisturbance(u, self.dmax, self.family, shape)

    def stack_rows(self, current, rows, realized, batch_shape):
        if self.params is not None:
            return self
        cur = None if current is None else current._u
        u = _stack_param(cur, rows, [r._u for r in realized], batch_shape, (2, INBOUND_PARAMS))
        return InBoundDisturbance(u, self.dmax, self.family, tuple(batch_shape))

    def value(self, t):
        if self.params is None:
            raise RuntimeError("InBoundDisturbance with random parameters must be realised with `realize(rng)` first")
        t = np.asarray(t, dtype=float)
        u = self._batched(self._u, t, 2)  # batch + (1,)* extra + (2, 6)
        f = _inbound_unit(u, t[..., None])
        return np.asarray(self.dmax) * f


@dataclass(frozen=True)
class CasesDisturbance(Disturbance):
    """One of a fixed list of in-bound disturbances per episode, drawn uniformly at reset.

    :param cases: parameter arrays ``(2, 6)`` of :class:`InBoundDisturbance` (e.g. the worst cases
        of ``baselines.worst_case``).
    :param dmax: their declared bounds.
    """

    cases: tuple = ()
    dmax: tuple[float, float] = (1.0, 10.0)

    def __post_init__(self):
        if len(self.cases) == 0:
            raise ValueError("CasesDisturbance needs at least one case")
        object.__setattr__(self, "_cases", [InBoundDisturbance(np.asarray(c, dtype=float), self.dmax) for c in self.cases])

    @property
    def bounds(self):
        return self._cases[0].bounds

    def realize(self, rng, batch_shape=()):
        if batch_shape:
            raise ValueError("CasesDisturbance realises one episode at a time (the env stacks them)")
        return self._cases[int(rng.integers(len(self._cases)))]

    def stack_rows(self, current, rows, realized, batch_shape):
        cur = None if current is None else current._u
        u = _stack_param(cur, rows, [r._u for r in realized], batch_shape, (2, INBOUND_PARAMS))
        return InBoundDisturbance(u, self.dmax, None, tuple(batch_shape))

    def value(self, t):
        raise RuntimeError("CasesDisturbance must be realised with `realize(rng)` first")


#: The worst cases that ``python -m baselines.worst_case --save`` wrote, shipped with the package:
#: version -> file in ``chained_env/data``. A new search is a new version (the suite names it).
WORST_CASE_FILES = {"v1": "worst_cases_v1.json"}


def worst_case_data(version: str = "v1") -> dict:
    """The shipped worst-case search result ``version`` (JSON: parameters, policy, costs, command)."""
    import json
    from importlib import resources

    if version not in WORST_CASE_FILES:
        raise ValueError(f"worst-case `version` must be one of {sorted(WORST_CASE_FILES)}, got {version!r}")
    return json.loads(resources.files("chained_env").joinpath("data", WORST_CASE_FILES[version]).read_text())


def worst_case_disturbance(version: str = "v1") -> CasesDisturbance:
    """One of the shipped worst cases ``version`` per episode (drawn at reset)."""
    return CasesDisturbance(tuple(np.asarray(c["params"]) for c in worst_case_data(version)["cases"]))


DISTURBANCES["inbound_random"] = InBoundDisturbance
DISTURBANCES["worst_case_v1"] = lambda: worst_case_disturbance("v1")
__all__ += ["INBOUND_FAMILIES", "INBOUND_PARAMS", "InBoundDisturbance", "CasesDisturbance", "WORST_CASE_FILES",
            "worst_case_data", "worst_case_disturbance"]
