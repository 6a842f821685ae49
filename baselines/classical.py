"""Classical comparison controllers for the chained-form tracking env, as SB3-style policies.

All four read the observation (``chained_env.OBS_NAMES``) like the experts and share their
structure: Sigma1 = (e1, e2) is a double integrator, ``e1' = e2``, ``e2' = u1 - u1_ref + d1``;
Sigma2 is steered through ``zeta4 = e4 x2_ref`` (paper eq. 19-20), for which

    e3' = zeta4 + x4 e2,    zeta4' = (u2 - u2_ref) x2_ref + e4 u1_ref + d2 x2_ref,

so a Sigma2 law ``v2`` for ``zeta4'`` is applied as ``u2 = u2_ref - e4 u1_ref / x2_ref + v2 / x2_ref``
(the only division is by ``x2_ref``, nonzero by Assumption 2). The term ``x4 e2`` vanishes once
Sigma1 has converged, hence the two stages: ``u2 = u2_ref`` for ``t < t_switch``, Sigma2 control
after. ``t_switch`` defaults to the paper's ``Ts`` (2.530 s), so each controller has the same time
budget as the expert; ``t_switch = 0`` controls both subsystems from the start.

- :class:`PDController`: two-stage PD (asymptotic).
- :class:`BacksteppingController`: smooth backstepping on the exact ``e3`` dynamics (asymptotic).
- :class:`SlidingModeController`: conventional first-order SMC, optional boundary layer.
- :class:`TerminalSlidingModeController`: nonsingular terminal SMC (finite time).

Default gains are tuned for the RL default control period ``dt = 1e-2`` s on the paper's
reference and disturbance (``d1 = sin 20t``, ``d2 = 10 cos 10t``): each keeps ``omega dt``
(its closed-loop bandwidth times the period) at or below about 0.3, so the sampled loop keeps the
continuous-time behaviour, while rejecting as much of the 10 rad/s disturbance as that allows.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .fixed_time import PAPER_GAINS, settling_times
from .policy import ChainedPolicy, EnvFacts, bounded_facts, unpack_obs

__all__ = ["BacksteppingController", "PDController", "SlidingModeController", "TerminalSlidingModeController"]

PAPER_TS = settling_times(**PAPER_GAINS)[0]


def _positive(name: str, v: float, allow_zero: bool = False) -> float:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
        raise ValueError(f"`{name}` must be finite and {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    return float(v)


def _switch(u2_late: np.ndarray, o: dict, t_switch: float) -> np.ndarray:
    """``u2 = u2_ref`` before ``t_switch``, the Sigma2 law after."""
    return np.where(o["t"] < t_switch, o["u2_ref"], u2_late)


def _zeta4_input(v2: np.ndarray, o: dict) -> np.ndarray:
    """``u2`` that makes ``zeta4' = v2 + d2 x2_ref``: ``u2_ref - e4 u1_ref / x2_ref + v2 / x2_ref``."""
    x2r = o["x2_ref"]
    return o["u2_ref"] + (v2 - o["e4"] * o["u1_ref"]) / x2r


def _sat(z: np.ndarray, width: float) -> np.ndarray:
    """``sign(z)`` for ``width = 0``, else ``clip(z / width, -1, 1)`` (the boundary layer)."""
    return np.sign(z) if width == 0 else np.clip(z / width, -1.0, 1.0)


class _TwoStage(ChainedPolicy):
    def __init__(self, u_max, t_switch):
        super().__init__(u_max)
        self.t_switch = _positive("t_switch", t_switch, allow_zero=True)


class _Sliding(_TwoStage):
    """The reaching margins, boundary layers and declared bounds both sliding-mode laws share."""

    def __init__(self, u_max, t_switch, eta1, eta2, phi1, phi2, d1max, d2max):
        super().__init__(u_max, t_switch)
        self.eta1, self.eta2 = _positive("eta1", eta1), _positive("eta2", eta2)
        self.phi1, self.phi2 = _positive("phi1", phi1, True), _positive("phi2", phi2, True)
        self.d1max, self.d2max = _positive("d1max", d1max, True), _positive("d2max", d2max, True)

    @classmethod
    def _from_facts(cls, facts: EnvFacts) -> dict[str, Any]:
        return bounded_facts(facts)


class PDController(_TwoStage):
    """Two-stage PD (asymptotic): a PD on each subsystem, with reference feedforward.

        u1 = u1_ref - kp1 e1 - kd1 e2
        u2 = u2_ref                                                   t <  t_switch
        u2 = u2_ref - e4 u1_ref / x2_ref + (-kp2 e3 - kd2 zeta4) / x2_ref,   zeta4 = e4 x2_ref

    Without disturbance each subsystem is ``e'' + kd e' + kp e = 0`` (Sigma2 once ``e2 = 0``).
    Defaults: critically damped, ``kp = omega^2``, ``kd = 2 omega``, with ``omega1 = 10`` rad/s
    for Sigma1 (``d1``, of amplitude 1, leaves ``|e1|`` of about 2e-3) and ``omega2 = 30`` rad/s for
    Sigma2, the most ``dt = 1e-2`` allows (``omega2 dt = 0.3``): the disturbance ``d2 x2_ref`` (up
    to about 230) still leaves ``|e3|`` of order 0.1-0.2 at 10 rad/s. A PD has no integral action
    and no robustness margin: it is the asymptotic baseline.

    :param kp1: proportional gain on e1, > 0 (1/s^2).
    :param kd1: derivative gain on e2, > 0 (1/s).
    :param kp2: proportional gain on e3, > 0 (1/s^2).
    :param kd2: derivative gain on zeta4, > 0 (1/s).
    :param t_switch: start of Sigma2 control in s, >= 0 (default: the paper's ``Ts``).
    :param u_max: the env's physical bound per input (action scaling).
    """

    def __init__(
        self,
        *,
        kp1: float = 100.0,
        kd1: float = 20.0,
        kp2: float = 900.0,
        kd2: float = 60.0,
        t_switch: float = PAPER_TS,
        u_max: float | tuple[float, float] = (1e4, 1e4),
    ):
        super().__init__(u_max, t_switch)
        self.kp1, self.kd1 = _positive("kp1", kp1), _positive("kd1", kd1)
        self.kp2, self.kd2 = _positive("kp2", kp2), _positive("kd2", kd2)

    def control(self, obs, state=None, episode_start=None):
        o = unpack_obs(obs)
        u1 = o["u1_ref"] - self.kp1 * o["e1"] - self.kd1 * o["e2"]
        zeta4 = o["e4"] * o["x2_ref"]
        u2 = _switch(_zeta4_input(-self.kp2 * o["e3"] - self.kd2 * zeta4, o), o, self.t_switch)
        return np.stack([u1, u2], axis=-1), None


class BacksteppingController(_TwoStage):
    """Smooth backstepping (asymptotic), on the exact ``e3' = x2 e4 + x4_ref e2``.

    Sigma1, with ``z1 = e1``, virtual control ``e2* = -c1 e1``, ``z2 = e2 + c1 e1``:

        u1 = u1_ref - c1 e2 - z1 - c2 z2              (z1' = -c1 z1 + z2,  z2' = -z1 - c2 z2 + d1)

    Sigma2, with ``z3 = e3`` and the virtual control ``e4* = -(c3 e3 + x4_ref e2) / x2`` that makes
    ``e3' = -c3 e3 + x2 z4``, ``z4 = e4 - e4*``:

        u2 = u2_ref + (e4*)' - x2 z3 - c4 z4           (z3' = -c3 z3 + x2 z4,  z4' = -x2 z3 - c4 z4 + d2)

    ``(e4*)'`` is computed from the model with ``d = 0``: ``x2' = u1``, ``e2' = u1 - u1_ref``,
    ``x4_ref' = u2_ref``, ``e3' = x2 e4 + x4_ref e2``. ``V = (z1^2 + z2^2 + z3^2 + z4^2)/2`` then has
    ``V' = -c1 z1^2 - c2 z2^2 - c3 z3^2 - c4 z4^2`` without disturbance. The virtual control divides
    by the plant's speed ``x2``, uncontrollable at 0 (the nonholonomic constraint); in the division it
    is kept at least ``x2_min_ratio |x2_ref|`` in the reference's direction, which matters only
    while Sigma1 is still far from converged. Sigma2 control starts at ``t_switch``.

    Defaults ``c1 = c2 = 10`` (Sigma1 poles at about -10 rad/s), ``c3 = c4 = 20``: the coupling
    ``x2 z3 z4`` adds ``x2^2`` (up to about 500) to the Sigma2 stiffness, so ``omega dt`` stays near
    0.3 at ``dt = 1e-2`` on the paper's reference.

    :param c1: > 0 (1/s).
    :param c2: > 0 (1/s).
    :param c3: > 0 (1/s).
    :param c4: > 0 (1/s).
    :param x2_min_ratio: floor of ``|x2| / |x2_ref|`` in the virtual control, in (0, 1].
    :param t_switch: start of Sigma2 control in s, >= 0 (default: the paper's ``Ts``).
    :param u_max: the env's physical bound per input (action scaling).
    """

    def __init__(
        self,
        *,
        c1: float = 10.0,
        c2: float = 10.0,
        c3: float = 20.0,
        c4: float = 20.0,
        x2_min_ratio: float = 0.5,
        t_switch: float = PAPER_TS,
        u_max: float | tuple[float, float] = (1e4, 1e4),
    ):
        super().__init__(u_max, t_switch)
        self.c1, self.c2, self.c3, self.c4 = (
            _positive(n, v) for n, v in (("c1", c1), ("c2", c2), ("c3", c3), ("c4", c4))
        )
        if not (isinstance(x2_min_ratio, (int, float)) and 0 < x2_min_ratio <= 1):
            raise ValueError(f"`x2_min_ratio` must be in (0, 1], got {x2_min_ratio!r}")
        self.x2_min_ratio = float(x2_min_ratio)

    def control(self, obs, state=None, episode_start=None):
        o = unpack_obs(obs)
        c1, c2, c3, c4 = self.c1, self.c2, self.c3, self.c4
        e1, e2, e3, e4 = o["e1"], o["e2"], o["e3"], o["e4"]
        x2r, x4r, u1r, u2r = o["x2_ref"], o["x4_ref"], o["u1_ref"], o["u2_ref"]
        z2 = e2 + c1 * e1
        u1 = u1r - c1 * e2 - e1 - c2 * z2

        x2 = x2r + e2
        sgn = np.where(x2r < 0, -1.0, 1.0)
        floor = self.x2_min_ratio * np.abs(x2r)
        x2g = sgn * np.maximum(sgn * x2, floor)  # x2, kept on the reference's side of 0
        floored = sgn * x2 < floor
        num = c3 * e3 + x4r * e2
        e4_star = -num / x2g
        e3_dot = x2 * e4 + x4r * e2
        num_dot = c3 * e3_dot + u2r * e2 + x4r * (u1 - u1r)
        x2g_dot = np.where(floored, 0.0, u1)  # d/dt of the floor's x2_ref term is neglected
        e4_star_dot = -(num_dot * x2g - num * x2g_dot) / (x2g * x2g)
        z4 = e4 - e4_star
        u2_late = u2r + e4_star_dot - x2 * e3 - c4 * z4
        return np.stack([u1, _switch(u2_late, o, self.t_switch)], axis=-1), None


class SlidingModeController(_Sliding):
    """Conventional first-order sliding-mode control, with an optional boundary layer.

        s1 = e2 + lambda1 e1,      u1 = u1_ref - lambda1 e2 - k1 sat(s1 / phi1),     k1 = d1max + eta1
        s2 = zeta4 + lambda2 e3,   v2 = -lambda2 zeta4 - k2 sat(s2 / phi2),          k2 = d2max |x2_ref| + eta2
        u2 = u2_ref - e4 u1_ref / x2_ref + v2 / x2_ref     (t >= t_switch; u2_ref before)

    ``sat(z) = sign(z)`` when the layer ``phi = 0`` (the default: conventional SMC, which chatters
    with amplitude about ``k dt`` in ``e2`` and ``zeta4`` when sampled); ``phi > 0`` replaces it by
    ``clip(z / phi, -1, 1)`` (Slotine's boundary layer: no chattering, a residual of order ``phi``).
    ``s' = -k sign(s) + d`` reaches ``s = 0`` in at most ``|s(0)| / eta``; on it ``e' = -lambda e``
    (exponential). Defaults: ``lambda1 = 5``, ``eta1 = 20`` (reaches ``|s1|`` about 50, the paper's
    initial one, within about 2.5 s), ``lambda2 = 5``, ``eta2 = 20``; ``k2`` carries the
    ``d2max |x2_ref|`` scaling the disturbance has in zeta4 coordinates (SPEC defect 2).
    A boundary layer of ``phi = 2 k dt`` (with k at its peak) keeps ``k dt / phi`` below 1/2.

    :param lambda1: surface slope on e1, > 0 (1/s).
    :param lambda2: surface slope on e3, > 0 (1/s).
    :param eta1: reaching margin above ``d1max``, > 0.
    :param eta2: reaching margin above ``d2max |x2_ref|``, > 0.
    :param phi1: boundary layer width on s1, >= 0 (0 = pure sign).
    :param phi2: boundary layer width on s2, >= 0 (0 = pure sign).
    :param d1max: declared bound of ``|d1|``, >= 0.
    :param d2max: declared bound of ``|d2|``, >= 0.
    :param t_switch: start of Sigma2 control in s, >= 0 (default: the paper's ``Ts``).
    :param u_max: the env's physical bound per input (action scaling).
    """

    def __init__(
        self,
        *,
        lambda1: float = 5.0,
        lambda2: float = 5.0,
        eta1: float = 20.0,
        eta2: float = 20.0,
        phi1: float = 0.0,
        phi2: float = 0.0,
        d1max: float = 1.0,
        d2max: float = 10.0,
        t_switch: float = PAPER_TS,
        u_max: float | tuple[float, float] = (1e4, 1e4),
    ):
        super().__init__(u_max, t_switch, eta1, eta2, phi1, phi2, d1max, d2max)
        self.lambda1, self.lambda2 = _positive("lambda1", lambda1), _positive("lambda2", lambda2)

    def control(self, obs, state=None, episode_start=None):
        o = unpack_obs(obs)
        e1, e2, e3 = o["e1"], o["e2"], o["e3"]
        x2r = o["x2_ref"]
        s1 = e2 + self.lambda1 * e1
        u1 = o["u1_ref"] - self.lambda1 * e2 - (self.d1max + self.eta1) * _sat(s1, self.phi1)
        zeta4 = o["e4"] * x2r
        s2 = zeta4 + self.lambda2 * e3
        k2 = self.d2max * np.abs(x2r) + self.eta2
        v2 = -self.lambda2 * zeta4 - k2 * _sat(s2, self.phi2)
        return np.stack([u1, _switch(_zeta4_input(v2, o), o, self.t_switch)], axis=-1), None


class TerminalSlidingModeController(_Sliding):
    """Nonsingular terminal sliding-mode control (finite time; Feng, Yu & Man, Automatica 2002).

    With ``r = p/q`` in (1, 2) and ``sig(z)^r = sign(z)|z|^r``:

        s1 = e1 + sig(e2)^r / gamma1,       u1 = u1_ref - gamma1 sig(e2)^(2-r) / r - k1 sat(s1 / phi1)
        s2 = e3 + sig(zeta4)^r / gamma2,    v2 = -gamma2 sig(zeta4)^(2-r) / r - k2 sat(s2 / phi2)
        u2 = u2_ref - e4 u1_ref / x2_ref + v2 / x2_ref     (t >= t_switch; u2_ref before)

    with ``k1 = d1max + eta1``, ``k2 = d2max |x2_ref| + eta2``. Off the surface,
    ``s' = (r/gamma) |e'|^(r-1) (-k sat + d)``: it reaches ``s = 0`` in finite time; on it,
    ``e' = -sig(gamma e)^(1/r)``, which reaches 0 in finite time. "Nonsingular": ``2 - r > 0``, so
    no negative power of ``e2`` appears (unlike the plain terminal surface ``e2 + gamma sig(e1)^(q/p)``).
    Defaults ``r = 5/3``, ``gamma1 = gamma2 = 5``, ``eta1 = eta2 = 20``, no boundary layer;
    a layer ``phi > 0`` removes the sampled chattering at the price of a residual of order ``phi``.

    :param gamma1: surface gain on Sigma1, > 0.
    :param gamma2: surface gain on Sigma2, > 0.
    :param p: numerator of ``r = p/q``, an odd integer with ``q < p < 2q``.
    :param q: denominator of ``r = p/q``, an odd integer.
    :param eta1: reaching margin above ``d1max``, > 0.
    :param eta2: reaching margin above ``d2max |x2_ref|``, > 0.
    :param phi1: boundary layer width on s1, >= 0 (0 = pure sign).
    :param phi2: boundary layer width on s2, >= 0 (0 = pure sign).
    :param d1max: declared bound of ``|d1|``, >= 0.
    :param d2max: declared bound of ``|d2|``, >= 0.
    :param t_switch: start of Sigma2 control in s, >= 0 (default: the paper's ``Ts``).
    :param u_max: the env's physical bound per input (action scaling).
    """

    def __init__(
        self,
        *,
        gamma1: float = 5.0,
        gamma2: float = 5.0,
        p: int = 5,
        q: int = 3,
        eta1: float = 20.0,
        eta2: float = 20.0,
        phi1: float = 0.0,
        phi2: float = 0.0,
        d1max: float = 1.0,
        d2max: float = 10.0,
        t_switch: float = PAPER_TS,
        u_max: float | tuple[float, float] = (1e4, 1e4),
    ):
        super().__init__(u_max, t_switch, eta1, eta2, phi1, phi2, d1max, d2max)
        if not (isinstance(p, int) and isinstance(q, int) and p % 2 == 1 and q % 2 == 1 and 0 < q < p < 2 * q):
            raise ValueError(f"`p` and `q` must be odd positive integers with q < p < 2q, got p={p!r}, q={q!r}")
        self.p, self.q = p, q
        self.gamma1, self.gamma2 = _positive("gamma1", gamma1), _positive("gamma2", gamma2)

    def control(self, obs, state=None, episode_start=None):
        o = unpack_obs(obs)
        r = self.p / self.q
        e1, e2, e3 = o["e1"], o["e2"], o["e3"]
        x2r = o["x2_ref"]
        zeta4 = o["e4"] * x2r
        a2, az = np.abs(e2), np.abs(zeta4)
        s1 = e1 + np.sign(e2) * a2**r / self.gamma1
        u1 = (
            o["u1_ref"]
            - self.gamma1 * np.sign(e2) * a2 ** (2.0 - r) / r
            - (self.d1max + self.eta1) * _sat(s1, self.phi1)
        )
        s2 = e3 + np.sign(zeta4) * az**r / self.gamma2
        k2 = self.d2max * np.abs(x2r) + self.eta2
        v2 = -self.gamma2 * np.sign(zeta4) * az ** (2.0 - r) / r - k2 * _sat(s2, self.phi2)
        return np.stack([u1, _switch(_zeta4_input(v2, o), o, self.t_switch)], axis=-1), None
