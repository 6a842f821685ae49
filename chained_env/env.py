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

from .core import (
    OBS_INDEX, OBS_NAMES, POST_END_WARNING, RESET_OPTIONS, check_action, make_core, observation_bounds, observe,
    post_end_outputs, step_cost,
)
from .params import PRESETS, EnvParams

__all__ = ["ChainedTrackingEnv", "OBS_NAMES", "OBS_INDEX", "RESET_OPTIONS", "observation_bounds", "observe", "step_cost"]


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
    non-finite action or one of the wrong shape raises ``ValueError``. Any real dtype works, with
    the same numbers on both backends; complex, bool, string and object actions raise ``TypeError``.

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
    - After the end, without ``reset()``: the env does not advance; each ``step`` returns the
      terminal observation, flags and info again (``u = 0``) with reward -1 (cost 1) and warns once
      (:func:`chained_env.core.post_end_outputs`). ``step`` before ``reset`` raises ``ResetNeeded``.

    ## Info

    On reset and every step: ``t`` (s), ``x``, ``x_ref``, ``e`` (after the step, float64),
    ``u`` (the physical control applied during the step; zeros on reset), ``d`` (the disturbance
    at the step's start), ``termination_reason`` (a str: ``""`` unless terminated).

    ## Arguments

    Every field of :class:`chained_env.EnvParams` is a keyword (unknown ones raise ``TypeError``,
    invalid values ``ValueError``), plus ``render_mode``, ``preset`` and ``backend`` (``"auto"``:
    the numba-compiled step when numba is installed, ``"numba"`` or ``"numpy"``; bitwise the same numbers).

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

    def __init__(self, render_mode: str | None = None, preset: str = "default", backend: str = "auto", **kwargs: Any):
        if preset not in PRESETS:
            raise ValueError(f"`preset` must be one of {sorted(PRESETS)}, got {preset!r}")
        self.params = EnvParams.from_kwargs(**{**PRESETS[preset], **kwargs})
        p = self.params
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"`render_mode` must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        fps = min(1.0 / p.dt, 50.0)
        self.metadata = {**self.metadata, "render_fps": int(round(fps)) if abs(fps - round(fps)) < 1e-9 else fps}

        self._core = core = make_core(p, (), backend)
        self.reference = core.reference
        self.disturbance_bounds = core.disturbance_bounds
        self.dt = p.dt
        self.u_max = core.u_max
        self.n_steps = core.n_steps
        self.observation_space = spaces.Box(core.obs_low, core.obs_high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._started = False
        self._live = False  # reset and not ended: step() advances (the one flag the hot path reads)
        self._final = None  # (obs, terminated, truncated, info) of the step that ended the episode
        self._warned_post_end = False
        self._renderer = None

    # -- Gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._core.reset_rows(None, self.np_random, options)
        self._started = self._live = True
        self._final = None
        obs, info = self._core.observe(self.np_random)  # (with u = 0, d now, termination_reason "")
        self._trail_reset()
        return obs, info

    def step(self, action):
        if not self._live:
            return self._step_not_live(action)
        obs, reward, terminated, truncated, info = self._core.step(action, self.np_random)
        if terminated or truncated:
            self._live = False
            self._final = (obs.copy(), terminated, truncated, _copy_info(info))
        if self.render_mode is not None:
            self._trail_append(info)
            if self.render_mode == "human":
                self.render()
        return obs, reward, terminated, truncated, info

    def _step_not_live(self, action):
        """``step()`` before ``reset()`` (``ResetNeeded``) or after the episode ended: then the env
        does not advance (:func:`chained_env.core.post_end_outputs`: the terminal outputs again,
        reward -1), warning once per env. The action is still validated."""
        if not self._started:
            raise gym.error.ResetNeeded("Call reset() before step().")
        check_action(action, ())
        if not self._warned_post_end:
            self._warned_post_end = True
            gym.logger.warn(POST_END_WARNING)
        return post_end_outputs(self._final)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                'You can specify the render_mode at initialization, e.g. gym.make("ChainedTracking-v0", render_mode="rgb_array")'
            )
            return None
        if not self._started:
            raise gym.error.ResetNeeded("Call reset() before render().")
        from .rendering import Renderer  # lazy: pygame is imported on the renderer's first draw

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
        return float(self._core.k * self.params.dt)

    @property
    def state(self) -> np.ndarray:
        """A copy of the plant state ``x`` (float64); for rendering and diagnostics, not for policies."""
        return self._core.x.copy()

    # Trails for rendering live with the renderer. It is created at reset whenever a render mode is
    # set (that needs no pygame), so the trails start at x(0) even if render() is first called later.
    def _trail_reset(self):
        if self.render_mode is None:
            return
        if self._renderer is None:
            from .rendering import Renderer

            self._renderer = Renderer(self.render_mode, self.metadata["render_fps"])
        self._renderer.reset_trails(self.t, self.state, self.reference.state(self.t))
        if self.render_mode == "human":
            self.render()  # as in classic control: the window shows the initial state

    def _trail_append(self, info):
        if self._renderer is not None:
            self._renderer.append(info)


def _copy_info(info: dict[str, Any]) -> dict[str, Any]:
    """A copy of a step's ``info`` that the caller's edits of the returned one do not reach."""
    return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
