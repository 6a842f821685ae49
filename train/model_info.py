"""What a model folder expects, for a plain-SB3 user: ``python -m train.policies show models/NAME``.

A shipped network does not take the env's raw 9-dim observation: a residual takes multi-scale
features and the expert's action, a direct one multi-scale features (or, for ``train.imitation``'s
DAgger policies, features with the policy's own disturbance estimate), and its action goes through
a power map or a residual composition. :func:`show` prints, from the folder's ``config.json``:
the observation the network takes (its wrappers and every input feature, in order), the action
mapping, the VecNormalize statistics, and the exact lines to load and predict, with
:func:`train.policies.load_policy` (the wrappers applied inside) and with plain SB3.

SB3 itself says, when the raw observation goes into such a network,
``Unexpected observation shape (9,) for Box environment, please use (23,) or (n_env, 23) for the
observation shape``: the 23 (or 21, or 33) is the number of features listed here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .model_card import _sb3_snippet, _wrappers, observation_features

__all__ = ["SB3_SHAPE_ERROR", "show"]

#: The start of SB3's error when a network gets the env's raw observation instead of its features.
SB3_SHAPE_ERROR = "Unexpected observation shape (9,) for Box environment"


def _features(cfg: dict[str, Any]) -> list[str]:
    if cfg.get("loader") == "imitation":
        return list(cfg["imitation"]["features"])
    return observation_features(cfg)


def _action(cfg: dict[str, Any]) -> str:
    u_max = tuple(cfg["u_max"])
    if cfg.get("loader") == "imitation":
        p = cfg["imitation"]["spec"]["power"]
        return (f"tanh output a in [-1, 1]^2; control u = sign(a) |a|^{p:g} * u_max, u_max = {u_max}; "
                "env action = u / u_max of the env it acts in")
    res = cfg.get("residual")
    if cfg["mode"] == "residual":
        t_off = "always" if res["t_off"] is None else f"while t < {res['t_off']:.4f} s (the expert's Ts), then 0"
        return (f"a residual: u = clip(u_{res['base_policy']} + {list(res['scale'])} * a, +-u_max), {t_off}; "
                f"u_max = {u_max}")
    power = float(cfg.get("action", {}).get("power", 1.0))
    if power != 1.0:
        return f"env action = sign(a) |a|^{power:g} (PowerAction), in units of u_max = {u_max}"
    return f"env action = a, in units of u_max = {u_max}"


def _normalize(cfg: dict[str, Any], folder: Path) -> str:
    norm = cfg.get("normalize") or {}
    if not norm.get("obs"):
        return "none"
    return (f"observations normalised by the VecNormalize statistics in {folder / norm['file']} "
            "(frozen: training = False, no reward normalisation at test time)")


def show(folder: str | Path) -> str:
    """The text of ``python -m train.policies show FOLDER`` (see the module docstring)."""
    folder = Path(folder)
    cfg_file = folder / "config.json"
    if not cfg_file.is_file():
        raise ValueError(f"{folder}: not a model folder (no config.json); `show` describes what train.train or "
                         "train.imitation wrote")
    cfg = json.loads(cfg_file.read_text())
    feats = _features(cfg)
    rel = folder.as_posix().rstrip("/")
    imitation = cfg.get("loader") == "imitation"
    kind = ("direct, trained by DAgger (train.imitation)" if imitation else
            f"{cfg['mode']}" + (f" on the {cfg['residual']['base_policy']} expert" if cfg["mode"] == "residual" else ""))
    out = [f"{rel}: {cfg['algo'].upper()}, {kind}; env {cfg['env_id']}"
           + (f" {cfg['env_kwargs']}" if cfg.get("env_kwargs") else "") + f", u_max {tuple(cfg['u_max'])}", ""]
    out += [(f"Observation: the network takes {len(feats)} features, not the env's raw 9-vector "
             "(e1..e4, x2_ref, x4_ref, u1_ref, u2_ref, t).")]
    if imitation:
        out += ["  built by train.imitation.features(obs, d1_hat, d2_hat, spec): the policy's own one-step disturbance",
                "  estimate from its previous observation and applied action (memory through predict's state)"]
    else:
        out += ["  wrappers (innermost first):"]
        out += [f"    {k + 1}. {w.replace('`', '')}" for k, w in enumerate(_wrappers(cfg))]
    out += ["  features, in order:"]
    out += [f"    {k:2d} {f}" for k, f in enumerate(feats)]
    out += ["", f"Action: {_action(cfg)}", f"VecNormalize: {_normalize(cfg, folder)}", ""]
    out += ["Load and predict on the raw observation (the wrappers, normalisation and expert applied inside):", "",
            "    import gymnasium as gym",
            "    import chained_env",
            "    from train.policies import load_policy",
            "",
            f"    env = gym.make({cfg['env_id']!r})",
            f"    policy = load_policy({rel!r}, env)",
            "    obs, _ = env.reset(seed=1000)",
            "    state, start, done = None, True, False",
            "    while not done:",
            "        action, state = policy.predict(obs, state, episode_start=start, deterministic=True)",
            "        obs, reward, terminated, truncated, info = env.step(action)",
            "        start, done = False, terminated or truncated", ""]
    if imitation:
        out += [f"Plain SB3: TD3.load({rel + '/' + cfg['model_file']!r}) is the network alone; its input is",
                "train.imitation.features(...) with the policy's memory, which load_policy computes.", ""]
    else:
        out += ["Plain SB3 (the same wrappers rebuilt; float32 torch inference):", ""]
        out += ["    " + line if line else "" for line in _sb3_snippet(cfg, rel).splitlines()]
        out += [""]
    out += [f"If SB3 says \"{SB3_SHAPE_ERROR}, please use ({len(feats)},) ...\", the env's raw observation",
            f"went into the network: wrap the env as above, or use load_policy. (python -m train.policies show {rel})"]
    return "\n".join(out)
