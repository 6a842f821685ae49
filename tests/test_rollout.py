"""The shared batched runner against scalar envs stepped by hand."""

import numpy as np
import pytest

from baselines import FixedTimeExpert
from chained_env import ChainedTrackingEnv
from chained_env.rollout import run_episodes
from chained_env.vector_env import ChainedTrackingVectorEnv


def test_run_episodes_equals_scalar_envs_and_masks_ended_episodes():
    kw = dict(e_max=3.0, horizon=4.0, e0_norm=(0.01, 0.7))
    venv = ChainedTrackingVectorEnv(6, autoreset_mode="Disabled", **kw)
    ex = FixedTimeExpert.for_env(venv)
    run = run_episodes(ex, venv, seed=10)
    # e3 drifts while Sigma2 runs open loop: most leave this small box, seed 14 does not
    assert run.terminated.any() and not run.terminated.all()
    for i in range(6):
        env = ChainedTrackingEnv(**kw)
        obs, info = env.reset(seed=10 + i)
        es, us = [info["e"]], []
        while True:
            obs, r, term, trunc, info = env.step(ex.predict(obs)[0])
            es.append(info["e"]), us.append(info["u"])
            if term or trunc:
                break
        ep = run.episode(i)
        assert ep["terminated"] == term and run.length[i] == len(us)
        np.testing.assert_allclose(ep["e"], np.array(es), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ep["u"], np.array(us), rtol=1e-12, atol=1e-12)
        assert np.all(np.isnan(run.e[i, len(es):]))


def test_run_episodes_refuses_autoreset_and_unknown_fields():
    ex = FixedTimeExpert()
    with pytest.raises(ValueError, match="Disabled"):
        run_episodes(ex, ChainedTrackingVectorEnv(2))
    with pytest.raises(ValueError, match="record"):
        run_episodes(ex, ChainedTrackingVectorEnv(2, autoreset_mode="Disabled"), record=("obs",))
