"""Model cards: ``models/<name>/README.md`` from the folder's ``config.json`` and ``eval.json``.

    python -m train.model_card models/*          # (re)write every card
    python -m train.model_card --check models/*  # exit 1 if a card is missing or stale

A card says what the model is, the command that trained it, the observation features and wrappers
it expects, how to load it (:func:`train.policies.load_policy`, and plain SB3 with the same
wrappers), and its test results (``eval.json``'s ``"test"``, written by
``python -m train.policies ... --write-eval``). Everything in it comes from those two files, so a
card is regenerated, never edited.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["card", "main", "observation_features"]

_ALGO_CLASS = {"sac": "SAC", "td3": "TD3", "ppo": "PPO", "a2c": "A2C", "ddpg": "DDPG", "tqc": "TQC"}


def observation_features(cfg: dict[str, Any]) -> list[str]:
    """The agent's observation, feature by feature (what the network's input columns are)."""
    raw = ["e1", "e2", "e3", "e4", "x2_ref", "x4_ref", "u1_ref", "u2_ref", "t"]
    res = cfg.get("residual") or {}
    extra = ["u1_base / u_max1", "u2_base / u_max2"] if res.get("append_base_action") else []
    obs = cfg["observation"]
    if obs["wrapper"] == "multiscale":
        feats = [f"tanh({e} / {s:g})" for e in raw[:4] for s in obs["scales"]]
        feats += [f"{r} / {cfg['obs_high'][k + 4]:.4g}" for k, r in enumerate(raw[4:])]
    else:
        feats = list(raw)
    feats += [f"{x} (clipped to [-1, 1])" for x in extra]
    if cfg["normalize"]["obs"]:
        feats = [f"VecNormalize({f})" for f in feats]
    return feats


def _wrappers(cfg: dict[str, Any]) -> list[str]:
    out = [f"`gym.make({cfg['env_id']!r}{', **' + repr(cfg['env_kwargs']) if cfg.get('env_kwargs') else ''})`"]
    res = cfg.get("residual")
    if cfg["mode"] == "residual":
        t_off = "always on" if res["t_off"] is None else f"only while t < {res['t_off']:.4f} s (the expert's Ts)"
        out.append(f"`ResidualAction` over the `{res['base_policy']}` expert: u = clip(u_base + "
                   f"{res['scale']} * a, +-u_max), {t_off}"
                   + (", with the base action appended to the observation" if res["append_base_action"] else ""))
    power = float(cfg.get("action", {}).get("power", 1.0))
    if power != 1.0:
        out.append(f"`PowerAction({power:g})`: env action = sign(a) |a|^{power:g}")
    if cfg["observation"]["wrapper"] == "multiscale":
        out.append(f"`MultiScaleObservation(scales={tuple(cfg['observation']['scales'])})`")
    if cfg["normalize"]["obs"]:
        out.append(f"`VecNormalize` statistics from `{cfg['normalize']['file']}` (frozen: `training = False`, "
                   "no reward normalisation at test time)")
    return out


def _sb3_snippet(cfg: dict[str, Any], folder: str) -> str:
    cls = _ALGO_CLASS.get(cfg["algo"], cfg["algo"].upper())
    module = "sb3_contrib" if cfg["algo"] == "tqc" else "stable_baselines3"
    lines = ["import gymnasium as gym", "import chained_env  # registers the env ids",
             f"from {module} import {cls}"]
    imports = []
    if cfg["observation"]["wrapper"] == "multiscale":
        imports.append("MultiScaleObservation")
    power = float(cfg.get("action", {}).get("power", 1.0))
    if power != 1.0:
        imports.append("PowerAction")
    if imports:
        lines.append(f"from chained_env.wrappers import {', '.join(imports)}")
    if cfg["mode"] == "residual":
        lines.append("from train.policies import residual_wrapper")
    kw = f", **{cfg['env_kwargs']!r}" if cfg.get("env_kwargs") else ""
    lines += ["", f"env = gym.make({cfg['env_id']!r}{kw})"]
    res = cfg.get("residual")
    if cfg["mode"] == "residual":
        lines.append(f"env = residual_wrapper(env, base={res['base_policy']!r}, scale={tuple(res['scale'])}, "
                     f"t_off={res['t_off']!r}, t_fade={res['t_fade']!r}, append_base_action={res['append_base_action']!r})")
    if power != 1.0:
        lines.append(f"env = PowerAction(env, {power:g})")
    if cfg["observation"]["wrapper"] == "multiscale":
        lines.append(f"env = MultiScaleObservation(env, scales={tuple(cfg['observation']['scales'])})")
    lines.append(f"model = {cls}.load({folder + '/' + cfg['model_file']!r}, device='cpu')")
    if cfg["normalize"]["obs"]:
        lines += ["import pickle", f"with open({folder + '/' + cfg['normalize']['file']!r}, 'rb') as f:",
                  "    vecnorm = pickle.load(f)", "vecnorm.training = False"]
    lines += ["obs, _ = env.reset(seed=1000)", "done = False", "while not done:"]
    x = "vecnorm.normalize_obs(obs)" if cfg["normalize"]["obs"] else "obs"
    lines += [f"    action, _ = model.predict({x}, deterministic=True)",
              "    obs, reward, terminated, truncated, info = env.step(action)",
              "    done = terminated or truncated"]
    return "\n".join(lines)


_TEST_COLS = (("success", "success", "{:.0%}"), ("settling_time", "settling [s] (median)", "{:.2f}"),
              ("ise", "ISE", "{:.3g}"), ("rms_after_T", "RMS e after T", "{:.2g}"),
              ("chatter_u2", "chatter u2", "{:.3g}"), ("tv_rate_u1", "TV rate u1", "{:.3g}"),
              ("effort_l2_u1", "int u1^2", "{:.3g}"), ("peak_u2", "peak u2", "{:.3g}"),
              ("episode_return", "return", "{:.1f}"))
#: The safety net's two shares (:mod:`baselines.safety`), for a model evaluated behind it.
_SAFETY_COLS = (("intervention_rate", "safety interventions", "{:.1%}"), ("handover_rate", "designed hand-over", "{:.1%}"))


def card(folder: str | Path) -> str:
    """The markdown card of one model folder (``config.json`` and, if present, ``eval.json``)."""
    folder = Path(folder)
    cfg = json.loads((folder / "config.json").read_text())
    if cfg.get("loader") == "imitation":  # train.imitation's direct policies describe themselves (issue 14)
        from train.imitation import card as imitation_card

        return imitation_card(folder)
    ev = json.loads((folder / "eval.json").read_text()) if (folder / "eval.json").is_file() else {}
    rel = f"models/{folder.name}"
    name, mode, algo = cfg["name"], cfg["mode"], cfg["algo"].upper()
    res = cfg.get("residual")
    if mode == "residual":
        what = (f"{algo} trained as a **residual** on the `{res['base_policy']}` fixed-time expert "
                f"(`chained_env.wrappers.ResidualAction`): the agent adds `{res['scale']} * a` to the expert's "
                f"control, " + ("always." if res["t_off"] is None else
                                f"only while `t < {res['t_off']:.4f} s` (the expert's Ts); from then on the expert acts alone."))
    else:
        what = f"{algo} trained **directly** (from scratch): the agent's action is the control, in units of `u_max`."
    feats = observation_features(cfg)
    args = cfg.get("args", {})
    out = [
        f"# {name}", "",
        "<!-- generated by `python -m train.model_card models/*` from config.json and eval.json: do not edit -->", "",
        what, "",
        (f"- env: `{cfg['env_id']}` (dt = {args.get('dt', '?')} s, u_max = {tuple(cfg['u_max'])})"
         + (f", kwargs {cfg['env_kwargs']}" if cfg.get("env_kwargs") else "")),
        f"- role in `python -m train.compare`: learned {mode}",
        (f"- training: {cfg.get('total_timesteps', '?')} env steps (of {args.get('total_timesteps', '?')} asked; "
         f"the wall-time limit was {args.get('max_wall_minutes', '?')} min), seed {cfg.get('seed', '?')}, "
         f"{cfg.get('wall_time_s', float('nan')) / 60:.1f} min wall"),
        "- versions: " + ", ".join(f"{k} {v}" for k, v in cfg.get("versions", {}).items()),
        "", "## Training command", "", "```bash", cfg.get("command", "?"), "```", "",
        "## Observation and wrappers", "",
        ("The network does **not** take the env's raw 9-vector: "
         f"it takes {len(feats)} features, built by this wrapper stack (innermost first):"), "",
        *[f"{k + 1}. {w}" for k, w in enumerate(_wrappers(cfg))], "",
        f"Its {len(feats)} input features, in order: " + ", ".join(f"`{f}`" for f in feats) + ".", "",
        "## Load it", "",
        ("As a policy on the raw observation (the wrappers, the base expert and the residual composition are "
         "applied inside; deterministic float64 inference, the numbers below):"), "",
        "```python", "import gymnasium as gym", "import chained_env", "from train.policies import load_policy", "",
        f"env = gym.make({cfg['env_id']!r})",
        f"policy = load_policy({rel!r}, env)        # or load_policy(path) for the training env",
        "obs, _ = env.reset(seed=1000)",
        "state, start, done = None, True, False",
        "while not done:  # state: the base expert's memory; episode_start=True resets it",
        "    action, state = policy.predict(obs, state, episode_start=start, deterministic=True)",
        "    obs, reward, terminated, truncated, info = env.step(action)",
        "    start, done = False, terminated or truncated",
        "```", "",
        ("With plain SB3, rebuild the same wrappers (SB3's float32 torch inference: closed-loop metrics can "
         "differ from the table below by up to a few percent, because the loop amplifies last-bit differences; "
         "see `train/inference.py`):"), "",
        "```python", _sb3_snippet(cfg, rel), "```", "",
        (f"If SB3 says `Unexpected observation shape (9,) for Box environment, please use ({len(feats)},)`, the "
         f"env's raw observation went into the network: wrap the env as above, or use `load_policy`. "
         f"`python -m train.policies show {rel}` prints what this folder expects."), "",
        f"In a comparison: `python -m train.compare --policies implicit {rel}`.", "",
    ]
    test = ev.get("test")
    if test:
        seeds = test.get("seeds", [])
        span = f"{seeds[0]}-{seeds[-1]}" if seeds else "?"
        cols = _TEST_COLS + (_SAFETY_COLS if "intervention_rate" in test else ())
        out += ["## Test results", "",
                (f"`{test.get('env_id', cfg['env_id'])}`, {len(seeds)} test seeds ({span}, disjoint from the "
                 f"evaluation seeds {ev.get('eval_seeds', '?')} that picked the checkpoint), deterministic actions; "
                 "mean over episodes, median settling time. Regenerate with "
                 "`python -m train.policies implicit fixed_time models/* --seeds $(seq 1000 1019) --write-eval` "
                 "then `python -m train.model_card models/*`."), "",
                "| " + " | ".join(h for _, h, _ in cols) + " |", "|" + "---|" * len(cols),
                "| " + " | ".join(f.format(test[k]) if k in test else "-" for k, _, f in cols) + " |", ""]
        if "intervention_rate" in test:
            out += [("Behind the safety net (`baselines.safety`, `load_policy`'s default): *safety interventions* is "
                     "the share of steps where the net overrode the policy; *designed hand-over* the share where the "
                     "policy itself hands over to its expert by design (the residual is off from `t_off`), not "
                     "counted as interventions."), ""]
        best = ev.get("best")
        if isinstance(best, dict) and "timesteps" in best:
            out += [f"Shipped checkpoint: step {best['timesteps']} (the best on the evaluation seeds: highest success rate, then lowest ISE).", ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.model_card", description=__doc__.split("\n")[0])
    parser.add_argument("folders", nargs="+", help="model folders (with config.json)")
    parser.add_argument("--check", action="store_true", help="only check that every card is up to date")
    args = parser.parse_args(argv)
    stale = []
    for f in args.folders:
        folder = Path(f)
        if not (folder / "config.json").is_file():
            print(f"skip {folder}: no config.json", file=sys.stderr)
            continue
        text = card(folder)
        path = folder / "README.md"
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
        else:
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print("stale or missing model cards: " + ", ".join(stale) + " (python -m train.model_card models/*)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
