"""Where each controller breaks: settling, divergence and chattering against ``dt`` and ``|e0|``.

``python -m baselines.dt_map [--quick]`` writes ``docs/figures/dt_map.png`` and
``docs/results/dt_map.csv`` (``--plot-only`` redraws the PNG from the CSV). Rows of the map:

- the explicit expert (:class:`FixedTimeExpert`) and the implicit one
  (:class:`ImplicitFixedTimeExpert`, with and without the disturbance estimate) at
  ``dt`` in ``DTS`` = {1e-4, 1e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1} s;
- the classical controllers of :mod:`baselines.classical` at ``dt = 1e-2``;
- every controller at ``dt = 1e-2`` with the action saturated at ``|u_i| <= 50, 200, 1000``;
- with ``--nmpc RUNS`` (instead of the map): :class:`baselines.NonlinearMPC` at ``dt = 1e-2`` and
  ``5e-2`` and saturated at 50 (``NMPC_ROWS``), ``RUNS`` runs per decade (a solve per run and step
  is slow), written to ``docs/results/dt_map_nmpc.csv`` and ``docs/figures/dt_map_nmpc.png`` (each
  row drawn under the implicit expert's row of the main CSV at the same settings).

Columns: the initial error norm ``|e0|`` by decades from 1e-2 to 1e3 (log-uniform within a
decade, direction uniform on the sphere of R^4), on the paper reference with the paper's
disturbance amplitudes and random phases (the RL default's family). Quantities per cell:

- ``settled``: fraction of runs inside the bands ``|e1| < 1e-2, |e2| < 5e-2, |e3| < 5e-2,
  |e4| < 0.1`` from some time ``<= T = 2 Ts`` to the end of the horizon;
- ``diverged``: fraction of runs whose state became non-finite, or whose final error
  ``max_i |e_i(horizon)|`` exceeds ``10 max(1, max_i |e0_i|)`` (it never came back);
- ``chatter_u1``, ``chatter_u2``: the chattering index, mean ``|u_k - u_{k-1}|`` per step over
  ``t >= T``, averaged over the runs that did not diverge.

The simulation steps arrays directly with the plant's exact zero-order-hold kernel
(:func:`rollout`), with float32 observations built like the env's (:func:`chained_env.env.observe`,
unclipped) and the control clipped to ``u_max`` as the env does.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chained_env.disturbances import Signal, random_phase_disturbance
from chained_env.dynamics import zoh_step
from chained_env.env import observe
from chained_env.references import PaperReference, Reference

from .progress import progress as _progress

__all__ = [
    "BANDS",
    "CONTROLLERS",
    "DECADES",
    "DTS",
    "SATURATIONS",
    "RolloutResult",
    "RowStack",
    "main",
    "make_controller",
    "random_initial_errors",
    "rollout",
    "run_map",
]

#: Settling bands on ``|e1|, |e2|, |e3|, |e4|``.
BANDS = np.array([1e-2, 5e-2, 5e-2, 0.1])
DTS = (1e-4, 1e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1)
DECADES = ((1e-2, 1e-1), (1e-1, 1e0), (1e0, 1e1), (1e1, 1e2), (1e2, 1e3))
SATURATIONS = (50.0, 200.0, 1000.0)
#: ``u_max`` that means "unsaturated" (finite, so that the policies accept it).
UNSATURATED = 1e300

_NO_CLIP_LO = np.full(9, -np.inf)
_NO_CLIP_HI = np.full(9, np.inf)


@dataclass
class RolloutResult:
    """Streaming metrics of a batch of closed-loop runs (one entry per run), plus optional traces.

    :param t_settle: first sample time after the last exit from all four bands (``inf`` if out
        at the end).
    :param t_settle1: the same for Sigma1 bands only (``|e1|``, ``|e2|``).
    :param t_settle2: the same for Sigma2 bands only (``|e3|``, ``|e4|``).
    :param non_finite: the state became NaN or infinite.
    :param any_nan: a NaN appeared in the state or in the control.
    :param diverged: ``non_finite``, or ``max_i |e_i(end)| > 10 max(1, max_i |e0_i|)``.
    :param residual: ``max |e_i|`` over ``[T_res, horizon]``, shape ``(N, 4)``.
    :param chatter: mean ``|u_k - u_{k-1}|`` per step over ``t >= T_res``, shape ``(N, 2)``.
    :param peak_u: ``max |u_i|`` over the run (applied control), shape ``(N, 2)``.
    :param saturated: fraction of steps with ``|u_i| >= u_max_i``, shape ``(N, 2)``.
    :param e_final: error at the horizon, shape ``(N, 4)``.
    :param t: sample times (only with ``record=True``).
    :param e: errors ``(steps + 1, N, 4)`` (only with ``record=True``).
    :param u: applied controls ``(steps, N, 2)`` (only with ``record=True``).
    """

    t_settle: np.ndarray
    t_settle1: np.ndarray
    t_settle2: np.ndarray
    non_finite: np.ndarray
    any_nan: np.ndarray
    diverged: np.ndarray
    residual: np.ndarray
    chatter: np.ndarray
    peak_u: np.ndarray
    saturated: np.ndarray
    e_final: np.ndarray
    t: np.ndarray | None = None
    e: np.ndarray | None = None
    u: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def rollout(
    policy: Any,
    e0: np.ndarray,
    dt: float,
    horizon: float,
    disturbance: Signal,
    reference: Reference | None = None,
    u_max: float | tuple[float, float] = UNSATURATED,
    t_res: float = 0.0,
    record: bool = False,
    t0: float = 0.0,
) -> RolloutResult:
    """Run ``N`` closed loops at once: float32 observation, ``policy.control``, clip, exact ZOH step.

    :param policy: a :class:`baselines.policy.ChainedPolicy` (its ``control`` is called on float64
        copies of the float32 observations, with its memory through ``state``).
    :param e0: initial errors, shape ``(N, 4)``; ``x(0) = x_ref(0) + e0``.
    :param dt: control period in s, > 0.
    :param horizon: simulated duration in s (from ``t0``), >= dt; ``ceil(horizon/dt)`` steps.
    :param disturbance: a realised disturbance, batched over ``N`` or not.
    :param reference: the reference (default: the paper's).
    :param u_max: the env's clip on the physical control, per input.
    :param t_res: start of the window for ``residual`` and ``chatter`` (usually ``T``).
    :param record: also return the traces ``t, e, u``.
    :param t0: start time in s, >= 0: ``x(t0) = x_ref(t0) + e0`` (the policies start with fresh memory).
    """
    if not (dt > 0 and horizon >= dt):
        raise ValueError(f"`dt` must be > 0 and `horizon` >= dt, got dt={dt!r}, horizon={horizon!r}")
    ref = PaperReference() if reference is None else reference
    e0 = np.atleast_2d(np.asarray(e0, dtype=np.float64))
    n = e0.shape[0]
    umax = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (2,))
    steps = math.ceil(horizon / dt * (1 - 1e-9))
    if not (math.isfinite(t0) and t0 >= 0):
        raise ValueError(f"`t0` must be finite and >= 0, got {t0!r}")
    x = ref.state(t0) + e0
    state, start = None, np.ones(n, dtype=bool)
    last_out = np.full(n, -1)
    last_out1 = np.full(n, -1)
    last_out2 = np.full(n, -1)
    non_finite = np.zeros(n, dtype=bool)
    any_nan = np.zeros(n, dtype=bool)
    residual = np.zeros((n, 4))
    chatter = np.zeros((n, 2))
    n_chatter = 0
    peak = np.zeros((n, 2))
    sat = np.zeros((n, 2))
    u_prev = None
    traces_e = [e0.copy()] if record else None
    traces_u = [] if record else None
    e = e0
    with np.errstate(all="ignore"):
        for k in range(steps + 1):
            t = t0 + k * dt
            xr = ref.state(t)
            e = x - xr
            fin = np.all(np.isfinite(x), axis=-1)
            non_finite |= ~fin
            any_nan |= np.any(np.isnan(x), axis=-1)
            ae = np.where(fin[:, None], np.abs(e), np.inf)
            out = ae >= BANDS
            last_out = np.where(np.any(out, axis=-1), k, last_out)
            last_out1 = np.where(np.any(out[:, :2], axis=-1), k, last_out1)
            last_out2 = np.where(np.any(out[:, 2:], axis=-1), k, last_out2)
            if t >= t_res - 1e-12:
                residual = np.maximum(residual, ae)
            if record and k > 0:
                traces_e.append(e.copy())
            if k == steps:
                break
            obs = observe(e, xr[None], ref.control(t)[None], np.full(n, t), _NO_CLIP_LO, _NO_CLIP_HI)
            u, state = policy.control(obs.astype(np.float64), state, start)
            start = None
            any_nan |= np.any(np.isnan(u), axis=-1)
            u = np.clip(np.nan_to_num(u, nan=0.0), -umax, umax)
            peak = np.maximum(peak, np.abs(u))
            sat += np.abs(u) >= umax
            if u_prev is not None and t >= t_res - 1e-12 + dt:
                chatter += np.abs(u - u_prev)
                n_chatter += 1
            u_prev = u
            if record:
                traces_u.append(u.copy())
            x = zoh_step(x, u, np.full(n, t), dt, disturbance)
    t_grid = t0 + np.arange(steps + 1) * dt

    def settle(lo):
        return np.where(lo < 0, 0.0, np.where(lo >= steps, np.inf, t_grid[np.minimum(lo + 1, steps)]))

    e_final = np.where(np.isfinite(e), e, np.inf)
    diverged = non_finite | (np.max(np.abs(e_final), axis=-1) > 10.0 * np.maximum(1.0, np.max(np.abs(e0), axis=-1)))
    return RolloutResult(
        t_settle=settle(last_out),
        t_settle1=settle(last_out1),
        t_settle2=settle(last_out2),
        non_finite=non_finite,
        any_nan=any_nan,
        diverged=diverged,
        residual=residual,
        chatter=chatter / max(n_chatter, 1),
        peak_u=peak,
        saturated=sat / steps,
        e_final=e_final,
        t=t_grid if record else None,
        e=np.stack(traces_e) if record else None,
        u=np.stack(traces_u) if record else None,
    )


class RowStack:
    """Several policies side by side in one batched rollout: policy ``i`` drives rows ``i*m .. (i+1)*m - 1``.

    A convenience for comparisons (one :func:`rollout` instead of one per controller). Its memory is
    the tuple of the policies' memories.

    :param policies: the policies (anything with ``control(obs, state, episode_start)``).
    :param rows_each: rows per policy, >= 1.
    """

    def __init__(self, policies, rows_each: int = 1):
        if not policies or rows_each < 1:
            raise ValueError(f"`policies` must be non-empty and `rows_each` >= 1, got {len(policies)}, {rows_each}")
        self.policies = list(policies)
        self.rows_each = int(rows_each)

    def control(self, obs, state=None, episode_start=None):
        m = self.rows_each
        if obs.shape[0] != m * len(self.policies):
            raise ValueError(f"RowStack expects {m * len(self.policies)} rows, got {obs.shape[0]}")
        state = (None,) * len(self.policies) if state is None else state
        us, new = [], []
        for i, (pol, st) in enumerate(zip(self.policies, state)):
            rows = slice(i * m, (i + 1) * m)
            start = None if episode_start is None else np.asarray(episode_start)[rows]
            u, st = pol.control(obs[rows], st, start)
            us.append(u)
            new.append(st)
        return np.concatenate(us), tuple(new)


def random_initial_errors(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """``n`` errors ``r v``: ``v`` uniform on the unit sphere of R^4, ``r`` log-uniform in ``[lo, hi]``."""
    v = rng.standard_normal((n, 4))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    r = np.exp(rng.uniform(math.log(lo), math.log(hi), n))
    return r[:, None] * v


# -- the map -------------------------------------------------------------------------------------


#: Controllers of the map: name -> (label, factory(dt, u_max, reference, bounds)).
def _explicit(dt, u_max, reference, bounds):
    from .fixed_time import FixedTimeExpert

    return FixedTimeExpert(u_max=u_max, d1max=bounds[0], d2max=bounds[1])


def _implicit(estimate):
    def make(dt, u_max, reference, bounds):
        from .implicit import ImplicitFixedTimeExpert

        return ImplicitFixedTimeExpert(
            dt=dt, u_max=u_max, reference=reference, d1max=bounds[0], d2max=bounds[1], estimate=estimate
        )

    return make


def _classical(cls_name, **kw):
    def make(dt, u_max, reference, bounds):
        from . import classical

        cls = getattr(classical, cls_name)
        extra = {"d1max": bounds[0], "d2max": bounds[1]} if "SlidingMode" in cls_name else {}
        return cls(u_max=u_max, **extra, **kw)

    return make


def _nmpc(dt, u_max, reference, bounds):
    from .nmpc import NonlinearMPC

    # "Unsaturated" rows have u_max = 1e300: keep the effort weights relative to the RL default's bounds.
    return NonlinearMPC(dt=dt, u_max=u_max, u_scale=(50.0, 2500.0), reference=reference, d1max=bounds[0], d2max=bounds[1])


CONTROLLERS: dict[str, tuple[str, Any]] = {
    "explicit": ("explicit expert", _explicit),
    "implicit": ("implicit expert", _implicit(True)),
    "implicit_noest": ("implicit, no estimate", _implicit(False)),
    "pd": ("two-stage PD", _classical("PDController")),
    "backstepping": ("backstepping", _classical("BacksteppingController")),
    "smc": ("SMC (sign)", _classical("SlidingModeController")),
    "smc_bl": ("SMC, boundary layer", _classical("SlidingModeController", phi1=0.5, phi2=5.0)),
    "ntsmc": ("terminal SMC", _classical("TerminalSlidingModeController")),
    "nmpc": ("nonlinear MPC", _nmpc),
}
EXPERTS = ("explicit", "implicit", "implicit_noest")
CLASSICAL = ("pd", "backstepping", "smc", "smc_bl", "ntsmc")
#: NMPC rows (``--nmpc RUNS``): a solve per run and step, so fewer runs per cell, added to an existing map.
NMPC_ROWS = (("nmpc", 1e-2, math.inf), ("nmpc", 5e-2, math.inf), ("nmpc", 1e-2, 50.0))


def make_controller(
    name: str,
    dt: float,
    u_max: float = UNSATURATED,
    reference: Reference | None = None,
    bounds: tuple[float, float] = (1.0, 10.0),
):
    """Build a controller of the map by name (see ``CONTROLLERS``) for period ``dt`` and bound ``u_max``."""
    if name not in CONTROLLERS:
        raise ValueError(f"`name` must be one of {sorted(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name][1](dt, (u_max, u_max), PaperReference() if reference is None else reference, bounds)


@dataclass(frozen=True)
class MapRow:
    """One row of the map: a controller at a period, with a saturation (``inf``: none)."""

    group: str
    controller: str
    dt: float
    u_max: float = math.inf

    @property
    def label(self) -> str:
        sat = "" if math.isinf(self.u_max) else f", |u|<={self.u_max:g}"
        return f"{CONTROLLERS[self.controller][0]}, dt={self.dt:g}{sat}"


def map_rows(dts=DTS, saturations=SATURATIONS) -> list[MapRow]:
    """The rows of the map: experts over ``dts``, classical at 1e-2, everything saturated at 1e-2."""
    rows = [MapRow("dt", c, dt) for c in EXPERTS for dt in dts]
    rows += [MapRow("classical", c, 1e-2) for c in CLASSICAL]
    rows += [MapRow("saturation", c, 1e-2, s) for s in saturations for c in EXPERTS + CLASSICAL]
    return rows


def run_map(
    n_per_decade: int = 40,
    horizon: float = 10.0,
    dts=DTS,
    saturations=SATURATIONS,
    seed: int = 0,
    progress: bool = True,
    rows: list[MapRow] | None = None,
) -> list[dict]:
    """Run every row of the map over the ``|e0|`` decades; one record (dict) per cell.

    Every row sees the same initial errors and disturbance phases (common random numbers).
    """
    from .fixed_time import PAPER_GAINS, settling_times

    Ts, T = settling_times(**PAPER_GAINS)
    ref = PaperReference()
    rng = np.random.default_rng(seed)
    e0 = np.concatenate([random_initial_errors(rng, n_per_decade, lo, hi) for lo, hi in DECADES])
    n = e0.shape[0]
    dist = random_phase_disturbance().realize(rng, (n,))
    decade = np.repeat(np.arange(len(DECADES)), n_per_decade)
    rows = map_rows(dts, saturations) if rows is None else rows
    records = []
    # (a tqdm bar on a terminal; plain lines into a file or a pipe: baselines.progress)
    for row in _progress(rows, "dt map", "row", label=lambda row: row.label, enabled=progress):
        u_max = UNSATURATED if math.isinf(row.u_max) else row.u_max
        pol = make_controller(row.controller, row.dt, u_max, ref)
        r = rollout(pol, e0, row.dt, horizon, dist, ref, u_max=u_max, t_res=T)
        for j, (lo, hi) in enumerate(DECADES):
            m = decade == j
            ok = m & ~r.diverged

            def med(v, ok=ok):
                return float(np.median(v[ok])) if ok.any() else float("nan")

            records.append(
                {
                    "group": row.group,
                    "controller": row.controller,
                    "label": row.label,
                    "dt": row.dt,
                    "u_max": row.u_max,
                    "horizon": horizon,
                    "e0_lo": lo,
                    "e0_hi": hi,
                    "n_runs": int(m.sum()),
                    "settled": float(np.mean(r.t_settle[m] <= T)),
                    "diverged": float(np.mean(r.diverged[m])),
                    "sigma1_before_Ts": float(np.mean(r.t_settle1[m] <= Ts)),
                    "chatter_u1": float(np.mean(r.chatter[ok, 0])) if ok.any() else float("nan"),
                    "chatter_u2": float(np.mean(r.chatter[ok, 1])) if ok.any() else float("nan"),
                    **{f"residual_e{i + 1}": med(r.residual[:, i]) for i in range(4)},
                    "peak_u1": med(r.peak_u[:, 0]),
                    "peak_u2": med(r.peak_u[:, 1]),
                }
            )
    return records


CSV_FIELDS = (
    "group",
    "controller",
    "label",
    "dt",
    "u_max",
    "horizon",
    "e0_lo",
    "e0_hi",
    "n_runs",
    "settled",
    "diverged",
    "sigma1_before_Ts",
    "chatter_u1",
    "chatter_u2",
    "residual_e1",
    "residual_e2",
    "residual_e3",
    "residual_e4",
    "peak_u1",
    "peak_u2",
)


def write_csv(records: list[dict], path: str) -> None:
    """One line per (row, decade) cell; medians are over the runs that did not diverge."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for rec in records:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in rec.items() if k in CSV_FIELDS})


def _is_dark(im, v: float) -> bool:
    """Whether the colour of ``v`` in image ``im`` is dark (for the cell text's colour)."""
    r, g, b, _ = im.cmap(im.norm(v))
    return 0.299 * r + 0.587 * g + 0.114 * b < 0.45


def read_csv(path: str) -> list[dict]:
    """Records back from :func:`write_csv` (numbers as floats, ``n_runs`` as int)."""
    text = ("group", "controller", "label")
    with open(path, newline="", encoding="utf-8") as f:
        return [
            {k: (v if k in text else int(v) if k == "n_runs" else float(v)) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


def plot_map(records: list[dict], path: str, title: str = "") -> None:
    """Four heatmaps side by side (settled, diverged, chattering u1, u2); rows as in the CSV."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    labels = list(dict.fromkeys(r["label"] for r in records))
    groups = [next(r["group"] for r in records if r["label"] == lab) for lab in labels]
    cols = [f"[{lo:g}, {hi:g})" for lo, hi in DECADES]
    index = {lab: i for i, lab in enumerate(labels)}
    grids = {
        k: np.full((len(labels), len(DECADES)), np.nan) for k in ("settled", "diverged", "chatter_u1", "chatter_u2")
    }
    for r in records:
        j = next(j for j, (lo, _) in enumerate(DECADES) if lo == r["e0_lo"])
        for k, grid in grids.items():
            grid[index[r["label"]], j] = r[k]
    panels = (
        ("settled", "settled within T (rate)", "RdYlGn", None),
        ("diverged", "diverged (rate)", "RdYlGn_r", None),
        ("chatter_u1", "chattering u1: mean |du| per step after T", "magma_r", "log"),
        ("chatter_u2", "chattering u2: mean |du| per step after T", "magma_r", "log"),
    )
    fig, axes = plt.subplots(1, 4, figsize=(17, 0.24 * len(labels) + 1.8), sharey=True)
    for ax, (key, name, cmap, scale) in zip(axes, panels):
        z = grids[key]
        if scale == "log":
            pos = z[np.isfinite(z) & (z > 0)]
            norm = LogNorm(vmin=max(pos.min(), 1e-6), vmax=pos.max()) if pos.size else None
            im = ax.imshow(np.where(z > 0, z, np.nan), aspect="auto", cmap=cmap, norm=norm)
            fmt = "{:.1e}"
        else:
            im = ax.imshow(z, aspect="auto", cmap=cmap, vmin=0.0, vmax=1.0)
            fmt = "{:.2f}"
        for (i, j), v in np.ndenumerate(z):
            dark = np.isfinite(v) and (v > 0 or scale is None) and _is_dark(im, v)
            ax.text(
                j,
                i,
                "-" if not np.isfinite(v) else fmt.format(v),
                ha="center",
                va="center",
                fontsize=5.5,
                color="w" if dark else "k",
            )
        for i in range(1, len(labels)):
            if groups[i] != groups[i - 1] or (
                groups[i] == "dt" and labels[i].split(",")[0] != labels[i - 1].split(",")[0]
            ):
                ax.axhline(i - 0.5, color="k", lw=0.8)
        ax.set_xticks(range(len(cols)), cols, rotation=30, fontsize=7)
        ax.set_xlabel("|e0| decade")
        ax.set_title(name, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02)
    axes[0].set_yticks(range(len(labels)), labels, fontsize=7)
    fig.suptitle(title or "Where each controller breaks (paper reference, random-phase paper disturbance)", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _title(records: list[dict], quick: bool) -> str:
    cmd = "python -m baselines.dt_map" + (" --quick" if quick else "")
    return (
        f"Where each controller breaks: {records[0]['n_runs']} runs per |e0| decade, horizon "
        f"{records[0].get('horizon', float('nan')):g} s (paper reference, random-phase paper disturbance); `{cmd}`"
    )


NMPC_CSV = os.path.join("docs", "results", "dt_map_nmpc.csv")
NMPC_PNG = os.path.join("docs", "figures", "dt_map_nmpc.png")


def plot_nmpc(nmpc_records: list[dict], main_records: list[dict], path: str) -> None:
    """The NMPC rows, each under the implicit expert's row of the main map at the same dt and saturation."""
    records = []
    for _, dt, u in NMPC_ROWS:
        records += [r for r in main_records if r["controller"] == "implicit" and r["dt"] == dt and r["u_max"] == u]
        records += [r for r in nmpc_records if r["dt"] == dt and r["u_max"] == u]
    runs = sorted({r["n_runs"] for r in nmpc_records})
    plot_map(records, path, f"Nonlinear MPC ({'/'.join(map(str, runs))} runs per |e0| decade) under the implicit "
             f"expert's row of the main map; `python -m baselines.dt_map --nmpc {runs[0] if runs else 8}`")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m baselines.dt_map", description=__doc__.split("\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="4 runs per decade, 7 s horizon, no dt = 1e-4 row (a smoke run, about a minute)",
    )
    parser.add_argument("--runs", type=int, default=None, help="runs per |e0| decade (default 40; quick 4)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--png", default=os.path.join("docs", "figures", "dt_map.png"))
    parser.add_argument("--csv", default=os.path.join("docs", "results", "dt_map.csv"))
    parser.add_argument("--plot-only", action="store_true", help="redraw the PNG from an existing CSV")
    parser.add_argument(
        "--nmpc", type=int, default=0, metavar="RUNS",
        help="run only the nonlinear-MPC rows (RUNS runs per decade) into dt_map_nmpc.csv/.png",
    )
    args = parser.parse_args(argv)
    if args.nmpc:
        if args.nmpc < 1:
            raise ValueError(f"`--nmpc` must be >= 1, got {args.nmpc}")
        # Own files (the main map is not rerun nor rewritten); the implicit expert's rows of the
        # main CSV at the same settings are drawn beside them for comparison.
        main_rows = read_csv(args.csv) if os.path.isfile(args.csv) else []
        horizon = main_rows[0]["horizon"] if main_rows else 10.0
        rows = [MapRow("nmpc", c, dt, u) for c, dt, u in NMPC_ROWS]
        new = run_map(n_per_decade=args.nmpc, horizon=horizon, seed=args.seed, rows=rows)
        for r in new:
            r["label"] += f" ({args.nmpc} runs/cell)"
        write_csv(new, NMPC_CSV)
        plot_nmpc(new, main_rows, NMPC_PNG)
        print(f"wrote {NMPC_PNG} and {NMPC_CSV} (NMPC rows: {args.nmpc} runs per decade)")
        return 0
    if args.plot_only:
        records = read_csv(args.csv)
        plot_map(records, args.png, _title(records, args.quick))
        print(f"wrote {args.png} from {args.csv}")
        return 0
    if args.runs is not None and args.runs < 1:
        raise ValueError(f"`--runs` must be >= 1, got {args.runs}")
    n = args.runs or (4 if args.quick else 40)
    dts = tuple(d for d in DTS if d > 1e-4) if args.quick else DTS
    horizon = 7.0 if args.quick else 10.0
    records = run_map(n_per_decade=n, horizon=horizon, dts=dts, seed=args.seed)
    write_csv(records, args.csv)
    plot_map(records, args.png, _title(records, args.quick))
    print(f"wrote {args.png} and {args.csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
