"""The thesis's figure set, from a stored run: entry point and the flight (time) plots.

Figures are drawn with matplotlib's object API on ``Figure`` objects saved through the
Agg/PDF canvases, so nothing here touches pyplot's global state or the backend of the
user's session. Each figure function returns the paths it saved (PNG and PDF) and raises
:class:`FigureSkipped` when the run lacks its data; :func:`all_figures` turns that into a
logged note. Figure numbers follow the thesis (chapter 4).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import numpy as np

from bench.report.data import RunData, figure_logs, is_spiral, method_label, trajectory_info

log_ = logging.getLogger(__name__)

_COLORS = {"orb_lk": "tab:blue", "fpc": "tab:orange", "superpoint": "tab:green",
           "ours": "tab:red"}
_OTHER = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
GT_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.4, "label": "ground truth"}
_RC = {"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
       "axes.grid": True, "grid.alpha": 0.3, "savefig.bbox": "tight"}


class FigureSkipped(Exception):  # noqa: N818 (control flow, not an error)
    """A figure's data is not in the run (reason in the message); not an error."""


_MARKERS = ("o", "s", "^", "D", "v", "P")


def _plugin_index(method: str, methods: list[str] | None) -> int | None:
    """Position of a plug-in among ``methods``' plug-ins (0 if absent); None for a
    thesis method, which has a fixed colour."""
    if method in _COLORS:
        return None
    others = [m for m in (methods or [method]) if m not in _COLORS]
    return others.index(method) if method in others else 0


def color(method: str, methods: list[str] | None = None) -> str:
    """A fixed colour per thesis method; plug-ins cycle through the rest."""
    i = _plugin_index(method, methods)
    return _COLORS[method] if i is None else _OTHER[i % len(_OTHER)]


def _per_round(styles: tuple[str, ...], method: str, methods: list[str] | None) -> str:
    """The style of ``method``'s round through the colour palette: the first for the
    thesis methods and the first round, the next for each later round."""
    i = _plugin_index(method, methods)
    return styles[0] if i is None else styles[(i // len(_OTHER)) % len(styles)]


_LINESTYLES = ("-", "--", ":", "-.")


def linestyle(method: str, methods: list[str] | None = None) -> str:
    """A line style that, with :func:`color`, tells methods apart once the colours repeat:
    each round through the palette takes the next style (as :func:`marker` for points)."""
    return _per_round(_LINESTYLES, method, methods)


def marker(method: str, methods: list[str] | None = None) -> str:
    """A marker that, with :func:`color`, tells methods apart once the colours repeat
    (more plug-ins than colours): each round through the palette takes the next shape."""
    return _per_round(_MARKERS, method, methods)


@contextmanager
def new_figure(**kw: Any) -> Iterator[Any]:
    """A fresh ``Figure`` inside a local rc context (no global matplotlib state)."""
    import matplotlib
    from matplotlib.figure import Figure

    with matplotlib.rc_context(_RC):
        yield Figure(layout="constrained", **kw)


#: Whether :func:`save` also writes the PDF (the HTML report embeds the PNG only).
_PDF: ContextVar[bool] = ContextVar("_PDF", default=True)


@contextmanager
def png_only() -> Iterator[None]:
    """Inside this block :func:`save` writes the PNG alone (no PDF)."""
    token = _PDF.set(False)
    try:
        yield
    finally:
        _PDF.reset(token)


def save(fig: Any, out_dir: Path, name: str) -> list[Path]:
    """Save ``fig`` as ``name.png`` (150 dpi) and ``name.pdf``; return both paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{name}.png"] + ([out_dir / f"{name}.pdf"] if _PDF.get() else [])
    fig.savefig(paths[0], dpi=150)
    if len(paths) > 1:
        fig.savefig(paths[1])
    return paths


def log_axis(ax: Any, which: str = "x") -> None:
    """Log scale with plain tick labels at 1, 2, 3, 5 x 10^k (readable over a short range)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis = ax.xaxis if which == "x" else ax.yaxis
    (ax.set_xscale if which == "x" else ax.set_yscale)("log")
    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 3.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def min_span(ax: Any, span: float) -> None:
    """Show at least ``span`` (data units) on y, with no offset notation, so that a
    near-constant signal is not blown up to look noisy."""
    ax.ticklabel_format(axis="y", useOffset=False)
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - span / 2, mid + span / 2)


def not_shown(run: RunData, log: str | None, shown: list[str]) -> str:
    """A note naming the methods (of ``log``, or of the run) missing from a figure."""
    d = run.accuracy if log is None else run.accuracy[run.accuracy["log"] == log]
    missing = [m for m in run.methods(d) if m not in shown]
    if not missing:
        return ""
    parts = []
    for m in missing:
        st = d.loc[d["method"] == m, "status"]
        why = "failed" if (st != "ok").all() else "no data"
        parts.append(f"{method_label(m)} ({why})")
    return "\nnot shown: " + ", ".join(parts)


def slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(text))


def traj_title(traj: str) -> str:
    num, label = trajectory_info(traj)
    return f"Trajectory {num} ({label})" if num < 99 else f"Trajectory {label}"


def log_series(run: RunData, log: str, *, trial: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """``{method: series}`` of the ok results of ``log`` (one trial), methods in order."""
    d = run.accuracy
    d = d[(d["log"] == log) & (d["status"] == "ok")]
    if trial in set(d["trial"]):
        d = d[d["trial"] == trial]
    out = {}
    for m in run.methods(d):
        s = run.series(d[d["method"] == m].iloc[0]["key"])
        if s is not None:
            out[m] = s
    return out


def _time_s(s: Mapping[str, np.ndarray], t0_ns: int) -> np.ndarray:
    return (s["t_ns"].astype(np.int64) - t0_ns) * 1e-9


def _state_series(series: dict[str, dict[str, np.ndarray]], key: str
                  ) -> dict[str, dict[str, np.ndarray]]:
    """Methods whose series hold ``key`` with one row per frame time."""
    return {m: s for m, s in series.items()
            if key in s and "t_ns" in s and len(s[key]) == len(s["t_ns"]) and len(s["t_ns"])}


def fig_flight(run: RunData, traj: str, log: str, out_dir: Path, *, quantity: str
               ) -> list[Path]:
    """Estimated vs ground-truth position (thesis Fig. 13/15/17) or planar velocity
    (Fig. 14/16/18/21) over time, every method overlaid, one panel per axis."""
    est_key, gt_key, axes, unit, what = (
        ("est_p_world_m", "gt_p_world_m", "xyz", "m", "Position") if quantity == "position"
        else ("est_v_world_mps", "gt_v_world_mps", "xy", "m/s", "Planar velocity"))
    series = _state_series(log_series(run, log), est_key)
    if not series:
        raise FigureSkipped(f"no stored {est_key} for log {log}")
    methods = list(series)
    t0 = min(int(s["t_ns"][0]) for s in series.values())
    ref = next((s for s in series.values() if gt_key in s), None)
    with new_figure(figsize=(8, 1.9 * len(axes) + 0.6)) as fig:
        axs = fig.subplots(len(axes), 1, sharex=True, squeeze=False)[:, 0]
        for i, (ax, name) in enumerate(zip(axs, axes, strict=True)):
            if ref is not None:
                ax.plot(_time_s(ref, t0), ref[gt_key][:, i], **GT_STYLE)
            for m, s in series.items():
                ax.plot(_time_s(s, t0), s[est_key][:, i], color=color(m, methods), lw=1.1,
                        label=method_label(m))
            sym = "p" if quantity == "position" else "v"
            ax.set_ylabel(f"${sym}_{name}$ world ({unit})")
        axs[-1].set_xlabel("time (s)")
        for ax in axs:
            min_span(ax, 0.05)
        fig.legend(*axs[0].get_legend_handles_labels(), loc="outside lower center",
                   ncol=min(len(methods) + 1, 6))
        fig.suptitle(f"{what}: estimate vs ground truth, {traj_title(traj)}, log {log}"
                     + not_shown(run, log, methods))
        return save(fig, out_dir, f"{quantity}_{slug(log)}")


def fig_spiral(run: RunData, traj: str, log: str, out_dir: Path) -> list[Path]:
    """The spiral in 3-D (thesis Fig. 19) and from the top (Fig. 20)."""
    series = _state_series(log_series(run, log), "est_p_world_m")
    if not series:
        raise FigureSkipped(f"no stored est_p_world_m for spiral log {log}")
    methods = list(series)
    ref = next((s for s in series.values() if "gt_p_world_m" in s), None)
    paths: list[Path] = []
    with new_figure(figsize=(6.5, 5.5)) as fig:
        ax = fig.add_subplot(projection="3d")
        if ref is not None:
            ax.plot(*ref["gt_p_world_m"].T, **GT_STYLE)
        for m, s in series.items():
            ax.plot(*s["est_p_world_m"].T, color=color(m, methods), lw=1.0, label=method_label(m))
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(loc="upper left")
        ax.set_title(f"Cylindrical spiral in 3-D, log {log}" + not_shown(run, log, methods))
        paths += save(fig, out_dir, f"spiral3d_{slug(log)}")
    with new_figure(figsize=(6, 5.5)) as fig:
        ax = fig.add_subplot()
        if ref is not None:
            ax.plot(*ref["gt_p_world_m"][:, :2].T, **GT_STYLE)
        for m, s in series.items():
            ax.plot(*s["est_p_world_m"][:, :2].T, color=color(m, methods), lw=1.0,
                    label=method_label(m))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x world (m)")
        ax.set_ylabel("y world (m)")
        ax.legend(loc="best")
        ax.set_title(f"Cylindrical spiral, top view, log {log}" + not_shown(run, log, methods))
        paths += save(fig, out_dir, f"spiral_top_{slug(log)}")
    return paths


def all_figures(run: RunData, out_dir: str | Path) -> tuple[list[Path], list[str]]:
    """Draw every figure the run has data for. Returns (saved paths, skip notes)."""
    from bench.report import figures_consistency as fc
    from bench.report import figures_features as ff
    from bench.report import figures_stages as fst
    from bench.report import figures_summary as fs

    out_dir = Path(out_dir)
    jobs: list[tuple[str, Callable[[], list[Path]]]] = []
    logs = figure_logs(run)
    if not logs:
        jobs.append(("flight figures", _skip("no accuracy results")))
    for traj, log in logs.items():
        for q, nums in (("position", "13/15/17"), ("velocity", "14/16/18/21")):
            jobs.append((f"fig {nums} {q} {log}",
                         lambda t=traj, lg=log, q=q: fig_flight(run, t, lg, out_dir, quantity=q)))
        jobs += [(f"velocity error {log}",
                  lambda t=traj, lg=log: fc.fig_velocity_error(run, t, lg, out_dir)),
                 (f"NEES {log}", lambda t=traj, lg=log: fc.fig_nees(run, t, lg, out_dir))]
        if is_spiral(traj):
            jobs.append((f"fig 19-20 spiral {log}",
                         lambda t=traj, lg=log: fig_spiral(run, t, lg, out_dir)))
        jobs += [(f"fig 24 features on frame {log}",
                  lambda t=traj, lg=log: ff.fig_features_on_frame(run, t, lg, out_dir)),
                 (f"fig 25 feature counts {log}",
                  lambda t=traj, lg=log: ff.fig_feature_counts(run, t, lg, out_dir)),
                 (f"fig 26 feature distribution {log}",
                  lambda t=traj, lg=log: ff.fig_feature_distribution(run, t, lg, out_dir)),
                 (f"fig 27 adaptive threshold {log}",
                  lambda t=traj, lg=log: ff.fig_threshold(run, t, lg, out_dir))]
    jobs += [("fig 22 lighting", lambda: fs.fig_lighting(run, out_dir)),
             ("fig 23 speed", lambda: fs.fig_speed(run, out_dir)),
             ("rate", lambda: fs.fig_rate(run, out_dir)),
             ("fig 28 timing", lambda: fs.fig_timing(run, out_dir)),
             ("per-stage timing", lambda: fst.fig_stages(run, out_dir)),
             ("pareto", lambda: fs.fig_pareto(run, out_dir))]
    paths: list[Path] = []
    skipped: list[str] = []
    for name, job in jobs:
        try:
            paths += job()
        except FigureSkipped as exc:
            note = f"{name}: skipped ({exc})"
            log_.info("%s", note)
            skipped.append(note)
    return paths, skipped


def _skip(reason: str) -> Callable[[], list[Path]]:
    def job() -> list[Path]:
        raise FigureSkipped(reason)

    return job
