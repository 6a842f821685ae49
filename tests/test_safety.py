"""The safety net for learned actions (baselines.safety, train.policies.load_policy(safety=...))."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import chained_env  # noqa: F401
from baselines import ImplicitFixedTimeExpert, SafetyFilter, TrainingRegion

ROOT = Path(__file__).resolve().parents[1]
RESIDUAL = ROOT / "models" / "sac_residual_s0"
FAST = {"fallback_kwargs": {"backend": "numpy"}}  # no numba compile in the tests (bitwise the same actions)


@pytest.fixture(scope="module", autouse=True)
def numpy_backend():
    """numpy for the env and the experts in this module: no numba compile (bitwise the same results)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CHAINED_ENV_BACKEND", "numpy")
        yield


@pytest.fixture(scope="module")
def env(numpy_backend):
    e = gym.make("ChainedTracking-v0")
    yield e
    e.close()


@pytest.fixture(scope="module")
def net(env):
    return SafetyFilter.for_env(env, TrainingRegion.from_env(env), **FAST)


def _expert_action(env, obs, start=True):
    a, _ = ImplicitFixedTimeExpert.for_env(env, backend="numpy").predict(obs, None, np.array([start]))
    return a


def test_nominal_start_is_not_touched(env, net):
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        a = np.array([0.01, -0.02])
        out, state = net.certify_action(obs, a)
        assert not net.last_info["intervened"][0]
        np.testing.assert_array_equal(out, a)
        assert state.shape == (1, len(net.fallback.memory_fields) + 1) and state[0, -1] == 0


def test_out_of_region_start_falls_back_and_latches(env, net):
    obs, _ = env.reset(seed=0, options={"e0": [1.5, 0.0, -0.5, 0.2]})  # |e0| > 0.5: outside training
    a = np.array([0.01, -0.001])
    out, state = net.certify_action(obs, a, None, np.array([True]))
    assert net.last_info["region"][0] and net.last_info["intervened"][0]
    np.testing.assert_array_equal(out, _expert_action(env, obs))
    # Latched: the next step (in region by the start test, which only applies at a start) still falls back.
    obs2, *_ = env.step(out)
    _, state = net.certify_action(obs2, a, state, np.array([False]))
    assert net.last_info["intervened"][0] and not net.last_info["region"][0] and state[0, -1] == 1
    # A new episode clears the latch.
    obs3, _ = env.reset(seed=1)
    net.certify_action(obs3, a, state, np.array([True]))
    assert not net.last_info["intervened"][0]


def test_other_reference_and_other_env_facts_are_out_of_region(env):
    region = TrainingRegion.from_env(env)
    other = gym.make("ChainedTracking-v0", reference="bounded")
    obs, _ = other.reset(seed=0)
    net = SafetyFilter.for_env(other, region, **FAST)
    assert net.facts_ok  # same declared facts, but the reference features differ
    net.certify_action(obs, np.zeros(2))
    assert net.last_info["region"][0]
    fast = gym.make("ChainedTracking-v0", dt=2e-2)
    net = SafetyFilter.for_env(fast, region, **FAST)
    assert net.facts_mismatch == ["dt"] and not net.facts_ok
    obs, _ = fast.reset(seed=0)
    net.certify_action(obs, np.zeros(2))
    assert net.last_info["region"][0]


def test_predicted_bound_trigger(env, net):
    obs, _ = env.reset(seed=3)
    obs = obs.copy()
    obs[1] = 1.95  # e2 near the trusted bound (4 x 0.5 = 2), mid-episode
    mid = np.array([False])
    u_max = np.asarray(env.unwrapped.u_max)
    # The prediction is the expert's sampled model: e2+ = e2 + u1 dt - R2 (no disturbance).
    e_next = net.predict_errors(obs[None].astype(np.float64), np.array([[u_max[0], 0.0]]))
    assert e_next[0, 1] == pytest.approx(1.95 + u_max[0] * 0.01 - (env.unwrapped.reference.state(0.01)[1] - obs[4]), abs=1e-4)
    out, state = net.certify_action(obs, np.array([1.0, 0.0]), None, mid)  # pushes e2 past 2
    assert net.last_info["predicted"][0] and not net.last_info["region"][0] and state[0, -1] == 1
    np.testing.assert_array_equal(out, _expert_action(env, obs, start=False))
    out, _ = net.certify_action(obs, np.array([-0.2, 0.0]), None, mid)  # pulls e2 back: allowed
    assert not net.last_info["intervened"][0]
    np.testing.assert_array_equal(out, [-0.2, 0.0])
    # From the expert's Ts on, the trusted bound is the success band: a push that takes e2 from
    # inside the band (0.05) out of it is refused even though it is tiny against the early bound.
    late = obs.copy()
    late[:4], late[8] = 0.0, np.float32(net.t_late + 0.01)  # on target: the expert would stay
    late[4:8] = [*np.asarray(env.unwrapped.reference.state(float(late[8])))[[1, 3]],
                 *np.asarray(env.unwrapped.reference.control(float(late[8])))]
    net.certify_action(late, np.array([0.25, 0.0]), None, mid)  # u1 = 12.5: e2+ = (u1 - u1_ref) dt ~ 0.1
    assert net.last_info["predicted"][0] and not net.last_info["region"][0]
    early = late.copy()
    early[8] = np.float32(1.0)
    early[4:8] = [*np.asarray(env.unwrapped.reference.state(1.0))[[1, 3]], *np.asarray(env.unwrapped.reference.control(1.0))]
    net.certify_action(early, np.array([0.25, 0.0]), None, mid)
    assert not net.last_info["intervened"][0]
    # Breaking the bound's definition must show: a huge trusted bound lets the push through.
    loose = SafetyFilter.for_env(env, TrainingRegion.from_env(env), e_trust=50.0, **FAST)
    loose.certify_action(obs, np.array([1.0, 0.0]), None, mid)
    assert not loose.last_info["intervened"][0]


def test_batched_equals_row_by_row(env, net):
    rng = np.random.default_rng(0)
    obs = []
    for seed in range(6):
        o, _ = env.reset(seed=seed, options={"e0": rng.normal(0, 0.6, 4)})  # some in, some out of region
        obs.append(o)
    obs = np.array(obs)
    obs[2, 1] = 1.95
    acts = rng.uniform(-0.05, 0.05, (6, 2))
    acts[3] = [0.0, 1.0]  # a predicted-bound violation
    starts = np.array([True, True, False, False, True, False])
    out_b, st_b = net.certify_action(obs, acts, None, starts)
    info_b = {k: v.copy() for k, v in net.last_info.items()}
    assert info_b["intervened"].any() and not info_b["intervened"].all()
    out_b2, st_b2 = net.certify_action(obs, acts[::-1], st_b, np.zeros(6, bool))
    for i in range(6):
        o1, s1 = net.certify_action(obs[i], acts[i], None, starts[i : i + 1])
        assert net.last_info["intervened"][0] == info_b["intervened"][i]
        np.testing.assert_array_equal(o1, out_b[i])
        np.testing.assert_array_equal(s1[0], st_b[i])
        o2, s2 = net.certify_action(obs[i], acts[::-1][i], s1, np.zeros(1, bool))
        np.testing.assert_array_equal(o2, out_b2[i])
        np.testing.assert_array_equal(s2[0], st_b2[i])


def test_statistics(env):
    net = SafetyFilter.for_env(env, TrainingRegion.from_env(env), **FAST)
    obs = np.array([env.reset(seed=s, options={"e0": [0.1 * (s + 1), 0, 0, 0]})[0] for s in range(8)])
    net.certify_action(obs, np.zeros((8, 2)))  # |e0| = 0.1 .. 0.8: rows 5.. (> 0.525) out
    assert net.stats == {"steps": 8, "interventions": 3, "handover": 0, "replaced": 3, "region": 3, "predicted": 0}
    assert net.intervention_rate == pytest.approx(3 / 8)
    np.testing.assert_allclose(net.episode_rates([1] * 8), [0] * 5 + [1] * 3)


def test_replaced_steps_in_the_designed_handover_are_not_interventions(env):
    """Rows the policy marks as its designed hand-over (``handover``) change no action; a replaced
    step there counts as hand-over, not as an intervention."""
    net = SafetyFilter.for_env(env, TrainingRegion.from_env(env), **FAST)
    obs = np.array([env.reset(seed=s, options={"e0": [0.1 * (s + 1), 0, 0, 0]})[0] for s in range(8)])
    out_plain, _ = net.certify_action(obs, np.zeros((8, 2)))
    handover = np.array([False, True, False, False, False, False, True, True])  # rows 5..7 are replaced
    out, _ = net.certify_action(obs, np.zeros((8, 2)), None, None, handover)
    np.testing.assert_array_equal(out, out_plain)
    assert net.stats["interventions"] == 3 + 1 and net.stats["replaced"] == 3 + 3  # row 5 only, the second time
    assert net.stats["handover"] == 3
    np.testing.assert_allclose(net.episode_rates([1] * 8), [0] * 5 + [1, 0, 0])  # history of the last episode
    np.testing.assert_allclose(net.episode_handover_rates([1] * 8), handover.astype(float))
    assert net.handover_rate == pytest.approx(3 / 16)


def test_bad_options(env):
    region = TrainingRegion.from_env(env)
    with pytest.raises(ValueError, match="e_trust"):
        SafetyFilter.for_env(env, region, e_trust=-1.0)
    with pytest.raises(ValueError, match="rel_slack"):
        SafetyFilter.for_env(env, region, rel_slack=float("nan"))
    with pytest.raises(TypeError, match="fallback"):
        SafetyFilter(object(), region)
    net = SafetyFilter.for_env(env, region, **FAST)
    with pytest.raises(ValueError, match="state"):
        net.certify_action(np.zeros((2, 9)), np.zeros((2, 2)), np.zeros((3, 2)))


@pytest.mark.skipif(not RESIDUAL.exists(), reason="no shipped residual model")
def test_load_policy_net_on_by_default_and_off_with_none(env):
    from train.policies import evaluate_control, load_policy

    on = load_policy(RESIDUAL, env)
    off = load_policy(RESIDUAL, env, safety=None)
    assert isinstance(on.safety, SafetyFilter) and off.safety is None
    obs, _ = env.reset(seed=2000)
    start = np.array([True])
    a_on, s_on = on.predict(obs, None, start)
    a_off, s_off = off.predict(obs, None, start)
    np.testing.assert_array_equal(a_on, a_off)  # nominal start: no intervention
    assert isinstance(s_on, tuple) and isinstance(s_off, np.ndarray)
    np.testing.assert_array_equal(s_on[0], s_off)  # the base expert's memory is the same
    # Out of the training range, the net hands over to the default implicit expert.
    obs, _ = env.reset(seed=2000, options={"e0": [2.0, -1.0, 1.0, 0.5]})
    a_on, _ = on.predict(obs, None, start)
    np.testing.assert_array_equal(a_on, _expert_action(env, obs))
    assert not np.array_equal(a_on, off.predict(obs, None, start)[0])
    # Options through a dict; the intervention rate in the evaluation rows.
    strict = load_policy(RESIDUAL, env, safety={"e0_tol": 0.0})
    assert strict.safety.e0_tol == 0.0
    rows = evaluate_control(on, [2000, 2001], env_kwargs={"horizon": 0.3, "e0_norm": (0.01, 2.0)})
    assert all(0.0 <= r["intervention_rate"] <= 1.0 for r in rows)
    assert "intervention_rate" not in evaluate_control(off, [2000], env_kwargs={"horizon": 0.3})[0]
    with pytest.raises(TypeError, match="safety"):
        load_policy(RESIDUAL, env, safety="on")


@pytest.mark.skipif(not RESIDUAL.exists(), reason="no shipped residual model")
@pytest.mark.parametrize("kwargs", [{"dt": 2e-2}, {"reference": "bounded"}, {"u_max": (10.0, 500.0)}],
                         ids=["other-dt", "other-reference", "other-u_max"])
def test_out_of_region_env_is_exactly_the_expert(kwargs):
    """Where the env is out of the training region from the first step, the net *is* the default
    implicit expert: the same episodes, bit for bit (so the suite's scenarios with another dt,
    u_max, noise or reference need no separate measurement of the target)."""
    from train.policies import evaluate_control, load_policy

    env = gym.make("ChainedTracking-v0", **kwargs)
    kw = {**kwargs, "horizon": 0.4, "e0_norm": (0.01, 2.0)}
    net = evaluate_control(load_policy(RESIDUAL, env), [2000, 2001, 2002], env_kwargs=kw)
    expert = evaluate_control(ImplicitFixedTimeExpert.for_env(env), [2000, 2001, 2002], env_kwargs=kw)
    assert all(r["intervention_rate"] == 1.0 and r["handover_rate"] == 0.0 for r in net)  # horizon < Ts
    for a, b in zip(net, expert):
        np.testing.assert_equal({k: v for k, v in a.items() if k not in ("intervention_rate", "handover_rate")}, b)


@pytest.mark.skipif(not RESIDUAL.exists(), reason="no shipped residual model")
def test_a_residual_in_its_region_has_no_interventions_and_its_handover_apart(env):
    """A gated residual that never leaves its region (nominal test seeds it settles on) has 0
    interventions; its designed hand-over to the expert from ``t_off`` (the expert's Ts) is reported
    apart, as the share of the steps from ``t_off`` on. The net latches at Ts on seed 1001 and
    replaces the residual's own base expert by the default one from then on: before the split
    that episode counted 75% of its steps as interventions."""
    from train.policies import evaluate_control, load_policy

    policy = load_policy(RESIDUAL, env)
    rows = evaluate_control(policy, [1000, 1001])
    t_off = policy.residual["t_off"]
    steps = round(env.unwrapped.params.horizon / env.unwrapped.params.dt)
    share = np.mean(np.arange(steps) * env.unwrapped.params.dt >= t_off - 1e-6)
    for r in rows:
        assert r["success"] and r["intervention_rate"] == 0.0
        assert r["handover_rate"] == pytest.approx(share, abs=2 / steps)
    assert policy.safety.stats["interventions"] == 0
    assert policy.safety.stats["replaced"] > 0  # the latch at Ts: replaced steps, all in the hand-over
    assert policy.safety.stats["replaced"] <= policy.safety.stats["handover"]


def test_compiled_prediction_check_equals_the_numpy_one(env):
    """The numba pass of ``predicted_violation`` (one compiled loop over the rows) gives the numpy
    passes' booleans, row for row: near the bound, saturated, early and late, and with NaN."""
    pytest.importorskip("numba")
    region = TrainingRegion.from_env(env)
    fast = SafetyFilter.for_env(env, region, fallback_kwargs={"backend": "numba"})
    slow = SafetyFilter.for_env(env, region, **FAST)
    assert fast.fallback.backend == "numba" and slow.fallback.backend == "numpy"
    rng = np.random.default_rng(3)
    obs0, _ = env.reset(seed=0)
    n = 400
    obs = np.repeat(np.asarray(obs0, np.float64)[None], n, axis=0)
    obs[:, :4] = rng.normal(0, 1, (n, 4)) * rng.choice([1e-4, 1e-2, 0.3, 3.0], (n, 1))
    obs[:, 8] = rng.choice([0.0, 1.0, fast.t_late - 1e-12, fast.t_late + 0.5], n)
    u_max = fast.u_max
    u_x = rng.normal(0, 1, (n, 2)) * u_max * 0.3
    u_l = u_x + rng.normal(0, 1, (n, 2)) * u_max * rng.choice([0.0, 1e-3, 0.1, 2.0], (n, 1))
    u_l[:5] = np.nan
    u_x[5:8] = np.nan
    obs[8:10, 1] = np.nan
    for t in (None, 0.0, 1.0, 2.53, 7.31):  # rows at different times, and all at one (one period row)
        o = obs.copy()
        if t is not None:
            o[:, 8] = np.float32(t)
        got, want = fast.predicted_violation(o, u_l, u_x), slow.predicted_violation(o, u_l, u_x)
        np.testing.assert_array_equal(got, want)
        assert got.any() and not got.all()
    assert got[:10].all()  # NaN counts as a violation


def _out_of_region_by_the_formula(net, obs, starts):
    """The region check written out as the module docstring states it (every row on its own: the
    reference evaluated at each row's time), the reference for ``SafetyFilter.out_of_region``."""
    reg = net.region
    obs = np.asarray(obs, dtype=np.float64)
    radius = np.linalg.norm(obs[:, :4] / reg.e0_scale, axis=-1)
    out = starts & (radius > reg.e0_norm_max * (1.0 + net.e0_tol))
    t = obs[:, 8]
    out |= (t < -reg.dt) | (t > reg.horizon + reg.dt) | ~np.all(np.isfinite(obs[:, :9]), axis=-1)
    for i, ti in enumerate(np.clip(t, 0.0, reg.horizon)):
        xr, ur = reg.reference.state(np.array([ti]))[0], reg.reference.control(np.array([ti]))[0]
        want = np.array([xr[1], xr[3], ur[0], ur[1]])
        tol = net.ref_tol * (reg.ref_envelope + 1.0) + 1e-6 * np.abs(want)
        out[i] |= bool(np.any(np.abs(obs[i, 4:8] - want) > tol))
    return out


def test_region_check_equals_the_formula_row_by_row_and_in_lockstep(env, net):
    """``out_of_region`` (the shared time of a lockstep batch read from a table of the reference at
    the next steps' float32 times) gives the formula's booleans: along a vector env's episode, at
    random times and features (near the tolerance, NaN, outside the horizon), with and without
    episode starts, and with a reference that is not a frozen dataclass (evaluated at each call)."""
    import dataclasses

    from baselines import safety

    rng = np.random.default_rng(5)
    venv = gym.make_vec("ChainedTracking-v0", num_envs=4, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=3)
    expert = ImplicitFixedTimeExpert.for_env(venv, backend="numpy")
    state, starts = None, np.ones(4, bool)
    safety._REF_BLOCKS.clear()
    for step in range(150):  # crosses two tables
        got = net.out_of_region(np.asarray(obs, np.float64), starts)
        np.testing.assert_array_equal(got, _out_of_region_by_the_formula(net, obs, starts), err_msg=f"step {step}")
        reg, tt = net.region, float(np.clip(np.float64(obs[0, 8]), 0.0, net.region.horizon))
        np.testing.assert_array_equal(safety._shared_features(reg.reference, reg.dt, reg.horizon, tt),
                                      safety._reference_features(reg.reference, np.array([tt])))  # the same bits
        a, state = expert.predict(obs, state, starts)
        obs, *_ = venv.step(a)
        starts = np.zeros(4, bool)
    venv.close()
    assert safety._REF_BLOCKS, "the lockstep times were not served from a table"
    n = 300
    obs = np.repeat(np.asarray(obs, np.float64)[:1], n, axis=0)
    obs[:, :4] = rng.normal(0, 0.5, (n, 4))
    tol = net.ref_tol * (net.region.ref_envelope + 1.0)
    obs[:, 4:8] += rng.choice([0.0, 0.5, 0.999, 1.001, 3.0], (n, 4)) * tol * rng.choice([-1, 1], (n, 4))
    obs[:3, 5] = np.nan
    for t in (None, 0.0, 2.5, net.region.horizon + 0.5, -1.0):
        o = obs.copy()
        o[:, 8] = np.float32(rng.uniform(0, 10, n)) if t is None else np.float32(t)
        if t == 2.5:  # the features of the reference at that time, perturbed: inside and outside the tolerance
            o[:, 4:8] = _reference_row(net, o[0, 8]) + (o[:, 4:8] - obs[:, 4:8])
        for starts in (np.zeros(n, bool), rng.random(n) < 0.5):
            got = net.out_of_region(o, starts)
            np.testing.assert_array_equal(got, _out_of_region_by_the_formula(net, o, starts))
        if t == 2.5:
            assert got.any() and not got.all()

    @dataclasses.dataclass
    class Mutable:  # not frozen: never tabulated
        inner: object

        def state(self, t):
            return self.inner.state(t)

        def control(self, t):
            return self.inner.control(t)

    @dataclasses.dataclass(frozen=True)
    class Float32Signed:  # a frozen (tabulated) reference in float32 whose features see the sign of t = 0
        inner: object

        def state(self, t):
            return np.asarray(self.inner.state(t), np.float32) + np.copysign(1e-3, t)[..., None].astype(np.float32)

        def control(self, t):
            return np.asarray(self.inner.control(t), np.float32)

    odd = SafetyFilter.for_env(env, TrainingRegion.from_env(env), **FAST)
    odd.region.reference = Float32Signed(net.region.reference)
    o = obs.copy()
    for t in (-0.0, 0.0, 0.0, 0.01, 1.23):  # -0.0 is evaluated alone, not served +0.0's row
        o[:, 8] = np.float32(t)
        o[:, 4:8] = _reference_row(net, 0.0) + (obs[:, 4:8] - obs[:1, 4:8])
        for starts in (np.zeros(n, bool), np.ones(n, bool)):
            np.testing.assert_array_equal(odd.out_of_region(o, starts), _out_of_region_by_the_formula(odd, o, starts))
        want = safety._reference_features(odd.region.reference, np.array([t]))
        got = safety._shared_features(odd.region.reference, odd.region.dt, odd.region.horizon, float(np.float32(t)))
        assert got.dtype == np.float32 and np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))

    blocks = list(safety._REF_BLOCKS)
    mutable = SafetyFilter.for_env(env, TrainingRegion.from_env(env), **FAST)
    mutable.region.reference = Mutable(net.region.reference)
    o = obs.copy()
    o[:, 8] = np.float32(0.37)
    np.testing.assert_array_equal(mutable.out_of_region(o, np.zeros(n, bool)), net.out_of_region(o, np.zeros(n, bool)))
    assert all(b[0] is not mutable.region.reference for b in safety._REF_BLOCKS) and len(safety._REF_BLOCKS) >= len(blocks)


def _reference_row(net, t):
    ref = net.region.reference
    xr, ur = ref.state(np.array([float(t)]))[0], ref.control(np.array([float(t)]))[0]
    return np.array([xr[1], xr[3], ur[0], ur[1]])
