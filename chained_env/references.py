"""Reference trajectories: the undisturbed chained form driven by ``u_ref(t)`` (paper eq. 6).

    x1_ref' = x2_ref,  x2_ref' = u1_ref,  x3_ref' = x4_ref * x2_ref,  x4_ref' = u2_ref

A :class:`Reference` gives ``state(t) -> (..., 4)`` and ``control(t) -> (..., 2)`` for any array
of times. Assumption 2 of the paper (eq. 9) requires ``x2_ref(t) != 0``; the controller divides by
``x2_ref``. :meth:`Reference.check_feasible` refuses a reference whose ``|x2_ref|`` comes within a
tolerance of 0 over the horizon, and says when.

- :class:`PaperReference`: Section V, ``x_ref(0) = [0, 2, 0, 0]``, ``u1_ref = 2 + sin t``,
  ``u2_ref = 1``, in closed form: ``x2_ref = 3 + 2t - cos t``, ``x4_ref = t``,
  ``x1_ref = 3t + t^2 - sin t``, ``x3_ref = 1.5 t^2 + (2/3) t^3 - t sin t - cos t + 1``.
- :class:`BoundedSpeedReference`: ``u1_ref = sin t``, ``u2_ref = a cos t`` from ``[0, 2, 0, 0]``:
  ``x2_ref = 3 - cos t`` in [2, 4], ``x4_ref = a sin t``, ``x1_ref = 3t - sin t``,
  ``x3_ref = a (3 (1 - cos t) - sin^2(t) / 2)``.
- :class:`GeneratedReference`: any ``u1_ref(t)``, ``u2_ref(t)`` and ``x_ref(0)``, integrated with
  the plant's own exact zero-order-hold kernel (a time-varying input is a "disturbance" there) on
  a grid, and evaluated between grid points by one more exact step from the grid point below.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .disturbances import CallableDisturbance, Signal
from .dynamics import zoh_step

__all__ = [
    "Reference",
    "PaperReference",
    "BoundedSpeedReference",
    "GeneratedReference",
    "REFERENCES",
    "make_reference",
]


class Reference:
    """A reference trajectory ``x_ref(t)`` with its input ``u_ref(t)``; both batched over ``t``.

    ``state`` and ``control`` are evaluated element by element (the value at one time does not
    depend on the other times of the array): the env tabulates them once on its grid, and the
    implicit expert evaluates a frozen-dataclass reference for a block of steps at once, as the
    built-in ones are. A subclass should be a frozen dataclass too (its values fixed functions of
    ``t``); one that is not is evaluated a step at a time."""

    def state(self, t) -> np.ndarray:
        """``x_ref(t)``, shape ``shape(t) + (4,)``."""
        raise NotImplementedError

    def control(self, t) -> np.ndarray:
        """``u_ref(t)``, shape ``shape(t) + (2,)``."""
        raise NotImplementedError

    def check_feasible(self, horizon: float, x2_ref_min: float, resolution: float = 1e-3) -> None:
        """Refuse a reference that violates Assumption 2 (``|x2_ref| >= x2_ref_min``) on ``[0, horizon]``.

        Sampled every ``resolution`` s, plus a sign-change test between samples.

        :raises ValueError: naming the first time where ``|x2_ref| < x2_ref_min`` or it changes sign.
        """
        n = int(np.ceil(horizon / resolution)) + 1
        t = np.linspace(0.0, horizon, n)
        x = self.state(t)
        if not np.all(np.isfinite(x)):
            k = int(np.argmax(~np.all(np.isfinite(x), axis=-1)))
            raise ValueError(f"reference state is not finite at t = {t[k]:.4g} s")
        x2 = x[:, 1]
        bad = (np.abs(x2) < x2_ref_min) | np.r_[False, np.sign(x2[1:]) != np.sign(x2[:-1])]
        if np.any(bad):
            k = int(np.argmax(bad))
            raise ValueError(
                "reference violates Assumption 2 (x2_ref != 0, the controller divides by it): "
                f"|x2_ref| = {abs(x2[k]):.4g} < x2_ref_min = {x2_ref_min:g} at t = {t[k]:.4g} s "
                f"(horizon {horizon:g} s)"
            )

    def envelope(self, horizon: float, resolution: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Max ``|.|`` over ``[0, horizon]`` of ``(x_ref, u_ref)``: used for observation bounds."""
        t = np.linspace(0.0, horizon, int(np.ceil(horizon / resolution)) + 1)
        return np.max(np.abs(self.state(t)), axis=0), np.max(np.abs(self.control(t)), axis=0)


@dataclass(frozen=True)
class PaperReference(Reference):
    """Section V of the paper, in closed form (see the module docstring)."""

    def state(self, t):
        t = np.asarray(t, dtype=np.float64)
        s, c = np.sin(t), np.cos(t)
        return np.stack(
            [3.0 * t + t * t - s, 3.0 + 2.0 * t - c, 1.5 * t * t + (2.0 / 3.0) * t**3 - t * s - c + 1.0, t],
            axis=-1,
        )

    def control(self, t):
        t = np.asarray(t, dtype=np.float64)
        return np.stack([2.0 + np.sin(t), np.ones_like(t)], axis=-1)


@dataclass(frozen=True)
class BoundedSpeedReference(Reference):
    """``u1_ref = sin t``, ``u2_ref = slope * cos t`` from ``[0, 2, 0, 0]``: speed in [2, 4], bounded slope.

    :param slope: amplitude ``a`` of ``x4_ref = a sin t`` (the heading is ``atan(x4_ref)``).
    """

    slope: float = 0.5

    def state(self, t):
        t = np.asarray(t, dtype=np.float64)
        s, c = np.sin(t), np.cos(t)
        a = self.slope
        return np.stack([3.0 * t - s, 3.0 - c, a * (3.0 * (1.0 - c) - 0.5 * s * s), a * s], axis=-1)

    def control(self, t):
        t = np.asarray(t, dtype=np.float64)
        return np.stack([np.sin(t), self.slope * np.cos(t)], axis=-1)


@dataclass(frozen=True)
class GeneratedReference(Reference):
    """A reference generated from user inputs ``u1_ref(t)``, ``u2_ref(t)`` and ``x_ref(0)``.

    :param u1_ref: ``t -> u1_ref(t)``; vectorised over arrays if possible (scalar ones are looped).
    :param u2_ref: ``t -> u2_ref(t)``.
    :param x0: ``x_ref(0)``, four numbers.
    :param t_max: the table covers ``[0, t_max]`` s; evaluating beyond raises ``ValueError``.
    :param grid: table spacing in s. Accuracy is that of the plant's exact kernel: round-off for
        inputs smooth over one spacing.

    ``u1_ref`` must be differentiable (Assumption 2); for pickling, use module-level functions.
    """

    u1_ref: Callable = None  # type: ignore[assignment]
    u2_ref: Callable = None  # type: ignore[assignment]
    x0: tuple[float, float, float, float] = (0.0, 2.0, 0.0, 0.0)
    t_max: float = 20.0
    grid: float = 1e-2
    _input: Signal = field(init=False, repr=False, compare=False)
    _table: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if not (callable(self.u1_ref) and callable(self.u2_ref)):
            raise ValueError("GeneratedReference needs callables `u1_ref` and `u2_ref`")
        x0 = np.asarray(self.x0, dtype=np.float64)
        if x0.shape != (4,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"GeneratedReference `x0` must be 4 finite numbers, got {self.x0!r}")
        if not (self.t_max > 0 and 0 < self.grid <= self.t_max):
            raise ValueError(
                f"GeneratedReference needs t_max > 0 and 0 < grid <= t_max, got t_max={self.t_max}, grid={self.grid}"
            )
        u1, u2 = self.u1_ref, self.u2_ref
        inp = CallableDisturbance(lambda t: np.stack(np.broadcast_arrays(u1(t), u2(t)), axis=-1), (0.0, 0.0))
        n = int(np.ceil(self.t_max / self.grid))
        table = np.empty((n + 1, 4))
        table[0] = x0
        for k in range(n):
            table[k + 1] = zoh_step(table[k], np.zeros(2), k * self.grid, self.grid, inp)
        object.__setattr__(self, "_input", inp)
        object.__setattr__(self, "_table", table)

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_input", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        u1, u2 = self.u1_ref, self.u2_ref
        object.__setattr__(
            self, "_input", CallableDisturbance(lambda t: np.stack(np.broadcast_arrays(u1(t), u2(t)), axis=-1), (0.0, 0.0))
        )

    def _index(self, t):
        t = np.asarray(t, dtype=np.float64)
        if np.any(t < 0) or np.any(t > self.t_max * (1 + 1e-12)) or not np.all(np.isfinite(t)):
            raise ValueError(f"GeneratedReference covers t in [0, {self.t_max}] s (its `t_max`); asked for t outside it")
        k = np.minimum((t / self.grid).astype(np.int64), len(self._table) - 2)
        return t, k

    def state(self, t):
        t, k = self._index(t)
        tk = k * self.grid
        return zoh_step(self._table[k], np.zeros(2), tk, t - tk, self._input)

    def control(self, t):
        t = np.asarray(t, dtype=np.float64)
        return self._input.value(t)


REFERENCES: dict[str, Callable[[], Reference]] = {
    "paper": PaperReference,
    "bounded": BoundedSpeedReference,
}


def make_reference(spec: str | Reference) -> Reference:
    """Return a reference from a registered name (see ``REFERENCES``) or pass one through."""
    if isinstance(spec, Reference):
        return spec
    if isinstance(spec, str) and spec in REFERENCES:
        return REFERENCES[spec]()
    raise ValueError(f"`reference` must be a Reference or one of {sorted(REFERENCES)}, got {spec!r}")


# -- Plane paths for the scenario suite ----------------------------------------------------------------
# A closed loop in the (x1, x3) plane cannot be written in these coordinates: x1 would have to turn
# back (x2_ref = 0, violating Assumption 2) and x4_ref = dx3/dx1 would be infinite where the tangent
# is vertical. So the loops are drawn in a frame that moves along x1 at a constant speed v fast
# enough to keep x1 increasing: relative to that frame the path *is* the circle (figure-eight); in the
# plane it is the corresponding curtate trochoid (a looping-free "cycloid of the loop").


def _moving_frame_state(t, v, a, w, x3, dx3, ddx3) -> np.ndarray:
    """``x_ref`` and ``u_ref`` for ``x1 = v t + a sin(w t)`` and ``x3(t)`` with its two derivatives.

    ``x2 = v + a w cos(w t)``, ``x4 = x3' / x2``, ``u1 = x2'``, ``u2 = x4' = (x3'' x2 - x3' u1) / x2^2``.
    """
    s, c = np.sin(w * t), np.cos(w * t)
    x2 = v + a * w * c
    u1 = -a * w * w * s
    x4 = dx3 / x2
    u2 = (ddx3 * x2 - dx3 * u1) / (x2 * x2)
    return np.stack([v * t + a * s, x2, x3, x4], axis=-1), np.stack([u1, u2], axis=-1)


def _check_moving_frame(name: str, speed: float, amp: float, omega: float) -> None:
    if not all(np.isfinite(v) for v in (speed, amp, omega)) or amp < 0 or omega <= 0:
        raise ValueError(f"{name} needs finite size >= 0 and omega > 0, got size={amp!r}, omega={omega!r}")
    if not speed > amp * omega:
        raise ValueError(
            f"{name} needs speed > size * omega so that x2_ref = speed + size*omega*cos(omega t) stays > 0 "
            f"(Assumption 2); got speed={speed:g}, size*omega={amp * omega:g}"
        )


@dataclass(frozen=True)
class CircleReference(Reference):
    """A circle of radius ``R`` traced at ``omega`` rad/s in a frame moving along x1 at ``speed``.

        x1_ref = speed t + R sin(omega t),   x3_ref = R (1 - cos(omega t))

    so ``(x1_ref - speed t, x3_ref - R)`` runs on the circle of radius R, and
    ``x2_ref = speed + R omega cos(omega t)`` lies in ``[speed - R omega, speed + R omega]``,
    ``x4_ref = R omega sin / x2_ref``, ``u1_ref = -R omega^2 sin(omega t)``,
    ``u2_ref = R omega^2 (speed cos(omega t) + R omega) / x2_ref^2``. From ``x_ref(0) = [0, speed + R omega, 0, 0]``.
    Needs ``speed > R omega`` (Assumption 2).
    """

    radius: float = 2.0
    omega: float = 1.0
    speed: float = 3.0

    def __post_init__(self):
        _check_moving_frame("CircleReference", self.speed, self.radius, self.omega)

    def _both(self, t):
        t = np.asarray(t, dtype=np.float64)
        r, w = self.radius, self.omega
        s, c = np.sin(w * t), np.cos(w * t)
        return _moving_frame_state(t, self.speed, r, w, r * (1.0 - c), r * w * s, r * w * w * c)

    def state(self, t):
        return self._both(t)[0]

    def control(self, t):
        return self._both(t)[1]


@dataclass(frozen=True)
class FigureEightReference(Reference):
    """A figure-eight (Lissajous 1:2) in a frame moving along x1 at ``speed``.

        x1_ref = speed t + a sin(omega t),   x3_ref = b sin(2 omega t)

    so ``(x1_ref - speed t, x3_ref)`` runs on the figure-eight ``(a sin th, b sin 2 th)``;
    ``x2_ref = speed + a omega cos(omega t)``, ``x4_ref = 2 b omega cos(2 omega t) / x2_ref``.
    From ``x_ref(0) = [0, speed + a omega, 0, 2 b omega / (speed + a omega)]``. Needs ``speed > a omega``.
    """

    a: float = 2.0
    b: float = 1.0
    omega: float = 1.0
    speed: float = 3.0

    def __post_init__(self):
        _check_moving_frame("FigureEightReference", self.speed, self.a, self.omega)
        if not (np.isfinite(self.b) and self.b >= 0):
            raise ValueError(f"FigureEightReference needs a finite `b` >= 0, got {self.b!r}")

    def _both(self, t):
        t = np.asarray(t, dtype=np.float64)
        b, w = self.b, self.omega
        s2, c2 = np.sin(2 * w * t), np.cos(2 * w * t)
        return _moving_frame_state(t, self.speed, self.a, w, b * s2, 2 * b * w * c2, -4 * b * w * w * s2)

    def state(self, t):
        return self._both(t)[0]

    def control(self, t):
        return self._both(t)[1]


REFERENCES.update({"circle": CircleReference, "figure_eight": FigureEightReference})
__all__ += ["CircleReference", "FigureEightReference"]
