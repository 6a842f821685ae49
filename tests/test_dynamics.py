"""The plant kernel against closed forms and an independent fine-step integration."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from chained_env import ConstantDisturbance, ZeroDisturbance, rhs, zoh_step
from chained_env.disturbances import Signal, SumOfSines, paper_disturbance


def _closed_form(x, u, d, h):
    """Constant input w = u + d held over h: polynomial in h."""
    x1, x2, x3, x4 = x
    w1, w2 = u + d
    return np.array(
        [
            x1 + x2 * h + w1 * h**2 / 2,
            x2 + w1 * h,
            x3 + x4 * x2 * h + (x4 * w1 + x2 * w2) * h**2 / 2 + w1 * w2 * h**3 / 3,
            x4 + w2 * h,
        ]
    )


@pytest.mark.parametrize("h", [1e-3, 1e-2, 0.1, 1.0])
def test_exact_without_disturbance(h):
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, u = rng.normal(size=4) * 5, rng.normal(size=2) * 30
        got = zoh_step(x, u, rng.uniform(0, 10), h, ZeroDisturbance())
        np.testing.assert_allclose(got, _closed_form(x, u, np.zeros(2), h), rtol=1e-13, atol=1e-13)


def test_exact_with_constant_disturbance():
    rng = np.random.default_rng(1)
    c = np.array([0.7, -3.0])
    for _ in range(20):
        x, u = rng.normal(size=4) * 5, rng.normal(size=2) * 30
        got = zoh_step(x, u, rng.uniform(0, 10), 0.05, ConstantDisturbance(tuple(c)))
        np.testing.assert_allclose(got, _closed_form(x, u, c, 0.05), rtol=1e-13, atol=1e-13)


def _reference_step(x, u, t, h, d):
    sol = solve_ivp(lambda s, y: rhs(y, u, d.value(s)), (t, t + h), x, method="DOP853", rtol=1e-12, atol=1e-14)
    return sol.y[:, -1]


@pytest.mark.parametrize("dt", [1e-3, 1e-2, 5e-2, 1e-1])
def test_against_solve_ivp_paper_disturbance(dt):
    """Relative one-step state error <= 1e-9 (issue 2); in fact round-off at every dt listed."""
    rng = np.random.default_rng(2)
    d = paper_disturbance()
    worst = 0.0
    for _ in range(15):
        x, u, t = rng.normal(size=4) * 5, rng.normal(size=2) * 30, rng.uniform(0, 10)
        ref = _reference_step(x, u, t, dt, d)
        worst = max(worst, np.linalg.norm(zoh_step(x, u, t, dt, d) - ref) / np.linalg.norm(ref))
    assert worst <= 1e-9, worst


def test_against_solve_ivp_random_sum_of_sines():
    rng = np.random.default_rng(3)
    d = SumOfSines(((1.0, 0.5), (10.0, 2.0)), ((20.0, 3.0), (10.0, 7.0)), None).realize(rng)
    for _ in range(10):
        x, u, t = rng.normal(size=4) * 5, rng.normal(size=2) * 30, rng.uniform(0, 10)
        ref = _reference_step(x, u, t, 1e-2, d)
        assert np.linalg.norm(zoh_step(x, u, t, 1e-2, d) - ref) / np.linalg.norm(ref) <= 1e-9


def test_rk4_converges_to_exact():
    d = paper_disturbance()
    x, u = np.array([10.0, 1.0, 3.0, 1.0]), np.array([5.0, -2.0])
    exact = zoh_step(x, u, 0.3, 0.05, d)
    errs = [np.linalg.norm(zoh_step(x, u, 0.3, 0.05, d, substeps=n, integrator="rk4") - exact) for n in (1, 2, 4)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] / errs[2] == pytest.approx(16, rel=0.3)  # fourth order


def test_batched_equals_loop():
    rng = np.random.default_rng(4)
    n = 7
    d = SumOfSines(((1.0,), (10.0,)), ((20.0,), (10.0,)), None).realize(rng, (n,))
    x, u, t = rng.normal(size=(n, 4)), rng.normal(size=(n, 2)), rng.uniform(0, 5, n)
    batch = zoh_step(x, u, t, 0.01, d)
    for i in range(n):
        di = SumOfSines(d.amplitude, d.omega, d.phase[i])
        np.testing.assert_allclose(batch[i], zoh_step(x[i], u[i], t[i], 0.01, di), rtol=1e-15, atol=1e-15)


def test_sine_integrals_match_generic_quadrature():
    """Closed-form I, J of a sum of sines against the base class's Gauss quadrature."""
    d = SumOfSines(((1.0, 0.3), (10.0, 1.0)), ((20.0, 1.0), (10.0, 50.0)), ((0.1, 2.0), (1.0, 4.0)))
    t0 = np.array([0.0, 1.3, 7.7])[:, None]
    tau = np.array([1e-6, 1e-3, 1e-2, 3e-2])
    i_cf, j_cf = d.integrals(t0, tau)
    i_q, j_q = Signal.integrals(d, t0, tau)
    np.testing.assert_allclose(i_cf, i_q, rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(j_cf, j_q, rtol=1e-10, atol=1e-18)


def test_invalid_integrator():
    with pytest.raises(ValueError, match="integrator"):
        zoh_step(np.zeros(4), np.zeros(2), 0.0, 0.01, ZeroDisturbance(), integrator="euler")
