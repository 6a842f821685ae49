"""The paper's fixed-time sliding-mode tracking controller (Theorem 1), corrected or literal.

Symbols (paper equation numbers): tracking errors ``e = x - x_ref`` (10); subsystems
``Sigma1 = (e1, e2)``, ``Sigma2 = (e3, zeta4)`` with ``zeta4 = e4 * x2_ref`` (11), (19)-(20);
control law ``u1``, ``u2`` (12); ``phi1``, ``phi2`` (13); sliding surfaces ``s1``, ``s2`` (14);
switching time ``Ts`` and settling time ``T = 2 Ts`` (15). ``sig(z)^p = sign(z)|z|^p``.

    s(a, b)      = b + sig( sig(b)^2 + alpha1 a + beta1 sig(a)^3 )^(1/2)
    phi(a, b; k) = -((alpha1 + 3 beta1 g^2)/2 + k) sign(s) - sig(alpha2 s + beta2 sig(s)^3)^(1/2)
    u1 = u1_ref + phi(e1, e2; k1),                 g = e1, k1 = d1max
    u2 = u2_first                                                           for t <  Ts
    u2 = u2_ref - e4 u1_ref / x2_ref + phi(e3, zeta4; k2) / x2_ref          for t >= Ts
    Ts = 2/sqrt(alpha2) + 2/sqrt(beta2) + 2 sqrt(2)/sqrt(alpha1) + 2 sqrt(2)/sqrt(beta1)

Corrections (SPEC section 4), each with its own switch, all off under ``paper_literal=True``:

1. ``phi2_uses_e3``: the state-dependent gain of phi2 is ``3 beta1 e3^2`` (printed: ``e2^2``).
2. ``k2_scales_with_speed``: ``k2 = d2max |x2_ref|`` (printed: ``d2max``); the disturbance enters
   ``zeta4' = phi2 + d2 x2_ref`` (21), so robustness needs the scaled gain.
3. ``signed_s2``: ``s2`` uses ``sig(zeta4)^2`` and ``sig(e3)^3`` (printed: ``|zeta4|^2``, ``|e3|^3``).
4. ``u2_first``: ``u2`` before ``Ts``; ``None`` means ``u2_ref`` (printed: the constant 1).
5. ``exact_zeta4`` (off by default, also in the corrected law): the proof drops a term,
   ``e3' = zeta4 + x4 e2``. With this switch ``zeta4 := x4 x2 - x4_ref x2_ref`` (the exact
   ``e3'``) and ``u2 = (u2_ref x2_ref + x4_ref u1_ref - x4 u1 + phi2) / x2``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .policy import (
    OBS_DIM, ChainedPolicy, EnvFacts, bounded_facts, check_actions_finite, check_episode_start, sig, unpack_obs,
)

__all__ = ["FixedTimeBase", "FixedTimeExpert", "fixed_time_law", "phi", "settling_times", "surface"]

PAPER_GAINS = {"alpha1": 20.0, "alpha2": 10.0, "beta1": 20.0, "beta2": 10.0}


def settling_times(alpha1: float, alpha2: float, beta1: float, beta2: float) -> tuple[float, float]:
    """``(Ts, T)`` of eq. (15): ``Ts = 2/sqrt(a2) + 2/sqrt(b2) + 2 sqrt2/sqrt(a1) + 2 sqrt2/sqrt(b1)``, ``T = 2 Ts``."""
    ts = 2 / math.sqrt(alpha2) + 2 / math.sqrt(beta2) + 2 * math.sqrt(2) / math.sqrt(alpha1) + 2 * math.sqrt(2) / math.sqrt(beta1)
    return ts, 2 * ts


def surface(a, b, alpha1: float, beta1: float, signed: bool = True) -> np.ndarray:
    """Sliding variable ``s(a, b)`` of eq. (14); ``signed=False`` is the printed s2 (defect 3)."""
    if signed:
        inner = sig(b, 2) + alpha1 * a + beta1 * sig(a, 3)
    else:
        inner = b * b + alpha1 * a + beta1 * (np.abs(a) * np.abs(a) * np.abs(a))
    return b + sig(inner, 0.5)


def phi(s, g, k, alpha1: float, alpha2: float, beta1: float, beta2: float) -> np.ndarray:
    """``phi`` of eq. (13): ``-((alpha1 + 3 beta1 g^2)/2 + k) sign(s) - sig(alpha2 s + beta2 sig(s)^3)^(1/2)``."""
    return -((alpha1 + 3.0 * beta1 * g * g) / 2.0 + k) * np.sign(s) - sig(alpha2 * s + beta2 * sig(s, 3), 0.5)


class FixedTimeBase(ChainedPolicy):
    """What both fixed-time experts share: the gains of eq. (13)-(15), the declared bounds, ``Ts``, ``T``.

    :param gains: ``alpha1, alpha2, beta1, beta2``, each finite and > 0.
    :param d1max: declared bound of ``|d1|``, >= 0.
    :param d2max: declared bound of ``|d2|``, >= 0.
    :param u_max: the env's action scaling.
    :param u2_first: ``u2`` for ``t < Ts``, finite, or ``None`` for ``u2_ref``.
    :param Ts: switching time in s, >= 0; ``None`` = eq. (15).
    """

    def __init__(self, gains: dict[str, float], d1max: float, d2max: float, u_max, u2_first: float | None, Ts: float | None):
        super().__init__(u_max)
        for name, v in gains.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"`{name}` must be finite and > 0, got {v!r}")
        for name, v in (("d1max", d1max), ("d2max", d2max)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"`{name}` must be finite and >= 0, got {v!r}")
        if u2_first is not None and not (isinstance(u2_first, (int, float)) and math.isfinite(u2_first)):
            raise ValueError(f"`u2_first` must be finite or None (u2_ref), got {u2_first!r}")
        if Ts is not None and not (isinstance(Ts, (int, float)) and math.isfinite(Ts) and Ts >= 0):
            raise ValueError(f"`Ts` must be finite and >= 0, got {Ts!r}")
        self.gains = {k: float(v) for k, v in gains.items()}
        self.d1max, self.d2max = float(d1max), float(d2max)
        self.u2_first = None if u2_first is None else float(u2_first)
        self._Ts = settling_times(**self.gains)[0] if Ts is None else float(Ts)

    @property
    def Ts(self) -> float:
        """Switching time in s: Sigma1 has settled by then (eq. 15)."""
        return self._Ts

    @property
    def T(self) -> float:
        """Settling time bound ``2 Ts`` in s (eq. 15): the paper's 'T = 4.5 s' does not follow from it."""
        return 2.0 * self._Ts

    @classmethod
    def _from_facts(cls, facts: EnvFacts) -> dict[str, Any]:
        return bounded_facts(facts)


class FixedTimeExpert(FixedTimeBase):
    """Theorem 1's controller as a policy (explicit: evaluated at the sample, held over ``dt``).

    :param alpha1: gain > 0 (paper: 20).
    :param alpha2: gain > 0 (paper: 10).
    :param beta1: gain > 0 (paper: 20).
    :param beta2: gain > 0 (paper: 10).
    :param d1max: declared bound of ``|d1|``, >= 0.
    :param d2max: declared bound of ``|d2|``, >= 0.
    :param u_max: the env's action scaling (physical units per action unit).
    :param paper_literal: start from the printed law with all its defects (each switch below
        left at ``None`` follows it).
    :param phi2_uses_e3: defect 1 corrected (default ``not paper_literal``).
    :param k2_scales_with_speed: defect 2 corrected (default ``not paper_literal``).
    :param signed_s2: defect 3 corrected (default ``not paper_literal``).
    :param u2_first: ``u2`` for ``t < Ts``; ``None`` = ``u2_ref`` (default; literal: 1.0).
    :param exact_zeta4: defect 5 compensated (default False).
    :param Ts: switching time in s; ``None`` = eq. (15) (2.530 s with the paper's gains).
    :param backend: ``"auto"`` (the compiled row loop when numba is installed), ``"numba"`` or
        ``"numpy"``: the same IEEE operations either way, so bitwise the same actions.
    """

    def __init__(
        self,
        *,
        alpha1: float = PAPER_GAINS["alpha1"],
        alpha2: float = PAPER_GAINS["alpha2"],
        beta1: float = PAPER_GAINS["beta1"],
        beta2: float = PAPER_GAINS["beta2"],
        d1max: float = 1.0,
        d2max: float = 10.0,
        u_max: float | tuple[float, float] = (1e4, 1e4),
        paper_literal: bool = False,
        phi2_uses_e3: bool | None = None,
        k2_scales_with_speed: bool | None = None,
        signed_s2: bool | None = None,
        u2_first: float | None | str = "default",
        exact_zeta4: bool = False,
        Ts: float | None = None,
        backend: str = "auto",
    ):
        self.paper_literal = bool(paper_literal)
        if isinstance(u2_first, str):
            if u2_first != "default":
                raise ValueError(f"`u2_first` must be a number, None (u2_ref) or 'default', got {u2_first!r}")
            u2_first = 1.0 if self.paper_literal else None
        gains = {"alpha1": alpha1, "alpha2": alpha2, "beta1": beta1, "beta2": beta2}
        super().__init__(gains, d1max, d2max, u_max, u2_first, Ts)
        fix = not self.paper_literal
        self.phi2_uses_e3 = fix if phi2_uses_e3 is None else bool(phi2_uses_e3)
        self.k2_scales_with_speed = fix if k2_scales_with_speed is None else bool(k2_scales_with_speed)
        self.signed_s2 = fix if signed_s2 is None else bool(signed_s2)
        self.exact_zeta4 = bool(exact_zeta4)
        from chained_env.jit import resolve_backend

        self.backend = resolve_backend(backend)
        self._compiled = _compiled_law_loop() if self.backend == "numba" else None
        g = self.gains
        self._law_args = (
            g["alpha1"], g["alpha2"], g["beta1"], g["beta2"], self.d1max, self.d2max, self._Ts,
            1.0 if self.u2_first is None else self.u2_first, self.u2_first is None, self.k2_scales_with_speed,
            self.phi2_uses_e3, self.signed_s2, self.exact_zeta4,
        )

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = observation
        if (
            self._compiled is not None and type(obs) is np.ndarray and obs.ndim in (1, 2) and obs.shape[-1] >= OBS_DIM
            and obs.dtype in (np.float32, np.float64)  # (other dtypes: validated and converted by the base class)
        ):
            batch = obs.reshape(-1, obs.shape[-1])
            a = np.empty((batch.shape[0], 2))
            self._compiled(batch, self._law_args, self.u_max, a, True)  # the law and the clip in one pass
            check_actions_finite(a, obs)
            if episode_start is not None:
                check_episode_start(episode_start, batch.shape[0])
            return (a[0] if obs.ndim == 1 else a), None
        return super().predict(observation, state, episode_start, deterministic)

    def control(self, obs, state=None, episode_start=None):
        if self._compiled is not None and obs.ndim == 2:
            u = np.empty((obs.shape[0], 2))
            self._compiled(obs, self._law_args, self.u_max, u, False)
            return u, None
        o = unpack_obs(obs)
        with np.errstate(divide="ignore", invalid="ignore"):
            u1, u2 = fixed_time_law(
                o["e1"], o["e2"], o["e3"], o["e4"], o["x2_ref"], o["x4_ref"], o["u1_ref"], o["u2_ref"], o["t"],
                *self._law_args,
            )
        return np.stack([u1, u2], axis=-1), None


def _select(cond, a, b):
    """``a`` where ``cond`` else ``b`` (numpy; the compiled law binds a scalar version)."""
    return np.where(cond, a, b)


def fixed_time_law(
    e1, e2, e3, e4, x2r, x4r, u1r, u2r, t,
    a1, a2, b1, b2, d1max, d2max, Ts, u2_first, u2_first_is_ref, k2_scales_with_speed, phi2_uses_e3,
    signed_s2, exact_zeta4,
):
    """``(u1, u2)`` of :class:`FixedTimeExpert` from the observation's components (floats or arrays).

    The whole law in one place, for the numpy path (arrays) and the compiled one (floats, with
    :func:`surface`, :func:`phi`, :func:`baselines.policy.sig` compiled from the same source).
    """
    s1 = surface(e1, e2, a1, b1)
    u1 = u1r + phi(s1, e1, d1max, a1, a2, b1, b2)
    k2 = d2max * np.abs(x2r) if k2_scales_with_speed else d2max
    g2 = e3 if phi2_uses_e3 else e2
    if exact_zeta4:
        x2, x4 = e2 + x2r, e4 + x4r
        zeta4 = x4 * x2 - x4r * x2r
        s2 = surface(e3, zeta4, a1, b1, signed_s2)
        u2_late = (u2r * x2r + x4r * u1r - x4 * u1 + phi(s2, g2, k2, a1, a2, b1, b2)) / x2
    else:
        zeta4 = e4 * x2r
        s2 = surface(e3, zeta4, a1, b1, signed_s2)
        u2_late = u2r - e4 * u1r / x2r + phi(s2, g2, k2, a1, a2, b1, b2) / x2r
    u2 = _select(t < Ts, u2r if u2_first_is_ref else u2_first, u2_late)
    return u1, u2


def _law_loop_py(obs, args, u_max, u, normalise):
    """``u[i] = fixed_time_law(obs[i, :9], *args)`` for every row (compiled by numba); with
    ``normalise``, the action ``clip(u / u_max, -1, 1)`` instead (as :meth:`ChainedPolicy.predict`)."""
    for i in range(obs.shape[0]):
        u1, u2 = fixed_time_law(
            np.float64(obs[i, 0]), np.float64(obs[i, 1]), np.float64(obs[i, 2]), np.float64(obs[i, 3]),
            np.float64(obs[i, 4]), np.float64(obs[i, 5]), np.float64(obs[i, 6]), np.float64(obs[i, 7]),
            np.float64(obs[i, 8]), *args,
        )
        if normalise:
            u1, u2 = u1 / u_max[0], u2 / u_max[1]
            u1 = -1.0 if u1 < -1.0 else (1.0 if u1 > 1.0 else u1)  # noqa: FURB136 (np.clip: NaN stays NaN)
            u2 = -1.0 if u2 < -1.0 else (1.0 if u2 > 1.0 else u2)  # noqa: FURB136
        u[i, 0], u[i, 1] = u1, u2


_LAW_LOOP = None


def _compiled_law_loop():
    """The compiled row loop (built on first use; ``None`` without numba)."""
    global _LAW_LOOP
    if _LAW_LOOP is None:
        from chained_env import jit as _fused

        if not _fused.AVAILABLE:
            return None
        jit, compile_with = _fused.inline_jit, _fused.compile_with
        sig_c = jit(sig)
        surface_c = compile_with(surface, inline=True, sig=sig_c)
        phi_c = compile_with(phi, inline=True, sig=sig_c)
        law_c = compile_with(fixed_time_law, surface=surface_c, phi=phi_c, _select=jit(_scalar_select))
        _LAW_LOOP = compile_with(_law_loop_py, fixed_time_law=law_c)
    return _LAW_LOOP


def _scalar_select(cond, a, b):
    return a if cond else b
