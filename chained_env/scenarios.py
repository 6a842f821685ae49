"""The versioned scenario suite: named env configurations plus seeds, for comparing policies.

A :class:`Scenario` is an env id, keyword arguments for it (any :class:`chained_env.EnvParams`
field, JSON-able: registered names for references and disturbances) and the seeds of its episodes.
The suite is frozen per :data:`SUITE_VERSION`: changing a scenario, adding or removing one changes
:func:`suite_fingerprint`, and a test pins the fingerprint of each version, so a published table
always names the suite that produced it. Families (SPEC section 7):

- ``paper``, ``paper_rl``: the paper's Section V case (x0 = [10, 1, 3, 1], d = (sin 20t, 10 cos 10t)),
  as printed (dt = 1e-3, wide actions) and on the RL env's settings (dt = 1e-2, u_max = (50, 2500)).
- ``nominal``: the training distribution of ``ChainedTracking-v0``.
- ``e0_small``, ``e0_medium``, ``e0_large``: random initial errors, norm log-uniform in
  [0.01, 0.1], [0.1, 1], [1, 10] (the explicit law's sampled basin at dt = 1e-2 is about 2).
- ``dist_x2``, ``dist_x5``: the disturbance at 2x and 5x its declared bound (which stays nominal).
- ``square``, ``chirp``, ``ou``, ``sines_other``: disturbance shapes never seen in training.
- ``obs_noise``: Gaussian noise on the observed errors (std = a tenth of the success band).
- ``ref_bounded``, ``ref_circle``, ``ref_figure_eight``: other references (the loops are drawn in a
  frame moving along x1; see :mod:`chained_env.references`).
- ``saturation``: actions bounded at a fifth of the RL default, ``u_max = (10, 500)``.
- ``dt_2e-3``, ``dt_2e-2``, ``dt_5e-2``: other control periods (the explicit law diverges from about
  0.018 s).
- ``inbound_worst``, ``inbound_random`` (family "in-bound worst case", suite v1): disturbances inside
  the declared bounds, one per episode: the worst cases that ``python -m baselines.worst_case`` found
  for the implicit expert (shipped as ``chained_env/data/worst_cases_v1.json``), and random members of
  the same families (constants, steps, low + high frequency sines, bang-bang, drifting biases).

Every scenario runs 10 s. ``gym.make(scenario.env_id, **scenario.kwargs)`` builds its env;
:meth:`Scenario.make_vec` the batched one (env ``i`` seeded with ``seeds[i]``, as scalar envs).

**Splits (suite v2).** Each scenario is marked ``split="train"`` or ``split="held-out"``
(:data:`TRAIN_SPLIT`, :data:`HELD_OUT`). The train split is the training distribution and its
near neighbourhood, what a policy or a controller's gains may be fitted or selected on:
``nominal`` (the training distribution itself), ``e0_small`` and ``e0_medium`` (initial errors
inside and just around the training box [0.01, 0.5]), ``paper_rl`` (the paper's own case on the RL
settings), ``dist_x2`` (the paper's disturbance shape at twice its bound) and ``sines_other`` (sums
of sines at other frequencies: the shape family of the training disturbance). Everything that asks
whether a policy generalises is held out: other references (``ref_*``), other control periods
(``dt_*`` and ``paper`` at dt = 1e-3), other disturbance shapes (``square``, ``chirp``, ``ou``) and
sizes (``dist_x5``), measurement noise, saturation, initial errors far outside training
(``e0_large``) and the in-bound worst cases (found against the expert: fitting them would be
fitting the test). :func:`check_split` is what the training and tuning commands call: a held-out
scenario (or an env configuration equal to one's, :func:`held_out_match`) is refused unless the
command is given ``--allow-held-out``. The split is part of :func:`suite_fingerprint`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

__all__ = ["HELD_OUT", "QUICK", "SPLITS", "SUITE", "SUITE_VERSION", "TRAIN_SPLIT", "HeldOutError", "Scenario",
           "check_split", "get_scenarios", "held_out_match", "suite_fingerprint"]

SUITE_VERSION = "v2"  # v1: the "in-bound worst case" family (issue 13); v2: every scenario's split
DEFAULT_SEEDS = tuple(range(10))
#: The splits a scenario may be in.
SPLITS = ("train", "held-out")


@dataclass(frozen=True)
class Scenario:
    """One named env configuration and its seeds.

    :param name: unique name (the CLI's ``--scenarios``).
    :param description: one line for tables and docs.
    :param kwargs: env keyword arguments (JSON-able), on top of ``env_id``'s preset.
    :param env_id: registered Gymnasium id.
    :param seeds: reset seeds, one episode each; the CLI's ``--seeds N`` takes the first N
        (continuing with consecutive integers past the end). A deterministic scenario has one.
    :param family: the comparison family it belongs to (SPEC section 7).
    :param split: ``"train"`` (training and tuning may use it) or ``"held-out"`` (the default: only
        for evaluation; the training commands refuse it without ``--allow-held-out``).
    """

    name: str
    description: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    env_id: str = "ChainedTracking-v0"
    seeds: tuple[int, ...] = DEFAULT_SEEDS
    family: str = ""
    split: str = "held-out"

    def __post_init__(self):
        object.__setattr__(self, "kwargs", MappingProxyType(dict(self.kwargs)))
        if self.split not in SPLITS:
            raise ValueError(f"`split` must be one of {SPLITS}, got {self.split!r}")

    @property
    def deterministic(self) -> bool:
        """One seed only: the env has no randomness (fixed x0, deterministic disturbance, no noise)."""
        return len(self.seeds) == 1

    def seeds_for(self, n: int | None = None) -> tuple[int, ...]:
        """The first ``n`` seeds (all if ``None``); a deterministic scenario always gives its one seed."""
        if n is None or self.deterministic:
            return self.seeds
        if n < 1:
            raise ValueError(f"the number of seeds must be >= 1, got {n}")
        extra = tuple(range(self.seeds[-1] + 1, self.seeds[-1] + 1 + max(0, n - len(self.seeds))))
        return (self.seeds + extra)[:n]

    def make_env(self, **overrides):
        """``gym.make(env_id, **kwargs, **overrides)``."""
        import gymnasium as gym  # the ids are registered: importing this module imported chained_env

        return gym.make(self.env_id, **{**self.kwargs, **overrides})

    def make_vec(self, num_envs: int, **overrides):
        """The native batched env of ``num_envs`` copies, without autoreset (episodes run to their end)."""
        import gymnasium as gym

        return gym.make_vec(
            self.env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode="Disabled",
            **{**self.kwargs, **overrides},
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "env_id": self.env_id,
            "kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in self.kwargs.items()},
            "seeds": list(self.seeds),
            "family": self.family,
            "split": self.split,
        }


def _suite(*scenarios: Scenario) -> dict[str, Scenario]:
    out = {}
    for s in scenarios:
        if s.name in out:
            raise ValueError(f"duplicate scenario name {s.name!r}")
        out[s.name] = s
    return out


PAPER_X0 = (10.0, 1.0, 3.0, 1.0)

SUITE: dict[str, Scenario] = _suite(
    Scenario("paper", "Section V as printed: x0 = [10, 1, 3, 1], paper d, dt = 1e-3, u_max = 1e4",
             {}, "ChainedTrackingPaper-v0", (0,), "nominal"),
    Scenario("paper_rl", "Section V's x0 and d on the RL settings (dt = 1e-2, u_max = (50, 2500))",
             {"x0": PAPER_X0, "disturbance": "paper"}, seeds=(0,), family="nominal", split="train"),
    Scenario("nominal", "the training distribution: |e0| log-uniform in [0.01, 0.5], random-phase d",
             {}, family="nominal", split="train"),
    Scenario("e0_small", "random initial error, |e0| in [0.01, 0.1]", {"e0_norm": (0.01, 0.1)}, family="initial error",
             split="train"),
    Scenario("e0_medium", "random initial error, |e0| in [0.1, 1]", {"e0_norm": (0.1, 1.0)}, family="initial error",
             split="train"),
    Scenario("e0_large", "random initial error, |e0| in [1, 10]", {"e0_norm": (1.0, 10.0)}, family="initial error"),
    Scenario("dist_x2", "disturbance at 2x its declared bound", {"disturbance": "random_phase_x2"}, family="disturbance size",
             split="train"),
    Scenario("dist_x5", "disturbance at 5x its declared bound", {"disturbance": "random_phase_x5"}, family="disturbance size"),
    Scenario("square", "square-wave disturbance (paper periods and bounds)", {"disturbance": "square"}, family="disturbance shape"),
    Scenario("chirp", "chirp disturbance, 1 Hz to 10 Hz (d1) and 5 Hz (d2) over 10 s", {"disturbance": "chirp"}, family="disturbance shape"),
    Scenario("ou", "Ornstein-Uhlenbeck noise, tau = 0.1 s, clipped at the bounds", {"disturbance": "ou"}, family="disturbance shape"),
    Scenario("sines_other", "sums of sines at 7, 31 and 3, 17 rad/s (paper: 20, 10)", {"disturbance": "sines_other"},
             family="disturbance shape", split="train"),
    Scenario("obs_noise", "Gaussian noise on the observed errors, std (1e-3, 5e-3, 5e-3, 1e-2)",
             {"obs_noise": (1e-3, 5e-3, 5e-3, 1e-2)}, family="measurement noise"),
    Scenario("ref_bounded", "bounded-speed reference (x2_ref in [2, 4])", {"reference": "bounded"}, family="reference"),
    Scenario("ref_circle", "circle of radius 2 in a frame moving at 3 (x2_ref in [1, 5])", {"reference": "circle"},
             family="reference"),
    Scenario("ref_figure_eight", "figure-eight 2 x 1 in a frame moving at 3", {"reference": "figure_eight"}, family="reference"),
    Scenario("saturation", "actions bounded at u_max = (10, 500), a fifth of the RL default", {"u_max": (10.0, 500.0)},
             family="saturation"),
    Scenario("dt_2e-3", "control period 2e-3 s", {"dt": 2e-3}, family="control period"),
    Scenario("dt_2e-2", "control period 2e-2 s", {"dt": 2e-2}, family="control period"),
    Scenario("dt_5e-2", "control period 5e-2 s", {"dt": 5e-2}, family="control period"),
    Scenario("inbound_worst", "in-bound worst cases found by baselines.worst_case (v1), one per episode",
             {"disturbance": "worst_case_v1"}, seeds=tuple(range(20)), family="in-bound worst case"),
    Scenario("inbound_random", "random in-bound disturbances: constants, steps, sines, bang-bang, drifts",
             {"disturbance": "inbound_random"}, seeds=tuple(range(20)), family="in-bound worst case"),
)

#: The ``--quick`` subset: one scenario per family, all at dt = 1e-2 except the dt family's (the paper's
#: case as ``paper_rl``, on the RL settings: ``paper`` at dt = 1e-3 is 10,000 steps, in the full suite only).
QUICK: tuple[str, ...] = (
    "paper_rl", "nominal", "e0_large", "dist_x5", "square", "obs_noise", "ref_circle", "saturation", "dt_5e-2",
    "inbound_worst",
)


#: The scenarios of each split, in suite order.
TRAIN_SPLIT: tuple[str, ...] = tuple(n for n, s in SUITE.items() if s.split == "train")
HELD_OUT: tuple[str, ...] = tuple(n for n, s in SUITE.items() if s.split == "held-out")


class HeldOutError(ValueError):
    """A training or tuning command was pointed at a held-out scenario without ``--allow-held-out``."""


def _params(env_id: str, kwargs: Mapping[str, Any]):
    import gymnasium as gym  # the ids are registered: importing this module imported chained_env

    from .params import PRESETS, EnvParams

    preset = gym.spec(env_id).kwargs.get("preset", "default") if env_id in gym.registry else "default"
    return EnvParams.from_kwargs(**{**PRESETS.get(preset, {}), **dict(kwargs)})


def held_out_match(env_id: str = "ChainedTracking-v0", kwargs: Mapping[str, Any] | None = None) -> list[str]:
    """The held-out scenarios whose env is the one ``gym.make(env_id, **kwargs)`` builds (the same
    :class:`~chained_env.params.EnvParams`), e.g. ``["dt_2e-2"]`` for ``kwargs={"dt": 0.02}``."""
    want = _params(env_id, kwargs or {})
    return [n for n in HELD_OUT if _params(SUITE[n].env_id, SUITE[n].kwargs) == want]


def check_split(scenarios=(), *, env_id: str | None = None, env_kwargs: Mapping[str, Any] | None = None,
                allow_held_out: bool = False, command: str = "this command") -> list[str]:
    """What a training or tuning command calls before it starts: the held-out scenarios among
    ``scenarios`` (names) and, with ``env_id``, those whose env equals the command's training env
    (:func:`held_out_match`). Raises :class:`HeldOutError` naming them unless ``allow_held_out``;
    returns them (empty: only the train split is used)."""
    names = [s.name if isinstance(s, Scenario) else str(s) for s in scenarios]
    get_scenarios(names)  # unknown names are refused with the valid ones
    held = [n for n in names if SUITE[n].split == "held-out"]
    if env_id is not None:
        held += [n for n in held_out_match(env_id, env_kwargs) if n not in held]
    if held and not allow_held_out:
        raise HeldOutError(
            f"{command}: {', '.join(map(repr, held))} {'is' if len(held) == 1 else 'are'} in the held-out split of "
            f"suite {SUITE_VERSION} (evaluation only); training and tuning use the train split "
            f"({', '.join(TRAIN_SPLIT)}). Pass --allow-held-out to use it anyway (and say so where the result is reported).")
    return held


def get_scenarios(names=None) -> list[Scenario]:
    """Scenarios by name (all of them for ``None``); an unknown name raises ``ValueError`` listing the valid ones."""
    if names is None:
        return list(SUITE.values())
    unknown = [n for n in names if n not in SUITE]
    if unknown:
        raise ValueError(f"unknown scenario(s) {', '.join(map(repr, unknown))}; valid (suite {SUITE_VERSION}): {', '.join(SUITE)}")
    return [SUITE[n] for n in dict.fromkeys(names)]


def suite_fingerprint(scenarios=None) -> str:
    """Short SHA-256 of the suite's definition (all scenarios, or the given ones): names, envs, kwargs,
    seeds, families and splits."""
    items = [s.to_dict() for s in (SUITE.values() if scenarios is None else scenarios)]
    blob = json.dumps({"version": SUITE_VERSION, "scenarios": items}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
