"""Model-based controllers for the chained-form tracking env, as SB3-style policies.

Every controller has ``predict(obs, state, episode_start, deterministic)`` and
``for_env(env, **overrides)``; see :mod:`baselines.policy`.
"""

from .classical import BacksteppingController, PDController, SlidingModeController, TerminalSlidingModeController
from .fixed_time import FixedTimeExpert, settling_times
from .implicit import ImplicitFixedTimeExpert
from .nmpc import NonlinearMPC
from .nmpc_rti import CondensedNMPC
from .policy import ChainedPolicy, EnvFacts, env_facts, sig
from .safety import SafetyFilter, TrainingRegion

__all__ = ["ChainedPolicy", "EnvFacts", "FixedTimeExpert", "env_facts", "settling_times", "sig"]
__all__ += ["BacksteppingController", "ImplicitFixedTimeExpert", "PDController", "SlidingModeController"]
__all__ += ["TerminalSlidingModeController"]
__all__ += ["CondensedNMPC", "NonlinearMPC"]
__all__ += ["SafetyFilter", "TrainingRegion"]
