"""References: closed forms, generated references, Assumption 2."""

import numpy as np
import pytest

from chained_env import BoundedSpeedReference, GeneratedReference, PaperReference, rhs


def _u1_paper(t):
    return 2.0 + np.sin(t)


def _u2_paper(t):
    return np.ones_like(t)


@pytest.mark.parametrize("ref", [PaperReference(), BoundedSpeedReference()])
def test_closed_form_satisfies_the_ode(ref):
    """Central differences of x_ref match eq. (6) driven by u_ref."""
    t = np.linspace(0.1, 10, 50)
    h = 1e-5
    fd = (ref.state(t + h) - ref.state(t - h)) / (2 * h)
    np.testing.assert_allclose(fd, rhs(ref.state(t), ref.control(t), np.zeros(2)), rtol=1e-7, atol=1e-6)


def test_paper_reference_initial_state_and_closed_form():
    ref = PaperReference()
    np.testing.assert_array_equal(ref.state(0.0), [0, 2, 0, 0])
    t = 2.0
    expected = [3 * t + t * t - np.sin(t), 3 + 2 * t - np.cos(t), 1.5 * t**2 + 2 / 3 * t**3 - t * np.sin(t) - np.cos(t) + 1, t]
    np.testing.assert_allclose(ref.state(t), expected, rtol=1e-15)


def test_generated_reference_matches_closed_form():
    gen = GeneratedReference(_u1_paper, _u2_paper, (0.0, 2.0, 0.0, 0.0), t_max=11.0)
    t = np.linspace(0, 11, 777)
    exact = PaperReference().state(t)
    np.testing.assert_allclose(gen.state(t), exact, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gen.control(t), PaperReference().control(t))


def test_generated_reference_with_scalar_callables():
    gen = GeneratedReference(lambda t: float(np.sin(t)), lambda t: 0.5 * float(np.cos(t)), t_max=3.0, grid=0.05)
    np.testing.assert_allclose(gen.state(np.array([0.7, 2.9])), BoundedSpeedReference().state(np.array([0.7, 2.9])), atol=1e-12)


def test_generated_reference_outside_table():
    gen = GeneratedReference(_u1_paper, _u2_paper, t_max=1.0)
    with pytest.raises(ValueError, match="t_max"):
        gen.state(1.5)


def test_bounded_speed_stays_in_2_4():
    x2 = BoundedSpeedReference().state(np.linspace(0, 100, 10001))[:, 1]
    assert x2.min() >= 2.0 - 1e-12 and x2.max() <= 4.0 + 1e-12


def test_infeasible_reference_refused_with_time():
    # x2_ref = 2 - t crosses 0 at t = 2: refused, and the message says when.
    gen = GeneratedReference(lambda t: -np.ones_like(t), lambda t: np.zeros_like(t), t_max=12.0)
    with pytest.raises(ValueError, match=r"Assumption 2.*t = 1\.9"):
        gen.check_feasible(10.0, 0.1)
    gen.check_feasible(1.5, 0.1)  # fine on a shorter horizon


def test_sign_change_between_samples_is_caught():
    class Jumpy(PaperReference):
        def state(self, t):
            x = super().state(t)
            x[..., 1] = np.where(np.asarray(t) < 0.5, 5.0, -5.0)
            return x

    with pytest.raises(ValueError, match="Assumption 2"):
        Jumpy().check_feasible(1.0, 0.1)
