"""Record a policy tracking the paper's reference as a GIF (or MP4): ``python -m baselines.record_video``.

    python -m baselines.record_video                                   # docs/figures/paper_expert.gif
    python -m baselines.record_video --policy zero --out /tmp/zero.gif --seconds 5
    python -m baselines.record_video --policy implicit --out /tmp/implicit.gif
    python -m baselines.record_video --policy models/dagger_direct_s0 --env-id ChainedTracking-v0 --seed 1000 \
        --out /tmp/dagger.gif
    python -m baselines.record_video --out /tmp/expert.mp4 --fps 25

``--policy`` is any name the comparison takes (``python -m train.compare --list``: the controllers
such as ``fixed_time``, ``implicit``, ``pd``, ``zero``, ``random``; a model folder; a bare SB3
``.zip``), resolved by :func:`train.policies.resolve_policies` (this script is the one module of
:mod:`baselines` that uses ``train``, for the names; without ``train`` importable, ``fixed_time``
and ``zero`` still work). A policy with memory gets its ``state`` and ``episode_start`` as SB3's
recurrent policies do.

The scenario is ``ChainedTrackingPaper-v0`` (Section V, dt = 1e-3 s; ``--env-id`` another id) with
``horizon = --seconds``, reset with ``--seed``. The policy acts at every step, but a frame is drawn
only every ``k = frame_stride(dt, fps)`` steps (``k = 50`` at 20 fps): ``RecordVideo`` would record
all 10 000 steps of a 10 s episode. Each frame lasts ``k dt`` s, so the video plays in real time;
the last frame is held for ``HOLD_LAST`` s before a GIF loops. For a fixed-time expert (or a
residual on one), the frames show its stage (``t < Ts`` or ``t >= Ts``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.error import DependencyNotInstalled

import chained_env  # noqa: F401  (registers the ids)
from chained_env.rendering import frame_stride

from .fixed_time import FixedTimeExpert

try:  # policy names as train.compare takes them (the layer above baselines; optional here)
    from train.policies import resolve_policies
except ImportError:  # pragma: no cover - train not importable: the two built-in names only
    resolve_policies = None

__all__ = ["POLICIES", "main", "record", "write_gif"]

#: The names that work without ``train`` (any name of ``python -m train.compare --list`` works with it).
POLICIES = ("fixed_time", "zero")
HOLD_LAST = 1.5  # s the final frame stays on screen before a GIF loops
GIF_COLORS = 64  # one shared palette: the renderer uses a few flat colours, so 64 keeps text and lines clean


def _make_policy(name: str, env: gym.Env) -> tuple[Any, float | None]:
    """The policy (SB3's ``predict(obs, state, episode_start, deterministic)``) for ``env``, and its
    switching time ``Ts`` (``None`` if it has no stages)."""
    if resolve_policies is None:
        if name == "fixed_time":
            expert = FixedTimeExpert.for_env(env)
            return expert, expert.Ts
        if name == "zero":
            return _Zero(env.action_space.shape), None
        raise ValueError(f"`policy` must be one of {POLICIES} without the train package, got {name!r}")
    specs = resolve_policies([name])  # (ValueError listing the valid names)
    if specs[0].members:
        raise ValueError(f"policy {name!r} is a seed group: record one of its model folders")
    policy = specs[0].make(env)
    stages = getattr(policy, "base_policy", None) or policy  # (a residual: its expert's stages)
    Ts = getattr(stages, "Ts", None)
    return policy, (float(Ts) if Ts is not None else None)


class _Zero:
    def __init__(self, shape):
        self.zero = np.zeros(shape)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.zero, state


def write_gif(frames: list[np.ndarray], path: Path, frame_seconds: float, hold_last: float = HOLD_LAST) -> None:
    """Write RGB frames as a looping GIF with one shared palette (Pillow).

    :param frames: ``(H, W, 3)`` uint8 arrays, at least one.
    :param path: output file.
    :param frame_seconds: display time of each frame in s (GIFs round it to 10 ms).
    :param hold_last: display time of the last frame in s.
    """
    try:
        from PIL import Image
    except ImportError as exc:
        raise DependencyNotInstalled('Pillow is not installed, run `pip install "chained-env[render]"`') from exc
    # A palette from frames across the run (not just the first): colours that appear later, such
    # as the green of settled errors, keep their own entries.
    sample = [frames[i] for i in np.linspace(0, len(frames) - 1, min(len(frames), 8)).astype(int)]
    palette = Image.fromarray(np.concatenate(sample, axis=0)).quantize(GIF_COLORS, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    durations = [round(1000 * frame_seconds)] * (len(images) - 1) + [round(1000 * max(hold_last, frame_seconds))]
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=False)


def _write_mp4(frames: list[np.ndarray], path: Path, fps: float) -> None:
    try:
        from moviepy import ImageSequenceClip
    except ImportError:
        try:  # moviepy < 2
            from moviepy.editor import ImageSequenceClip
        except ImportError as exc:
            raise DependencyNotInstalled('moviepy is not installed, run `pip install "chained-env[render]"`') from exc
    clip = ImageSequenceClip(frames, fps=fps)
    clip.write_videofile(str(path), logger=None)


def record(
    out: str | Path = "docs/figures/paper_expert.gif",
    policy: str = "fixed_time",
    seconds: float = 10.0,
    fps: float = 20.0,
    *,
    env_id: str = "ChainedTrackingPaper-v0",
    seed: int = 0,
) -> dict[str, Any]:
    """Run one paper-scenario episode with ``policy`` and write its video to ``out``.

    :param out: output path; ``.gif`` (Pillow) or ``.mp4`` (moviepy).
    :param policy: a policy name as ``train.compare`` takes it (a controller such as ``"fixed_time"``,
        the corrected expert, or ``"zero"``, u = 0; a model folder; an SB3 ``.zip``).
    :param seconds: simulated time to record in s (the episode's horizon), >= dt.
    :param fps: frames per second of simulated time, > 0; the actual rate is ``1/(k dt)`` with
        ``k = ceil(1/(dt fps))``, so never more than ``fps``.
    :param env_id: the Gymnasium id (default the paper's scenario).
    :param seed: the reset seed.
    :return: a summary: ``path``, ``frames``, ``fps``, ``bytes``, ``t_end``, ``termination_reason``.
    """
    out = Path(out)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"`out` must end in .gif or .mp4, got {str(out)!r}")
    if not (fps > 0):
        raise ValueError(f"`fps` must be > 0, got {fps!r}")
    env = gym.make(env_id, render_mode="rgb_array", horizon=seconds)
    pol, switch_time = _make_policy(policy, env)
    env.unwrapped.render_switch_time = switch_time
    dt = env.unwrapped.dt
    k = frame_stride(dt, fps)
    try:
        obs, info = env.reset(seed=seed)
        frames = [env.render()]
        n, done, state, start = 0, False, None, True
        while not done:
            action, state = pol.predict(obs, state, np.array([start]), True)
            obs, _, terminated, truncated, info = env.step(action)
            start = False
            n += 1
            done = terminated or truncated
            if n % k == 0 or done:
                frames.append(env.render())
    finally:
        env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        write_gif(frames, out, k * dt)
    else:
        _write_mp4(frames, out, 1.0 / (k * dt))
    return {
        "path": str(out),
        "frames": len(frames),
        "fps": 1.0 / (k * dt),
        "bytes": out.stat().st_size,
        "t_end": float(info["t"]),
        "termination_reason": info["termination_reason"],
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m baselines.record_video", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/figures/paper_expert.gif", help="output .gif or .mp4")
    parser.add_argument("--policy", default="fixed_time",
                        help="policy to record: a name of `python -m train.compare --list` (fixed_time, implicit, pd, "
                             "zero, ...), a model folder or an SB3 .zip")
    parser.add_argument("--env-id", default="ChainedTrackingPaper-v0", help="Gymnasium id (default: the paper's scenario)")
    parser.add_argument("--seed", type=int, default=0, help="reset seed")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds to record (the horizon)")
    parser.add_argument("--fps", type=float, default=20.0, help="frames per simulated second (at most)")
    args = parser.parse_args(argv)
    try:
        summary = record(args.out, args.policy, args.seconds, args.fps, env_id=args.env_id, seed=args.seed)
    except ValueError as err:
        parser.error(str(err))
    end = summary["termination_reason"] or "truncated"
    print(
        f"wrote {summary['path']}: {summary['frames']} frames at {summary['fps']:.3g} fps, "
        f"{summary['bytes'] / 1e6:.2f} MB, episode ended at t = {summary['t_end']:.3f} s ({end})"
    )
    return summary


if __name__ == "__main__":
    main()
