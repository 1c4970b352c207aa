"""Cross-log figures: lighting (thesis Fig. 22), speed (Fig. 23; commanded, or for imported
logs the measured mean speed), computation
time and rate per trajectory (Fig. 28) and the accuracy-vs-latency Pareto plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bench.report.data import POS_KEYS, VEL_KEYS, RunData, method_label, trajectory_info
from bench.report.figures import FigureSkipped, color, log_axis, marker, new_figure, not_shown, save
from bench.report.tables import MEASURED, MIN_HZ, with_speed


def per_log(run: RunData, cols: list[str]) -> pd.DataFrame:
    """One row per (log, method) of ok results: tags and the trial mean of ``cols``."""
    d = run.accuracy
    d = d[d["status"] == "ok"]
    cols = [c for c in cols if c in d]
    if d.empty or not cols:
        raise FigureSkipped("no successful results with the needed metrics")
    tag_cols = [c for c in ("trajectory", "speed_mps", "lighting", "camera_hz", "phenomena",
                            "log_path") if c in d]
    tags = d.groupby(["log", "method"])[tag_cols].first()
    vals = d.groupby(["log", "method"])[cols].mean()
    return tags.join(vals).reset_index()


def _metric_cols(run: RunData) -> list[tuple[str, str]]:
    pos = run.first_key(POS_KEYS) or POS_KEYS[-1]
    vel = run.first_key(VEL_KEYS) or VEL_KEYS[0]
    return [(pos[0], f"{pos[1]} (m)"), (vel[0], f"{vel[1]} (m/s)")]


def fig_lighting(run: RunData, out_dir: Path) -> list[Path]:
    """Position and velocity RMSE per method under each lighting level (Fig. 22), over
    the (trajectory, speed) pairs flown under every level (like for like)."""
    mets = _metric_cols(run)
    d = per_log(run, [c for c, _ in mets])
    lights = sorted(d["lighting"].dropna().unique(), key=lambda s: (s != "normal", s))
    if len(lights) < 2:
        raise FigureSkipped("the run has one lighting level only")
    d = d.assign(pair=list(zip(d["trajectory"], d["speed_mps"].fillna(-1), strict=True)))
    n_levels = d.groupby("pair")["lighting"].nunique()
    d = d[d["pair"].isin(n_levels[n_levels == len(lights)].index)]
    if d.empty:
        raise FigureSkipped("no (trajectory, speed) pair was flown under every lighting level")
    methods = run.methods(d)
    x = np.arange(len(methods))
    width = 0.8 / len(lights)
    shades = dict(zip(lights, ("#f2c14e", "#3b4a6b", "#8a8a8a", "#b5651d"), strict=False))
    with new_figure(figsize=(4.2 * len(mets) + 1, 3.8)) as fig:
        axs = fig.subplots(1, len(mets), squeeze=False)[0]
        for ax, (col, label) in zip(axs, mets, strict=True):
            for j, lt in enumerate(lights):
                g = d[d["lighting"] == lt].groupby("method")[col]
                mean, std = g.mean().reindex(methods), g.std().reindex(methods)
                ax.bar(x + (j - (len(lights) - 1) / 2) * width, mean, width, yerr=std,
                       capsize=3, color=shades.get(lt, "gray"), label=f"{lt} light")
            ax.set_xticks(x, [method_label(m) for m in methods])
            ax.set_ylabel(label)
        axs[0].legend()
        n_pairs = d["pair"].nunique()
        fig.suptitle(f"Normal vs low light: mean over {n_pairs} (trajectory, speed) pairs, "
                     "bars = std across logs" + not_shown(run, None, methods))
        return save(fig, out_dir, "lighting")


def fig_speed(run: RunData, out_dir: Path) -> list[Path]:
    """Position and velocity RMSE vs speed per method (Fig. 23), normal light: the
    commanded speed, or for imported logs the measured mean speed (one point per log)."""
    mets = _metric_cols(run)
    d = per_log(run, [c for c, _ in mets])
    if (d["lighting"] == "normal").any():
        d = d[d["lighting"] == "normal"]
    d, what = with_speed(d)
    speeds = sorted(d["speed"].dropna().unique())
    if len(speeds) < 2:
        raise FigureSkipped(f"the run has one {what} only")
    methods = run.methods(d)
    with new_figure(figsize=(4.2 * len(mets) + 1, 3.8)) as fig:
        axs = fig.subplots(1, len(mets), squeeze=False)[0]
        for ax, (col, label) in zip(axs, mets, strict=True):
            for m in methods:
                g = d[d["method"] == m].groupby("speed")[col]
                mean, std = g.mean(), g.std()
                ax.errorbar(mean.index, mean.values, yerr=std.values, marker="o", capsize=3,
                            color=color(m, methods), label=method_label(m))
            if what != MEASURED:  # measured speeds are continuous: automatic ticks
                ax.set_xticks(speeds)
            ax.set_xlabel(f"{what} (m/s)")
            ax.set_ylabel(label)
            ax.set_ylim(bottom=0)
        axs[0].legend()
        trajs = ", ".join(trajectory_info(t)[1] for t in run.trajectories(d))
        fig.suptitle(f"RMSE vs {what} (mean over {trajs}; bars = std across logs)"
                     + not_shown(run, None, methods))
        return save(fig, out_dir, "speed")


def fig_rate(run: RunData, out_dir: Path) -> list[Path]:
    """Velocity RMSE vs camera rate per method, one line per commanded speed: where each
    method breaks as the per-frame motion grows (the hard suite's rate axis)."""
    vel = _metric_cols(run)[1]
    d = per_log(run, [vel[0]])
    if "camera_hz" not in d or d["camera_hz"].dropna().nunique() < 2:
        raise FigureSkipped("the run has one camera rate only")
    d = d[d["camera_hz"].notna()]
    rates = sorted(d["camera_hz"].unique())
    speeds = sorted(d["speed_mps"].dropna().unique()) or [np.nan]
    methods = run.methods(d)
    with new_figure(figsize=(4.2 * len(speeds) + 1, 3.8)) as fig:
        axs = fig.subplots(1, len(speeds), squeeze=False, sharey=True)[0]
        for ax, sp in zip(axs, speeds, strict=True):
            ds = d if not np.isfinite(sp) else d[d["speed_mps"] == sp]
            for m in methods:
                g = ds[ds["method"] == m].groupby("camera_hz")[vel[0]]
                mean, std = g.mean(), g.std()
                if mean.empty:
                    continue
                ax.errorbar(mean.index, mean.values, yerr=std.values, marker="o", capsize=3,
                            color=color(m, methods), label=method_label(m))
            ax.set_xscale("log")
            ax.set_xticks(rates, [f"{r:g}" for r in rates])
            ax.set_xlabel("camera rate (Hz)")
            ax.set_title(f"{sp:g} m/s" if np.isfinite(sp) else "all speeds")
        axs[0].set_ylabel(vel[1])
        axs[0].legend(fontsize=7)
        fig.suptitle("Velocity RMSE vs camera rate (mean over logs; bars = std across logs)"
                     + not_shown(run, None, methods))
        return save(fig, out_dir, "rate")


def fig_timing(run: RunData, out_dir: Path) -> list[Path]:
    """Mean per-frame computation time and rate per method and trajectory (Fig. 28)."""
    d = per_log(run, ["time_mean_ms"])
    d = d[d["time_mean_ms"].notna()]
    if d.empty:
        raise FigureSkipped("no timing stored")
    trajs = run.trajectories(d)
    methods = run.methods(d)
    ms = d.groupby(["trajectory", "method"])["time_mean_ms"].mean()
    x = np.arange(len(trajs))
    width = 0.8 / len(methods)
    with new_figure(figsize=(max(7.0, 1.6 * len(trajs) + 4), 3.8)) as fig:
        axs = fig.subplots(1, 2)
        for j, m in enumerate(methods):
            vals = np.array([ms.get((t, m), np.nan) for t in trajs])
            off = x + (j - (len(methods) - 1) / 2) * width
            axs[0].bar(off, vals, width, color=color(m, methods), label=method_label(m))
            axs[1].bar(off, 1000.0 / vals, width, color=color(m, methods), label=method_label(m))
        labels = [trajectory_info(t)[1] for t in trajs]
        for ax in axs:
            ax.set_xticks(x, labels, rotation=15 if len(trajs) > 3 else 0)
        all_ms = ms.to_numpy(float)
        if np.nanmax(all_ms) / max(np.nanmin(all_ms), 1e-9) > 20:
            log_axis(axs[0], "y")
            log_axis(axs[1], "y")
        axs[0].set_ylabel("mean computation time per frame (ms)")
        axs[1].set_ylabel("processing rate = 1000 / mean ms (Hz)")
        axs[1].axhline(MIN_HZ, color="black", ls=":", lw=1.2, label=f"{MIN_HZ:.0f} Hz real time")
        fig.legend(*axs[1].get_legend_handles_labels(), loc="outside right center")
        fig.suptitle(f"Computation time and rate per trajectory ({_cpu(run)})"
                     + not_shown(run, None, methods))
        return save(fig, out_dir, "timing")


def _cpu(run: RunData) -> str:
    cpu = run.df["cpu"].dropna() if "cpu" in run.df else pd.Series([], dtype=object)
    return str(cpu.iloc[0]) if len(cpu) else "machine unknown"


def pareto_front(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the points not dominated (no other point has both lower x and lower y),
    sorted by x."""
    order = np.lexsort((y, x))
    best = np.inf
    keep = []
    for i in order:  # a few methods: a scalar loop is clearer than a vectorised sweep
        if y[i] < best:
            keep.append(i)
            best = y[i]
    return np.array(keep, int)


def fig_pareto(run: RunData, out_dir: Path) -> list[Path]:
    """Accuracy vs latency of every method: per-log points and the method mean, with the
    Pareto front of the means and the 30 Hz line."""
    (pos, pos_label), _ = _metric_cols(run)
    d = per_log(run, [pos, "time_mean_ms"])
    d = d[d[pos].notna() & d["time_mean_ms"].notna()]
    if d.empty:
        raise FigureSkipped("no result with both RMSE and timing")
    methods = run.methods(d)
    means = d.groupby("method")[[pos, "time_mean_ms"]].mean().reindex(methods)
    with new_figure(figsize=(6.5, 4.6)) as fig:
        ax = fig.add_subplot()
        for m in methods:
            dm = d[d["method"] == m]
            c, mk = color(m, methods), marker(m, methods)
            ax.scatter(dm["time_mean_ms"], dm[pos], s=12, color=c, marker=mk, alpha=0.35)
            ax.scatter(means.loc[m, "time_mean_ms"], means.loc[m, pos], s=80, color=c,
                       marker=mk, edgecolors="black", zorder=3,
                       label=f"{method_label(m)} (mean)")
        front = pareto_front(means["time_mean_ms"].to_numpy(float), means[pos].to_numpy(float))
        fx, fy = means["time_mean_ms"].to_numpy()[front], means[pos].to_numpy()[front]
        # One method dominating is a front of one point: draw it as a point, not a line
        # that is not there (the legend entry must match what is drawn).
        ax.plot(fx, fy, color="gray", lw=1.0, ls="-" if len(fx) > 1 else "none",
                marker="o" if len(fx) == 1 else None, ms=14, mfc="none", zorder=2,
                label="Pareto front" if len(fx) > 1 else
                f"Pareto front: {method_label(means.index[front][0])} dominates")
        ax.axvline(1000.0 / MIN_HZ, color="black", ls=":", lw=1.2,
                   label=f"{MIN_HZ:.0f} Hz ({1000.0 / MIN_HZ:.1f} ms)")
        log_axis(ax, "x")
        ax.set_xlabel("mean computation time per frame (ms, log scale)")
        ax.set_ylabel(pos_label)
        ax.set_ylim(bottom=0)
        ax.legend(loc="best")
        ax.set_title(f"Accuracy vs latency, {d['log'].nunique()} logs (small dots: one log)"
                     + not_shown(run, None, methods))
        return save(fig, out_dir, "pareto")
