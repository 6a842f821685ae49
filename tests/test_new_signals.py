"""The scenario suite's extra disturbance families and references: bounds, integrals, feasibility, envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

import chained_env  # noqa: F401
from chained_env import ChainedTrackingVectorEnv, rhs
from chained_env.disturbances import (
    DISTURBANCES,
    Chirp,
    OrnsteinUhlenbeck,
    ScaledDisturbance,
    SquareWave,
    make_disturbance,
)
from chained_env.references import REFERENCES, CircleReference, FigureEightReference

NEW_DISTURBANCES = ["random_phase_x2", "random_phase_x5", "paper_x2", "paper_x5", "square", "chirp", "ou", "sines_other"]
NEW_REFERENCES = ["circle", "figure_eight"]


def realized(name, seed=0):
    return make_disturbance(name).realize(np.random.default_rng(seed))


def quad_integrals(d, t0, tau, breaks=()):
    """Reference I, J of channel 0 and 1 by adaptive quadrature (``breaks``: known discontinuities)."""
    out_i, out_j = np.zeros(2), np.zeros(2)
    pts = [b for b in breaks if t0 < b < t0 + tau] or None
    points = None if pts is None else [p - t0 for p in pts]
    opts = {"points": points, "limit": 200, "epsabs": 1e-13, "epsrel": 1e-12}
    for c in range(2):
        out_i[c] = quad(lambda s, c=c: float(d.value(t0 + s)[c]), 0, tau, **opts)[0]
        out_j[c] = quad(lambda s, c=c: (tau - s) * float(d.value(t0 + s)[c]), 0, tau, **opts)[0]
    return out_i, out_j


@pytest.mark.parametrize("name", NEW_DISTURBANCES)
def test_registered_and_realised_values_respect_or_exceed_declared_bounds(name):
    d = realized(name)
    t = np.linspace(0, 20, 20001)
    v = d.value(t)
    assert v.shape == (t.size, 2) and np.all(np.isfinite(v))
    peak = np.max(np.abs(v), axis=0)
    bounds = np.asarray(d.bounds)
    if name.endswith(("_x2", "_x5")):
        factor = float(name[-1])
        np.testing.assert_allclose(bounds, (1.0, 10.0))  # declared at the nominal (design) bound
        assert np.all(peak > 0.9 * factor * bounds) and np.all(peak <= factor * bounds + 1e-9)
    else:
        assert np.all(peak <= bounds + 1e-12)
        assert np.all(peak > 0.5 * bounds)


@pytest.mark.parametrize("name", ["square", "chirp", "ou", "random_phase_x5", "sines_other"])
@pytest.mark.parametrize("tau", [1e-3, 1e-2, 0.05, 0.4])
def test_integrals_match_adaptive_quadrature(name, tau):
    d = realized(name, seed=3)
    rng = np.random.default_rng(7)
    breaks = ()
    if name == "square":
        # The switching times, so quad integrates each smooth piece.
        breaks = tuple(np.sort(np.concatenate([(np.arange(200) * 0.5 - o / p) * p for o, p in zip(d._off, d._P)])))
    elif name == "ou":
        breaks = tuple(np.arange(0, 30, d.grid))
    for t0 in rng.uniform(0, 9, size=4):
        i, j = d.integrals(t0, tau)
        qi, qj = quad_integrals(d, t0, tau, breaks)
        np.testing.assert_allclose(i, qi, rtol=1e-9, atol=1e-12 * max(1, tau))
        np.testing.assert_allclose(j, qj, rtol=1e-9, atol=1e-12 * max(1, tau) ** 2)


def test_square_wave_integrals_are_exact_across_switches_and_batched():
    d = SquareWave(amplitude=(2.0, -3.0), period=(0.2, 0.5), offset=(0.03, 0.11))
    # Brute-force cumulative sums on a very fine grid agree with the closed form across many periods.
    t0, tau = 0.37, 1.234
    s = np.linspace(0, tau, 2_000_001)
    v = d.value(t0 + s)
    ds = s[1] - s[0]
    i_num = np.sum(0.5 * (v[1:] + v[:-1]) * ds, axis=0)
    j_num = np.sum(0.5 * (((tau - s) [:, None] * v)[1:] + ((tau - s)[:, None] * v)[:-1]) * ds, axis=0)
    i, j = d.integrals(t0, tau)
    np.testing.assert_allclose(i, i_num, atol=1e-5)
    np.testing.assert_allclose(j, j_num, atol=1e-5)
    # A batch of offsets equals the unbatched signals row by row.
    offs = np.array([[0.0, 0.1], [0.05, 0.3], [0.19, 0.49]])
    batch = SquareWave((2.0, -3.0), (0.2, 0.5), offs, (3,))
    t = np.array([[0.1, 0.7], [1.3, 2.2], [0.0, 4.4]])
    ib, jb = batch.integrals(t, 0.07)
    for r in range(3):
        one = SquareWave((2.0, -3.0), (0.2, 0.5), offs[r])
        np.testing.assert_array_equal(batch.value(t)[r], one.value(t[r]))
        np.testing.assert_allclose(ib[r], one.integrals(t[r], 0.07)[0], rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(jb[r], one.integrals(t[r], 0.07)[1], rtol=1e-14, atol=1e-15)


def test_scaled_disturbance_is_factor_times_the_same_realisation():
    base = make_disturbance("random_phase")
    a = base.realize(np.random.default_rng(5))
    b = ScaledDisturbance(base, 5.0).realize(np.random.default_rng(5))
    t = np.linspace(0, 3, 31)
    np.testing.assert_array_equal(b.value(t), 5.0 * a.value(t))
    ia, ja = a.integrals(t, 0.01)
    ib, jb = b.integrals(t, 0.01)
    np.testing.assert_array_equal(ib, 5.0 * ia)
    np.testing.assert_array_equal(jb, 5.0 * ja)
    assert b.bounds == a.bounds
    with pytest.raises(ValueError, match="factor"):
        ScaledDisturbance("paper", -1.0)


def test_ou_is_reproducible_clipped_and_has_the_stationary_statistics():
    spec = OrnsteinUhlenbeck(std=(1.0, 1.0), tau=(0.1, 0.5), clip=(10.0, 10.0), grid=1e-2, t_max=2000.0)
    d1 = spec.realize(np.random.default_rng(1))
    d2 = spec.realize(np.random.default_rng(1))
    np.testing.assert_array_equal(d1.table, d2.table)
    v = d1.table[:, 0, :]
    assert np.std(v[:, 0]) == pytest.approx(1.0, rel=0.1)
    assert np.std(v[:, 1]) == pytest.approx(1.0, rel=0.15)
    # Lag-one correlation exp(-grid / tau).
    for c, tau in enumerate((0.1, 0.5)):
        r = np.corrcoef(v[:-1, c], v[1:, c])[0, 1]
        assert r == pytest.approx(np.exp(-1e-2 / tau), abs=0.01)
    clipped = OrnsteinUhlenbeck(std=(1.0, 1.0), clip=(0.5, 0.5)).realize(np.random.default_rng(0))
    assert np.max(np.abs(clipped.value(np.linspace(0, 30, 3001)))) <= 0.5
    with pytest.raises(ValueError, match="t_max"):
        clipped.value(31.0)
    with pytest.raises(RuntimeError, match="realise"):
        spec.value(0.0)


def test_chirp_sweeps_its_frequency():
    d = Chirp(amplitude=(1.0, 1.0), f0=(1.0, 1.0), f1=(5.0, 5.0), t_sweep=4.0, phase=(0.0, 0.0))
    t = np.linspace(0, 8, 80001)
    v = d.value(t)[:, 0]
    crossings = t[1:][np.diff(np.sign(v)) != 0]
    # Half-periods: about 1/(2 f); f = 1 + t at t < 4, then 5 Hz.
    early = np.diff(crossings[crossings < 0.6]).mean()
    late = np.diff(crossings[crossings > 5]).mean()
    assert early == pytest.approx(1 / (2 * 1.3), rel=0.15)
    assert late == pytest.approx(1 / 10, rel=0.01)


@pytest.mark.parametrize("name", NEW_DISTURBANCES)
def test_vector_env_equals_scalar_envs_with_each_new_disturbance(name):
    n, steps = 3, 25
    venv = ChainedTrackingVectorEnv(n, autoreset_mode="Disabled", disturbance=name)
    obs_v, _ = venv.reset(seed=11)
    envs = [gym.make("ChainedTracking-v0", disturbance=name) for _ in range(n)]
    obs_s = np.stack([e.reset(seed=11 + i)[0] for i, e in enumerate(envs)])
    np.testing.assert_array_equal(obs_v, obs_s)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        a = rng.uniform(-0.05, 0.05, size=(n, 2))
        obs_v, r_v, *_ = venv.step(a)
        outs = [e.step(a[i]) for i, e in enumerate(envs)]
        np.testing.assert_array_equal(obs_v, np.stack([o[0] for o in outs]))
        np.testing.assert_array_equal(r_v, np.array([o[1] for o in outs]))


@pytest.mark.parametrize("name", NEW_REFERENCES)
def test_reference_solves_its_own_ode(name):
    ref = REFERENCES[name]()
    sol = solve_ivp(
        lambda t, x: rhs(x, ref.control(t), np.zeros(2)), (0, 12), ref.state(0.0), rtol=1e-11, atol=1e-11,
        dense_output=True,
    )
    t = np.linspace(0, 12, 61)
    np.testing.assert_allclose(sol.sol(t).T, ref.state(t), rtol=1e-7, atol=1e-7)
    ref.check_feasible(100.0, 0.1)  # Assumption 2 holds with margin: min x2_ref = speed - size*omega


def test_paths_are_the_circle_and_figure_eight_in_the_moving_frame():
    t = np.linspace(0, 20, 2001)
    c = CircleReference(radius=1.5, omega=0.7, speed=2.0)
    x = c.state(t)
    np.testing.assert_allclose((x[:, 0] - 2.0 * t) ** 2 + (x[:, 2] - 1.5) ** 2, 1.5**2, rtol=1e-12)
    assert x[:, 1].min() == pytest.approx(2.0 - 1.5 * 0.7, abs=1e-5)
    f = FigureEightReference(a=2.0, b=1.0, omega=1.0, speed=3.0)
    y = f.state(t)
    th = t
    np.testing.assert_allclose(y[:, 0] - 3.0 * t, 2.0 * np.sin(th), atol=1e-12)
    np.testing.assert_allclose(y[:, 2], np.sin(2 * th), atol=1e-12)
    # The heading matches the plane path: x4 = dx3/dx1.
    slope = np.gradient(y[:, 2], t) / np.gradient(y[:, 0], t)
    np.testing.assert_allclose(y[1:-1, 3], slope[1:-1], atol=2e-3)


@pytest.mark.parametrize("cls", [CircleReference, FigureEightReference])
def test_infeasible_moving_frame_speed_is_refused(cls):
    with pytest.raises(ValueError, match="Assumption 2"):
        cls(omega=1.0, speed=1.5)


@pytest.mark.parametrize("name", NEW_REFERENCES + ["bounded"])
def test_envs_with_new_references_run_the_expert(name):
    from baselines import FixedTimeExpert

    env = gym.make("ChainedTracking-v0", reference=name, horizon=1.0, disturbance="zero")
    pol = FixedTimeExpert.for_env(env)
    obs, info = env.reset(seed=0, options={"e0": [0.01, 0, 0.01, 0]})
    for _ in range(100):
        obs, r, term, trunc, info = env.step(pol.predict(obs)[0])
        assert not term
    assert np.all(np.abs(info["e"][:2]) < 0.05)


def test_registry_lists_every_new_name():
    for name in NEW_DISTURBANCES:
        assert name in DISTURBANCES
    for name in NEW_REFERENCES:
        assert name in REFERENCES
