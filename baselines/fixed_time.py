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
from typing import Any, NamedTuple

import numpy as np

from chained_env.jit import AVAILABLE, compiled, jitable, resolve_backend

from .policy import OBS_DIM, ChainedPolicy, EnvFacts, bounded_facts, check_actions_finite, check_episode_start

__all__ = [
    "FixedTimeBase", "FixedTimeConstants", "FixedTimeExpert", "Observation", "fixed_time_law", "observation_record", "phi",
    "settling_times", "surface",
]

PAPER_GAINS = {"alpha1": 20.0, "alpha2": 10.0, "beta1": 20.0, "beta2": 10.0}


def settling_times(alpha1: float, alpha2: float, beta1: float, beta2: float) -> tuple[float, float]:
    """``(Ts, T)`` of eq. (15): ``Ts = 2/sqrt(a2) + 2/sqrt(b2) + 2 sqrt2/sqrt(a1) + 2 sqrt2/sqrt(b1)``, ``T = 2 Ts``."""
    ts = 2 / math.sqrt(alpha2) + 2 / math.sqrt(beta2) + 2 * math.sqrt(2) / math.sqrt(alpha1) + 2 * math.sqrt(2) / math.sqrt(beta1)
    return ts, 2 * ts


# -- the law, written once on records (numpy columns or one compiled row; see _select) -----------------
# Everything compiled code calls is defined in this file: numba's on-disk cache checks the stamp of
# the compiled function's own file only, so a callee in another file could go stale unnoticed.
class Observation(NamedTuple):
    """One observation's components (``chained_env.OBS_NAMES``): floats (one compiled row) or
    float64 arrays (numpy columns, one entry per env)."""

    e1: Any
    e2: Any
    e3: Any
    e4: Any
    x2r: Any
    x4r: Any
    u1r: Any
    u2r: Any
    t: Any


class FixedTimeConstants(NamedTuple):
    """Everything :func:`fixed_time_law` needs besides the observation (one expert's configuration)."""

    alpha1: float
    alpha2: float
    beta1: float
    beta2: float
    d1max: float
    d2max: float
    Ts: float
    u2_first: float  # used when not u2_first_is_ref
    u2_first_is_ref: bool
    k2_scales_with_speed: bool
    phi2_uses_e3: bool
    signed_s2: bool
    exact_zeta4: bool
    u1max: float  # action scaling
    u2max: float


@jitable
def _constants_from(v) -> FixedTimeConstants:
    """:class:`FixedTimeConstants` from its fields as a float64 vector (how the compiled call takes
    it: numba types an array argument in C, a record in Python, which costs more than the law)."""
    return FixedTimeConstants(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8] != 0.0, v[9] != 0.0, v[10] != 0.0,
                              v[11] != 0.0, v[12] != 0.0, v[13], v[14])


def _select(cond, a, b):
    """``a`` where ``cond`` else ``b``: ``np.where`` on arrays; compiled, a scalar select."""
    return np.where(cond, a, b)


def _f64(x):
    """``x`` as float64: an array without copy (numpy), a float32 or float64 value cast (compiled)."""
    return np.asarray(x, dtype=np.float64)


def _clip(x, lo, hi):
    """``np.clip``; compiled, ``minimum(maximum(x, lo), hi)`` on floats (NaN stays NaN)."""
    return np.clip(x, lo, hi)


if AVAILABLE:  # the scalar meaning of the three helpers above, in compiled code
    from numba.extending import overload

    overload(_select)(lambda cond, a, b: (lambda cond, a, b: a if cond else b))
    overload(_f64)(lambda x: (lambda x: np.float64(x)))
    overload(_clip)(lambda x, lo, hi: (lambda x, lo, hi: np.minimum(np.maximum(x, lo), hi)))


@jitable
def observation_record(O) -> Observation:
    """:class:`Observation` from ``O``, indexable by component: ``obs.T`` (numpy columns) or ``obs[i]``
    (one compiled row, float32 or float64)."""
    return Observation(_f64(O[0]), _f64(O[1]), _f64(O[2]), _f64(O[3]), _f64(O[4]), _f64(O[5]), _f64(O[6]),
                       _f64(O[7]), _f64(O[8]))


@jitable
def _sig_half(z):
    """``sig(z)^(1/2)`` exactly as :func:`baselines.policy.sig` computes it (sqrt)."""
    return np.sign(z) * np.sqrt(np.abs(z))


@jitable
def _sig_sq(z):
    """``sig(z)^2`` as :func:`baselines.policy.sig` (one product)."""
    a = np.abs(z)
    return np.sign(z) * (a * a)


@jitable
def _sig_cube(z):
    """``sig(z)^3`` as :func:`baselines.policy.sig` (two products)."""
    a = np.abs(z)
    return np.sign(z) * (a * a * a)


@jitable
def surface(a, b, alpha1: float, beta1: float, signed: bool = True) -> np.ndarray:
    """Sliding variable ``s(a, b)`` of eq. (14); ``signed=False`` is the printed s2 (defect 3)."""
    if signed:
        inner = _sig_sq(b) + alpha1 * a + beta1 * _sig_cube(a)
    else:
        inner = b * b + alpha1 * a + beta1 * (np.abs(a) * np.abs(a) * np.abs(a))
    return b + _sig_half(inner)


@jitable
def phi(s, g, k, alpha1: float, alpha2: float, beta1: float, beta2: float) -> np.ndarray:
    """``phi`` of eq. (13): ``-((alpha1 + 3 beta1 g^2)/2 + k) sign(s) - sig(alpha2 s + beta2 sig(s)^3)^(1/2)``."""
    return -((alpha1 + 3.0 * beta1 * g * g) / 2.0 + k) * np.sign(s) - _sig_half(alpha2 * s + beta2 * _sig_cube(s))


@jitable
def fixed_time_law(o: Observation, c: FixedTimeConstants):
    """``(u1, u2)`` of :class:`FixedTimeExpert` from an :class:`Observation` (floats or arrays).

    The whole law in one place, for the numpy path (columns) and the compiled row loop (floats),
    with the same operations in the same order (bitwise the same results).
    """
    a1, a2, b1, b2 = c.alpha1, c.alpha2, c.beta1, c.beta2
    s1 = surface(o.e1, o.e2, a1, b1)
    u1 = o.u1r + phi(s1, o.e1, c.d1max, a1, a2, b1, b2)
    k2 = c.d2max * np.abs(o.x2r) if c.k2_scales_with_speed else c.d2max
    g2 = o.e3 if c.phi2_uses_e3 else o.e2
    if c.exact_zeta4:
        x2, x4 = o.e2 + o.x2r, o.e4 + o.x4r
        zeta4 = x4 * x2 - o.x4r * o.x2r
        s2 = surface(o.e3, zeta4, a1, b1, c.signed_s2)
        u2_late = (o.u2r * o.x2r + o.x4r * o.u1r - x4 * u1 + phi(s2, g2, k2, a1, a2, b1, b2)) / x2
    else:
        zeta4 = o.e4 * o.x2r
        s2 = surface(o.e3, zeta4, a1, b1, c.signed_s2)
        u2_late = o.u2r - o.e4 * o.u1r / o.x2r + phi(s2, g2, k2, a1, a2, b1, b2) / o.x2r
    u2 = _select(o.t < c.Ts, o.u2r if c.u2_first_is_ref else c.u2_first, u2_late)
    return u1, u2


def _fixed_time_rows_py(cv, obs, u, a):
    """For every row ``i`` of ``obs (N, >= 9)``: ``u[i] = fixed_time_law(obs[i], c)`` and the action
    ``a[i] = clip(u[i] / u_max, -1, 1)`` (as :meth:`ChainedPolicy.predict`), with ``c`` the
    constants ``cv`` (:func:`_constants_from`). Compiled whole."""
    c = _constants_from(cv)
    for i in range(obs.shape[0]):
        o = Observation(_f64(obs[i, 0]), _f64(obs[i, 1]), _f64(obs[i, 2]), _f64(obs[i, 3]), _f64(obs[i, 4]),
                        _f64(obs[i, 5]), _f64(obs[i, 6]), _f64(obs[i, 7]), _f64(obs[i, 8]))
        u1, u2 = fixed_time_law(o, c)
        u[i, 0], u[i, 1] = u1, u2
        a[i, 0] = _clip(u1 / c.u1max, -1.0, 1.0)
        a[i, 1] = _clip(u2 / c.u2max, -1.0, 1.0)


_ROWS = None


def _compiled_rows():
    """The compiled row loop (made on first use, loaded from numba's disk cache when warm)."""
    global _ROWS
    if _ROWS is None:
        _ROWS = compiled(_fixed_time_rows_py)
    return _ROWS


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

    def _compiled_batch(self, obs) -> bool:
        """Whether ``predict`` takes the compiled row loop for ``obs`` (a float32/64 array of one or
        more observations on the numba backend; anything else is validated and converted by the base class)."""
        return (self.backend == "numba" and type(obs) is np.ndarray and obs.ndim in (1, 2)
                and obs.shape[-1] >= OBS_DIM and obs.dtype in (np.float32, np.float64))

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
        self.backend = resolve_backend(backend)
        g = self.gains
        #: The law's constants (:class:`FixedTimeConstants`): what the compiled row loop takes as an argument.
        self.constants = FixedTimeConstants(
            g["alpha1"], g["alpha2"], g["beta1"], g["beta2"], self.d1max, self.d2max, self._Ts,
            1.0 if self.u2_first is None else self.u2_first, self.u2_first is None, self.k2_scales_with_speed,
            self.phi2_uses_e3, self.signed_s2, self.exact_zeta4, float(self.u_max[0]), float(self.u_max[1]),
        )
        self._constant_vector = np.array([float(v) for v in self.constants])

    def _rows(self, obs):
        """``(u, a)`` of a batch ``obs (N, >= 9)`` (float32 or float64) in one compiled call."""
        u, a = np.empty((obs.shape[0], 2)), np.empty((obs.shape[0], 2))
        _compiled_rows()(self._constant_vector, obs, u, a)
        return u, a

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = observation
        if self._compiled_batch(obs):
            batch = obs.reshape(-1, obs.shape[-1])
            _, a = self._rows(batch)  # the law and the clip in one pass
            check_actions_finite(a, obs)
            if episode_start is not None:
                check_episode_start(episode_start, batch.shape[0])
            return (a[0] if obs.ndim == 1 else a), None
        return super().predict(observation, state, episode_start, deterministic)

    def control(self, obs, state=None, episode_start=None):
        if self.backend == "numba" and obs.ndim == 2:
            return self._rows(obs)[0], None
        with np.errstate(divide="ignore", invalid="ignore"):
            u1, u2 = fixed_time_law(observation_record(obs.T), self.constants)
        return np.stack(np.broadcast_arrays(u1, u2), axis=-1), None
