"""The one table of controllers by name, and the SB3 file format: what every CLI of train/ builds from.

- :data:`CONTROLLERS`: ``name -> (module, class, keyword overrides, description)`` of the
  controllers of :mod:`baselines`; :func:`make_controller` builds one for an env
  (``cls.for_env(env, **overrides, **kwargs)``), :func:`available_controllers` lists the importable
  ones, with the trivial floors ``zero`` (:class:`ZeroPolicy`) and ``random`` (:class:`RandomPolicy`).
- :data:`EXPERTS`: the fixed-time experts (``fixed_time``, ``implicit``); :data:`BASE_POLICIES`
  and :func:`make_base_policy`: the experts a residual model builds on (rl-zoo3's YAML,
  ``config.json``'s ``residual.base_policy``), the same table.
- The SB3 save format: :func:`algo_class` (``"sac"`` -> ``stable_baselines3.SAC``),
  :func:`check_sb3_zip`, :func:`zip_algo` (which algorithm saved a bare zip),
  :func:`load_vecnormalize`, :func:`load_sb3` (a zip loaded for inference, without importing
  ``torch._dynamo``). Zips and ``vecnormalize.pkl`` are pickles: load only files you trust.

Resolving a command-line name or path to a policy (model folders, bare zips, seed groups) is
:func:`train.policies.resolve_policies`, on top of this table.
"""

from __future__ import annotations

import functools
import importlib
import json
import pickle
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from baselines.tune import tuned_params

__all__ = [
    "BASE_POLICIES",
    "CONTROLLERS",
    "EXPERTS",
    "OPTIMAL_CONTROL",
    "RandomPolicy",
    "ZeroPolicy",
    "algo_class",
    "load_sb3",
    "available_controllers",
    "check_sb3_zip",
    "controller_class",
    "default_base_policy",
    "load_vecnormalize",
    "make_base_policy",
    "make_controller",
    "zip_algo",
]

#: Built-in controllers: name -> (module, class, keyword overrides, description).
CONTROLLERS: dict[str, tuple[str, str, dict[str, Any], str]] = {
    "fixed_time": ("baselines.fixed_time", "FixedTimeExpert", {}, "the paper's law, corrected, explicit (sampled)"),
    "fixed_time_literal": ("baselines.fixed_time", "FixedTimeExpert", {"paper_literal": True}, "the law as printed, defects included"),
    "implicit": ("baselines.implicit", "ImplicitFixedTimeExpert", {},
                 "the law discretised implicitly; first stage cancels d_hat; one-step d estimate, Kalman observer under declared noise"),
    "implicit_literal": ("baselines.implicit", "ImplicitFixedTimeExpert", {"first_stage": "literal", "observer": "one_step"},
                         "implicit with the paper's literal first stage and the one-step estimate (the default before issue 13)"),
    "implicit_no_estimate": ("baselines.implicit", "ImplicitFixedTimeExpert", {"estimate": False}, "implicit, without the d estimate"),
    # The classical controllers with the gains of the one search that tunes them all (baselines.tune:
    # Optuna, the same trial budget each, the nominal scenario's training seeds 0..9; shipped in
    # baselines/data/tuned.json), and with their textbook gains (the classes' defaults).
    "pd": ("baselines.classical", "PDController", tuned_params("pd"), "two-stage PD, gains tuned by baselines.tune"),
    "backstepping": ("baselines.classical", "BacksteppingController", tuned_params("backstepping"),
                     "smooth backstepping, gains tuned by baselines.tune"),
    "smc": ("baselines.classical", "SlidingModeController", tuned_params("smc"),
            "first-order sliding mode, gains tuned by baselines.tune"),
    "terminal_smc": ("baselines.classical", "TerminalSlidingModeController", tuned_params("terminal_smc"),
                     "nonsingular terminal sliding mode, gains tuned by baselines.tune"),
    "pd_textbook": ("baselines.classical", "PDController", {}, "two-stage PD, textbook gains"),
    "backstepping_textbook": ("baselines.classical", "BacksteppingController", {}, "smooth backstepping, textbook gains"),
    "smc_textbook": ("baselines.classical", "SlidingModeController", {}, "first-order sliding mode, textbook gains"),
    "terminal_smc_textbook": ("baselines.classical", "TerminalSlidingModeController", {},
                              "nonsingular terminal sliding mode, textbook gains"),
    # Nonlinear MPC (CasADi, the `mpc` extra): slow (a solve per env and step), so not in the defaults.
    "nmpc": ("baselines.nmpc", "NonlinearMPC", {}, "nonlinear MPC (CasADi), with the implicit expert's d estimate"),
    "nmpc_nominal": ("baselines.nmpc", "NonlinearMPC", {"disturbance": "nominal"}, "nonlinear MPC, nominal prediction (d = 0)"),
    "nmpc_long": ("baselines.nmpc", "NonlinearMPC", {"horizon": 40, "max_iter": 200}, "nonlinear MPC, horizon 40 periods"),
    "nmpc_ipopt": ("baselines.nmpc", "NonlinearMPC", {"solver": "ipopt"}, "nonlinear MPC solved by IPOPT"),
    # The same problem solved by condensed Gauss-Newton SQP in numba (baselines.nmpc_rti): the same
    # solution to the tolerance (nmpc_condensed), about 1/15 of the solve time; and its real-time
    # iteration (one SQP step per period: a different controller on fast transients).
    "nmpc_condensed": ("baselines.nmpc_rti", "CondensedNMPC", {},
                       "nonlinear MPC (the nmpc problem), condensed Gauss-Newton SQP in numba to convergence"),
    "nmpc_rti": ("baselines.nmpc_rti", "CondensedNMPC", {"max_iter": 1, "real_time_iteration": True},
                 "nonlinear MPC, real-time iteration: one condensed Gauss-Newton SQP step per period"),
}
#: The fixed-time experts (role ``expert`` in every table; NMPC is ``optimal control``, the others ``classical``).
EXPERTS = ("fixed_time", "implicit")
#: The optimal-control peers (role ``optimal control``): the controllers of :mod:`baselines.nmpc` and
#: :mod:`baselines.nmpc_rti`.
OPTIMAL_CONTROL = tuple(name for name, (module, *_) in CONTROLLERS.items() if module.startswith("baselines.nmpc"))
#: The controllers without an env: ``name -> description``.
TRIVIAL = {"zero": "u = 0 (the open-loop floor)", "random": "uniform actions in [-1, 1]^2 (seeded)"}


class ZeroPolicy:
    """``u = 0``: the open-loop floor."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        return np.zeros(obs.shape[:-1] + (2,)), state


class RandomPolicy:
    """Uniform actions in [-1, 1]^2 from its own generator (seeded: reruns are identical)."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        return self.rng.uniform(-1.0, 1.0, size=obs.shape[:-1] + (2,)), state


def controller_class(name: str):
    """The class of controller ``name`` (a key of :data:`CONTROLLERS`), or ``None`` if its module
    does not import here (e.g. ``nmpc`` without CasADi)."""
    module, cls, _, _ = CONTROLLERS[name]
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError):
        return None


def available_controllers() -> dict[str, str]:
    """Controller names usable here (importable), then ``zero`` and ``random``, with descriptions."""
    out = {name: desc for name, (_, _, _, desc) in CONTROLLERS.items() if controller_class(name) is not None}
    return {**out, **TRIVIAL}


def _ignore_env(cls):
    return lambda env: cls()


def make_controller(name: str) -> Callable[[Any], Any]:
    """``env -> controller`` for a name of :func:`available_controllers` (``ValueError`` otherwise)."""
    if name == "zero":
        return _ignore_env(ZeroPolicy)
    if name == "random":
        return _ignore_env(RandomPolicy)
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid names: {', '.join(available_controllers())}")
    cls = controller_class(name)
    if cls is None:
        raise ValueError(f"policy {name!r} needs {CONTROLLERS[name][0]}, which is not available here")
    return functools.partial(cls.for_env, **CONTROLLERS[name][2])


# -- the base experts of residual models -------------------------------------------------------------
def _expert_maker(name: str):
    def make(env, **kwargs):
        return make_controller(name)(env, **kwargs)

    make.__name__ = f"make_{name}"
    return make


#: Base controllers by name: ``name -> f(env, **kwargs) -> policy`` (the experts of :data:`CONTROLLERS`).
BASE_POLICIES = {"implicit": _expert_maker("implicit"), "fixed_time": _expert_maker("fixed_time")}


def default_base_policy() -> str:
    """``"implicit"`` (the sampling-consistent expert) when :mod:`baselines.implicit` exists, else ``"fixed_time"``."""
    return "implicit" if controller_class("implicit") is not None else "fixed_time"


def make_base_policy(name: str, env: Any, **kwargs: Any):
    """The controller ``name`` (a key of :data:`BASE_POLICIES`, or ``"auto"``: :func:`default_base_policy`)
    built from ``env``'s declared facts."""
    if name == "auto":
        name = default_base_policy()
    if name not in BASE_POLICIES:
        raise ValueError(f"base policy must be one of {sorted(BASE_POLICIES)}, got {name!r}")
    return BASE_POLICIES[name](env, **kwargs)


# -- the SB3 save format -----------------------------------------------------------------------------
ALGOS = ("a2c", "ddpg", "ppo", "sac", "td3", "tqc")


def algo_class(algo: str):
    """The SB3 (or sb3-contrib, for ``tqc``) class of an algorithm name."""
    if algo == "tqc":
        from sb3_contrib import TQC

        return TQC
    import stable_baselines3 as sb3

    classes = {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO, "ddpg": sb3.DDPG, "a2c": sb3.A2C}
    if algo not in classes:
        raise ValueError(f"`algo` must be one of {sorted([*classes, 'tqc'])}, got {algo!r}")
    return classes[algo]


def load_sb3(algo: str, path: str | Path, device: str = "cpu"):
    """``algo_class(algo).load(path, device=device)``, without importing ``torch._dynamo`` (about 3 s
    of the ~7 s a fresh process spends loading the comparison's models).

    SB3's load builds the model's optimizers; torch's ``Optimizer.add_param_group`` and
    ``load_state_dict`` are wrapped so that their first call imports ``torch._dynamo`` to mark them
    "not to be compiled". Nothing is compiled here, so during the load each wrapper is given its
    own plain function as that mark, and the marks are removed after: the model (weights, optimizer
    state) is the same, and later calls get torch's behaviour. If torch's wrappers ever look
    different, this is a plain load.
    """
    cls = algo_class(algo)
    marked = []
    try:
        import torch

        if "torch._dynamo" not in sys.modules:
            for name in ("add_param_group", "load_state_dict", "state_dict", "zero_grad"):
                fn = getattr(getattr(torch.optim.Optimizer, name, None), "__wrapped__", None)
                if callable(fn) and getattr(fn, "__dynamo_disable", None) is None:
                    fn.__dynamo_disable = fn
                    marked.append(fn)
        return cls.load(path, device=device)
    finally:
        for fn in marked:
            if getattr(fn, "__dynamo_disable", None) is fn:
                del fn.__dynamo_disable


def check_sb3_zip(path: str | Path) -> Path:
    """``path`` if it is an SB3 save (a zip archive with SB3's ``data`` entry), else ``ValueError``.

    Only the archive's structure is checked: loading it still unpickles parts of it, so load only
    files you trust.
    """
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such model file")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a zip archive (an SB3 model is saved as one by model.save)")
    with zipfile.ZipFile(path) as z:
        if "data" not in z.namelist():
            raise ValueError(f"{path}: a zip archive but not an SB3 save (it has no 'data' entry)")
    return path


#: Saved attributes that only one algorithm has, in the order they are tested.
_ALGO_KEYS = (("top_quantiles_to_drop_per_net", "tqc"), ("target_entropy", "sac"), ("policy_delay", "td3"),
              ("clip_range", "ppo"), ("normalize_advantage", "a2c"))


def zip_algo(path: str | Path) -> str:
    """The SB3 algorithm of a saved zip: its policy class's module (``stable_baselines3.<algo>.policies``)
    or, for the shared ``common`` policies (PPO, A2C), an attribute only that algorithm saves.
    ``ValueError`` if the zip is not an SB3 save or its ``data`` is not JSON."""
    import zipfile

    path = check_sb3_zip(path)
    with zipfile.ZipFile(path) as z:
        raw = z.read("data")
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: its SB3 'data' entry is not valid JSON ({exc})") from None
    parts = data.get("policy_class", {}).get("__module__", "").split(".")
    if len(parts) >= 2 and parts[0] in ("stable_baselines3", "sb3_contrib") and parts[1] != "common":
        return parts[1]
    for key, algo in _ALGO_KEYS:
        if key in data:
            return algo
    raise ValueError(f"{path}: cannot tell which SB3 algorithm saved it")


def load_vecnormalize(path: str | Path):
    """A saved ``VecNormalize`` (its observation statistics), in evaluation mode (``training = False``)."""
    with open(path, "rb") as f:
        vecnorm = pickle.load(f)
    vecnorm.training = False
    return vecnorm
