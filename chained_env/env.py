"""``ChainedTrackingEnv``: fixed-time tracking of the disturbed chained form, as a Gymnasium env.

Symbols follow the paper (Anggraeni, Defoort, Djemai, Zuo): plant eq. (5) in
:mod:`chained_env.dynamics`, reference eq. (6) in :mod:`chained_env.references`, disturbance
bounds eq. (8) in :mod:`chained_env.disturbances`, tracking error ``e = x - x_ref`` eq. (10).
The batched pieces (:func:`observe`, :func:`step_cost`) serve the scalar and the vector env.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .disturbances import make_disturbance
from .dynamics import zoh_step
from .params import PRESETS, EnvParams
from .references import make_reference

__all__ = ["ChainedTrackingEnv", "OBS_NAMES", "OBS_INDEX", "observation_bounds", "observe", "step_cost"]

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


def step_cost(params: EnvParams, e, u, a, a_prev, scales, weights) -> np.ndarray:
    """Batched per-step cost in [0, 1]; the reward is its negative.

    ``cost = (w_error c_e + w_control c_u + w_rate c_du) / (w_error + w_control + w_rate)`` with
    ``c_e = sum_i weights_i mean_s |e_i|/(|e_i| + s) / sum_i weights_i`` (multi-scale, bounded,
    informative from 1e-3 to 1e2), ``c_u = mean_j (u_j/u_max_j)^2`` and
    ``c_du = mean_j ((a_j - a_prev_j)/2)^2``, every term in [0, 1].
    """
    ae = np.abs(e)[..., None]
    c_e = np.sum(weights * np.mean(ae / (ae + scales), axis=-1), axis=-1) / np.sum(weights)
    c_u = np.mean((u / np.asarray(params.u_max)) ** 2, axis=-1)
    c_du = np.mean((0.5 * (a - a_prev)) ** 2, axis=-1)
    total = params.w_error + params.w_control + params.w_rate
    return (params.w_error * c_e + params.w_control * c_u + params.w_rate * c_du) / total


class ChainedTrackingEnv(gym.Env):
    r"""
    ## Description

    Track a reference trajectory with the disturbed chained-form system (paper eq. 5), a
    unicycle-like robot at ``(x1, x3)`` in the plane, moving along x1 at speed ``x2`` with slope
    ``x4 = dx3/dx1`` (heading ``atan(x4)``):

        x1' = x2,   x2' = u1 + d1(t),   x3' = x4 x2,   x4' = u2 + d2(t)

    The reference obeys the same equations without disturbance, driven by ``u_ref(t)``.
    The agent sets ``u`` once per control period ``dt`` (zero-order hold); the plant is
    integrated exactly over the period (closed forms, plus Gauss quadrature for the disturbance
    coupling of x3; see :mod:`chained_env.dynamics`). The disturbance ``d`` is unknown to the agent;
    its bounds ``(d1max, d2max)`` are declared (``env.unwrapped.disturbance_bounds``).

    ## Action Space

    ``Box(-1, 1, (2,), float32)``; the physical control is ``u = u_max * a``, computed in float64
    (a float64 action keeps full precision). Finite actions outside [-1, 1] are clipped; a
    non-finite action or one of the wrong shape raises ``ValueError``.

    | Num | Action | Min | Max | Physical         | Unit                     |
    |-----|--------|-----|-----|------------------|--------------------------|
    | 0   | a1     | -1  | 1   | u1 = u1_max * a1 | acceleration along x1    |
    | 1   | a2     | -1  | 1   | u2 = u2_max * a2 | rate of the slope x4     |

    ## Observation Space

    ``Box(low, high, (9,), float32)``: everything a state-feedback tracking controller needs, so
    the experts are functions of the observation alone. Values are clipped into the box.

    | Num | Observation | Meaning                      | Min              | Max             |
    |-----|-------------|------------------------------|------------------|-----------------|
    | 0-3 | e1..e4      | tracking error x - x_ref     | -e_max           | e_max           |
    | 4   | x2_ref      | reference speed              | -(1.25 max + 1)  | 1.25 max + 1    |
    | 5   | x4_ref      | reference slope              | -(1.25 max + 1)  | 1.25 max + 1    |
    | 6   | u1_ref      | reference input 1            | -(1.25 max + 1)  | 1.25 max + 1    |
    | 7   | u2_ref      | reference input 2            | -(1.25 max + 1)  | 1.25 max + 1    |
    | 8   | t           | time in s                    | 0                | horizon + dt    |

    ("max" is the reference's envelope over the horizon.) With ``obs_noise > 0``, Gaussian noise
    is added to the observed errors only.

    ## Rewards

    ``r = -cost`` with ``cost`` in [0, 1] per step (:func:`step_cost`): a multi-scale bounded
    error cost (``|e_i|/(|e_i| + s)`` averaged over ``error_scales``), a control cost
    ``mean((u/u_max)^2)`` and an optional action-rate cost, weighted by ``w_error``, ``w_control``,
    ``w_rate`` and normalised by their sum. Ending the episode never pays: a terminated step is
    charged the worst cost, 1, for itself and for every step left to the horizon.

    ## Starting State

    ``x(0) = x_ref(0) + e0``. ``ChainedTracking-v0``: ``e0 = r (v * e0_scale)``, ``v`` uniform on the
    unit sphere of R^4, ``r`` log-uniform in ``e0_norm`` (default [0.01, 0.5]), and the disturbance
    phases uniform in [0, 2 pi); all from ``self.np_random``. ``ChainedTrackingPaper-v0``:
    ``x(0) = [10, 1, 3, 1]``, deterministic. Reset options ``x0`` (plant state) or ``e0`` (initial
    error), four finite numbers each, override the start on both ids.

    ## Episode End

    - Truncation when ``t`` reaches ``horizon`` (default 10 s), for any ``dt``: the env counts
      ``ceil(horizon/dt)`` steps itself, and no ``max_episode_steps`` is registered.
    - Termination when any ``|e_i| > e_max`` (``info["termination_reason"] = "error_bound"``) or the
      state is not finite (``"non_finite"``). No NaN observation is ever returned.

    ## Info

    On reset and every step: ``t`` (s), ``x``, ``x_ref``, ``e`` (after the step, float64),
    ``u`` (the physical control applied during the step; zeros on reset), ``d`` (the disturbance
    at the step's start), ``termination_reason`` (``None`` unless terminated).

    ## Arguments

    Every field of :class:`chained_env.EnvParams` is a keyword (unknown ones raise ``TypeError``,
    invalid values ``ValueError``), plus ``render_mode`` and ``preset``.

    ```python
    >>> import gymnasium as gym, chained_env
    >>> env = gym.make("ChainedTracking-v0", dt=0.02, u_max=(50, 100), horizon=8.0)
    >>> obs, info = env.reset(seed=0, options={"e0": [0.1, 0.0, -0.2, 0.05]})
    >>> paper = gym.make("ChainedTrackingPaper-v0")      # Section V, dt = 1e-3
    ```

    ## Version History

    * v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(self, render_mode: str | None = None, preset: str = "default", **kwargs: Any):
        if preset not in PRESETS:
            raise ValueError(f"`preset` must be one of {sorted(PRESETS)}, got {preset!r}")
        self.params = EnvParams.from_kwargs(**{**PRESETS[preset], **kwargs})
        p = self.params
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"`render_mode` must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(round(min(1.0 / p.dt, 50.0)))}

        self.reference = make_reference(p.reference)
        self.reference.check_feasible(p.horizon + p.dt, p.x2_ref_min)
        self._disturbance_spec = make_disturbance(p.disturbance)
        self.disturbance_bounds = self._disturbance_spec.bounds
        self.dt = p.dt
        self.u_max = np.asarray(p.u_max)
        self.n_steps = p.n_steps

        high = observation_bounds(p, self.reference)
        low = -high
        low[-1] = 0.0
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._low, self._high = low.astype(np.float64), high.astype(np.float64)
        self._scales = np.asarray(p.error_scales)
        self._weights = np.asarray(p.error_weights)
        self._noise = np.asarray(p.obs_noise) if any(p.obs_noise) else None
        self._x0_ref = self.reference.state(0.0)

        self._disturbance = None
        self._x = None
        self._k = 0
        self._a_prev = np.zeros(2)
        self._renderer = None

    # -- Gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        x0 = self._initial_state(options)
        self._disturbance = self._disturbance_spec.realize(self.np_random)
        self._x = x0
        self._k = 0
        self._a_prev = np.zeros(2)
        self._trail_reset()
        return self._obs_info(np.zeros(2), self._disturbance.value(0.0), None)

    def step(self, action):
        if self._x is None:
            raise gym.error.ResetNeeded("Call reset() before step().")
        a = self._check_action(action)
        u = self.u_max * a
        p = self.params
        t0 = self._k * p.dt
        d0 = self._disturbance.value(t0)
        with np.errstate(all="ignore"):
            x = zoh_step(self._x, u, t0, p.dt, self._disturbance, p.substeps, p.integrator)
        self._k += 1
        self._x = x
        obs, info = self._obs_info(u, d0, None)
        e = info["e"]
        reason = None
        if not np.all(np.isfinite(x)):
            reason = "non_finite"
        elif np.any(np.abs(e) > p.e_max):
            reason = "error_bound"
        terminated = reason is not None
        if terminated:
            info["termination_reason"] = reason
            reward = -float(1 + self.n_steps - self._k)
        else:
            reward = -float(step_cost(p, e, u, a, self._a_prev, self._scales, self._weights))
        truncated = (not terminated) and self._k >= self.n_steps
        self._a_prev = a
        self._trail_append(info)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                'You can specify the render_mode at initialization, e.g. gym.make("ChainedTracking-v0", render_mode="rgb_array")'
            )
            return None
        from .rendering import Renderer  # lazy: pygame is an optional extra

        if self._renderer is None:
            self._renderer = Renderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.draw(self)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- helpers ---------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Current time in s."""
        return self._k * self.params.dt

    def _obs_info(self, u, d, reason):
        t = self._k * self.params.dt
        x_ref = self.reference.state(t)
        u_ref = self.reference.control(t)
        with np.errstate(all="ignore"):
            e = self._x - x_ref
        noise = None if self._noise is None else self._noise * self.np_random.standard_normal(4)
        obs = observe(e, x_ref, u_ref, t, self._low, self._high, noise)
        info = {
            "t": t,
            "x": self._x.copy(),
            "x_ref": x_ref,
            "e": e,
            "u": np.array(u, dtype=np.float64),
            "d": np.asarray(d, dtype=np.float64).copy(),
            "termination_reason": reason,
        }
        return obs, info

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,) (normalised u1, u2 in [-1, 1]), got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"action must be numeric, got dtype {a.dtype}")
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _initial_state(self, options) -> np.ndarray:
        options = {} if options is None else dict(options)
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid: {list(RESET_OPTIONS)}")
        if "x0" in options and "e0" in options:
            raise ValueError("reset options `x0` and `e0` are exclusive: give one of them")
        p = self.params
        for name in RESET_OPTIONS:
            if name in options:
                v = np.asarray(options[name], dtype=np.float64) if _numeric(options[name]) else None
                if v is None or v.shape != (4,) or not np.all(np.isfinite(v)):
                    raise ValueError(f"reset option `{name}` must be 4 finite numbers, got {options[name]!r}")
                e0 = v - self._x0_ref if name == "x0" else v
                if np.any(np.abs(e0) > p.e_max):
                    raise ValueError(
                        f"reset option `{name}` gives an initial error {e0.tolist()} outside the box "
                        f"|e_i| <= e_max = {p.e_max:g}; raise `e_max` or reduce it"
                    )
                return self._x0_ref + e0
        if p.x0 is not None:
            return np.array(p.x0, dtype=np.float64)
        v = self.np_random.standard_normal(4)
        v /= np.linalg.norm(v)
        lo, hi = p.e0_norm
        r = np.exp(self.np_random.uniform(np.log(lo), np.log(hi)))
        return self._x0_ref + r * v * np.asarray(p.e0_scale)

    # Trails for rendering live with the renderer; these are no-ops until it exists.
    def _trail_reset(self):
        if self._renderer is not None:
            self._renderer.reset_trails()

    def _trail_append(self, info):
        if self._renderer is not None:
            self._renderer.append(info)


def _numeric(v) -> bool:
    try:
        np.asarray(v, dtype=np.float64)
        return True
    except (TypeError, ValueError):
        return False
