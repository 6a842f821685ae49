"""Classical comparison controllers: tracking without disturbance, protocol, options, validation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401  (registers the ids)
from baselines import BacksteppingController, PDController, SlidingModeController, TerminalSlidingModeController
from baselines.dt_map import UNSATURATED, RowStack, rollout
from chained_env.disturbances import ZeroDisturbance, paper_disturbance
from chained_env.references import PaperReference

REF = PaperReference()
PAPER_E0 = (np.array([10.0, 1.0, 3.0, 1.0]) - REF.state(0.0))[None]
CLASSES = [PDController, BacksteppingController, SlidingModeController, TerminalSlidingModeController]
BANDS = np.array([1e-2, 5e-2, 5e-2, 0.1])


def test_each_tracks_the_paper_reference_without_disturbance():
    env = gym.make("ChainedTrackingPaper-v0", disturbance="zero")
    pols = RowStack([cls.for_env(env, u_max=UNSATURATED) for cls in CLASSES])
    r = rollout(pols, np.repeat(PAPER_E0, len(CLASSES), axis=0), 2e-3, 6.0, ZeroDisturbance(), REF, t_res=5.0)
    for i, cls in enumerate(CLASSES):
        assert not r.diverged[i], cls.__name__
        assert np.all(r.residual[i] < BANDS), (cls.__name__, r.residual[i])  # inside every band over [5, 6] s
        assert r.t_settle[i] < 5.0, cls.__name__


def test_each_stays_bounded_with_the_paper_disturbance_at_dt_1e2():
    pols = RowStack([cls(u_max=UNSATURATED) for cls in CLASSES])
    r = rollout(pols, np.repeat(PAPER_E0, len(CLASSES), axis=0), 1e-2, 8.0, paper_disturbance(), REF, t_res=5.06)
    for i, cls in enumerate(CLASSES):
        assert not r.diverged[i], cls.__name__
        assert np.all(r.residual[i] < [0.02, 0.3, 0.5, 0.5]), (cls.__name__, r.residual[i])


def _random_obs(n, seed):
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, 8.0, n)
    t[:2] = [0.0, PDController().t_switch]
    x_ref, u_ref = REF.state(t), REF.control(t)
    e = rng.standard_normal((n, 4)) * 10 ** rng.uniform(-3, 1.5, (n, 1))
    obs = np.concatenate([e, x_ref[:, [1, 3]], u_ref, t[:, None]], axis=-1)
    return obs.astype(np.float32)


@pytest.mark.parametrize(
    "pol",
    [
        PDController(),
        BacksteppingController(t_switch=0.0),
        SlidingModeController(phi1=0.5, phi2=5.0),
        SlidingModeController(),
        TerminalSlidingModeController(),
        TerminalSlidingModeController(phi1=0.1, phi2=1.0),
    ],
    ids=["pd", "backstepping", "smc_bl", "smc", "ntsmc", "ntsmc_bl"],
)
def test_batched_and_single_predictions_agree_exactly(pol):
    obs = _random_obs(64, seed=2)
    a_b, s_b = pol.predict(obs)
    assert s_b is None and a_b.shape == (64, 2)
    for i in range(obs.shape[0]):
        a_s, s_s = pol.predict(obs[i], state=None, episode_start=np.array([i % 2 == 0]))
        assert s_s is None
        assert np.array_equal(a_s, a_b[i]), i


def test_boundary_layer_removes_the_sampled_chattering():
    pols = RowStack(
        [SlidingModeController(u_max=UNSATURATED), SlidingModeController(phi1=0.5, phi2=5.0, u_max=UNSATURATED)]
    )
    r = rollout(pols, np.repeat(PAPER_E0, 2, axis=0), 1e-2, 7.0, paper_disturbance(), REF, t_res=5.06)
    assert np.all(r.chatter[1] < r.chatter[0] / 10)


def test_pd_law_as_documented():
    pol = PDController(kp1=4.0, kd1=3.0, kp2=9.0, kd2=2.0, t_switch=1.0)
    obs = np.array([[0.5, -0.2, 0.3, 0.1, 2.0, 0.7, 1.5, 0.25, 2.0], [0.5, -0.2, 0.3, 0.1, 2.0, 0.7, 1.5, 0.25, 0.5]])
    u, _ = pol.control(obs)
    zeta4 = 0.1 * 2.0
    assert np.isclose(u[0, 0], 1.5 - 4.0 * 0.5 - 3.0 * -0.2)
    assert np.isclose(u[0, 1], 0.25 - 0.1 * 1.5 / 2.0 + (-9.0 * 0.3 - 2.0 * zeta4) / 2.0)
    assert u[1, 1] == 0.25  # before t_switch: u2 = u2_ref


def test_sliding_mode_for_env_takes_the_declared_bounds():
    env = gym.make("ChainedTracking-v0")
    for cls in (SlidingModeController, TerminalSlidingModeController):
        pol = cls.for_env(env)
        assert (pol.d1max, pol.d2max) == tuple(env.unwrapped.disturbance_bounds)
        assert np.array_equal(pol.u_max, env.unwrapped.u_max)


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: PDController(kp1=0.0), "kp1"),
        (lambda: BacksteppingController(c3=-1.0), "c3"),
        (lambda: BacksteppingController(x2_min_ratio=2.0), "x2_min_ratio"),
        (lambda: SlidingModeController(phi2=-0.1), "phi2"),
        (lambda: SlidingModeController(t_switch=float("nan")), "t_switch"),
        (lambda: TerminalSlidingModeController(p=4, q=3), "p"),
        (lambda: TerminalSlidingModeController(gamma1=0.0), "gamma1"),
    ],
)
def test_invalid_gains_raise_value_errors_naming_them(make, name):
    with pytest.raises(ValueError, match=name):
        make()
