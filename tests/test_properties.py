"""Property tests: no parameter set and action sequence yields a non-finite observation or reward."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chained_env import ChainedTrackingEnv

params = st.fixed_dictionaries(
    {
        "dt": st.floats(1e-3, 0.2),
        "horizon": st.floats(0.2, 2.0),
        "u_max": st.tuples(st.floats(1e-2, 1e6), st.floats(1e-2, 1e6)),
        "e_max": st.floats(1e-2, 1e4),
        "disturbance": st.sampled_from(["paper", "random_phase", "zero"]),
        "reference": st.sampled_from(["paper", "bounded"]),
        "obs_noise": st.floats(0, 1.0),
        "substeps": st.integers(1, 3),
        "integrator": st.sampled_from(["exact", "rk4"]),
        "w_rate": st.floats(0, 2.0),
    }
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(p=params, seed=st.integers(0, 2**31 - 1), actions=st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=1, max_size=60))
def test_never_non_finite(p, seed, actions):
    env = ChainedTrackingEnv(**p, e0_norm=(min(1e-3, p["e_max"] / 4), p["e_max"] / 2))
    obs, _ = env.reset(seed=seed)
    assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs)
    for a in actions:
        obs, r, term, trunc, info = env.step(np.array(a))
        assert np.all(np.isfinite(obs)) and np.isfinite(r) and env.observation_space.contains(obs)
        assert r <= 0
        if term or trunc:
            assert not (term and trunc)
            break
