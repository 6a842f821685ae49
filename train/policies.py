"""Policies by name or path: trained models as policies, residual bases, and what the CLIs resolve.

Shared by :mod:`train.train`, :mod:`train.export_expert`, rl-zoo3's YAML and the comparison CLI,
on top of the one controller table (:mod:`train.registry`) and the one evaluation loop
(:mod:`train.evaluate`):

- :func:`make_base_policy` (``"implicit"``, ``"fixed_time"``; from :mod:`train.registry`): the
  experts built for an env; :func:`residual_wrapper` puts one under
  :class:`chained_env.wrappers.ResidualAction` from a name, so rl-zoo3's ``env_wrapper`` YAML can use it.
- :func:`load_policy`: a model folder (``models/<name>/``) as a policy with SB3's
  ``predict(obs, state, episode_start, deterministic)`` on the *raw* env observation, returning
  *normalised env actions*: the observation wrappers, VecNormalize and the residual composition
  are applied inside, so a comparison treats it exactly like an expert. :func:`load_zip`: a bare
  SB3 zip as a direct policy.
- :func:`resolve_policies`: command-line names (controllers, model folders, zips, seed groups
  ``group:NAME``) as :class:`PolicySpec` records; :func:`default_policies`, :func:`shipped_models`.
- :func:`evaluate_control` (from :mod:`train.evaluate`): roll any such policy on an env id's
  test seeds and score every episode; ``python -m train.policies`` prints the test table.

``config.json`` schema (``"schema": "chained-env/model/v1"``), written by :mod:`train.train`::

    name            str    folder name (run name)
    env_id          str    e.g. "ChainedTracking-v0"
    env_kwargs      dict   EnvParams overrides used in training (JSON-able), usually {}
    algo            str    "sac" | "td3" | "ppo" | "tqc"
    mode            str    "direct" | "residual"
    model_file      str    "model.zip"
    u_max           [2]    the training env's physical bound (the policy's action unit)
    obs_high        [9]    the training env's observation bounds (fixed feature scaling)
    observation     dict   {"wrapper": "raw" | "multiscale", "scales": [..]}
    action          dict   {"power": p}: direct mode's env action is sig(a)^p (1: linear)
    normalize       dict   {"obs": bool, "file": "vecnormalize.pkl" | null}
    residual        dict | null   {"base_policy": "implicit" | "fixed_time", "base_kwargs": {},
                                   "scale": [s1, s2], "t_off": float | null, "t_fade": float,
                                   "append_base_action": bool}
    args            dict   the full training dataclass (train.train.Args)
    command         str    the command line that trained it
    seed, total_timesteps, wall_time_s, versions {python, numpy, torch, stable_baselines3,
                    sb3_contrib, gymnasium, chained_env}, created (ISO time)
"""

from __future__ import annotations

import copy
import dataclasses
import glob
import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chained_env import OBS_INDEX
from chained_env.wrappers import (
    ResidualAction,
    base_control,
    multiscale_features,
    power_action,
    residual_control,
    residual_gate,
)

from . import durable
from .cli import replace_between
from .reproducibility import tolerance_note
from .evaluate import evaluate_control
from .evaluate import mean_metrics as aggregate
from .model_info import show as show_model
from .registry import (
    ALGOS,
    BASE_POLICIES,
    CONTROLLERS,
    EXPERTS,
    algo_class,
    available_controllers,
    check_sb3_zip,
    default_base_policy,
    load_sb3,
    load_vecnormalize,
    make_base_policy,
    make_controller,
    zip_algo,
)

_algo_class = algo_class  # (the name train.train imports)

__all__ = [
    "BASE_DEFAULTS",
    "BASE_POLICIES",
    "SCHEMA",
    "LoadedPolicy",
    "PolicySpec",
    "aggregate",
    "available_policies",
    "base_kwargs_of",
    "check_model_folder",
    "check_sb3_zip",
    "default_base_policy",
    "default_policies",
    "evaluate_control",
    "expert_times",
    "group_seeds",
    "load_model",
    "load_policy",
    "load_zip",
    "make_base_policy",
    "residual_wrapper",
    "resolve_policies",
    "safety_filter",
    "seed_group_members",
    "shipped_models",
]

SCHEMA = "chained-env/model/v1"


def expert_times(policy: Any) -> tuple[float, float]:
    """``(Ts, T)`` of a fixed-time expert (paper gains: 2.530 s, 5.060 s if it declares none)."""
    from baselines import settling_times

    if hasattr(policy, "Ts") and hasattr(policy, "T"):
        return float(policy.Ts), float(policy.T)
    return settling_times(20.0, 10.0, 20.0, 10.0)


def residual_wrapper(
    env,
    base: str = "implicit",
    scale: float | tuple[float, float] = 20.0,
    t_off: float | str | None = None,
    t_fade: float = 0.0,
    append_base_action: bool = False,
    base_kwargs: dict | None = None,
):
    """:class:`ResidualAction` over the base controller ``base`` (by name); for rl-zoo3's ``env_wrapper``.

    ``t_off="Ts"`` or ``"T"`` reads the time from the base expert (residual only while t < Ts).
    """
    policy = make_base_policy(base, env, **(base_kwargs or {}))
    if isinstance(t_off, str):
        ts, T = expert_times(policy)
        if t_off not in ("Ts", "T"):
            raise ValueError(f"`t_off` must be a time in s, None, 'Ts' or 'T', got {t_off!r}")
        t_off = ts if t_off == "Ts" else T
    return ResidualAction(env, policy, scale=scale, append_base_action=append_base_action, t_off=t_off, t_fade=t_fade)


# -- trained models as policies ----------------------------------------------------------------------
class LoadedPolicy:
    """A trained model with its observation transform, normalisation and residual composition.

    ``predict`` takes the env's raw observations ``(9,)`` or ``(N, 9)`` and returns normalised env
    actions (float64) for the env it was built for, like :meth:`baselines.ChainedPolicy.predict`.
    ``state`` is the base controller's memory (residual mode) and ``episode_start`` resets it.

    ``inference="float64"`` (default) computes deterministic actions with the network's weights in
    float64 numpy (:mod:`train.inference`: machine- and thread-independent to far below the printed
    digits, and 5x faster than SB3's call); ``"sb3"`` (or a policy it does not support, or
    ``deterministic=False``) uses ``model.predict`` (float32 torch).
    """

    def __init__(self, model, config: dict, base_policy=None, vecnormalize=None, u_max_env=None, inference: str = "float64",
                 safety=None):
        if inference not in ("float64", "sb3"):
            raise ValueError(f"`inference` must be 'float64' or 'sb3', got {inference!r}")
        self.model = model
        self.inference = inference
        self._actor = None
        if inference == "float64":
            from train.inference import numpy_actor

            self._actor = numpy_actor(model)
        #: the :class:`baselines.safety.SafetyFilter` certifying the actions, or None (off). With
        #: it, ``state`` is the pair ``(base controller's memory, filter's memory)``.
        self.safety = safety
        self.config = config
        self.base_policy = base_policy
        self.vecnormalize = vecnormalize
        self.name = config["name"]
        self.mode = config["mode"]
        self.u_max_train = np.asarray(config["u_max"], dtype=np.float64)
        self.u_max = self.u_max_train if u_max_env is None else np.asarray(u_max_env, dtype=np.float64)
        self.obs_high = np.asarray(config["obs_high"], dtype=np.float64)
        obs_cfg = config["observation"]
        self.multiscale = obs_cfg["wrapper"] == "multiscale"
        self.scales = tuple(obs_cfg.get("scales") or ())
        self.power = float(config.get("action", {}).get("power", 1.0))
        self.residual = config.get("residual")
        if self.mode == "residual" and base_policy is None:
            raise ValueError("a residual model needs its base policy")

    def _features(self, obs: np.ndarray, u_base) -> np.ndarray:
        x = obs.astype(np.float32)
        if self.residual is not None and self.residual["append_base_action"]:
            a_base = np.clip(u_base / self.u_max_train, -1.0, 1.0).astype(np.float32)
            x = np.concatenate([x, a_base], axis=-1)
        if self.multiscale:
            x = multiscale_features(x, self.obs_high, self.scales)
        if self.vecnormalize is not None:
            x = self.vecnormalize.normalize_obs(x)
        return x

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(observation)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        n = obs.shape[0]
        starts = np.ones(n, bool) if episode_start is None else np.atleast_1d(np.asarray(episode_start, bool))
        safety_state = None
        if self.safety is not None:
            state, safety_state = (None, None) if state is None else state
        act, state = self.propose(obs, state, starts, deterministic)
        if self.safety is not None:
            act, safety_state = self.safety.certify_action(obs, act, safety_state, starts, self.handover(obs))
            state = (state, safety_state)
        return (act[0] if single else act), state

    def handover(self, obs: np.ndarray) -> np.ndarray:
        """Rows of raw observations ``(N, 9)`` in the policy's designed hand-over to its base expert: a
        residual gated off (``t >= t_off + t_fade``, the expert's ``Ts``), whose action there is its
        base's by design. The safety net counts a replaced step there as hand-over, not as an
        intervention (:mod:`baselines.safety`)."""
        obs = np.asarray(obs).reshape(-1, np.asarray(obs).shape[-1])
        if self.mode != "residual" or self.residual.get("t_off") is None:
            return np.zeros(obs.shape[0], dtype=bool)
        r = self.residual
        return residual_gate(obs[:, OBS_INDEX["t"]].astype(np.float64), r["t_off"], r["t_fade"]) == 0.0

    def family_key(self) -> str | None:
        """What makes loaded policies one family that :meth:`propose_many` runs in one call: every
        setting of :meth:`propose` but the network's weights and the base expert object (each
        member keeps its own); ``None``: not stackable (no float64 actor, or a VecNormalize)."""
        if self._actor is None or self.vecnormalize is not None or not hasattr(self._actor, "signature"):
            return None
        return repr((type(self).__qualname__, self.mode, self.u_max_train.tolist(), self.u_max.tolist(),
                     self.obs_high.tolist(), self.multiscale, self.scales, self.power, self.residual,
                     type(self.base_policy).__qualname__, self._actor.signature()))

    @staticmethod
    def propose_many(members: list[LoadedPolicy], actor, obs: np.ndarray, states: list, starts: np.ndarray):
        """:meth:`propose` (deterministic) of a family (same :meth:`family_key`) on their stacked rows
        in one call: ``obs (k n, 9)``, member ``j`` on rows ``[j n, (j + 1) n)`` with its base memory
        ``states[j]``, ``actor`` their :func:`train.inference.stack_actors`. Each member's base expert
        computes its own rows. Returns ``(actions (k n, 2), [base memory of member j])``, every row
        with the bits of its member's own call (features and residual composition are row-wise)."""
        k = len(members)
        n = obs.shape[0] // k
        stacked = copy.copy(members[0])
        stacked._actor, stacked.safety = actor, None
        if stacked.mode == "residual":
            stacked.base_policy = _StackedBase([m.base_policy for m in members], n, stacked.u_max)
        act, new = stacked.propose(obs, list(states), starts, True)
        return act, (new if stacked.mode == "residual" else list(states))

    def propose(self, obs: np.ndarray, state, starts: np.ndarray, deterministic: bool = True):
        """The action before the safety net: ``(actions (N, 2), base memory)`` for raw observations
        ``(N, 9)``, the base controller's memory ``state`` and ``starts (N,)``. :meth:`predict` is
        this, then ``safety.certify_action`` (``train.evaluate.PolicyGroup`` certifies several
        policies' proposals in one call)."""
        n = obs.shape[0]
        u_base = gate = None
        if self.mode == "residual":
            u_base, state = base_control(self.base_policy, obs, state, starts, self.u_max)
            r = self.residual
            gate = residual_gate(obs[:, OBS_INDEX["t"]].astype(np.float64), r["t_off"], r["t_fade"])
        x = self._features(obs, u_base)
        if self._actor is not None and deterministic:
            if gate is not None and not gate.any() and np.isfinite(x).all():
                # The residual is off on every row (t past t_off): a finite action adds gate * a = 0,
                # so the network is not evaluated (the same actions: the base's, clipped).
                a = np.zeros((n, 2))
            else:
                a = self._actor(x)
        else:
            a, _ = self.model.predict(x, deterministic=deterministic)
        a = np.asarray(a, dtype=np.float64).reshape(n, 2)
        if self.mode == "residual":
            act = residual_control(u_base, a, np.asarray(r["scale"]), self.u_max, gate)
        else:
            act = np.clip(power_action(a, self.power) * self.u_max_train / self.u_max, -1.0, 1.0)
        return act, state


class _StackedBase:
    """The base experts of a :meth:`LoadedPolicy.propose_many` family as one base: each computes its
    member's rows with its member's memory (``state``: the list of them)."""

    def __init__(self, bases: list, n: int, u_max: np.ndarray):
        self.bases, self.n, self.u_max = bases, n, u_max

    def control(self, obs, state, episode_start):
        n, us, new = self.n, [], []
        for j, base in enumerate(self.bases):
            sl = slice(j * n, (j + 1) * n)
            u, s = base_control(base, obs[sl], state[j], episode_start[sl], self.u_max)
            us.append(u)
            new.append(s)
        return np.concatenate(us), new


#: The ``residual["base_defaults"]`` that ``train.train`` writes: the base expert's defaults it trained on.
BASE_DEFAULTS = "v2"


def base_kwargs_of(residual: dict) -> dict:
    """The base expert's keywords of a config's ``residual`` block, with the defaults it was trained on.

    Configs without ``base_defaults`` (written before issue 13) trained on the implicit expert's
    old defaults (the paper's literal first stage, the one-step estimate): those are pinned
    (:data:`baselines.implicit.LEGACY_OPTIONS`) under the keywords the config gives, so the policy
    behaves as it did in training."""
    kwargs = dict(residual.get("base_kwargs", {}))
    if residual.get("base_defaults") is None and residual.get("base_policy") in ("implicit", "auto"):
        from baselines.implicit import LEGACY_OPTIONS

        kwargs = {**LEGACY_OPTIONS, **kwargs}
    return kwargs


def _plain_name(folder: Path, value: Any, key: str) -> Path:
    if not (isinstance(value, str) and value and Path(value).name == value and value not in (".", "..")):
        raise ValueError(f"{folder / 'config.json'}: `{key}` must be a file name inside the folder, got {value!r}")
    return folder / value


def check_model_folder(path: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a model folder, after checking that it and the folder's files match
    the schema :data:`SCHEMA` (``ValueError`` naming the folder, the key and what was expected).

    Checked: the folder and its ``config.json`` exist and parse; ``schema``; the keys the loader
    reads and their types (``name``, ``env_id``, ``env_kwargs``, ``algo``, ``mode``,
    ``model_file``, ``u_max``, ``obs_high``, ``observation``, ``normalize``, ``residual``); that
    ``model_file`` is an SB3 zip (:func:`check_sb3_zip`) and ``normalize.file`` exists, both inside
    the folder. SB3 zips and ``vecnormalize.pkl`` are pickles: load only folders you trust.
    """
    folder = Path(path)
    cfg_file = folder / "config.json"
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a model folder (a directory with config.json and the model file)")
    if durable.is_partial(folder):
        raise ValueError(f"{folder}: a temporary folder that a run is writing (or a killed run left), not a model "
                         "folder; the model appears under its own name when complete (train.durable)")
    if not cfg_file.is_file():
        raise ValueError(f"{folder}: no config.json (a model folder is what train.train writes)")
    try:
        config = json.loads(cfg_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{cfg_file}: not valid JSON ({exc})") from None
    if not isinstance(config, dict):
        raise ValueError(f"{cfg_file}: expected a JSON object, got {type(config).__name__}")  # noqa: TRY004 (a file's content)
    if config.get("schema") != SCHEMA:
        raise ValueError(f"{cfg_file}: expected schema {SCHEMA!r}, got {config.get('schema')!r}")

    def need(key, ok, what):
        if key not in config or not ok(config[key]):
            got = repr(config[key])[:80] if key in config else "nothing"
            raise ValueError(f"{cfg_file}: `{key}` must be {what}, got {got}")

    def numbers(n):
        return lambda v: isinstance(v, list) and len(v) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v
        )

    need("name", lambda v: isinstance(v, str), "a string")
    need("env_id", lambda v: isinstance(v, str), "a Gymnasium id (a string)")
    if "env_kwargs" in config:
        need("env_kwargs", lambda v: isinstance(v, dict), "an object of env keywords")
    need("algo", lambda v: v in ALGOS, f"one of {list(ALGOS)}")
    need("mode", lambda v: v in ("direct", "residual"), "'direct' or 'residual'")
    need("u_max", numbers(2), "2 finite numbers")
    need("obs_high", numbers(len(OBS_INDEX)), f"{len(OBS_INDEX)} finite numbers")
    need("observation", lambda v: isinstance(v, dict) and v.get("wrapper") in ("raw", "multiscale")
         and isinstance(v.get("scales", []), (list, type(None))), "{'wrapper': 'raw' or 'multiscale', 'scales': [...]}")
    if "action" in config:
        need("action", lambda v: isinstance(v, dict) and isinstance(v.get("power", 1.0), (int, float)), "{'power': a number}")
    need("normalize", lambda v: isinstance(v, dict) and isinstance(v.get("obs"), bool), "{'obs': true/false, 'file': ...}")
    if config["mode"] == "residual":
        need("residual", lambda v: isinstance(v, dict) and {"base_policy", "scale", "t_off", "t_fade",
                                                             "append_base_action"} <= set(v),
             "an object with base_policy, scale, t_off, t_fade and append_base_action (a residual model)")
    check_sb3_zip(_plain_name(folder, config.get("model_file"), "model_file"))
    if config["normalize"]["obs"]:
        stats = _plain_name(folder, config["normalize"].get("file"), "normalize.file")
        if not stats.is_file():
            raise ValueError(f"{cfg_file}: `normalize.file` names {stats.name}, which is not in the folder")
    return config


#: ``load_policy``'s default ``safety``: the safety net's default options.
SAFETY_DEFAULT = "default"


def load_model(path: str | Path, device: str = "cpu", *, for_inference: bool = False):
    """The SB3 model of a model folder (checked first, :func:`check_model_folder`), for
    :func:`load_policy`'s ``model`` (one load for policies built for several envs). A pickle: load
    only folders you trust.

    ``for_inference=True``: where :func:`train.inference.read_inference_model` reads the save (SAC
    and TD3 MLPs), a :class:`train.inference.InferenceModel` instead: the float64 actor and the
    spaces, without importing torch or SB3 (about 3 s of a fresh process), the SB3 model loaded
    only if something else of it is asked for; the same actions bitwise."""
    path = Path(path)
    config = check_model_folder(path)
    if for_inference:
        from train.inference import read_inference_model

        light = read_inference_model(path / config["model_file"], config["algo"], device)
        if light is not None:
            return light
    return load_sb3(config["algo"], path / config["model_file"], device)


def load_policy(path: str | Path, env: Any = None, device: str = "cpu", *, safety: Any = SAFETY_DEFAULT,
                inference: str = "float64", model: Any = None) -> LoadedPolicy:
    """Load ``models/<name>/`` (``config.json``, ``model.zip``, ``vecnormalize.pkl``) as a policy.

    The folder is checked first (:func:`check_model_folder`: a ``ValueError`` names what does not
    match the schema). **SB3 zips and ``vecnormalize.pkl`` are pickles**: loading one can run
    arbitrary code, so load only model folders you trust.

    :param path: the model folder.
    :param env: the env (or vector env) it will act in, to build the base controller from *its*
        declared facts and to map actions to *its* ``u_max``; ``None``: the training env
        (``gym.make(config["env_id"], **config["env_kwargs"])``).
    :param device: torch device for the model.
    :param inference: ``"float64"`` (deterministic actions in float64 numpy, the default) or ``"sb3"``
        (``model.predict``); see :class:`LoadedPolicy`.
    :param safety: the safety net of a *residual* model (:class:`baselines.safety.SafetyFilter`,
        built by :func:`safety_filter` for ``env`` and the model's training env): ``"default"``
        (on, default options), a dict of :meth:`SafetyFilter.for_env` keywords (on, those options),
        or ``None`` (off). Direct models never get one.
    :param model: the folder's SB3 model already loaded (:func:`load_model`; the comparison loads
        each model once per process and builds its policy for every scenario's env from it), or
        ``None``: load it. Predicting does not change it, so policies may share it.
    """
    import gymnasium as gym

    import chained_env  # noqa: F401  (registers the ids)

    path = Path(path)
    config = check_model_folder(path)
    if config.get("loader") == "imitation":  # a direct policy with its own memory (train.imitation, issue 14)
        from train.imitation import load_imitation_policy

        return load_imitation_policy(path, env, device=device, inference=inference, model=model)
    if model is None:
        model = load_sb3(config["algo"], path / config["model_file"], device)
    vecnorm = load_vecnormalize(path / config["normalize"]["file"]) if config["normalize"]["obs"] else None
    own_env = env is None
    if own_env:
        env = gym.make(config["env_id"], **config.get("env_kwargs", {}))
    base = None
    res = config.get("residual")
    if config["mode"] == "residual":
        base = make_base_policy(res["base_policy"], env, **base_kwargs_of(res))
    from baselines.policy import env_facts

    u_max_env = env_facts(env).u_max
    net = safety_filter(config, env, safety) if config["mode"] == "residual" else None
    if own_env:
        env.close()
    return LoadedPolicy(model, config, base, vecnorm, u_max_env, inference=inference, safety=net)


def safety_filter(config: dict, env: Any, safety: Any = SAFETY_DEFAULT):
    """The :class:`baselines.safety.SafetyFilter` of a model (``config.json`` as a dict) acting in
    ``env``, from ``safety`` as :func:`load_policy` takes it (``None``: no filter)."""
    if safety is None:
        return None
    from baselines.safety import SafetyFilter, TrainingRegion

    if isinstance(safety, SafetyFilter):
        return safety
    if safety == SAFETY_DEFAULT:
        safety = {}
    if not isinstance(safety, dict):
        raise TypeError(f"`safety` must be 'default', a dict of SafetyFilter.for_env keywords, a SafetyFilter or None, got {safety!r}")
    return SafetyFilter.for_env(env, TrainingRegion.from_config(config), **safety)


# -- policies by name or path: what the command lines resolve ----------------------------------------
REPO = Path(__file__).resolve().parent.parent
#: A model folder trained with seed ``k`` ends in ``_s<k>`` (``train.train``'s run names).
SEED_SUFFIX = re.compile(r"^(?P<base>.+)_s(?P<seed>\d+)$")
GROUP_PREFIX = "group:"


@dataclass(frozen=True)
class PolicySpec:
    """A policy to evaluate: ``make(env)`` builds it for a (vector) env; ``source`` says where from.

    A *seed group* (``members`` not empty: the same recipe trained with several seeds) is one row
    of the comparison: its members run as policies of their own, and their metrics are aggregated
    per training seed first (:func:`train.evaluate.aggregate_seed_groups`); ``make`` builds its
    first member.
    """

    name: str
    description: str
    make: Callable[[Any], Any]
    source: str
    key: str = ""
    """What named it on the command line (a worker process resolves it again from this)."""
    members: tuple[PolicySpec, ...] = ()
    """The training seeds of a seed group (each a model folder's spec); empty for a single policy."""


def available_policies() -> dict[str, str]:
    """Names usable in ``--policies`` (besides model paths and seed groups) with their descriptions."""
    return available_controllers()


def _model_dirs(root: Path) -> list[Path]:
    """Model folders under ``root``: those with a ``config.json`` and the model file it names. Hidden
    names are skipped: ``.<name>.partial-<pid>`` is a folder a run is still writing (or a killed run
    left; :mod:`train.durable`)."""
    found = []
    for cfg in sorted(root.glob("*/config.json")):
        if durable.is_temporary(cfg.parent):
            continue
        try:
            model_file = json.loads(cfg.read_text()).get("model_file", "model.zip")
        except (OSError, json.JSONDecodeError):
            continue
        if (cfg.parent / model_file).is_file():
            found.append(cfg.parent)
    return found


def _model_roots() -> list[Path]:
    return list(dict.fromkeys(p.resolve() for p in (Path.cwd() / "models", REPO / "models") if p.is_dir()))


def shipped_models() -> list[Path]:
    """Every model folder under ``./models`` and the repository's ``models/``."""
    return [d for root in _model_roots() for d in _model_dirs(root)]


HEADLINE_FAMILIES = ("sac_residual_v3", "dagger_direct")
"""The shipped model families (``<family>_s<k>``, five training seeds each) that ``--quick`` compares."""


def default_policies(quick: bool = False) -> list[str]:
    """The experts (``fixed_time``, ``implicit``) and every shipped model folder; with ``quick``, only
    the folders of :data:`HEADLINE_FAMILIES` (train.compare groups each family's seeds into one row)."""
    names = [n for n in EXPERTS if n in available_policies()]
    models = [p for p in shipped_models() if not quick or SEED_SUFFIX.match(p.name)
              and SEED_SUFFIX.match(p.name)["base"] in HEADLINE_FAMILIES]
    return names + [str(p) for p in models]


class _DirectZipPolicy:
    """A bare SB3 zip as a direct policy on the raw observation (VecNormalize stats if beside it).

    Its actions are taken in units of ``u_max_train`` (the RL default's) and re-expressed in the
    evaluated env's, so a scenario with other bounds saturates the same physical control.
    """

    def __init__(self, model, vecnormalize, u_max_train, u_max_env):
        from train.inference import numpy_actor

        self.model, self.vecnormalize = model, vecnormalize
        self._actor = numpy_actor(model)  # float64 numpy actions (train.inference); None: model.predict
        self.ratio = np.asarray(u_max_train, dtype=np.float64) / np.asarray(u_max_env, dtype=np.float64)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=np.float32)
        if self.vecnormalize is not None:
            obs = self.vecnormalize.normalize_obs(obs)
        if self._actor is not None and deterministic:
            a = self._actor(obs)
        else:
            a, _ = self.model.predict(obs, deterministic=deterministic)
        a = np.asarray(a, dtype=np.float64).reshape(np.shape(observation)[:-1] + (2,))
        return np.clip(np.clip(a, -1.0, 1.0) * self.ratio, -1.0, 1.0), state


def load_zip(path: str | Path, env: Any, device: str = "cpu") -> _DirectZipPolicy:
    """A bare SB3 ``.zip`` (any algorithm of :data:`train.registry.ALGOS`, told from the zip) as a
    direct policy on the raw observation for ``env``, with the ``vecnormalize.pkl`` beside it if
    there is one. A pickle: load only files you trust."""
    from chained_env import EnvParams

    path = Path(path)
    model = load_sb3(zip_algo(path), path, device)
    stats = path.parent / "vecnormalize.pkl"
    vecnorm = load_vecnormalize(stats) if stats.is_file() else None
    return _DirectZipPolicy(model, vecnorm, EnvParams().u_max, env.unwrapped.params.u_max)


def _unique(name: str, taken: set[str]) -> str:
    base, k = name, 2
    while name in taken:
        name, k = f"{base}_{k}", k + 1
    return name


def _model_spec(path: Path, device: str, taken: set[str]) -> PolicySpec:
    """The spec of a model folder (checked against the ``config.json`` schema before anything is
    unpickled; loaded by :func:`load_policy`) or of a bare SB3 zip (:func:`load_zip`)."""
    folder = path if path.is_dir() else path.parent
    cfg_file = folder / "config.json"
    name = folder.name if path.is_dir() or (path.suffix == ".zip" and cfg_file.is_file()) else path.stem
    name = _unique(name, taken)
    if cfg_file.is_file():
        cfg = check_model_folder(folder)
        desc = f"{cfg.get('algo', '?')} {cfg.get('mode', '?')} model ({folder})"
        return PolicySpec(name, desc, _folder_maker(folder, device), str(folder))
    if path.suffix != ".zip" or not path.is_file():
        raise ValueError(f"{path}: not a model folder (no config.json) nor a .zip file")
    zip_algo(path)  # an SB3 save whose algorithm can be told, or ValueError
    return PolicySpec(name, f"SB3 zip, direct ({path})", lambda env: load_zip(path, env, device), str(path))


def _folder_maker(folder: Path, device: str) -> Callable[[Any], Any]:
    """``env -> load_policy(folder, env)``, loading the SB3 model once (on the first call) for
    every env it is called with: a comparison builds each policy once per scenario (its float64
    actor read without torch where it can be, :func:`load_model`'s ``for_inference``)."""
    loaded: list[Any] = []

    def make(env):
        if not loaded:
            loaded.append(load_model(folder, device, for_inference=True))
        return load_policy(folder, env, device=device, model=loaded[0])

    return make


def _is_glob(text: str) -> bool:
    return any(c in text for c in "*?[")


def seed_group_members(pattern: str) -> list[Path]:
    """The model folders of a seed group: ``NAME`` (the folders ``NAME_s<k>`` under ``./models`` and
    the repository's ``models/``) or a glob of folders (``models/sac_residual_v3_s*``), sorted by
    training seed."""
    if _is_glob(pattern) or "/" in pattern or Path(pattern).is_dir():
        paths = [Path(p) for p in sorted(glob.glob(pattern))] if _is_glob(pattern) else [Path(pattern)]
        found = [p for p in paths if (p / "config.json").is_file()]
    else:
        found = [d for root in _model_roots() for d in _model_dirs(root)
                 if (m := SEED_SUFFIX.match(d.name)) is not None and m["base"] == pattern]
    found = list(dict.fromkeys(found))

    def seed(p: Path):
        m = SEED_SUFFIX.match(p.name)
        return (0, int(m["seed"]), p.name) if m else (1, 0, p.name)

    return sorted(found, key=seed)


def _group_name(pattern: str, members: list[Path]) -> str:
    """``NAME`` for ``group:NAME``; for a glob, the members' common ``<base>`` of ``<base>_s<k>``."""
    bases = {m["base"] for p in members if (m := SEED_SUFFIX.match(p.name)) is not None}
    if len(bases) == 1 and all(SEED_SUFFIX.match(p.name) for p in members):
        return bases.pop()
    return re.sub(r"[*?\[\]]+", "", Path(pattern).name).rstrip("_") or "group"


def _group_spec(raw: str, pattern: str, device: str, taken: set[str]) -> PolicySpec:
    paths = seed_group_members(pattern)
    if not paths:
        raise ValueError(f"seed group {raw!r}: no model folder matches (a group is group:NAME for the folders "
                         f"models/NAME_s<k>, or a glob of model folders such as 'models/sac_residual_s*')")
    members = []
    for p in paths:
        m = _model_spec(p, device, taken)
        members.append(dataclasses.replace(m, key=str(p)))
        taken.add(m.name)
    modes = {json.loads((p / "config.json").read_text()).get("mode") for p in paths}
    if len(modes) > 1:
        raise ValueError(f"seed group {raw!r} mixes direct and residual models ({', '.join(map(str, paths))})")
    name = _unique(_group_name(pattern, paths), taken)
    desc = f"seed group of {len(members)}: {', '.join(m.name for m in members)}"
    return PolicySpec(name, desc, members[0].make, members[0].source, members=tuple(members))


def group_seeds(names) -> list[str]:
    """``names`` with the model folders ``<base>_s<k>`` that share a base (two or more) replaced,
    at the first one's place, by the seed group ``group:<dir>/<base>_s*`` (``--seed-groups``)."""
    names = list(names)
    bases: dict[tuple[str, str], list[str]] = {}
    for n in names:
        p = Path(n)
        m = SEED_SUFFIX.match(p.name)
        if m is not None and (p / "config.json").is_file():
            bases.setdefault((str(p.parent), m["base"]), []).append(n)
    out: list[str] = []
    for n in names:
        p = Path(n)
        m = SEED_SUFFIX.match(p.name)
        key = (str(p.parent), m["base"]) if m is not None else None
        if key in bases and len(bases[key]) > 1:
            group = f"{GROUP_PREFIX}{Path(key[0]) / key[1]}_s*"
            if group not in out:
                out.append(group)
        else:
            out.append(n)
    return out


def resolve_policies(names, device: str = "cpu") -> list[PolicySpec]:
    """Policies by name or path; an unknown one raises ``ValueError`` listing the valid names.

    A name is a controller of :data:`train.registry.CONTROLLERS` (or ``zero``/``random``), a model
    folder (``config.json``), a bare SB3 ``.zip``, or a seed group: ``group:NAME`` (the folders
    ``models/NAME_s<k>``), ``group:GLOB``, or a quoted glob of model folders matching two or more
    (``'models/sac_residual_s*'``), evaluated as one policy (:class:`PolicySpec`'s ``members``).
    """
    avail = available_policies()
    specs: list[PolicySpec] = []
    taken: set[str] = set()
    for raw in dict.fromkeys(names):
        if raw in avail:
            specs.append(PolicySpec(raw, avail[raw], make_controller(raw), "builtin"))
        elif raw in CONTROLLERS:
            raise ValueError(f"policy {raw!r} needs {CONTROLLERS[raw][0]}, which is not available here")
        elif raw.startswith(GROUP_PREFIX):
            specs.append(_group_spec(raw, raw[len(GROUP_PREFIX):], device, taken))
        elif Path(raw).exists():
            specs.append(_model_spec(Path(raw), device, taken))
        elif _is_glob(raw) and len(seed_group_members(raw)) > 1:
            specs.append(_group_spec(raw, raw, device, taken))
        elif _is_glob(raw) and len(found := seed_group_members(raw)) == 1:
            specs.append(_model_spec(found[0], device, taken))
        else:
            raise ValueError(
                f"unknown policy {raw!r}; valid names: {', '.join(avail)}, or the path of a model folder "
                f"(with config.json) or an SB3 .zip, or a seed group (group:NAME or a glob of model folders)"
            )
        specs[-1] = dataclasses.replace(specs[-1], key=raw)
        taken.add(specs[-1].name)
    return specs

# -- command line: the final table -------------------------------------------------------------------
TABLE = (
    ("success", "success", "{:.0%}"),
    ("settling_time", "settling time [s] (median)", "{:.2f}"),
    ("ise", "ISE", "{:.3g}"),
    ("rms_after_T", "RMS after T", "{:.2g}"),
    ("chatter_u1", "chatter u1", "{:.3g}"),
    ("chatter_u2", "chatter u2", "{:.3g}"),
    ("tv_rate_u1", "TV rate u1 [1/s]", "{:.3g}"),
    ("tv_rate_u2", "TV rate u2 [1/s]", "{:.3g}"),
    ("effort_l2_u1", "effort int u1^2", "{:.3g}"),
    ("effort_l2_u2", "effort int u2^2", "{:.3g}"),
    ("peak_u2", "peak u2", "{:.3g}"),
    ("episode_return", "return", "{:.1f}"),
    ("intervention_rate", "safety interventions", "{:.1%}"),
    ("handover_rate", "designed hand-over", "{:.1%}"),
)


def _policy_from_name(name: str, env):
    if name in BASE_POLICIES or name == "auto":
        return make_base_policy(name, env)
    if name in CONTROLLERS:  # the other built-in controllers (pd, pd_textbook, ...): train.registry
        return make_controller(name)(env)
    return load_policy(name, env)


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    """``python -m train.policies [--seeds 1000 ... ] [--write-eval] POLICY ...``: the metric table on test seeds.
    ``python -m train.policies show FOLDER ...``: what a model folder expects (:func:`train.model_info.show`).

    POLICY is a controller name of ``train.registry`` (``implicit``, ``fixed_time``, ``pd``,
    ``pd_textbook``, ...) or a model folder. Prints a
    markdown table (mean over episodes, median settling time); ``--write-eval`` stores each model's
    row under ``"test"`` in its ``eval.json``.
    """
    import argparse
    import sys

    import gymnasium as gym

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["show"]:  # python -m train.policies show FOLDER ...: what a model folder expects (train.model_info)
        shown = argparse.ArgumentParser(prog="python -m train.policies show",
                                        description="what a model folder expects: observation wrappers and features, "
                                                    "action mapping, VecNormalize, the lines to load and predict")
        shown.add_argument("folders", nargs="+", help="model folders (with config.json)")
        texts = {}
        for folder in shown.parse_args(argv[1:]).folders:
            try:
                texts[folder] = show_model(folder)
            except ValueError as err:
                shown.error(str(err))
            print(texts[folder] + "\n")
        return texts
    parser = argparse.ArgumentParser(description="control metrics of policies on ChainedTracking-v0 test seeds")
    parser.add_argument("policies", nargs="+", help="controller names (train.registry) or model folders")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(1000, 1020)), help="reset seeds")
    parser.add_argument("--env-id", default="ChainedTracking-v0")
    parser.add_argument("--write-eval", action="store_true",
                        help="store the rows in each model's eval.json and rewrite its model card (README.md)")
    parser.add_argument("--update-readme", action="store_true",
                        help="rewrite the table between <!-- policies-test:begin/end --> in the repository's README.md")
    args = parser.parse_args(argv)
    env = gym.make(args.env_id)
    table = {}
    for name in args.policies:
        start = time.time()
        rows = evaluate_control(_policy_from_name(name, env), args.seeds, args.env_id)
        table[name] = {**aggregate(rows), "eval_wall_s": time.time() - start}
        if args.write_eval and Path(name, "eval.json").exists():
            path = Path(name, "eval.json")
            data = json.loads(path.read_text())
            data["test"] = {"seeds": args.seeds, "env_id": args.env_id, **table[name]}
            path.write_text(json.dumps(data, indent=2) + "\n")
            from train.model_card import card

            Path(name, "README.md").write_text(card(name))
    md = test_table(table)
    print(f"{args.env_id}, {len(args.seeds)} test seeds ({args.seeds[0]}..{args.seeds[-1]})\n")
    print(md)
    if args.update_readme:
        seeds = args.seeds
        seed_arg = (f"$(seq {seeds[0]} {seeds[-1]})" if seeds == list(range(seeds[0], seeds[-1] + 1))
                    else " ".join(map(str, seeds)))
        names = " ".join("models/*" if n == "models/*" else n for n in _collapse_models(args.policies))
        command = f"python -m train.policies {names} --seeds {seed_arg} --write-eval --update-readme"
        readme = Path(__file__).resolve().parent.parent / "README.md"
        ok = replace_between(readme, "policies-test", f"Regenerate this table (and each model's eval.json "
                             f"\"test\" and model card) with:\n\n```bash\n{command}\n```\n\n{md}\n\n"
                             f"{tolerance_note()}.")
        print(f"{'updated' if ok else 'no policies-test block in'} {readme}")
    return table


def _collapse_models(names: list[str]) -> list[str]:
    """The command-line names, with every model folder under ``models/`` written as ``models/*`` once."""
    out: list[str] = []
    for n in names:
        if Path(n).parent.name == "models" and (Path(n) / "config.json").is_file():
            if "models/*" not in out:
                out.append("models/*")
        else:
            out.append(n)
    return out


def _role(name: str) -> str:
    if name in BASE_POLICIES:
        return "expert"
    if name in CONTROLLERS:
        return "classical"
    try:
        mode = json.loads(Path(name, "config.json").read_text()).get("mode", "direct")
    except (OSError, json.JSONDecodeError):
        return "?"
    return f"learned {mode}"


def test_table(table: dict[str, dict[str, float]]) -> str:
    """The markdown table of :func:`main` (policy, role, then :data:`TABLE`'s columns)."""
    lines = ["| policy | role | " + " | ".join(h for _, h, _ in TABLE) + " |", "|---" * (len(TABLE) + 2) + "|"]
    for name, m in table.items():
        label = f"{name} expert" if name in BASE_POLICIES else name if name in CONTROLLERS else Path(name).name
        lines.append(f"| {label} | {_role(name)} | " + " | ".join(
            "-" if k not in m else "never" if k == "settling_time" and m[k] == float("inf") else fmt.format(m[k])
            for k, _, fmt in TABLE) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
