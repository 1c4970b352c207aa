"""Feature figures (thesis Fig. 24-27): candidates vs kept features on one frame, feature
counts over time, their spatial distribution, and the adaptive threshold."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.errors import LogError
from bench.report.data import RunData, method_label
from bench.report.figures import (
    FigureSkipped,
    color,
    log_series,
    new_figure,
    save,
    slug,
    traj_title,
)


def candidate_frame(s: dict[str, np.ndarray]) -> int:
    """Index of the measurement whose candidates ``cand_px`` holds.

    The runner keeps the candidates of the first measurement from the middle of the log
    on that has them; without a stored index (``cand_frame``), that is the first one
    from the middle whose ``n_detected`` equals the number of candidates.
    """
    if "cand_frame" in s:
        return int(s["cand_frame"])
    n = len(s["cand_px"])
    counts = s.get("n_detected", np.zeros(0))
    mid = len(counts) // 2
    hits = np.flatnonzero(counts[mid:] == n)
    if len(hits) == 0:
        raise FigureSkipped("cannot tell which frame the stored candidates belong to")
    return int(mid + hits[0])


def _log_of(run: RunData, log: str):
    """The log (for images and the camera size) or None if it is gone."""
    from bench.logio import open_log

    paths = run.accuracy.loc[run.accuracy["log"] == log, "log_path"].dropna()
    if paths.empty:
        return None
    try:
        return open_log(paths.iloc[0])
    except (LogError, OSError):
        return None


def fig_features_on_frame(run: RunData, traj: str, log: str, out_dir: Path) -> list[Path]:
    """All ORB candidates vs the features a method kept, drawn on the frame (Fig. 24).

    Candidates and kept points both lie in the *previous* frame of their measurement
    (the detector runs on it), so measurement ``i`` is drawn on frame ``i - 1``.
    """
    series = {m: s for m, s in log_series(run, log).items() if "cand_px" in s and len(s["cand_px"])}
    if not series:
        raise FigureSkipped(f"no method stored its candidates (cand_px) for log {log}")
    flight = _log_of(run, log)
    if flight is None:
        raise FigureSkipped(f"the log {log} is no longer at its stored path")
    paths: list[Path] = []
    for m, s in series.items():
        i = candidate_frame(s)
        if i < 1:
            raise FigureSkipped("candidates belong to the first frame (no previous image)")
        if i - 1 >= len(flight):
            raise FigureSkipped(f"log {log} now has {len(flight)} frames, fewer than when it "
                                "was run (it changed since)")
        try:
            image = flight.read_image(i - 1)
        except LogError as exc:
            raise FigureSkipped(str(exc)) from exc
        cand = s["cand_px"]
        kept = s["feat_px"][s["feat_frame"] == i] if "feat_px" in s else np.zeros((0, 2))
        with new_figure(figsize=(11, 4.2)) as fig:
            axs = fig.subplots(1, 2, sharex=True, sharey=True)
            for ax, pts, what, mk in ((axs[0], cand, "all ORB candidates", "tab:cyan"),
                                      (axs[1], kept, f"kept and tracked by {method_label(m)}",
                                       color(m))):
                ax.imshow(image, cmap="gray", vmin=0, vmax=255)
                ax.scatter(pts[:, 0], pts[:, 1], s=14, facecolors="none", edgecolors=mk,
                           linewidths=0.9)
                ax.set_title(f"{what}: {len(pts)}")
                ax.set_xlabel("u (px)")
                ax.grid(False)
            axs[0].set_ylabel("v (px)")
            fig.suptitle(f"Features on frame {i - 1}, {traj_title(traj)}, log {log}")
            paths += save(fig, out_dir, f"features_frame_{slug(m)}_{slug(log)}")
    return paths


def fig_feature_counts(run: RunData, traj: str, log: str, out_dir: Path) -> list[Path]:
    """Detected, selected and tracked features per frame over time (Fig. 25)."""
    series = {m: s for m, s in log_series(run, log).items()
              if "n_detected" in s and np.any(s["n_detected"] > 0)}
    if not series:
        raise FigureSkipped(f"no method reports feature counts for log {log}")
    t0 = min(int(s["t_ns"][0]) for s in series.values())
    with new_figure(figsize=(8, 1.8 * len(series) + 0.7)) as fig:
        axs = fig.subplots(len(series), 1, sharex=True, squeeze=False)[:, 0]
        for ax, (m, s) in zip(axs, series.items(), strict=True):
            t = (s["t_ns"] - t0) * 1e-9
            c = color(m, list(series))
            if np.array_equal(s["n_detected"], s["n_selected"]):
                ax.plot(t, s["n_detected"], color=c, lw=1.4, label="detected = selected")
            else:
                ax.plot(t, s["n_detected"], color=c, ls="--", lw=1.0, label="detected")
                ax.plot(t, s["n_selected"], color=c, lw=1.4, label="selected")
            if "n_tracked" in s:
                ax.plot(t, s["n_tracked"], color="black", lw=0.8, alpha=0.6, label="tracked")
            ax.set_ylabel("features per frame")
            ax.set_title(method_label(m), loc="left")
            ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, frameon=False)
            ax.set_ylim(0, 1.1 * max(float(s["n_detected"].max()), 1.0))
        axs[-1].set_xlabel("time (s)")
        fig.suptitle(f"Detected vs selected features per frame, {traj_title(traj)}, log {log}")
        return save(fig, out_dir, f"feature_counts_{slug(log)}")


def fig_feature_distribution(run: RunData, traj: str, log: str, out_dir: Path) -> list[Path]:
    """2-D histogram of the kept features' image positions over a flight (Fig. 26)."""
    series = {m: s for m, s in log_series(run, log).items() if "feat_px" in s and len(s["feat_px"])}
    if not series:
        raise FigureSkipped(f"no method stored per-frame features (feat_px) for log {log}")
    flight = _log_of(run, log)
    if flight is not None:
        w, h = flight.calib.camera.width, flight.calib.camera.height
    else:  # the log is gone: the features' own extent bounds the image
        allp = np.concatenate([s["feat_px"] for s in series.values()])
        w, h = int(np.ceil(allp[:, 0].max())) + 1, int(np.ceil(allp[:, 1].max())) + 1
    nx = 32
    ny = max(4, round(nx * h / w))
    edges = (np.linspace(0, w, nx + 1), np.linspace(0, h, ny + 1))
    hists = {}
    for m, s in series.items():
        n_frames = max(len(np.unique(s["feat_frame"])), 1) if "feat_frame" in s else 1
        hh, _, _ = np.histogram2d(s["feat_px"][:, 0], s["feat_px"][:, 1], bins=edges)
        hists[m] = hh.T / n_frames  # features per frame per cell, rows = v
    vmax = max(float(hh.max()) for hh in hists.values()) or 1.0
    ncol = min(len(hists), 2)
    nrow = int(np.ceil(len(hists) / ncol))
    with new_figure(figsize=(5.2 * ncol + 0.8, 3.6 * nrow * h / w + 1.0)) as fig:
        axs = fig.subplots(nrow, ncol, squeeze=False).ravel()
        im = None
        for ax, (m, hh) in zip(axs, hists.items(), strict=False):
            im = ax.imshow(hh, extent=(0, w, h, 0), cmap="viridis", vmin=0, vmax=vmax,
                           interpolation="nearest", aspect="equal")
            total = len(series[m]["feat_px"])
            ax.set_title(f"{method_label(m)}: {total} features in the flight")
            ax.set_xlabel("u (px)")
            ax.set_ylabel("v (px)")
            ax.grid(False)
        for ax in axs[len(hists):]:
            ax.set_visible(False)
        fig.colorbar(im, ax=list(axs[:len(hists)]), label="features per frame per cell")
        fig.suptitle(f"Spatial distribution of kept features, {traj_title(traj)}, log {log}")
        return save(fig, out_dir, f"feature_distribution_{slug(log)}")


def fig_threshold(run: RunData, traj: str, log: str, out_dir: Path) -> list[Path]:
    """Adaptive threshold tau and the number of selected features over time (Fig. 27)."""
    series = {m: s for m, s in log_series(run, log).items() if "diag_tau" in s}
    if not series:
        raise FigureSkipped(f"no method reports an adaptive threshold (diag_tau) for log {log}")
    t0 = min(int(s["t_ns"][0]) for s in series.values())
    with new_figure(figsize=(8, 2.4 * len(series) + 0.6)) as fig:
        axs = fig.subplots(len(series), 1, sharex=True, squeeze=False)[:, 0]
        for ax, (m, s) in zip(axs, series.items(), strict=True):
            t = (s["t_ns"] - t0) * 1e-9
            la = ax.plot(t, s["diag_tau"], color=color(m), lw=1.4, label="threshold tau")
            ax.set_ylabel("CNN threshold tau")
            ax2 = ax.twinx()
            lb = ax2.plot(t, s["n_selected"], color="black", lw=0.9, alpha=0.7,
                          label="selected features")
            ax2.set_ylabel("selected features")
            ax2.set_ylim(bottom=0)
            ax2.grid(False)
            ax.set_title(method_label(m), loc="left")
            ax.legend(la + lb, [ln.get_label() for ln in la + lb], loc="lower right",
                      bbox_to_anchor=(1.0, 1.0), ncol=2, frameon=False)  # above the axes
        axs[-1].set_xlabel("time (s)")
        fig.suptitle(f"Adaptive threshold and selected features, {traj_title(traj)}, log {log}")
        return save(fig, out_dir, f"threshold_{slug(log)}")
