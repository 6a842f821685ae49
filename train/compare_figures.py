"""The figures of :mod:`train.compare`: errors, controls and plane paths per scenario (first seed),
and per-metric bars with CIs. The reference expert solid black, other experts dashed dark red,
classical grey, learned policies in a 10-colour palette (:func:`train.report.styles`); legends
outside the axes; a caption line with scenario and seeds. A policy whose first episode is the
reference expert's (the same errors and controls) is drawn under it: its legend entry says
"(= implicit expert)". In the controls, a chattering policy (total variation over 10x the
reference's) is drawn thin and behind the others, its legend entry saying so.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from chained_env.metrics import DT_BASE, METRICS
from chained_env.scenarios import SUITE, SUITE_VERSION

from .compare_report import _index
from .evaluate import Episode
from .report import styles

__all__ = ["BAR_METRICS", "bar_figures", "scenario_figures", "submit_bar_figures", "warm_up", "write_figures"]

BAR_METRICS = ("success", "settling_time", "rms_after_T", "iae", "peak_u1", "chatter_u2", "episode_return")


def _first_episodes(episodes: list[Episode], scenario: str, policies: list[str]) -> list[Episode]:
    first: dict[str, Episode] = {}
    for ep in episodes:
        if ep.scenario == scenario and ep.policy not in first:
            first[ep.policy] = ep
    return [first[p] for p in policies if p in first]


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` thinned for drawing: above ``max_points`` samples, each bin keeps its min and max
    (in time order), so chattering keeps its envelope and a 10,000-step episode draws as fast as a
    1,000-step one."""
    n = y.shape[0]
    if n <= max_points:
        return t, y
    k = math.ceil(n / (max_points // 2))
    m = (n // k) * k
    tb, yb = t[:m].reshape(-1, k), y[:m].reshape(-1, k)
    lo, hi = np.argmin(yb, axis=1), np.argmax(yb, axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    rows = np.arange(tb.shape[0])
    tt = np.stack([tb[rows, first], tb[rows, second]], axis=1).reshape(-1)
    yy = np.stack([yb[rows, first], yb[rows, second]], axis=1).reshape(-1)
    return np.concatenate([tt, t[m:]]), np.concatenate([yy, y[m:]])


def write_figures(episodes, summary, policies, scenarios, out: Path, T: float, roles: dict[str, str] | None = None,
                  seeds_desc: str = "") -> list[Path]:
    """The PNG figures (see the module docstring); returns their paths.

    The reference expert ``implicit`` is solid black, on top; other experts dashed dark red; classical controllers grey and
    dotted, learned policies in a 10-colour palette (solid: residual, dash-dot: direct); each
    legend names the role and sits outside the axes; every figure has a caption line with the
    scenario(s) and seeds.
    """
    roles = roles or {p: "classical" for p in policies}
    written = []
    for s in scenarios:
        written += scenario_figures([ep for ep in episodes if ep.scenario == s], s, policies, out, T, roles, seeds_desc)
    return written + bar_figures(summary, policies, scenarios, out, roles, seeds_desc)


def _drawing(policies, roles, out: Path, written: list[Path]):
    """The shared drawing helpers of the figures (plain Agg figures, :func:`_agg_figure`)."""
    sty = styles(policies, roles)

    def line_kw(p):
        st = sty[p]
        return {"color": st["color"], "ls": st["ls"], "lw": st["lw"], "zorder": st["zorder"], "label": st["label"]}

    def legend(fig, ax, x: float = 0.745):
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="center left", bbox_to_anchor=(x, 0.5), fontsize=7, frameon=False)

    def caption(fig, text):
        fig.text(0.01, 0.005, text, fontsize=7, color="0.25", ha="left", va="bottom")

    def save(fig, name):
        path = out / f"{name}.png"
        fig.savefig(path, dpi=90, pil_kwargs={"compress_level": 3})  # (the same pixels, a third faster than zlib's 6)
        written.append(path)

    return sty, line_kw, legend, caption, save


def warm_up() -> None:
    """Import Matplotlib and render one small figure with text (fonts loaded, caches filled): a
    worker that will draw figures does this first (``train.compare_run.worker_pool``), so that its
    first real figure does not pay it. Without Matplotlib it does nothing (drawing then fails
    where it is done, with Matplotlib's own error: in a worker, raised again in the main process by
    the figure's future), nor if Matplotlib fails to start: an initializer that raises would break
    the workers' pool."""
    try:
        fig = _agg_figure((1.0, 1.0))
        fig.text(0.5, 0.5, "0.1")
        fig.canvas.draw()
    except Exception:  # pragma: no cover - a pool initializer must not raise (it would break the pool)
        return


def _agg_figure(figsize: tuple[float, float]):
    """A Matplotlib figure on an Agg canvas, not registered with pyplot (nothing to close)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


#: The scenario figures, kept from one scenario to the next (per kind): a scenario removes the last
#: one's lines and texts and draws its own, on the same axes, whose tick objects and text layouts
#: are then reused (the same pixels as a new figure, about a third less drawing time).
_CANVASES: dict[str, tuple[Any, list[Any]]] = {}


def _canvas(kind: str, figsize: tuple[float, float], nrows: int) -> tuple[Any, list[Any]]:
    """The figure and axes of ``kind`` (``nrows`` rows, shared x), emptied of data lines, legends
    and captions; made on first use (a plain Agg figure, not registered with pyplot)."""
    if kind in _CANVASES:
        fig, axes = _CANVASES[kind]
        for ax in axes:
            for artist in [*ax.lines, *ax.collections, *ax.patches]:
                artist.remove()
            ax.relim()
        for artist in [*fig.legends, *fig.texts]:
            artist.remove()
        return fig, axes
    fig = _agg_figure(figsize)
    axes = list(np.atleast_1d(fig.subplots(nrows, 1, sharex=True)))
    _CANVASES[kind] = (fig, axes)
    return fig, axes


def scenario_figures(episodes, s: str, policies, out: Path, T: float, roles: dict[str, str], seeds_desc: str = "") -> list[Path]:
    """``errors_<s>.png``, ``controls_<s>.png`` and ``paths_<s>.png`` from one scenario's episodes (the
    first seed of each policy); what :func:`write_figures` draws per scenario (:mod:`train.compare`
    calls it as each scenario's episodes arrive, while the others still run)."""
    from chained_env.metrics import default_band

    written: list[Path] = []
    sty, _line_kw, legend, caption, save = _drawing(policies, roles, out, written)
    eps = _first_episodes(episodes, s, policies)
    if not eps:
        return written
    scen = SUITE[s]
    seed_note = f"scenario {s} (suite {SUITE_VERSION}), seed {eps[0].seed} (first of {seeds_desc or 'its seeds'})"
    dt = eps[0].t[1] - eps[0].t[0] if eps[0].t.size > 1 else DT_BASE
    band = default_band(float(dt))
    same = _same_as_reference(eps, roles)

    def line_kw(p):  # (the legend says when a line is the reference expert's, drawn under it)
        kw = _line_kw(p)
        if p in same:
            kw["label"] += f"\n  (= {same[p]}: drawn under it)"
        return kw

    fig, axes = _canvas("errors", (10.5, 8), 4)
    for i, ax in enumerate(axes):
        for ep in eps:
            ax.semilogy(*_envelope(ep.t, np.maximum(np.abs(ep.e[:, i]), 1e-9)), **line_kw(ep.policy))
        ax.axhline(band[i], color="k", ls="--", lw=0.6, alpha=0.6)
        ax.axvline(T, color="gray", ls=":", lw=0.8)
        ax.set_ylabel(f"|e{i + 1}|")
        ax.yaxis.set_label_coords(-0.085, 0.5)
    # y=1.0: a fixed title position where nothing can be drawn above the axes (log and symlog y
    # axes have no offset text such as "1e-7"); matplotlib otherwise searches the tick labels for
    # overlaps at every draw (a fifth of a bar chart's time). Linear y axes keep the automatic
    # position, which moves the title above an offset text.
    axes[0].set_title(f"{s}: {scen.description}\n(dashed: success band; dotted: T = {T:.2f} s)", fontsize=9, y=1.0)
    legend(fig, axes[0])
    axes[-1].set_xlabel("t [s]")
    for ax in axes:  # (fixed label positions: no search of the tick labels' extents at every draw)
        ax.xaxis.set_label_coords(0.5, -0.22)
    fig.subplots_adjust(left=0.08, right=0.75, top=0.93, bottom=0.09, hspace=0.12)
    caption(fig, seed_note)
    save(fig, f"errors_{s}")

    fig, axes = _canvas("controls", (10.5, 5), 2)
    chatters = _chattering(eps, roles)
    for j, ax in enumerate(axes):
        for ep in eps:
            tu, uu = _envelope(ep.t[:-1], ep.u[:, j])
            kw = line_kw(ep.policy)
            if ep.policy in chatters:  # (thin, light and behind: it would hide every other control)
                kw.update(lw=0.5, alpha=0.55, zorder=1, label=kw["label"] + "\n  (chattering: thin, behind)")
            ax.step(tu, uu, where="post", **kw)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylabel(f"u{j + 1}")
        ax.yaxis.set_label_coords(-0.085, 0.5)
    axes[0].set_title(f"{s}: controls", fontsize=9, y=1.0)
    legend(fig, axes[0])
    axes[-1].set_xlabel("t [s]")
    for ax in axes:
        ax.xaxis.set_label_coords(0.5, -0.17)
    fig.subplots_adjust(left=0.08, right=0.75, top=0.92, bottom=0.14, hspace=0.12)
    caption(fig, seed_note)
    save(fig, f"controls_{s}")

    fig, (ax,) = _canvas("paths", (9.5, 5), 1)
    ref = eps[0].x_ref
    ax.plot(ref[:, 0], ref[:, 2], color="0.6", ls="--", lw=2.5, label="reference", zorder=1)
    for ep in eps:
        step = max(1, ep.x.shape[0] // 2000)
        ax.plot(ep.x[::step, 0], ep.x[::step, 2], **line_kw(ep.policy))
        ax.plot(ep.x[0, 0], ep.x[0, 2], "o", color=sty[ep.policy]["color"], ms=3)
    # Frame the reference (with a margin): a diverged path must not shrink it to a dot.
    lo, hi = ref[:, [0, 2]].min(axis=0), ref[:, [0, 2]].max(axis=0)
    pad = 0.2 * (hi - lo) + 1.0
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax.set_xlabel("x1")
    ax.set_ylabel("x3")
    ax.set_title(f"{s}: plane path (x1, x3)", fontsize=9)
    legend(fig, ax)
    fig.subplots_adjust(left=0.08, right=0.72, top=0.93, bottom=0.14)
    caption(fig, seed_note)
    save(fig, f"paths_{s}")

    return written


def _reference(eps: list[Episode], roles: dict[str, str]) -> Episode | None:
    """The reference expert's episode (``implicit``, else the first expert: the solid black line of
    :func:`train.report.styles`), or ``None``."""
    experts = [ep for ep in eps if roles.get(ep.policy) == "expert"]
    return next((ep for ep in experts if ep.policy == "implicit"), experts[0] if experts else None)


def _same_as_reference(eps: list[Episode], roles: dict[str, str]) -> dict[str, str]:
    """``{policy: "implicit expert"}`` for the policies whose episode is the reference expert's
    (:func:`_reference`; the same errors and controls to 1e-12), drawn under its line."""
    ref = _reference(eps, roles)
    if ref is None:
        return {}
    name = ref.policy if ref.policy.endswith("expert") else f"{ref.policy} expert"
    out = {}
    for ep in eps:
        if ep is ref or ep.e.shape != ref.e.shape or ep.u.shape != ref.u.shape:
            continue
        if np.allclose(ep.e, ref.e, rtol=1e-12, atol=1e-15) and np.allclose(ep.u, ref.u, rtol=1e-12, atol=1e-15):
            out[ep.policy] = name
    return out


def _chattering(eps: list[Episode], roles: dict[str, str], factor: float = 10.0) -> set[str]:
    """The policies whose controls' total variation is over ``factor`` times the reference expert's
    (or, without an expert, the median policy's): drawn thin and behind in ``controls_<s>.png``."""
    if len(eps) < 2:
        return set()
    tv = {ep.policy: float(np.nansum(np.abs(np.diff(ep.u, axis=0)) / np.maximum(np.nanmax(np.abs(ep.u), axis=0), 1e-12)))
          for ep in eps if ep.u.shape[0] > 1}
    ref_ep = _reference(eps, roles)
    ref = ref_ep.policy if ref_ep is not None and ref_ep.policy in tv else None
    base = tv[ref] if ref is not None else float(np.median(list(tv.values()))) if tv else 0.0
    return {p for p, v in tv.items() if p != ref and base > 0 and v > factor * base}


def submit_bar_figures(summary, policies, scenarios, out: Path, roles: dict[str, str], seeds_desc: str = "",
                       metrics: tuple[str, ...] = BAR_METRICS, pool: Any = None, workers: int = 2,
                       here: bool = False) -> Callable[[], list[Path]]:
    """Start drawing :func:`bar_figures`' charts in ``pool``'s ``workers`` processes, one share of
    the metrics each (and, with ``here=True``, one share for this process, drawn by ``collect()``);
    returns ``collect()``, which draws this process's share and waits for the workers', and returns
    the paths in the order of ``metrics``. So ``train.compare`` writes its tables and the verdict
    while the workers draw, then draws its share. Without ``pool`` (or with one metric) they are
    drawn here, now. The same files and pixels either way: a figure does not depend on what was
    drawn before it."""
    if pool is None or len(metrics) < 2:
        paths = bar_figures(summary, policies, scenarios, out, roles, seeds_desc, metrics)
        return lambda: paths
    n = workers + 1 if here else workers
    chunks = [metrics[k::n] for k in range(n) if metrics[k::n]]  # (with ``here``, the last, the smallest, drawn here)
    sent = chunks[:-1] if here else chunks
    futures = [pool.submit(bar_figures, summary, policies, scenarios, out, roles, seeds_desc, chunk) for chunk in sent]

    def collect() -> list[Path]:
        mine = bar_figures(summary, policies, scenarios, out, roles, seeds_desc, chunks[-1]) if here else []
        paths = {p.name: p for p in mine}
        for fut in futures:
            paths.update((p.name, p) for p in fut.result())
        return [paths[f"bars_{m}.png"] for m in metrics]

    return collect


def bar_figures(summary, policies, scenarios, out: Path, roles: dict[str, str], seeds_desc: str = "",
                metrics: tuple[str, ...] = BAR_METRICS, pool: Any = None, workers: int = 2) -> list[Path]:
    """``bars_<metric>.png`` for ``metrics`` (default :data:`BAR_METRICS`): per-scenario means with their CIs.

    :param pool: an executor of ``workers`` processes (``train.compare_run.worker_pool``): the
        metrics are then split between its workers and this process, which draw them at the same
        time (the same files and pixels: a figure does not depend on what was drawn before it)."""
    if pool is not None and len(metrics) > 1:
        return submit_bar_figures(summary, policies, scenarios, out, roles, seeds_desc, metrics, pool, workers, here=True)()
    from matplotlib.ticker import NullLocator

    written: list[Path] = []
    sty, _, legend, caption, save = _drawing(policies, roles, out, written)
    idx = _index(summary)
    width = 0.8 / max(1, len(policies))
    x = np.arange(len(scenarios))
    fig = ax = None
    for metric in metrics:
        if fig is None:  # one figure for all the metrics, cleared in between (the same pixels, less drawing)
            fig = _agg_figure((max(8.0, 0.75 * len(scenarios) + 4.5), 3.6))
            ax = fig.subplots()
        else:
            ax.cla()
            for artist in [*fig.legends, *fig.texts]:
                artist.remove()
        means_all = []
        for k, p in enumerate(policies):
            rows = [idx.get((p, s, metric)) for s in scenarios]
            m = np.array([r["mean"] if r else np.nan for r in rows])
            lo = np.array([r["ci_lo"] if r else np.nan for r in rows])
            hi = np.array([r["ci_hi"] if r else np.nan for r in rows])
            err = np.vstack([np.maximum(m - lo, 0), np.maximum(hi - m, 0)])
            st = sty[p]
            xs = x + (k - (len(policies) - 1) / 2) * width
            second_expert = roles.get(p) == "expert" and st["ls"] != "-"
            ax.bar(xs, m, width, yerr=err, capsize=2, color="white" if second_expert else st["color"],
                   label=st["label"], edgecolor="black" if roles.get(p) == "expert" else st["color"], linewidth=1.0,
                   hatch="xxx" if second_expert else None)
            zero = np.isfinite(m) & (m == 0)
            # A 0 bar has no height: mark it, so it reads as 0, not as a missing bar.
            ax.plot(xs[zero], np.zeros(int(zero.sum())), marker="_", ls="none", ms=max(4, 300 * width / max(1, len(scenarios)) ** 0.5),
                    mew=2.5, color="black" if second_expert else st["color"], zorder=6, clip_on=False)
            means_all.append(m)
        vals = np.concatenate(means_all)
        vals = vals[np.isfinite(vals)]
        if vals.size and np.all(vals > 0) and vals.max() / vals.min() > 100:
            ax.set_yscale("log")
            ax.yaxis.set_minor_locator(NullLocator())  # (decades only: the minor ticks cost a fifth of the chart)
        elif vals.size and np.all(vals >= 0):
            top = float(vals.max()) if vals.max() > 0 else 1.0
            ax.set_ylim(-0.03 * top, None)
        if metric == "success":
            ax.set_ylim(-0.04, 1.08)
        ax.set_xticks(x, scenarios, rotation=30, ha="right", fontsize=8)
        desc, better = METRICS[metric]
        ax.set_title(f"{metric}: {desc}\n({better} is better; mean and 95% bootstrap CI over seeds; "
                     f"a bar at 0 is drawn as a short dash)", fontsize=9,
                     y=1.0 if ax.get_yscale() == "log" else None)  # (see scenario_figures)
        legend(fig, ax, x=0.795)
        ax.xaxis.set_label_coords(0.5, -0.3)  # (no axis labels: no search of the tick labels' extents)
        ax.yaxis.set_label_coords(-0.07, 0.5)
        fig.subplots_adjust(left=0.06, right=0.79, top=0.84, bottom=0.22)
        caption(fig, f"suite {SUITE_VERSION}, {seeds_desc}; the reference expert solid black, other experts hatched")
        save(fig, f"bars_{metric}")
    return written



