"""The batched tracking problem: one implementation behind the scalar and the vector env.

:class:`TrackingCore` holds the state of a batch of envs (batch shape ``()`` for the scalar env,
``(n,)`` for the vector env) and advances all of them with the shared kernels
(:func:`chained_env.dynamics.zoh_step`, :func:`chained_env.env.observe`,
:func:`chained_env.env.step_cost`). Randomness is drawn per env, from that env's own generator,
in the same order as a scalar env would, so ``n`` scalar envs and one vector env seeded alike give
the same rollouts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .disturbances import Disturbance, make_disturbance
from .dynamics import zoh_step
from .params import EnvParams
from .references import make_reference

__all__ = ["TrackingCore", "RESET_OPTIONS", "OBS_NAMES", "OBS_INDEX", "observation_bounds", "observe", "step_cost"]

#: Observation layout; experts read it by name, so it is part of the public contract.
OBS_NAMES = ("e1", "e2", "e3", "e4", "x2_ref", "x4_ref", "u1_ref", "u2_ref", "t")
OBS_INDEX = {name: i for i, name in enumerate(OBS_NAMES)}
RESET_OPTIONS = ("x0", "e0")


def observation_bounds(params: EnvParams, reference) -> np.ndarray:
    """Upper bounds of the observation (float32); the lower bounds are ``-high`` except ``t >= 0``.

    The reference entries get 25% (plus 1) of headroom over their envelope on ``[0, horizon]``.
    """
    x_env, u_env = reference.envelope(params.horizon + params.dt)
    ref = np.array([x_env[1], x_env[3], u_env[0], u_env[1]]) * 1.25 + 1.0
    return np.concatenate([np.full(4, params.e_max), ref, [params.horizon + params.dt]]).astype(np.float32)


def observe(e, x_ref, u_ref, t, low, high, noise=None) -> np.ndarray:
    """Batched observation ``(..., 9)`` as float32, clipped into ``[low, high]``, never NaN.

    A non-finite error (a diverged plant) is observed as the bound of its sign.
    """
    e_obs = e if noise is None else e + noise
    batch = np.broadcast_shapes(e.shape[:-1], x_ref.shape[:-1], np.shape(t))
    t = np.asarray(t, dtype=np.float64)[..., None]
    parts = (e_obs, x_ref[..., 1:2], x_ref[..., 3:4], u_ref, t)
    obs = np.concatenate([np.broadcast_to(q, batch + q.shape[-1:]) for q in parts], axis=-1)
    obs = np.nan_to_num(obs, nan=high[0], posinf=high[0], neginf=-high[0])
    return np.clip(obs, low, high).astype(np.float32)


def step_cost(params: EnvParams, e, u, a, a_prev) -> np.ndarray:
    """Batched per-step cost in [0, 1]; the reward is its negative.

    ``cost = (w_error c_e + w_control c_u + w_rate c_du) / (w_error + w_control + w_rate)`` with
    ``c_e = sum_i w_i mean_s |e_i|/(|e_i| + s) / sum_i w_i`` (``w = error_weights``,
    ``s`` in ``error_scales``: multi-scale, bounded, informative from 1e-3 to 1e2),
    ``c_u = mean_j (u_j/u_max_j)^2`` and ``c_du = mean_j ((a_j - a_prev_j)/2)^2``, each in [0, 1].
    """
    weights = np.asarray(params.error_weights)
    ae = np.abs(e)[..., None]
    c_e = np.sum(weights * np.mean(ae / (ae + np.asarray(params.error_scales)), axis=-1), axis=-1) / np.sum(weights)
    c_u = np.mean((u / np.asarray(params.u_max)) ** 2, axis=-1)
    c_du = np.mean((0.5 * (a - a_prev)) ** 2, axis=-1)
    total = params.w_error + params.w_control + params.w_rate
    return (params.w_error * c_e + params.w_control * c_u + params.w_rate * c_du) / total


def check_action(action, batch_shape: tuple[int, ...]) -> np.ndarray:
    """Validate and clip normalised actions to [-1, 1] in float64 (``ValueError`` otherwise)."""
    a = np.asarray(action)
    want = tuple(batch_shape) + (2,)
    if a.shape != want:
        raise ValueError(f"action must have shape {want} (normalised u1, u2 in [-1, 1]), got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"action must be numeric, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist() if a.size <= 8 else 'non-finite entries'}")
    return np.clip(a, -1.0, 1.0)


class TrackingCore:
    """State and step of a batch of chained-form tracking envs.

    :param params: the env parameters (validated).
    :param batch_shape: ``()`` for one env, ``(n,)`` for ``n`` envs.
    """

    def __init__(self, params: EnvParams, batch_shape: tuple[int, ...] = ()):
        self.params = p = params
        self.batch_shape = tuple(batch_shape)
        self.reference = make_reference(p.reference)
        self.reference.check_feasible(p.horizon + p.dt, p.x2_ref_min)
        self.disturbance_spec = make_disturbance(p.disturbance)
        self.disturbance_bounds = self.disturbance_spec.bounds
        self.u_max = np.asarray(p.u_max)
        self.n_steps = p.n_steps
        high = observation_bounds(p, self.reference)
        low = -high
        low[-1] = 0.0
        self.obs_high, self.obs_low = high, low
        self._low, self._high = low.astype(np.float64), high.astype(np.float64)
        self._noise = np.asarray(p.obs_noise) if any(p.obs_noise) else None
        self.x0_ref = self.reference.state(0.0)

        self.x = np.zeros(self.batch_shape + (4,))
        self.k = np.zeros(self.batch_shape, dtype=np.int64)
        self.a_prev = np.zeros(self.batch_shape + (2,))
        self.disturbance: Disturbance | None = None

    # -- reset -----------------------------------------------------------------------------------
    def initial_state(self, rng: np.random.Generator, options: dict[str, Any] | None) -> np.ndarray:
        """Draw (or read from ``options``) one env's initial plant state; validates the options."""
        options = {} if options is None else dict(options)
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid: {list(RESET_OPTIONS)}")
        if "x0" in options and "e0" in options:
            raise ValueError("reset options `x0` and `e0` are exclusive: give one of them")
        p = self.params
        for name in RESET_OPTIONS:
            if name in options:
                try:
                    v = np.asarray(options[name], dtype=np.float64)
                except (TypeError, ValueError):
                    v = None
                if v is None or v.shape != (4,) or not np.all(np.isfinite(v)):
                    raise ValueError(f"reset option `{name}` must be 4 finite numbers, got {options[name]!r}")
                e0 = v - self.x0_ref if name == "x0" else v
                if np.any(np.abs(e0) > p.e_max):
                    raise ValueError(
                        f"reset option `{name}` gives an initial error {e0.tolist()} outside the box "
                        f"|e_i| <= e_max = {p.e_max:g}; raise `e_max` or reduce it"
                    )
                return self.x0_ref + e0
        if p.x0 is not None:
            return np.array(p.x0, dtype=np.float64)
        v = rng.standard_normal(4)
        v /= np.linalg.norm(v)
        lo, hi = p.e0_norm
        r = np.exp(rng.uniform(np.log(lo), np.log(hi)))
        return self.x0_ref + r * v * np.asarray(p.e0_scale)

    def reset_rows(self, rows, rngs, options=None) -> None:
        """Reset the envs at ``rows`` (indices; ``None`` for the unbatched core) with their generators.

        Per env, in this order: the initial state, then the disturbance's random parts.
        """
        if self.batch_shape == ():
            self.x = self.initial_state(rngs, options)
            self.disturbance = self.disturbance_spec.realize(rngs)
            self.k = np.zeros((), dtype=np.int64)
            self.a_prev = np.zeros(2)
            return
        rows = np.asarray(rows, dtype=np.int64)
        new = []
        for i in rows:
            self.x[i] = self.initial_state(rngs[i], options)
            new.append(self.disturbance_spec.realize(rngs[i]))
        self.disturbance = self.disturbance_spec.stack_rows(self.disturbance, rows, new, self.batch_shape)
        self.k[rows] = 0
        self.a_prev[rows] = 0.0

    # -- step ------------------------------------------------------------------------------------
    def observe(self, rngs=None, noise_rows=None) -> tuple[np.ndarray, dict[str, Any]]:
        """Observation and info of the current state.

        With observation noise, only the envs in ``noise_rows`` (default: all) draw it, each from its
        own generator; the others are observed without noise (their rows are to be overwritten).
        """
        p = self.params
        t = self.k * p.dt
        x_ref = self.reference.state(t)
        u_ref = self.reference.control(t)
        with np.errstate(all="ignore"):
            e = self.x - x_ref
        noise = None
        if self._noise is not None:
            if self.batch_shape == ():
                noise = self._noise * rngs.standard_normal(4)
            else:
                noise = np.zeros(self.batch_shape + (4,))
                for i in range(self.batch_shape[0]) if noise_rows is None else noise_rows:
                    noise[i] = self._noise * rngs[i].standard_normal(4)
        obs = observe(e, x_ref, u_ref, t, self._low, self._high, noise)
        return obs, {"t": t, "x": self.x.copy(), "x_ref": x_ref, "e": e}

    def step(self, action, rngs=None, active=None):
        """Advance the envs by one period; returns ``obs, reward, terminated, truncated, info`` arrays.

        ``info`` has ``t, x, x_ref, e, u, d`` and ``termination_reason`` (object: ``None``,
        ``"error_bound"`` or ``"non_finite"``). Envs where the boolean array ``active`` is false keep
        their state (their outputs are to be overwritten by the caller, who resets them).
        """
        p = self.params
        a = check_action(action, self.batch_shape)
        u = self.u_max * a
        t0 = self.k * p.dt
        d0 = self.disturbance.value(t0)
        with np.errstate(all="ignore"):
            x = zoh_step(self.x, u, t0, p.dt, self.disturbance, p.substeps, p.integrator)
        if active is None:
            self.x, self.k, self.a_prev_old = x, self.k + 1, self.a_prev
            noise_rows = None
        else:
            self.x = np.where(active[:, None], x, self.x)
            self.k = np.where(active, self.k + 1, self.k)
            self.a_prev_old = self.a_prev
            noise_rows = np.flatnonzero(active)
        obs, info = self.observe(rngs, noise_rows)
        e = info["e"]
        non_finite = ~np.all(np.isfinite(self.x), axis=-1)
        out_of_box = ~non_finite & np.any(np.abs(e) > p.e_max, axis=-1)
        terminated = non_finite | out_of_box
        with np.errstate(all="ignore"):
            cost = step_cost(p, e, u, a, self.a_prev_old)
        # Ending never pays: the worst per-step cost (1) for this and every remaining step.
        reward = np.where(terminated, -(1.0 + self.n_steps - self.k), -cost)
        truncated = ~terminated & (self.k >= self.n_steps)
        self.a_prev = a if active is None else np.where(active[:, None], a, self.a_prev)
        reason = np.where(non_finite, "non_finite", np.where(out_of_box, "error_bound", None)).astype(object)
        info.update(u=u, d=d0, termination_reason=reason)
        return obs, reward, terminated, truncated, info
