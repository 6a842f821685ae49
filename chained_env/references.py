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
    """A reference trajectory ``x_ref(t)`` with its input ``u_ref(t)``; both batched over ``t``."""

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
