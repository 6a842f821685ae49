"""A safety net for learned actions: certify each action, or hand the row over to the implicit expert.

In the style of safe-control-gym's safety filters (``certify_action(obs, uncertified_action)``), for
a policy trained on one env distribution and deployed on another. :class:`SafetyFilter` checks,
per row of a batch (vector env), two things, and where either fails replaces the learned action by
the fallback expert's (by default the implicit expert with its default options, built for the env
the policy acts in):

(a) **Out of the training region.** The policy is only trusted where it was trained:

    - *env facts*: the acting env's declared ``dt``, ``u_max``, disturbance bounds and ``obs_noise``
      must be the training env's (otherwise every row is out of region);
    - *start*: at an episode's first observation, the weighted initial error
      ``|e0 / e0_scale|`` (2-norm) must be at most the training ``e0_norm[1]`` (times
      ``1 + e0_tol``);
    - *time*: ``t`` within the training horizon;
    - *reference features*: the observed ``(x2_ref, x4_ref, u1_ref, u2_ref)`` must be the training
      reference's at the same ``t`` (the training reference is a fixed function of time), within
      ``ref_tol`` (relative to the feature's envelope, plus float32 round-off).

    A row found out of region is *latched*: the expert acts for the rest of its episode.

(b) **Predicted error out of the trusted bound.** The exact one-step prediction of the sampled
    model, as the implicit expert computes it (:func:`baselines.implicit._observer_predict` with the
    reference increments of :meth:`ImplicitFixedTimeExpert._reference_increments`; the disturbance
    taken at its mean 0), gives the next errors ``e+`` under the learned action and under the
    expert's. The learned action is refused on a row when some component would leave the trusted
    bound: ``|e+_i| > max(e_trust_i(t), (1 + rel_slack) |e+_expert_i| + abs_slack_i)``. The trusted
    bound follows the expert's fixed-time guarantee: before the expert's ``Ts`` it is ``e_trust``
    (default ``trust_factor`` times the training start box ``e0_norm[1] * e0_scale``); from ``Ts``
    on (``t_late``), when the expert's closed loop drives every error into the success band, it is
    the band itself (``e_trust_late``, default :func:`chained_env.metrics.default_band`). So a
    learned action may not take an error further out than the expert would, by more than the
    slack, once it is outside that bound. By default (``latch_predicted=True``) a violation also
    latches the row (replacing only the offending steps lets a residual that is on after ``Ts``
    chatter against the expert: ``sac_residual_always_s0`` then fails every nominal episode).

The fallback's memory records the control actually applied (the certified one), so its one-step
disturbance estimate is not corrupted by the learned actions before a hand-over (with the Kalman
observer it records its own control: the shipped models were trained without noise, and an env
with noise is out of their region from the first step, so the expert then acts alone).

The filter's memory (the fallback expert's, plus the latch flag per row) travels through ``state``
and ``episode_start`` as in SB3's recurrent policies.

Statistics: two shares are counted apart. An **intervention** is a step where the net overrides the
policy: it replaces the action on a row where the policy acts as itself. The **hand-over** is the
policy's own designed hand-over to the expert: the rows the caller marks with ``certify_action``'s
``handover`` (a gated residual past its ``t_off``, the expert's ``Ts``, where the policy's action is
its base expert's by design; ``train.policies.LoadedPolicy.handover``). A replaced step there is not
an intervention (the expert acts either way); before this split a gated residual latched at ``Ts``
counted its whole hand-over, about 75% of an episode, as interventions. :attr:`SafetyFilter.stats`
(``interventions``: overrides only; ``handover``: steps in the designed hand-over; ``replaced``:
every replaced step, both kinds), :attr:`SafetyFilter.intervention_rate`,
:attr:`SafetyFilter.handover_rate` and, per step, :attr:`SafetyFilter.history` (one boolean row per
call: where the net overrode the policy) and :attr:`SafetyFilter.handover_history` (where the
policy was in its designed hand-over).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from chained_env import OBS_INDEX
from chained_env.jit import compiled
from chained_env.params import EnvParams
from chained_env.references import make_reference

from .implicit import ImplicitFixedTimeExpert, KalmanState, Period, _clip, _kalman_predict, _observer_predict
from .policy import EnvFacts, env_facts, unpack_obs
from .step_tables import StepTables

__all__ = ["SafetyFilter", "TrainingRegion"]

_REF_FEATURES = ("x2_ref", "x4_ref", "u1_ref", "u2_ref")
_REF_COLUMNS = [OBS_INDEX[k] for k in _REF_FEATURES]

#: Steps per table of the training reference's features at shared times (:func:`_shared_features`);
#: the last four tables are kept (:class:`baselines.step_tables.StepTables`, keyed on ``(dt, horizon)``).
REF_BLOCK = 64
_REF_TABLES = StepTables(REF_BLOCK)
_REF_BLOCKS: list = _REF_TABLES.tables  # ((reference, (dt, horizon), first step, times, table), ...), newest first


def _reference_features(reference: Any, tt: np.ndarray) -> np.ndarray:
    """``(m, 4)``: the reference's ``(x2_ref, x4_ref, u1_ref, u2_ref)`` at the times ``tt (m,)``, in
    the reference's own dtype (a float32 reference keeps its float32 tolerance arithmetic)."""
    xr = np.asarray(reference.state(tt)).reshape(-1, 4)
    ur = np.asarray(reference.control(tt)).reshape(-1, 2)
    return np.stack([xr[:, 1], xr[:, 3], ur[:, 0], ur[:, 1]], axis=-1)


def _shared_features(reference: Any, dt: float, horizon: float, tt: float) -> np.ndarray:
    """:func:`_reference_features` ``(1, 4)`` at one time ``tt`` shared by a batch (a vector env in
    lockstep), from a table of :data:`REF_BLOCK` steps evaluated at once: an env observes its time
    as the float32 of ``k dt``, clipped here to ``[0, horizon]``, so the next steps' times are known
    exactly; a table is used only where its time equals ``tt`` bitwise. The reference is evaluated
    element by element (:class:`chained_env.references.Reference`), so a table's row has the bits
    of ``tt`` evaluated alone. ``tt`` is evaluated alone (as before) where
    :class:`baselines.step_tables.StepTables` gives no row (the guards of the expert's period
    tables), and for ``-0.0`` or a time that is not such a step."""
    k = float(np.rint(tt / dt)) if dt > 0 else -1.0
    row = None
    if 0.0 <= k < 2.0**31 and math.copysign(1.0, tt) > 0:  # (-0.0 == 0.0, but not its features)
        row = _REF_TABLES.row(
            reference, (dt, horizon), int(k),
            times=lambda k0: np.clip(np.asarray(np.arange(k0, k0 + REF_BLOCK, dtype=np.float64) * dt, dtype=np.float32)
                                     .astype(np.float64), 0.0, horizon),
            evaluate=lambda T: _reference_features(reference, T), shape=(REF_BLOCK, 4), at=tt)
    return _reference_features(reference, np.array([tt])) if row is None else row


def _number(name: str, value: Any, lo: float = 0.0, strict: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > lo if strict else value >= lo)
    if not ok:
        raise ValueError(f"`{name}` must be a finite number {'>' if strict else '>='} {lo:g}, got {value!r}")
    return float(value)


class TrainingRegion:
    """The distribution a policy was trained on, read from the training env's parameters.

    :param params: the training env's :class:`~chained_env.params.EnvParams` (e.g.
        ``EnvParams.from_kwargs(**config["env_kwargs"])``).
    """

    def __init__(self, params: EnvParams, facts: EnvFacts):
        if not isinstance(params, EnvParams):
            raise TypeError(f"`params` must be an EnvParams, got {type(params).__name__}")
        if not isinstance(facts, EnvFacts):
            raise TypeError(f"`facts` must be an EnvFacts, got {type(facts).__name__}")
        self.params = params
        self.facts = facts
        self.e0_scale = np.asarray(params.e0_scale, dtype=np.float64)
        self.e0_norm_max = float(params.e0_norm[1])
        self.horizon = float(params.horizon)
        self.dt = float(params.dt)
        self.reference = make_reference(params.reference)
        xe, ue = self.reference.envelope(self.horizon)
        #: the envelope of (x2_ref, x4_ref, u1_ref, u2_ref) over the training horizon.
        self.ref_envelope = np.array([xe[1], xe[3], ue[0], ue[1]])

    @classmethod
    def from_env(cls, env: Any) -> TrainingRegion:
        """The region of the env a policy was trained in (its params and declared facts)."""
        base = env.unwrapped if hasattr(env, "unwrapped") else env
        return cls(base.params, env_facts(env))

    @classmethod
    def from_config(cls, config: dict) -> TrainingRegion:
        """The region of a model's ``config.json``: ``gym.make(config["env_id"], **config["env_kwargs"])``."""
        import gymnasium as gym

        import chained_env  # noqa: F401  (registers the ids)

        env = gym.make(config["env_id"], **dict(config.get("env_kwargs") or {}))
        try:
            return cls.from_env(env)
        finally:
            env.close()

    def facts_mismatch(self, env: Any) -> list[str]:
        """The declared facts of ``env`` that differ from the training env's (empty: same facts)."""
        acting, train = env_facts(env), self.facts
        out = []
        for k in ("dt", "u_max", "disturbance_bounds", "obs_noise"):
            a, b = np.asarray(getattr(acting, k), float), np.asarray(getattr(train, k), float)
            if a.shape != b.shape or not np.allclose(a, b, rtol=1e-9, atol=0.0):
                out.append(k)
        return out


class SafetyFilter:
    """Certify learned actions; fall back to ``fallback`` out of the training region or when the
    predicted next error leaves the trusted bound (see the module docstring).

    :param fallback: the expert that takes over, an :class:`~baselines.implicit.ImplicitFixedTimeExpert`
        built for the *acting* env (its ``dt`` and reference give the one-step prediction).
    :param region: the training region (:class:`TrainingRegion`).
    :param facts_ok: whether the acting env declares the training env's facts (``False``: every
        row is out of region); :meth:`for_env` checks it.
    :param e0_tol: relative tolerance on the start radius, >= 0.
    :param ref_tol: tolerance on the reference features, relative to their training envelope, >= 0.
    :param trust_factor: ``e_trust = trust_factor * e0_norm_max * e0_scale`` when ``e_trust`` is None, > 0.
    :param e_trust: the trusted bound per error component (number or 4, > 0), or None.
    :param rel_slack: relative slack over the expert's own predicted error, >= 0.
    :param abs_slack: absolute slack per component (number or 4), >= 0.
    :param e_trust_late: the trusted bound from ``t_late`` on (number or 4, > 0), or None: the success band.
    :param t_late: when the bound tightens, s >= 0; None: the fallback's ``Ts``.
    :param latch_predicted: a predicted-bound intervention also hands the rest of the episode to the expert.
    """

    def __init__(
        self,
        fallback: ImplicitFixedTimeExpert,
        region: TrainingRegion,
        *,
        facts_ok: bool = True,
        e0_tol: float = 0.05,
        ref_tol: float = 1e-3,
        trust_factor: float = 4.0,
        e_trust: float | tuple[float, float, float, float] | None = None,
        rel_slack: float = 0.1,
        abs_slack: float | tuple[float, float, float, float] = 1e-3,
        e_trust_late: float | tuple[float, float, float, float] | None = None,
        t_late: float | None = None,
        latch_predicted: bool = True,
    ):
        if not isinstance(fallback, ImplicitFixedTimeExpert):
            raise TypeError(f"`fallback` must be an ImplicitFixedTimeExpert, got {type(fallback).__name__}")
        if not isinstance(region, TrainingRegion):
            raise TypeError(f"`region` must be a TrainingRegion, got {type(region).__name__}")
        self.fallback = fallback
        self.region = region
        self.facts_ok = bool(facts_ok)
        self.e0_tol = _number("e0_tol", e0_tol)
        self.ref_tol = _number("ref_tol", ref_tol)
        trust_factor = _number("trust_factor", trust_factor, strict=True)
        if e_trust is None:
            e_trust = trust_factor * region.e0_norm_max * region.e0_scale
        self.e_trust = self._vec4("e_trust", e_trust, strict=True)
        if e_trust_late is None:
            from chained_env.metrics import default_band

            e_trust_late = default_band(region.dt, tuple(region.facts.disturbance_bounds))
        self.e_trust_late = self._vec4("e_trust_late", e_trust_late, strict=True)
        self.t_late = float(fallback.Ts) if t_late is None else _number("t_late", t_late)
        self.rel_slack = _number("rel_slack", rel_slack)
        self.abs_slack = self._vec4("abs_slack", abs_slack, strict=False)
        self.latch_predicted = bool(latch_predicted)
        self.u_max = np.asarray(fallback.u_max, dtype=np.float64)
        self.reset_stats()

    @staticmethod
    def _vec4(name, value, strict):
        try:
            v = np.broadcast_to(np.asarray(value, dtype=np.float64).reshape(-1), (4,)).copy()
        except (ValueError, TypeError):
            raise ValueError(f"`{name}` must be a number or 4 numbers, got {value!r}") from None
        if not (np.all(np.isfinite(v)) and np.all(v > 0 if strict else v >= 0)):
            raise ValueError(f"`{name}` must be finite and {'> 0' if strict else '>= 0'}, got {value!r}")
        return v

    @classmethod
    def for_env(cls, env: Any, region: TrainingRegion, fallback_kwargs: dict | None = None, **kwargs: Any) -> SafetyFilter:
        """The filter for a policy trained in ``region`` and acting in ``env``: the fallback is
        ``ImplicitFixedTimeExpert.for_env(env, **fallback_kwargs)`` (default options), and the env's
        declared facts are checked against the training env's."""
        fallback = ImplicitFixedTimeExpert.for_env(env, **(fallback_kwargs or {}))
        mismatch = region.facts_mismatch(env)
        filt = cls(fallback, region, facts_ok=not mismatch, **kwargs)
        filt.facts_mismatch = mismatch
        return filt

    # -- statistics ------------------------------------------------------------------------------
    def reset_stats(self) -> None:
        """Zero the counters and the per-step history."""
        self.stats = {"steps": 0, "interventions": 0, "handover": 0, "replaced": 0, "region": 0, "predicted": 0}
        self.history: list[np.ndarray] = []
        self.handover_history: list[np.ndarray] = []

    @property
    def intervention_rate(self) -> float:
        """Overrides (replaced actions outside the policy's designed hand-over) / certified actions
        since :meth:`reset_stats` (0 when none were certified)."""
        return self.stats["interventions"] / self.stats["steps"] if self.stats["steps"] else 0.0

    @property
    def handover_rate(self) -> float:
        """Steps in the policy's designed hand-over to the expert / certified actions since :meth:`reset_stats`."""
        return self.stats["handover"] / self.stats["steps"] if self.stats["steps"] else 0.0

    @staticmethod
    def _rates(history: list[np.ndarray], lengths) -> np.ndarray:
        h = np.array(history, dtype=bool).reshape(len(history), -1)
        lengths = np.asarray(lengths, dtype=int)
        return np.array([h[: max(int(m), 1), i].mean() if len(h) else 0.0 for i, m in enumerate(lengths)])

    def episode_rates(self, lengths) -> np.ndarray:
        """Per row, the fraction of its first ``lengths[i]`` steps (since :meth:`reset_stats`) where the
        net overrode the policy (the intervention rate of each episode)."""
        return self._rates(self.history, lengths)

    def episode_handover_rates(self, lengths) -> np.ndarray:
        """Per row, the fraction of its first ``lengths[i]`` steps in the policy's designed hand-over."""
        return self._rates(self.handover_history, lengths)

    # -- the checks ------------------------------------------------------------------------------
    def out_of_region(self, obs: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        """Rows of ``obs (N, >= 9)`` outside the training region (``episode_start``: the start test applies)."""
        n = obs.shape[0]
        if not self.facts_ok:
            return np.ones(n, dtype=bool)
        reg = self.region
        x = np.asarray(obs[:, :9], dtype=np.float64)
        starts = np.broadcast_to(np.asarray(episode_start, dtype=bool), (n,))
        if starts.any():
            radius = np.linalg.norm(x[:, :4] / reg.e0_scale, axis=-1)
            out = starts & (radius > reg.e0_norm_max * (1.0 + self.e0_tol))
        else:
            out = np.zeros(n, dtype=bool)
        t = x[:, OBS_INDEX["t"]]
        out |= (t < -reg.dt) | (t > reg.horizon + reg.dt) | ~np.isfinite(x).all(axis=-1)
        tt = np.clip(t, 0.0, reg.horizon)
        if tt.size > 1 and tt[0] == tt[-1] and np.all(tt == tt[0]):  # lockstep: one time, from a table
            want = _shared_features(reg.reference, reg.dt, reg.horizon, float(tt[0]))
        else:
            want = _reference_features(reg.reference, tt)
        tol = self.ref_tol * (reg.ref_envelope + 1.0) + 1e-6 * np.abs(want)
        out |= np.any(np.abs(x[:, _REF_COLUMNS] - want) > tol, axis=-1)
        return out

    def predict_errors(self, obs: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``e+ (N, 4)``: the errors one control period on, with the physical control ``u (N, 2)``
        held (clipped to ``u_max``) and no disturbance: the expert's exact sampled model."""
        return self._predict_errors(obs, [u])[0]

    def _predict_errors(self, obs: np.ndarray, controls: list[np.ndarray]) -> list[np.ndarray]:
        """:meth:`predict_errors` of the same observations under each of ``controls``, in one
        evaluation of the reference and one prediction on the stacked columns (row-wise: each
        column gets the bits of its own call)."""
        o = unpack_obs(obs.astype(np.float64))
        _, x2r, x4r, R2, R4, J1, J3 = self.fallback._reference_increments(o)
        n, m = obs.shape[0], len(controls)
        zero = np.zeros(n)
        Z = np.tile(np.stack([o["e1"], o["e2"], zero, zero, o["e3"], o["e4"], zero, zero]), (1, m))
        U = np.clip(np.concatenate([np.asarray(u, dtype=np.float64) for u in controls]), -self.u_max, self.u_max).T
        P = np.tile(np.stack(np.broadcast_arrays(x2r, x4r, R2, R4, J1, J3)), (1, m))
        out = np.empty_like(Z)
        with np.errstate(over="ignore", invalid="ignore"):
            _observer_predict(Z, U, P, self.fallback.dt, out)
        e = np.stack([out[0], out[1], out[4], out[5]], axis=-1)
        return [e[j * n : (j + 1) * n] for j in range(m)]

    def predicted_violation(self, obs: np.ndarray, u_learned: np.ndarray, u_expert: np.ndarray) -> np.ndarray:
        """Rows where the learned control's predicted next error leaves the trusted bound (module docstring, (b)).

        With the fallback's numba backend, one compiled pass over the rows (:func:`_violation_rows_py`:
        the same operations per row, so the same booleans as the numpy passes, which
        ``tests/test_safety.py`` checks)."""
        if self.fallback.backend == "numba":
            obs = np.asarray(obs, dtype=np.float64)
            P = np.ascontiguousarray(self.fallback._periods(obs))  # the expert's own table: one row if t is shared
            out = np.empty(obs.shape[0], dtype=bool)
            consts = np.array([self.fallback.dt, self.t_late, self.rel_slack, self.u_max[0], self.u_max[1]], dtype=np.float64)
            bounds = np.stack([self.e_trust, self.e_trust_late, self.abs_slack])
            _compiled_violation()(np.ascontiguousarray(obs), np.ascontiguousarray(u_learned, dtype=np.float64),
                                  np.ascontiguousarray(u_expert, dtype=np.float64), P, consts, bounds, out)
            return out
        e_l, e_x = (np.abs(e) for e in self._predict_errors(obs, [u_learned, u_expert]))
        late = (np.asarray(obs[:, OBS_INDEX["t"]], dtype=np.float64) >= self.t_late - 1e-9)[:, None]
        trust = np.where(late, self.e_trust_late, self.e_trust)
        bound = np.maximum(trust, (1.0 + self.rel_slack) * e_x + self.abs_slack)
        return np.any(~(e_l <= bound), axis=-1)  # NaN counts as a violation

    # -- the filter ------------------------------------------------------------------------------
    def initial_state(self, n: int) -> np.ndarray:
        """A fresh memory for ``n`` rows: the fallback's memory and the latch flag."""
        mem = self.fallback.initial_state(n) if self.fallback.estimate else np.zeros((n, 0))
        return np.concatenate([mem, np.zeros((n, 1))], axis=1)

    def certify_action(self, obs, action, state=None, episode_start=None, handover=None):
        """The certified actions and the filter's next memory.

        :param obs: raw env observations ``(9,)`` or ``(N, 9)``.
        :param action: the learned policy's normalised env actions, ``(2,)`` or ``(N, 2)``.
        :param state: the memory this method returned last (``None``: fresh).
        :param episode_start: ``(N,)`` booleans (``None``: every row starts an episode).
        :param handover: ``(N,)`` booleans: rows in the policy's designed hand-over to its expert
            (``None``: none). They change no action, only the counting: a replaced step there is
            counted as hand-over, not as an intervention (module docstring).
        :returns: ``(certified_action, state)``; ``self.last_info`` holds the masks of the call
            (``"intervened"``: replaced, ``"overridden"``: replaced outside the hand-over,
            ``"handover"``, ``"region"``, ``"predicted"``, ``"latched"``).
        """
        obs = np.asarray(obs, dtype=np.float64)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        n = obs.shape[0]
        a = np.asarray(action, dtype=np.float64).reshape(n, 2)
        starts = np.ones(n, bool) if episode_start is None else np.broadcast_to(np.asarray(episode_start, bool), (n,))
        handover = np.zeros(n, bool) if handover is None else np.broadcast_to(np.asarray(handover, bool), (n,)).copy()
        if state is None:
            state = self.initial_state(n)
        state = np.asarray(state, dtype=np.float64)
        width = self.initial_state(1).shape[1]
        if state.shape != (n, width):
            raise ValueError(f"`state` must be None or the array certify_action returned, shape ({n}, {width}), "
                             f"got {state.shape}")
        latched = (state[:, -1] > 0.5) & ~starts
        mem = state[:, :-1] if self.fallback.estimate else None
        u_raw, mem = self.fallback.control(obs, mem, starts)
        a_x = np.clip(u_raw / self.u_max, -1.0, 1.0)  # exactly the expert's predict()
        u_x = np.clip(u_raw, -self.u_max, self.u_max)
        region = self.out_of_region(obs, starts)
        predicted = self.predicted_violation(obs, a * self.u_max, u_x) & ~region
        replace = latched | region | predicted
        new_latch = latched | region | (predicted if self.latch_predicted else False)
        out = np.where(replace[:, None], a_x, a)
        if mem is not None and self.fallback.observer == "one_step":
            # The fallback's one-step estimate reads the disturbance from the control actually applied.
            # (rows handed over keep the expert's own record, which is what was applied).
            mem = mem.copy()
            keep = ~replace
            mem[keep, 3:5] = np.clip(out[keep], -1.0, 1.0) * self.u_max
        override = replace & ~handover
        if all(starts):
            self.history = []
            self.handover_history = []
        self.history.append(override)
        self.handover_history.append(handover)
        self.stats["steps"] += n
        self.stats["interventions"] += int(override.sum())
        self.stats["handover"] += int(handover.sum())
        self.stats["replaced"] += int(replace.sum())
        self.stats["region"] += int((region & ~latched).sum())
        self.stats["predicted"] += int((predicted & ~latched).sum())
        self.last_info = {"intervened": replace, "overridden": override, "handover": handover, "region": region,
                          "predicted": predicted, "latched": new_latch}
        mem = np.zeros((n, 0)) if mem is None else mem
        new_state = np.concatenate([mem, new_latch[:, None].astype(np.float64)], axis=1)
        return (out[0] if single else out), new_state


def _violation_rows_py(obs, ul, ux, P, consts, bounds, out):
    """:meth:`SafetyFilter.predicted_violation` compiled whole: for every row ``i``, the one-step
    predictions (:func:`baselines.implicit._kalman_predict`, no disturbance) under the learned and
    the expert's physical controls ``ul[i]``, ``ux[i]`` (clipped to ``u_max``) with the period's
    reference terms ``P[i]`` (:meth:`ImplicitFixedTimeExpert._periods`: one row shared by all, or
    one per row), and whether some component leaves ``max(trust, (1 + rel_slack) |e+_expert| +
    abs_slack)`` (NaN counts as leaving); into ``out[i]``. ``consts = (dt, t_late, rel_slack,
    u1_max, u2_max)``; ``bounds`` rows: ``e_trust``, ``e_trust_late``, ``abs_slack``."""
    dt, t_late, rel_slack = consts[0], consts[1], consts[2]
    u_max = (consts[3], consts[4])
    e_trust, e_late, abs_slack = bounds[0], bounds[1], bounds[2]
    sp = 0 if P.shape[0] == 1 else 1
    for i in range(obs.shape[0]):
        r = i * sp
        p = Period(P[r, 0], P[r, 1], P[r, 2], P[r, 3], P[r, 4], P[r, 5], P[r, 6])
        z = KalmanState(obs[i, 0], obs[i, 1], 0.0, 0.0, obs[i, 2], obs[i, 3], 0.0, 0.0)
        a = _kalman_predict(z, _clip(ul[i, 0], -u_max[0], u_max[0]), _clip(ul[i, 1], -u_max[1], u_max[1]), p, dt)
        b = _kalman_predict(z, _clip(ux[i, 0], -u_max[0], u_max[0]), _clip(ux[i, 1], -u_max[1], u_max[1]), p, dt)
        late = obs[i, 8] >= t_late - 1e-9
        el = (a.e1, a.e2, a.e3, a.e4)
        ex = (b.e1, b.e2, b.e3, b.e4)
        bad = False
        for j in range(4):
            trust = e_late[j] if late else e_trust[j]
            x = (1.0 + rel_slack) * abs(ex[j]) + abs_slack[j]
            bound = x if (x != x or x > trust) else trust  # np.maximum(trust, x): NaN propagates
            if not (abs(el[j]) <= bound):
                bad = True
        out[i] = bad


@functools.cache
def _compiled_violation():
    """The compiled :func:`_violation_rows_py` (made on first use; from numba's disk cache when warm)."""
    return compiled(_violation_rows_py)
