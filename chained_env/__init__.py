"""chained-env: fixed-time tracking of the disturbed chained-form system, as Gymnasium envs.

Ids (registered on import):

- ``ChainedTracking-v0``: the RL default (random initial error and disturbance phases, dt = 1e-2 s).
- ``ChainedTrackingPaper-v0``: the paper's Section V exactly (x0 = [10, 1, 3, 1], dt = 1e-3 s).

No ``max_episode_steps`` is registered: the env truncates at ``horizon`` seconds itself.
"""

from gymnasium.envs.registration import register, registry

from .disturbances import (
    DISTURBANCES,
    CallableDisturbance,
    ConstantDisturbance,
    Disturbance,
    InBoundDisturbance,
    Signal,
    SumOfSines,
    ZeroDisturbance,
    make_disturbance,
)
from .dynamics import rhs, zoh_step
from .core import OBS_INDEX, OBS_NAMES, TrackingCore
from .env import ChainedTrackingEnv
from .model import REASONS
from .vector_env import ChainedTrackingVectorEnv
from .params import PRESETS, EnvParams
from .references import (
    REFERENCES,
    BoundedSpeedReference,
    GeneratedReference,
    PaperReference,
    Reference,
    make_reference,
)

__version__ = "0.1.0"

__all__ = [
    "ChainedTrackingEnv",
    "ChainedTrackingVectorEnv",
    "TrackingCore",
    "EnvParams",
    "PRESETS",
    "OBS_NAMES",
    "OBS_INDEX",
    "REASONS",
    "rhs",
    "zoh_step",
    "Signal",
    "Disturbance",
    "ZeroDisturbance",
    "ConstantDisturbance",
    "SumOfSines",
    "CallableDisturbance",
    "InBoundDisturbance",
    "DISTURBANCES",
    "make_disturbance",
    "Reference",
    "PaperReference",
    "BoundedSpeedReference",
    "GeneratedReference",
    "REFERENCES",
    "make_reference",
]

_IDS = {
    "ChainedTracking-v0": {"preset": "default"},
    "ChainedTrackingPaper-v0": {"preset": "paper"},
}
for _id, _kwargs in _IDS.items():
    if _id not in registry:
        register(
            id=_id,
            entry_point="chained_env.env:ChainedTrackingEnv",
            vector_entry_point="chained_env.vector_env:ChainedTrackingVectorEnv",
            kwargs=_kwargs,
        )
