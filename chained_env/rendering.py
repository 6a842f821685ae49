"""Lazy pygame drawing of :class:`chained_env.ChainedTrackingEnv` (``render_mode`` "rgb_array" or "human").

pygame is an optional extra (``pip install "chained-env[render]"``); it is imported on the first
:meth:`Renderer.draw`, never when this module is imported, so the env can create its renderer (and
record trails) without it. A missing pygame raises ``gymnasium.error.DependencyNotInstalled``.

What is drawn (symbols as in SPEC section 1):

- the robot at ``(x1, x3)`` with heading ``atan(x4)`` (a unicycle: body, nose, two wheels), and
  the reference robot at ``(x1_ref, x3_ref)`` with heading ``atan(x4_ref)``; both trails;
- the time ``t``, the errors ``e1..e4``, the last applied control ``u``, the termination reason;
- the controller's stage, ``stage 1 (t < Ts)`` or ``stage 2 (t >= Ts)``, when a switching time is
  known. ``Ts`` belongs to the controller, not to the env (which never imports a controller), so
  it is read at every frame from the env attribute ``render_switch_time`` (seconds, or ``None``
  to hide the line). Set it from the controller, e.g.
  ``env.unwrapped.render_switch_time = FixedTimeExpert.for_env(env).Ts``.

Camera: the main view is centred on the reference robot, with equal scales on both axes (so
headings are drawn true); it never shows less than ``MIN_HALF_VIEW`` m around the reference and
zooms out just enough to keep the robot in view. The robot shapes have a fixed size in pixels
(the model has no physical size). A side panel, left of the view so it never hides a robot,
holds the text, a legend and an overview of the whole reference path over the horizon with the
robot's trail and the main view's footprint.

Timing: ``metadata["render_fps"]`` is the frame rate the env's frames are shown at. "rgb_array"
returns a frame on every call (``RecordVideo`` calls it once per step, so its video is real-time
when ``render_fps == 1/dt``, i.e. ``dt >= 1/50`` s, and slowed by ``1/(render_fps dt)`` otherwise).
"human" is called by the env after every step; it shows a frame only once simulated time has
advanced by ``1/render_fps`` (every :func:`frame_stride` steps for small ``dt``) and paces them
so that simulated time runs at wall-clock speed.
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled

__all__ = ["INSTALL_HINT", "Renderer", "frame_stride", "stage_label"]

INSTALL_HINT = 'pygame is not installed, run `pip install "chained-env[render]"`'

WIDTH, HEIGHT = 600, 400  # px, classic control's cartpole size: small GIFs, readable text
PANEL = 200  # px: the side panel (text, legend, overview) left of the main view
MIN_HALF_VIEW = 6.0  # m around the reference along the view's shorter side: the trails stay visible
VIEW_MARGIN = 1.5  # m added around the robot when the view zooms out to keep it in sight
GRID_PX = 80  # target spacing of grid lines in px

WHITE = (255, 255, 255)
PANEL_BG = (244, 244, 244)
GRID = (225, 225, 225)
GRID_TEXT = (150, 150, 150)
TEXT = (20, 20, 20)
ROBOT = (31, 119, 180)  # matplotlib's C0/C1, so the video matches the project's figures
ROBOT_DARK = (16, 62, 94)
REF = (255, 127, 14)
REF_DARK = (150, 70, 0)
GOOD = (0, 130, 0)
BAD = (200, 30, 30)
WHEEL = (40, 40, 40)

# Unicycle outline in px, in the robot frame (along the heading, to its left).
_BODY = np.array([(-12.0, -7.0), (9.0, -7.0), (16.0, 0.0), (9.0, 7.0), (-12.0, 7.0)])
_WHEEL = np.array([(-4.0, -1.5), (4.0, -1.5), (4.0, 1.5), (-4.0, 1.5)])
_WHEEL_OFFSETS = ((-3.0, 8.5), (-3.0, -8.5))


def frame_stride(dt: float, fps: float) -> int:
    """Steps per frame so that at most ``fps`` frames are shown per simulated second: ``ceil(1/(dt fps))``.

    :param dt: control period in s, > 0.
    :param fps: frame rate in frames per (simulated) second, > 0.
    """
    if not (dt > 0 and fps > 0):
        raise ValueError(f"`dt` and `fps` must be > 0, got dt={dt!r} and fps={fps!r}")
    return max(1, math.ceil(1.0 / (dt * fps) - 1e-9))


def stage_label(t: float, switch_time: float | None) -> str | None:
    """The controller's stage at time ``t`` for a switching time ``Ts`` (``None``: no label).

    :param t: time in s.
    :param switch_time: ``Ts`` in s, or ``None`` when the controller has no stages.
    """
    if switch_time is None:
        return None
    if t < switch_time:
        return f"stage 1 (t < Ts = {switch_time:.3f} s)"
    return f"stage 2 (t >= Ts = {switch_time:.3f} s)"


def headless_sdl_defaults(environ=os.environ, platform: str = sys.platform) -> bool:
    """On a Linux/BSD machine without a display (no ``DISPLAY``, no ``WAYLAND_DISPLAY``), make SDL
    use its dummy video and audio drivers, unless ``SDL_VIDEODRIVER``/``SDL_AUDIODRIVER`` are set
    (a user's explicit choice is kept). Without it SDL prints ``error: XDG_RUNTIME_DIR is invalid
    or not set`` when the human mode (e.g. in ``gymnasium.utils.env_checker.check_env``) opens its
    window. Called before pygame's display is initialised; returns whether it set anything."""
    if platform.startswith(("win", "darwin", "emscripten")) or environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"):
        return False
    changed = False
    for key in ("SDL_VIDEODRIVER", "SDL_AUDIODRIVER"):
        if key not in environ:
            environ[key] = "dummy"
            changed = True
    return changed


def _import_pygame():
    # Looked up on every new renderer (not cached at module level) so that removing pygame from
    # sys.modules, as the tests do, is seen.
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    headless_sdl_defaults()
    try:
        import pygame
        from pygame import gfxdraw
    except ImportError as exc:
        raise DependencyNotInstalled(INSTALL_HINT) from exc
    return pygame, gfxdraw


class _Trail:
    """Growable float64 buffer of rows ``(t, x1, x3, x1_ref, x3_ref)``; appending costs about 1 us."""

    def __init__(self):
        self._buf = np.empty((1024, 5))
        self._n = 0

    def clear(self):
        self._n = 0

    def add(self, t: float, x, x_ref):
        if self._n == len(self._buf):
            self._buf = np.concatenate([self._buf, np.empty_like(self._buf)])
        self._buf[self._n] = (t, x[0], x[2], x_ref[0], x_ref[2])
        self._n += 1

    def __len__(self) -> int:
        return self._n

    @property
    def data(self) -> np.ndarray:
        return self._buf[: self._n]


class _Font:
    """Text through pygame.font (SDL_ttf, in pygame's wheels), else pygame.freetype, else none.

    Both ship pygame's default font, so no system font is needed and it works headless.
    """

    def __init__(self, pygame, size: int):
        self._font = self._freetype = None
        try:
            pygame.font.init()
            self._font = pygame.font.Font(None, size)
        except (ImportError, NotImplementedError, pygame.error, AttributeError):
            try:
                import pygame.freetype

                pygame.freetype.init()
                self._freetype = pygame.freetype.Font(None, size * 0.75)
            except (ImportError, NotImplementedError, pygame.error, AttributeError):
                from gymnasium import logger

                logger.warn("pygame has neither font nor freetype support: frames are drawn without text")

    def render(self, text: str, color):
        if self._font is not None:
            return self._font.render(text, True, color)
        if self._freetype is not None:
            return self._freetype.render(text, color)[0]
        return None


class Renderer:
    """Draws a :class:`~chained_env.ChainedTrackingEnv` with pygame; owned by the env.

    The env calls :meth:`reset_trails` on reset, :meth:`append` after every step, :meth:`draw` from
    ``render()`` and :meth:`close` from ``close()``. Only :meth:`draw` needs pygame.

    :param render_mode: "rgb_array" (:meth:`draw` returns an ``(height, width, 3)`` uint8 array) or
        "human" (a window; :meth:`draw` returns ``None``).
    :param render_fps: frames per simulated second, > 0 (the env's ``metadata["render_fps"]``).
        In "human" mode the frame rate cap; frames are paced to real time.
    :param width: frame width in px, >= 400 (a 200 px side panel, the main view right of it).
    :param height: frame height in px, >= 300.
    """

    render_modes = ("rgb_array", "human")

    def __init__(self, render_mode: str, render_fps: float, width: int = WIDTH, height: int = HEIGHT):
        if render_mode not in self.render_modes:
            raise ValueError(f"`render_mode` must be one of {self.render_modes}, got {render_mode!r}")
        if not (isinstance(render_fps, (int, float)) and math.isfinite(render_fps) and render_fps > 0):
            raise ValueError(f"`render_fps` must be a finite number > 0, got {render_fps!r}")
        for name, v, least in (("width", width, PANEL + 200), ("height", height, 300)):
            if not (isinstance(v, int) and v >= least):
                raise ValueError(f"`{name}` must be an int >= {least} px, got {v!r}")
        self.render_mode = render_mode
        self.render_fps = float(render_fps)
        self.width, self.height = width, height
        self._trail = _Trail()
        self._current: dict[str, Any] | None = None
        self._pg = self._gfx = None
        self._screen = self._surface = None
        self._font = self._small = None
        self._overview_key = None
        self._overview_path = None
        self._shown_t: float | None = None
        self._anchor: tuple[float, float] | None = None

    def __getstate__(self):
        # pygame modules and surfaces cannot be pickled or deep-copied; they are rebuilt on the next draw.
        state = self.__dict__.copy()
        state.update(_pg=None, _gfx=None, _screen=None, _surface=None, _font=None, _small=None, _anchor=None)
        return state

    # -- bookkeeping (no pygame) ----------------------------------------------------------------
    def reset_trails(self, t: float | None = None, x=None, x_ref=None):
        """Forget the trails; with ``t``, ``x``, ``x_ref`` given, start them at that state.

        :param t: time in s of the starting state, or ``None`` for empty trails.
        :param x: plant state ``(4,)``.
        :param x_ref: reference state ``(4,)``.
        """
        self._trail.clear()
        self._current = None
        self._shown_t = None
        self._anchor = None
        if t is not None:
            self.append({"t": t, "x": x, "x_ref": x_ref})

    def append(self, info: dict[str, Any]):
        """Record one state; ``info`` is the env's step info (keys ``t``, ``x``, ``x_ref``; ``e``, ``u`` and
        ``termination_reason`` are optional)."""
        x = np.asarray(info["x"], dtype=np.float64)
        x_ref = np.asarray(info["x_ref"], dtype=np.float64)
        t = float(info["t"])
        self._trail.add(t, x, x_ref)
        e = info.get("e")
        self._current = {
            "t": t,
            "x": x.copy(),
            "x_ref": x_ref.copy(),
            "e": x - x_ref if e is None else np.asarray(e, dtype=np.float64).copy(),
            "u": None if info.get("u") is None else np.asarray(info["u"], dtype=np.float64).copy(),
            "termination_reason": info.get("termination_reason"),
        }

    def _sync(self, env):
        # The env keeps the trail current from reset on; this covers a renderer driven by hand, or
        # one created after the state was set, by recording the env's present state.
        t = float(env.t)
        if self._current is not None and self._current["t"] == t:
            return
        self.append({"t": t, "x": env.state, "x_ref": env.reference.state(t)})

    # -- drawing --------------------------------------------------------------------------------
    def draw(self, env) -> np.ndarray | None:
        """Draw the env's present state.

        :param env: the (unwrapped) env, after reset; read: ``t``, ``reference``, ``params.horizon``,
            ``render_switch_time`` (optional), and ``state`` when the trail is not current.
        :return: "rgb_array": the frame, ``(height, width, 3)`` uint8; "human": ``None``.
        """
        if self._pg is None:
            self._pg, self._gfx = _import_pygame()
        pg = self._pg
        self._sync(env)
        t = self._current["t"]
        if self.render_mode == "human" and self._screen is not None:
            pg.event.pump()  # keeps the window responsive on the frames it skips
            if self._shown_t is not None and self._shown_t <= t < self._shown_t + 1.0 / self.render_fps - 1e-9:
                return None
        self._ensure_surfaces()
        self._paint(env)
        if self.render_mode == "human":
            self._screen.blit(self._surface, (0, 0))
            pg.event.pump()
            pg.display.flip()
            self._pace(t)
            self._shown_t = t
            return None
        return np.ascontiguousarray(np.transpose(pg.surfarray.array3d(self._surface), (1, 0, 2)), dtype=np.uint8)

    def close(self):
        """Close the window (human mode). Leaves pygame itself initialised: ``pygame.quit()`` would also
        shut down the fonts of other renderers alive in the same process."""
        if self._screen is not None and self._pg is not None:
            self._pg.display.quit()
        self._screen = self._surface = None
        self._font = self._small = None

    def _ensure_surfaces(self):
        if self._surface is not None:
            return
        pg = self._pg
        if self.render_mode == "human":
            try:
                pg.display.init()
                self._screen = pg.display.set_mode((self.width, self.height))
            except pg.error as exc:
                raise RuntimeError(
                    f"pygame could not open a window ({exc}); without a display use render_mode='rgb_array', "
                    "or set the environment variable SDL_VIDEODRIVER=dummy"
                ) from exc
            pg.display.set_caption("chained-env")
        # rgb_array draws on a plain Surface: no display, so it works headless without SDL settings.
        self._surface = pg.Surface((self.width, self.height))
        self._font = _Font(pg, 19)
        self._small = _Font(pg, 15)

    def _pace(self, t: float):
        now = time.perf_counter()
        if self._anchor is None or t < self._anchor[1]:
            self._anchor = (now, t)
        delay = self._anchor[0] + (t - self._anchor[1]) - now
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.25:
            # Slower than real time (slow policy or machine): re-anchor instead of rushing to catch up.
            self._anchor = (now, t)

    def _paint(self, env):
        pg, surf = self._pg, self._surface
        cur = self._current
        x, x_ref = cur["x"], cur["x_ref"]
        surf.fill(WHITE)
        # The main view sits right of the side panel, so text and inset never hide the robots.
        v0, vw, vh = PANEL, self.width - PANEL, self.height
        surf.set_clip((v0, 0, vw, vh))

        # Camera: centred on the reference; zoom out only as far as the robot needs.
        c1, c3 = x_ref[0], x_ref[2]
        finite = bool(np.all(np.isfinite(x)))
        ex, ey = (abs(x[0] - c1), abs(x[2] - c3)) if finite else (0.0, 0.0)
        half = MIN_HALF_VIEW / min(vw, vh)  # m per px at the closest zoom, halved
        scale = min((vw / 2 - 16) / max(half * vw, ex + VIEW_MARGIN), (vh / 2 - 16) / max(half * vh, ey + VIEW_MARGIN))
        scale = max(scale, 1e-9)
        mid_x, mid_y = v0 + vw / 2, vh / 2

        def to_screen(p1, p3):
            return mid_x + (p1 - c1) * scale, mid_y - (p3 - c3) * scale

        self._draw_grid(c1, c3, scale, (v0, vw, vh))

        data = self._trail.data
        reach1, reach3 = vw / scale, vh / scale  # twice the half-view: segments crossing the edge are kept
        # Reference drawn last and thinner: once tracking converges it stays visible on the robot's trail.
        for cols, color, width in (((1, 2), ROBOT, 3), ((3, 4), REF, 1)):
            p1, p3 = data[:, cols[0]], data[:, cols[1]]
            with np.errstate(invalid="ignore"):
                keep = np.isfinite(p1) & np.isfinite(p3) & (np.abs(p1 - c1) < reach1) & (np.abs(p3 - c3) < reach3)
            sx, sy = to_screen(p1, p3)
            pts = np.stack([sx, sy], axis=-1)
            for run in _runs(keep):
                if len(run) >= 2:
                    pg.draw.lines(surf, color, False, pts[run].tolist(), width)

        ref_px = to_screen(c1, c3)
        if finite:
            rob_px = to_screen(x[0], x[2])
            pg.draw.aaline(surf, GRID_TEXT, ref_px, rob_px)
            self._draw_unicycle(rob_px, math.atan(x[3]), ROBOT, ROBOT_DARK)
        ref_heading = math.atan(x_ref[3]) if np.isfinite(x_ref[3]) else 0.0
        self._draw_unicycle(ref_px, ref_heading, REF + (150,), REF_DARK)
        surf.set_clip(None)

        pg.draw.rect(surf, PANEL_BG, (0, 0, PANEL, self.height))
        pg.draw.line(surf, GRID_TEXT, (PANEL - 1, 0), (PANEL - 1, self.height))
        y = self._draw_text(env, cur, finite)
        self._draw_overview(env, x, x_ref, finite, scale, (v0, vw, vh), y + 6)

    def _draw_grid(self, c1, c3, scale, view):
        pg, surf = self._pg, self._surface
        v0, vw, vh = view
        step = _nice_step(GRID_PX / scale)
        lo1, hi1 = c1 - vw / 2 / scale, c1 + vw / 2 / scale
        lo3, hi3 = c3 - vh / 2 / scale, c3 + vh / 2 / scale
        for v in np.arange(math.ceil(lo1 / step), math.floor(hi1 / step) + 1) * step:
            sx = v0 + vw / 2 + (v - c1) * scale
            pg.draw.line(surf, GRID, (sx, 0), (sx, vh))
            if sx < v0 + vw - 110:  # clear of the axis name
                self._blit(self._small, _fmt_tick(v, step), GRID_TEXT, (sx + 3, vh - 14))
        for v in np.arange(math.ceil(lo3 / step), math.floor(hi3 / step) + 1) * step:
            sy = vh / 2 - (v - c3) * scale
            pg.draw.line(surf, GRID, (v0, sy), (v0 + vw, sy))
            if 30 < sy < vh - 20:  # clear of the axis name and of the x1 ticks
                self._blit(self._small, _fmt_tick(v, step), GRID_TEXT, (v0 + 4, sy - 12))
        self._blit(self._small, "x1 (m) ->", GRID_TEXT, (v0 + vw - 60, vh - 28))
        self._blit(self._small, "^ x3 (m)", GRID_TEXT, (v0 + 4, 4))

    def _draw_unicycle(self, center, heading, fill, outline):
        gfx = self._gfx
        cos, sin = math.cos(heading), math.sin(heading)

        def place(local, offset=(0.0, 0.0)):
            a = local[:, 0] + offset[0]
            b = local[:, 1] + offset[1]
            # Robot frame (along, left) -> world (x1, x3) -> screen, whose y points down.
            return list(zip((center[0] + a * cos - b * sin).tolist(), (center[1] - a * sin - b * cos).tolist()))

        for off in _WHEEL_OFFSETS:
            gfx.filled_polygon(self._surface, place(_WHEEL, off), WHEEL)
        body = place(_BODY)
        gfx.filled_polygon(self._surface, body, fill)
        gfx.aapolygon(self._surface, body, outline)

    def _draw_text(self, env, cur, finite) -> int:
        """Side panel text; returns the y (px) below it."""
        lines = [(f"t = {cur['t']:.3f} s", TEXT)]
        stage = stage_label(cur["t"], getattr(env, "render_switch_time", None))
        if stage is not None:
            lines.append((stage, TEXT))
        for i, e in enumerate(cur["e"]):
            # Green below 1e-2: at a glance, which subsystem has settled.
            color = GOOD if abs(e) < 1e-2 else (BAD if not np.isfinite(e) else TEXT)
            lines.append((f"e{i + 1} = {e:+.3e}", color))
        # Always two lines (a dash before the first step) so the panel's layout never jumps.
        u = cur["u"]
        for j in range(2):
            lines.append((f"u{j + 1} = " + ("-" if u is None else f"{u[j]:+.3e}"), TEXT))
        if cur["termination_reason"]:
            lines.append((f"terminated: {cur['termination_reason']}", BAD))
        elif not finite:
            lines.append(("state not finite", BAD))
        y = 8
        for text, color in lines:
            self._blit(self._font, text, color, (8, y))
            y += 18
        y += 4
        for text, color, dark in (("robot x, heading atan(x4)", ROBOT, ROBOT_DARK), ("reference x_ref", REF, REF_DARK)):
            self._pg.draw.line(self._surface, color, (8, y + 6), (24, y + 6), 3)
            self._blit(self._small, text, dark, (30, y))
            y += 15
        return y

    def _draw_overview(self, env, x, x_ref, finite, scale, view, top):
        pg, surf = self._pg, self._surface
        ox, oy = 8, top
        iw, ih = PANEL - 16, self.height - top - 8
        if iw < 20 or ih < 20:
            return
        key = (id(env.reference), float(env.params.horizon))
        if key != self._overview_key:
            # The whole reference path, once per reference: the inset shows where the run is going.
            path = env.reference.state(np.linspace(0.0, env.params.horizon, 400))
            self._overview_path = path[:, [0, 2]]
            self._overview_key = key
        ref_path = self._overview_path
        data = self._trail.data
        robot = np.concatenate([data[:: max(1, len(data) // 400), 1:3], data[-1:, 1:3]])
        robot = robot[np.all(np.isfinite(robot), axis=1)]
        pts = np.concatenate([ref_path, robot]) if len(robot) else ref_path
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = np.maximum(hi - lo, 1e-9)
        s = min((iw - 12) / span[0], (ih - 24) / span[1])  # equal scales: the path's true shape
        mid = (lo + hi) / 2
        cx0, cy0 = ox + iw / 2, oy + 14 + (ih - 14) / 2

        def to_inset(p):
            p = np.atleast_2d(p)
            return np.stack([cx0 + (p[:, 0] - mid[0]) * s, cy0 - (p[:, 1] - mid[1]) * s], axis=-1)

        pg.draw.rect(surf, WHITE, (ox, oy, iw, ih))
        pg.draw.rect(surf, GRID_TEXT, (ox, oy, iw, ih), 1)
        self._blit(self._small, "overview", GRID_TEXT, (ox + 4, oy + 2))
        surf.set_clip((ox + 1, oy + 1, iw - 2, ih - 2))
        pg.draw.lines(surf, REF, False, to_inset(ref_path).tolist(), 1)
        if len(robot) >= 2:
            pg.draw.lines(surf, ROBOT, False, to_inset(robot).tolist(), 1)
        _, vw, vh = view
        fw, fh = vw / scale * s, vh / scale * s
        cx, cy = to_inset(x_ref[[0, 2]])[0]
        if 3 <= fw < iw and 3 <= fh < ih:  # the main view's footprint, when it is worth a box
            pg.draw.rect(surf, TEXT, (cx - fw / 2, cy - fh / 2, fw, fh), 1)
        if finite:
            pg.draw.circle(surf, ROBOT_DARK, to_inset(x[[0, 2]])[0].tolist(), 3)
        pg.draw.circle(surf, REF_DARK, (cx, cy), 2)
        surf.set_clip(None)

    def _blit(self, font, text, color, pos):
        img = font.render(text, color) if font is not None else None
        if img is not None:
            self._surface.blit(img, pos)


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the consecutive ``True`` runs of ``mask``."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)


def _nice_step(raw: float) -> float:
    """The smallest of 1, 2, 5 times a power of ten that is >= ``raw``."""
    if not (math.isfinite(raw) and raw > 0):
        return 1.0
    p = 10.0 ** math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * p >= raw * (1 - 1e-12):
            return m * p
    return 10.0 * p


def _fmt_tick(v: float, step: float) -> str:
    decimals = max(0, -math.floor(math.log10(step)))
    return f"{v:.{decimals}f}"
