"""ImplicitFixedTimeExpert: the scalar solves, the closed loop where the explicit law breaks, memory."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401  (registers the ids)
from baselines import FixedTimeExpert, ImplicitFixedTimeExpert
from baselines.dt_map import UNSATURATED, RowStack, random_initial_errors, rollout
from baselines.implicit import MEMORY_FIELDS, implicit_sign_target, solve_surface, surface_exact
from chained_env.disturbances import paper_disturbance, random_phase_disturbance
from chained_env.references import PaperReference

REF = PaperReference()
PAPER_E0 = (np.array([10.0, 1.0, 3.0, 1.0]) - REF.state(0.0))[None]


def implicit(dt, **kw):
    return ImplicitFixedTimeExpert(dt=dt, u_max=UNSATURATED, reference=REF, **kw)


# -- the two scalar problems ---------------------------------------------------------------------
def test_solve_surface_hits_target_over_many_decades():
    rng = np.random.default_rng(0)
    n = 20000
    A = rng.standard_normal(n) * 10 ** rng.uniform(-8, 6, n)
    rho = 10 ** rng.uniform(-5, -1, n)
    rho[::5] = 0.0
    sigma = rng.standard_normal(n) * 10 ** rng.uniform(-8, 5, n)
    sigma[::3] = 0.0
    b = solve_surface(A, rho, sigma, 20.0, 20.0)
    a = A + rho * b
    d = b - sigma
    g = b * np.abs(b) + d * np.abs(d) + 20.0 * a + 20.0 * a**3
    # Round-off scale: a = A + rho b is itself a difference when the root makes a small.
    scale = b * b + d * d + 20.0 * (np.abs(A) + np.abs(rho * b)) * (1.0 + 3.0 * a * a) + 1e-300
    assert np.all(np.isfinite(b))
    assert np.max(np.abs(g) / scale) < 1e-12
    # ... which is the surface equation s(A + rho b, b) = sigma, up to its own conditioning.
    s = surface_exact(a, b, 20.0, 20.0)
    assert np.median(np.abs(s - sigma) / (np.abs(sigma) + np.abs(b) + 1e-12)) < 1e-12


def test_implicit_sign_target_solves_the_implicit_euler_step():
    rng = np.random.default_rng(1)
    s = rng.standard_normal(5000) * 10 ** rng.uniform(-6, 8, 5000)
    K = 10 ** rng.uniform(0, 8, 5000)
    for dt in (1e-4, 1e-2, 1e-1):
        sigma = implicit_sign_target(s, K, dt, 10.0, 10.0)
        inside = np.abs(s) <= 2 * K * dt
        assert np.all(sigma[inside] == 0.0)
        y = np.abs(sigma[~inside])
        assert np.all(np.sign(sigma[~inside]) == np.sign(s[~inside]))
        res = y + dt * np.sqrt(10 * y + 10 * y**3) - (np.abs(s[~inside]) - 2 * K[~inside] * dt)
        assert np.max(np.abs(res) / np.abs(s[~inside])) < 1e-12


# -- closed loop ---------------------------------------------------------------------------------
def test_converges_at_dt_2e2_where_the_explicit_law_diverges():
    dt, T = 2e-2, implicit(2e-2).T
    pols = RowStack([FixedTimeExpert(u_max=UNSATURATED), implicit(dt)])
    r = rollout(pols, np.repeat(PAPER_E0, 2, axis=0), dt, 8.0, paper_disturbance(), REF, t_res=T)
    assert r.diverged[0]  # explicit
    assert not r.diverged[1] and not r.any_nan[1]
    assert r.t_settle1[1] <= implicit(dt).Ts
    assert r.t_settle[1] <= T  # all four bands, before T, kept to the end
    assert np.all(r.residual[1] < [1e-3, 1e-2, 2e-2, 2e-2])


def test_chattering_index_below_one_percent_of_the_explicit_law_at_dt_1e3():
    # Steady state after T on the paper reference and disturbance: start both laws on the
    # reference shortly before T (the full paper scenario is in the benchmark) and measure over 0.3 s.
    dt, T = 1e-3, implicit(1e-3).T
    pols = RowStack([FixedTimeExpert(u_max=UNSATURATED), implicit(dt)])
    e0 = np.full((2, 4), 1e-3)
    r = rollout(pols, e0, dt, 0.5, paper_disturbance(), REF, t_res=T, t0=T - 0.2)
    assert np.all(r.chatter[0] > 1.0)  # the explicit law does chatter here
    ratio = r.chatter[1] / r.chatter[0]
    assert np.all(ratio <= 0.01), ratio


def test_estimate_removes_the_sigma2_offset_at_dt_1e2():
    dt = 1e-2
    T = implicit(dt).T
    pols = RowStack([implicit(dt), implicit(dt, estimate=False)])
    r = rollout(pols, np.repeat(PAPER_E0, 2, axis=0), dt, 7.0, paper_disturbance(), REF, t_res=T)
    assert r.residual[1, 2] > 0.05  # without it, e3 keeps an offset absorbing d2 x2_ref
    assert r.residual[0, 2] < 0.05 / 10


def test_large_random_initial_errors_at_dt_5e2_do_not_diverge():
    rng = np.random.default_rng(3)
    n = 24
    e0 = random_initial_errors(rng, n, 1e-2, 1e3)
    dist = random_phase_disturbance().realize(rng, (n,))
    r = rollout(implicit(5e-2), e0, 5e-2, 6.0, dist, REF, t_res=5.06)
    assert not r.diverged.any() and not r.any_nan.any()
    assert np.all(r.t_settle1 <= implicit(5e-2).Ts)


def test_saturation_aware_output_and_memory():
    pol = ImplicitFixedTimeExpert(dt=1e-2, u_max=(5.0, 7.0), reference=REF)
    obs = np.zeros((3, 9))
    obs[:, :4] = [[10.0, 5.0, -3.0, 2.0], [-1.0, 0.0, 0.0, 0.0], [1e-3, 0.0, 0.0, 0.0]]
    obs[:, 4], obs[:, 6], obs[:, 7], obs[:, 8] = 2.0, 2.0, 1.0, [3.0, 3.0, 0.0]
    u, state = pol.control(obs, None, None)
    assert np.all(np.abs(u) <= [5.0, 7.0])
    assert np.array_equal(state[:, 3:5], u)
    assert np.array_equal(state[:, 0], np.ones(3))


# -- the policy protocol -------------------------------------------------------------------------
def _trajectory_obs(n, steps, dt, seed):
    """Observations of n closed loops (explicit expert, different start times), float32 like the env's."""
    rng = np.random.default_rng(seed)
    e0 = random_initial_errors(rng, n, 1e-2, 10.0)
    dist = random_phase_disturbance().realize(rng, (n,))
    r = rollout(FixedTimeExpert(u_max=UNSATURATED), e0, dt, steps * dt, dist, REF, record=True)
    t = r.t[:, None] + np.arange(n) * 0.7  # rows at different times, some on each side of Ts
    x2r, x4r = REF.state(t)[..., 1], REF.state(t)[..., 3]
    u1r, u2r = REF.control(t)[..., 0], REF.control(t)[..., 1]
    obs = np.concatenate([r.e, np.stack([x2r, x4r, u1r, u2r, t], axis=-1)], axis=-1)
    return obs.astype(np.float32)


@pytest.mark.parametrize("estimate", [True, False])
def test_batched_and_single_predictions_agree_exactly_with_memory(estimate):
    n, steps = 5, 40
    obs = _trajectory_obs(n, steps, 1e-2, seed=4)
    pol = ImplicitFixedTimeExpert(dt=1e-2, u_max=(50.0, 2500.0), reference=REF, estimate=estimate)
    starts = np.zeros((steps, n), dtype=bool)
    starts[0] = True
    starts[17, 1] = starts[25, 3] = True  # episode boundaries at different steps
    state_b, states_s = None, [None] * n
    for k in range(steps):
        a_b, state_b = pol.predict(obs[k], state=state_b, episode_start=starts[k])
        for i in range(n):
            a_s, states_s[i] = pol.predict(obs[k, i], state=states_s[i], episode_start=starts[k, i : i + 1])
            assert np.array_equal(a_s, a_b[i]), (k, i)
            if estimate:
                assert np.array_equal(states_s[i][0], state_b[i])
            else:
                assert states_s[i] is None and state_b is None


def test_episode_start_resets_the_memory():
    obs = _trajectory_obs(2, 20, 1e-2, seed=5)
    pol = implicit(1e-2)
    state = None
    for k in range(10):
        _, state = pol.control(obs[k].astype(np.float64), state, None)
    fresh, _ = pol.control(obs[10].astype(np.float64), None, None)
    reset, new = pol.control(obs[10].astype(np.float64), state, np.array([True, False]))
    kept, _ = pol.control(obs[10].astype(np.float64), state, None)
    assert np.array_equal(reset[0], fresh[0]) and np.array_equal(reset[1], kept[1])
    assert not np.array_equal(kept[0], fresh[0])
    assert new.shape == (2, len(MEMORY_FIELDS))


def test_for_env_reads_the_declared_facts_and_drives_the_env():
    env = gym.make("ChainedTracking-v0", dt=2e-2, horizon=6.0)
    pol = ImplicitFixedTimeExpert.for_env(env)
    base = env.unwrapped
    assert pol.dt == 2e-2 and pol.reference is base.reference
    assert np.array_equal(pol.u_max, base.u_max)
    assert (pol.d1max, pol.d2max) == tuple(base.disturbance_bounds)
    obs, info = env.reset(seed=0)
    state, start, done = None, np.ones(1, dtype=bool), False
    while not done:
        action, state = pol.predict(obs, state=state, episode_start=start)
        start = np.zeros(1, dtype=bool)
        obs, _, terminated, truncated, info = env.step(action)
        assert not terminated
        done = truncated
    assert np.all(np.abs(info["e"]) < [1e-2, 5e-2, 5e-2, 0.1])


def test_invalid_arguments_raise_value_errors_naming_them():
    with pytest.raises(ValueError, match="dt"):
        ImplicitFixedTimeExpert(dt=0.0)
    with pytest.raises(ValueError, match="alpha2"):
        ImplicitFixedTimeExpert(alpha2=-1.0)
    with pytest.raises(ValueError, match="d2max"):
        ImplicitFixedTimeExpert(d2max=float("nan"))
    with pytest.raises(ValueError, match="reference"):
        ImplicitFixedTimeExpert(reference="paper")
    with pytest.raises(ValueError, match="state"):
        ImplicitFixedTimeExpert().predict(np.zeros((2, 9)), state=np.zeros((3, len(MEMORY_FIELDS))))
