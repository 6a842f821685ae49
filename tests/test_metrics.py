"""Each metric of :mod:`chained_env.metrics` on synthetic signals with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chained_env.metrics import (
    EPS_BASE,
    METRICS,
    RolloutMetrics,
    default_band,
    first_entry_time,
    settling_time,
    summarize,
)

DT = 1e-3
T_END = 10.0


def grid(dt=DT, t_end=T_END):
    n = int(round(t_end / dt))
    return np.arange(n + 1) * dt


def run(e, u=None, t=None, **kw):
    t = grid() if t is None else t
    u = np.zeros((e.shape[0] - 1, 2)) if u is None else u
    kw = {"u_max": (10.0, 10.0), "dt": t[1] - t[0], "T": 5.0, **kw}
    return summarize(t, e, u, **kw)


def test_default_band_is_dt_aware_with_physical_floor():
    np.testing.assert_allclose(default_band(1e-3), EPS_BASE)
    np.testing.assert_allclose(default_band(1e-2), EPS_BASE)
    np.testing.assert_allclose(default_band(5e-2), np.asarray(EPS_BASE) * 5)
    # A large declared bound raises the floor of e2 and e4 only.
    np.testing.assert_allclose(default_band(1e-2, (20.0, 50.0)), [1e-2, 0.2, 5e-2, 0.5])
    with pytest.raises(ValueError, match="dt"):
        default_band(0.0)


def test_settling_and_first_entry_on_boolean_sequences():
    t = np.arange(6.0)
    assert settling_time(t, np.array([0, 1, 0, 1, 1, 1], bool)) == 3.0  # after the last exit
    assert settling_time(t, np.ones(6, bool)) == 0.0
    assert settling_time(t, np.array([1, 1, 1, 1, 1, 0], bool)) == math.inf
    assert first_entry_time(t, np.array([0, 1, 0, 1, 1, 1], bool)) == 1.0
    assert first_entry_time(t, np.zeros(6, bool)) == math.inf


def test_exponential_decay_settles_when_it_enters_the_band():
    t = grid()
    e = np.zeros((t.size, 4))
    e[:, 0] = np.exp(-t)  # enters |e1| <= 0.01 at ln(100) = 4.605 s
    m = run(e)
    assert m.settling_time == pytest.approx(math.log(100), abs=DT)
    assert m.first_entry_time == m.settling_time
    assert m.settling_time_sigma1 == m.settling_time
    assert m.success and not m.terminated
    # IAE = int_0^10 e^-t = 1 - e^-10; ISE = (1 - e^-20)/2; ITAE = 1 - 11 e^-10.
    assert m.iae == pytest.approx(1 - math.exp(-10), rel=1e-6)
    assert m.ise == pytest.approx((1 - math.exp(-20)) / 2, rel=1e-6)
    assert m.itae == pytest.approx(1 - 11 * math.exp(-10), rel=1e-6)
    # RMS over t >= 5 of e^-t: sqrt(mean of e^-2t) on the samples.
    late = t >= 5
    assert m.rms_after_T == pytest.approx(math.sqrt(np.mean(np.exp(-2 * t[late]))), rel=1e-12)
    assert m.rms_after_T_e1 == pytest.approx(m.rms_after_T)
    assert m.rms_after_T_e2 == 0.0


def test_settling_later_than_T_is_not_success():
    t = grid()
    e = np.zeros((t.size, 4))
    e[:, 3] = 0.5 * np.exp(-(t - 4.0).clip(0))  # |e4| <= 0.1 from 4 + ln 5 = 5.609 s
    m = run(e)
    assert m.settling_time == pytest.approx(4 + math.log(5), abs=DT)
    assert not m.success
    assert m.settling_time_sigma1 == 0.0  # Sigma1 was always settled


def test_leaving_the_band_after_settling_counts_the_last_exit():
    t = grid()
    e = np.zeros((t.size, 4))
    e[(t >= 6.0) & (t < 7.0), 2] = 1.0  # a 1 s excursion of e3 after T
    m = run(e)
    assert m.first_entry_time == 0.0
    assert m.settling_time == pytest.approx(7.0, abs=DT)
    assert not m.success


def test_ending_outside_is_never_settled():
    t = grid()
    e = np.zeros((t.size, 4))
    e[-1, 1] = 1.0
    m = run(e)
    assert m.settling_time == math.inf and not m.success
    assert m.first_entry_time == 0.0


def test_terminated_episode_is_charged_to_the_horizon():
    t = grid(t_end=2.0)
    e = np.zeros((t.size, 4))
    e[-1, 0] = math.inf  # diverged at the end
    m = run(e, t=t, terminated=True, horizon=10.0, e_max=100.0)
    assert m.terminated and not m.success and m.settling_time == math.inf
    # Last sample clipped to e_max = 100, held from 2 s to 10 s; plus the last trapezoid.
    assert m.iae == pytest.approx(100 * 8.0 + 0.5 * 100 * DT, rel=1e-9)
    assert m.rms_after_T == pytest.approx(100.0)
    assert m.duration == pytest.approx(2.0)


def test_band_override_and_nan_is_outside():
    t = grid()
    e = np.full((t.size, 4), 0.02)
    assert run(e).settling_time == math.inf  # |e1| = 0.02 > 0.01
    assert run(e, eps=0.03).settling_time == 0.0
    e[-1, 0] = np.nan
    assert run(e, eps=0.03).settling_time == math.inf


def test_control_effort_peak_chattering_and_saturation():
    dt = 0.01
    t = grid(dt)
    n = t.size - 1
    u = np.zeros((n, 2))
    u[:, 0] = 3.0  # constant: effort 3*10, 9*10, no chattering
    u[:, 1] = np.where(np.arange(n) % 2 == 0, 10.0, -10.0)  # +-u_max alternating: |du| = 20 per step
    m = run(np.zeros((t.size, 4)), u, t)
    assert m.effort_l1_u1 == pytest.approx(30.0)
    assert m.effort_l2_u1 == pytest.approx(90.0)
    assert m.effort_l1_u2 == pytest.approx(100.0)
    assert m.effort_l2_u2 == pytest.approx(1000.0)
    assert m.peak_u1 == 3.0 and m.peak_u2 == 10.0
    assert m.chatter_u1 == 0.0 and m.chatter_u2 == pytest.approx(20.0)
    assert m.tv_rate_u1 == 0.0
    assert m.tv_rate_u2 == pytest.approx(20.0 * (n - 1) / 10.0)
    assert m.saturation_ratio == 1.0  # every step has u2 at its bound


def test_chattering_is_measured_after_T_and_saturation_ratio_counts_steps():
    dt = 0.01
    t = grid(dt)
    n = t.size - 1
    u = np.zeros((n, 2))
    k = np.arange(n)
    u[:, 0] = np.where(t[:-1] < 4.9, np.where(k % 2 == 0, 1.0, -1.0), 0.0)  # chatters before T only
    u[: n // 4, 1] = 10.0  # saturated during the first quarter
    m = run(np.zeros((t.size, 4)), u, t)
    assert m.chatter_u1 == 0.0
    assert m.tv_rate_u1 > 0
    assert m.saturation_ratio == pytest.approx(0.25, abs=1 / n)


def test_episode_return_and_the_metric_table_are_consistent():
    t = grid(0.1)
    r = -np.ones(t.size - 1) * 0.5
    m = run(np.zeros((t.size, 4)), t=t, rewards=r)
    assert m.episode_return == pytest.approx(-0.5 * (t.size - 1))
    assert math.isnan(run(np.zeros((t.size, 4)), t=t).episode_return)
    assert set(METRICS) == set(RolloutMetrics.__dataclass_fields__)
    assert set(m.as_dict()) == set(METRICS)


def test_shapes_are_checked():
    t = grid(0.1)
    with pytest.raises(ValueError, match="expected t"):
        summarize(t, np.zeros((t.size, 3)), np.zeros((t.size - 1, 2)), u_max=1.0, dt=0.1, T=5.0)
    with pytest.raises(ValueError, match="rewards"):
        summarize(t, np.zeros((t.size, 4)), np.zeros((t.size - 1, 2)), u_max=1.0, dt=0.1, T=5.0, rewards=[0.0])


def test_on_a_real_rollout_the_expert_settles_on_the_paper_case():
    """Integration: the explicit expert at the paper's dt = 1e-3 settles before T in the default band."""
    import gymnasium as gym

    import chained_env  # noqa: F401
    from baselines import FixedTimeExpert

    env = gym.make("ChainedTrackingPaper-v0", horizon=7.0)
    pol = FixedTimeExpert.for_env(env)
    obs, info = env.reset(seed=0)
    ts, es, us, rs = [info["t"]], [info["e"]], [], []
    done = False
    while not done:
        a, _ = pol.predict(obs)
        obs, r, term, trunc, info = env.step(a)
        ts.append(info["t"]), es.append(info["e"]), us.append(info["u"]), rs.append(r)
        done = term or trunc
    m = summarize(
        np.array(ts), np.array(es), np.array(us), u_max=env.unwrapped.u_max, dt=env.unwrapped.dt, T=pol.T, rewards=rs
    )
    assert m.success, m
    assert m.settling_time_sigma1 < pol.Ts
    assert m.peak_u1 > 1e3  # the explicit law's large initial control (SPEC section 5)
