"""The paper's expert: settling times, defects, fixed-time property, policy protocol."""

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401
from baselines import FixedTimeExpert, settling_times
from baselines.fixed_time import phi, surface
from tests.helpers import batched_rollout, settle_time

# Bands at dt = 1e-3 (the explicit law chatters about 24*dt in e2 and 13*dt in e4, SPEC section 5).
DT = 1e-3
BAND = np.array([1e-3, 30 * DT, 10 * DT, 30 * DT])


def test_settling_times_formula():
    ts, t = settling_times(20, 10, 20, 10)
    assert ts == pytest.approx(2.5298, abs=1e-4) and t == pytest.approx(5.0596, abs=1e-4)
    ex = FixedTimeExpert()
    assert ex.Ts == ts and ex.T == t
    assert FixedTimeExpert(Ts=1.0).T == 2.0


def test_sig_never_uses_fractional_power_of_negative():
    s = surface(np.array([-3.0, 0.0, 2.0]), np.array([-1.0, 0.0, 4.0]), 20, 20)
    assert np.all(np.isfinite(s)) and s[1] == 0.0
    assert np.all(np.isfinite(phi(np.array([-5.0, 5.0]), np.array([1.0, -1.0]), 1.0, 20, 10, 20, 10)))


def test_surface_is_zero_on_the_sliding_manifold():
    # s(a, b) = 0  <=>  b = -sig((alpha1 a + beta1 sig(a)^3) / 2)^(1/2)
    a = np.linspace(-3, 3, 13)
    inner = (20 * a + 20 * np.sign(a) * np.abs(a) ** 3) / 2
    b = -np.sign(inner) * np.sqrt(np.abs(inner))
    np.testing.assert_allclose(surface(a, b, 20, 20), 0, atol=1e-12)


def _paper_run(options=None, **expert_kwargs):
    env = gym.make("ChainedTrackingPaper-v0")
    ex = FixedTimeExpert.for_env(env, **expert_kwargs)
    out = batched_rollout(ex, 1, preset="paper", options=options)
    return out, ex


def test_paper_scenario_corrected_settles_before_Ts_and_T():
    out, ex = _paper_run()
    t, e = out["t"], out["e"][0]
    assert not out["terminated"][0]
    s1 = settle_time(t, e[None, :, :2], BAND[:2])[0]
    s = settle_time(t, e[None], BAND)[0]
    assert s1 < ex.Ts, s1
    assert s < ex.T, s
    assert np.max(np.abs(out["u"][0, :, 0])) == pytest.approx(8.3e3, rel=0.01)  # SPEC section 5


def test_literal_law_sigma2_does_not_settle():
    out, ex = _paper_run(paper_literal=True)
    # The printed law blows up after the switch, near t = 3.2 s: defect 2 lets e3 oscillate through
    # negative values, where defect 3 destabilises s2.
    assert out["terminated"][0] and out["reason"][0] == "error_bound"
    k = np.flatnonzero(np.isfinite(out["e"][0, :, 0]))[-1]
    assert ex.Ts < out["t"][k] < ex.T


def test_defect2_alone_sigma2_keeps_oscillating():
    """With only the printed gain k2 = d2max (defect 2), e3 never settles (SPEC: amplitude ~0.9)."""
    out, ex = _paper_run(k2_scales_with_speed=False)
    t, e = out["t"], out["e"][0]
    late = t > ex.T
    assert not out["terminated"][0]
    assert np.max(np.abs(e[late, 2])) > 0.3 and np.max(np.abs(e[t > 9, 2])) > 0.3
    corrected, _ = _paper_run()
    assert np.max(np.abs(corrected["e"][0, late, 2])) < 0.02


def test_defect3_alone_diverges_when_e3_is_negative():
    """Unsigned powers in s2 coincide with the signed ones while e3, zeta4 > 0 (the paper's own start);
    from e3 < 0 the printed s2 alone diverges where the corrected law settles."""
    e0 = [0.0, 0.0, -0.5, 0.0]
    out, _ = _paper_run({"e0": e0}, signed_s2=False)
    assert out["terminated"][0] and out["reason"][0] == "error_bound"
    good, ex = _paper_run({"e0": e0})
    assert not good["terminated"][0] and settle_time(good["t"], good["e"], BAND)[0] < ex.T
    same, _ = _paper_run(signed_s2=False)  # the paper's start: no difference
    assert not same["terminated"][0]


def test_defect1_alone_still_settles_on_the_paper_case():
    out, ex = _paper_run(phi2_uses_e3=False)
    late = out["t"] > ex.T
    assert np.max(np.abs(out["e"][0, late, 2])) < 0.05  # the e2 gain only hurts where e3 is large


def test_u2_first_stage_is_a_parameter():
    obs = np.zeros(9)
    obs[4], obs[7], obs[8] = 3.0, 0.7, 1.0  # x2_ref, u2_ref, t < Ts
    assert FixedTimeExpert(u_max=1).control(obs[None])[0][0, 1] == pytest.approx(0.7)
    assert FixedTimeExpert(u_max=1, paper_literal=True).control(obs[None])[0][0, 1] == 1.0
    assert FixedTimeExpert(u_max=1, u2_first=-2.0).control(obs[None])[0][0, 1] == -2.0


def test_fixed_time_property_on_random_initial_errors():
    """>= 100 initial errors, norms log-uniform in [1e-2, 10], dt = 1e-3: all settle before T, none diverge.

    Disturbance phases are random too; controls are unsaturated (u_max = 1e6).
    """
    n = 100
    rng = np.random.default_rng(0)
    v = rng.normal(size=(n, 4))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    e0 = np.exp(rng.uniform(np.log(1e-2), np.log(10.0), n))[:, None] * v
    kw = dict(dt=DT, horizon=7.0, u_max=1e6, e_max=1e3)
    ex = FixedTimeExpert(u_max=1e6)
    out = batched_rollout(ex, n, seed=1, options={"e0": e0}, **kw)
    assert not out["terminated"].any()
    s = settle_time(out["t"], out["e"], BAND)
    assert np.all(s < ex.T), np.sort(s)[-5:]
    assert np.max(np.abs(out["u"])) < 1e6  # never saturated


def test_predict_protocol_single_and_batched():
    env = gym.make("ChainedTracking-v0")
    ex = FixedTimeExpert.for_env(env)
    assert ex.d1max == 1.0 and ex.d2max == 10.0 and tuple(ex.u_max) == (50.0, 2500.0)
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)])
    batched, state = ex.predict(obs)
    assert state is None and batched.shape == (5, 2) and batched.dtype == np.float64
    for i in range(5):
        np.testing.assert_array_equal(ex.predict(obs[i])[0], batched[i])
    assert np.all(np.abs(batched) <= 1)
    with pytest.raises(ValueError, match="observation must have shape"):
        ex.predict(np.zeros(4))


def test_evaluate_policy_scores_the_expert():
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make("ChainedTracking-v0"))
    ex = FixedTimeExpert.for_env(env)
    mean, std = evaluate_policy(ex, env, n_eval_episodes=2)
    assert -1000 < mean < -20  # 1000 steps, tracked: far above the termination penalty


@pytest.mark.parametrize("kwargs, match", [({"alpha1": 0}, "alpha1"), ({"d2max": -1}, "d2max"), ({"u_max": 0}, "u_max"),
                                           ({"u2_first": "ref"}, "u2_first"), ({"Ts": -1.0}, "Ts")])
def test_bad_expert_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FixedTimeExpert(**kwargs)


def test_exact_zeta4_option_uses_the_exact_e3_rate_and_settles():
    """Defect 5: with ``exact_zeta4`` the Σ2 loop is closed on e3' = x4 x2 - x4_ref x2_ref itself."""
    obs = np.array([0.0, 0.5, 0.2, 0.1, 3.0, 1.0, 2.0, 1.0, 4.0])  # e2 != 0, t > Ts
    ex, ex5 = FixedTimeExpert(u_max=1), FixedTimeExpert(u_max=1, exact_zeta4=True)
    u, u5 = ex.control(obs[None])[0][0], ex5.control(obs[None])[0][0]
    assert u[0] == u5[0] and u[1] != u5[1]
    obs[1] = 0.0  # with e2 = 0 and x2 = x2_ref the two coincide
    np.testing.assert_allclose(ex.control(obs[None])[0], ex5.control(obs[None])[0], rtol=1e-12)
    out, ex = _paper_run(exact_zeta4=True)
    assert not out["terminated"][0] and settle_time(out["t"], out["e"], BAND)[0] < ex.T
