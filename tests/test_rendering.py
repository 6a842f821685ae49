"""Rendering: rgb_array frames, human mode, RecordVideo, the GIF script, the missing-pygame error."""

import os

# Headless: must be set before pygame is first imported (the renderer imports it lazily).
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import sys
import time
from pathlib import Path
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import DependencyNotInstalled, ResetNeeded

import chained_env  # noqa: F401
from chained_env import ChainedTrackingEnv
from chained_env.rendering import HEIGHT, WIDTH, Renderer, frame_stride, stage_label

needs_pygame = pytest.mark.skipif(
    __import__("importlib").util.find_spec("pygame") is None, reason='needs the "render" extra (pygame)'
)


def _run(env, n, action=(0.0, 0.0)):
    for _ in range(n):
        env.step(np.asarray(action, dtype=np.float32))


@needs_pygame
@pytest.mark.parametrize("env_id", ["ChainedTracking-v0", "ChainedTrackingPaper-v0"])
def test_rgb_array_frame_shape_and_dtype(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    assert frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
    assert frame.flags["C_CONTIGUOUS"]
    assert frame.std() > 0  # something is drawn
    env.close()


@needs_pygame
def test_frames_change_over_time_and_are_a_function_of_the_state():
    env = gym.make("ChainedTrackingPaper-v0", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert np.array_equal(first, env.render())  # same state, same frame
    _run(env, 100)
    later = env.render()
    assert not np.array_equal(first, later)
    # A new episode starts new trails: its first frame is the first episode's first frame.
    env.reset(seed=0)
    assert np.array_equal(first, env.render())
    env.close()


@needs_pygame
def test_trails_start_at_reset_even_if_render_is_first_called_later():
    every = gym.make("ChainedTrackingPaper-v0", render_mode="rgb_array")
    late = gym.make("ChainedTrackingPaper-v0", render_mode="rgb_array")
    every.reset(seed=0)
    late.reset(seed=0)
    for _ in range(60):
        every.step(np.zeros(2, dtype=np.float32))
        every.render()
    _run(late, 60)
    assert np.array_equal(every.render(), late.render())
    every.close()
    late.close()


@needs_pygame
def test_stage_is_drawn_only_when_a_switch_time_is_set():
    assert stage_label(1.0, 2.53).startswith("stage 1 (t < Ts = 2.530")
    assert stage_label(2.53, 2.53).startswith("stage 2 (t >= Ts = 2.530")
    assert stage_label(1.0, None) is None
    env = gym.make("ChainedTrackingPaper-v0", render_mode="rgb_array")
    env.reset(seed=0)
    without = env.render()
    env.unwrapped.render_switch_time = 2.53
    assert not np.array_equal(without, env.render())
    env.close()


@needs_pygame
def test_unusual_states_still_render():
    env = ChainedTrackingEnv(render_mode="rgb_array")
    env.reset(seed=0)
    x_ref = env.reference.state(env.t)
    for x in (np.full(4, np.nan), x_ref + 1e6, x_ref + np.array([0.0, 0.0, np.inf, 0.0])):
        renderer = Renderer("rgb_array", 50)
        renderer.reset_trails(env.t, x, x_ref)
        frame = renderer.draw(env)
        assert frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
        renderer.close()
    env.close()


@needs_pygame
def test_a_rendering_env_pickles_and_copies():
    import copy
    import pickle

    env = ChainedTrackingEnv(preset="paper", render_mode="rgb_array")
    env.reset(seed=0)
    _run(env, 10)
    frame = env.render()
    for clone in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        assert np.array_equal(clone.render(), frame)  # the trails travel with the env
    env.close()


@needs_pygame
def test_record_video_writes_a_file(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = gym.make("ChainedTracking-v0", render_mode="rgb_array", horizon=0.1)
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


@needs_pygame
def test_human_mode_opens_and_closes():
    env = gym.make("ChainedTracking-v0", render_mode="human", horizon=0.05)
    env.reset(seed=0)
    assert env.render() is None
    _run(env, 5)
    env.close()
    env.close()  # idempotent
    env.reset(seed=1)  # a closed env can open a new window
    env.close()


@needs_pygame
def test_human_mode_shows_at_most_render_fps_frames_in_real_time(monkeypatch):
    import pygame

    flips = []
    real_flip = pygame.display.flip
    monkeypatch.setattr(pygame.display, "flip", lambda: (flips.append(1), real_flip())[1])
    env = gym.make("ChainedTrackingPaper-v0", render_mode="human", horizon=0.2)  # dt = 1e-3, 200 steps
    fps = env.metadata["render_fps"]
    start = time.perf_counter()
    env.reset(seed=0)
    _run(env, 200)
    elapsed = time.perf_counter() - start
    env.close()
    assert fps == 50
    assert len(flips) == 1 + 200 // frame_stride(1e-3, fps)  # reset, then every 20th step
    assert elapsed >= 0.2 - 0.03  # paced to simulated time


def test_missing_pygame_raises_dependency_not_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # makes `import pygame` fail
    env = ChainedTrackingEnv(render_mode="rgb_array")
    env.reset(seed=0)  # recording trails needs no pygame
    with pytest.raises(DependencyNotInstalled, match=r'pip install "chained-env\[render\]"'):
        env.render()
    with pytest.raises(DependencyNotInstalled, match=r'pip install "chained-env\[render\]"'):
        ChainedTrackingEnv(render_mode="human").reset(seed=0)  # human mode draws at reset


def test_render_without_mode_warns_and_returns_none():
    env = gym.make("ChainedTracking-v0")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="without specifying any render mode"):
        assert env.render() is None


def test_render_before_reset_raises():
    with pytest.raises(ResetNeeded):
        ChainedTrackingEnv(render_mode="rgb_array").render()


def test_renderer_validates_its_arguments():
    with pytest.raises(ValueError, match="render_mode"):
        Renderer("rgb_array_list", 50)
    with pytest.raises(ValueError, match="render_fps"):
        Renderer("rgb_array", 0)
    with pytest.raises(ValueError, match="width"):
        Renderer("rgb_array", 50, width=100)


def test_frame_stride():
    assert frame_stride(1e-3, 20) == 50
    assert frame_stride(1e-3, 50) == 20
    assert frame_stride(1e-2, 50) == 2
    assert frame_stride(1.5e-2, 50) == 2  # 33 fps: never more than asked
    assert frame_stride(5e-2, 50) == 1
    with pytest.raises(ValueError):
        frame_stride(0.0, 50)


@needs_pygame
def test_check_env_render_checks_raise_no_warning():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("ChainedTracking-v0", render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # also builds and renders a "human" env from the spec
    assert not [str(w.message) for w in caught if "render" in str(w.message).lower()]
    env.close()


@needs_pygame
@pytest.mark.parametrize("policy", ["fixed_time", "zero", "pd", "models/dagger_direct_s0", "models/sac_residual_s0"])
def test_record_video_script_writes_a_real_time_gif(tmp_path, policy):
    """Any policy the comparison takes: a controller, a direct model folder, a residual one."""
    from PIL import Image

    from baselines.record_video import main

    out = tmp_path / "figures" / "run.gif"
    if policy.startswith("models/"):
        policy = str(Path(__file__).resolve().parent.parent / policy)
    summary = main(["--out", str(out), "--policy", policy, "--seconds", "0.3", "--fps", "20"])
    assert summary["fps"] == pytest.approx(20.0)
    with Image.open(out) as gif:
        assert gif.n_frames == summary["frames"] == 1 + 300 // 50
        assert gif.info["duration"] == 50  # ms: k dt = 50 * 1e-3 s, real time
        assert gif.size == (WIDTH, HEIGHT)
