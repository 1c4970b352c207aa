"""Filter consistency figures: velocity error with 3-sigma envelopes, NEES against its band.

Both read the per-frame series a run stores (``est_v_world_mps``, ``gt_v_world_mps``,
``P_diag``, ``v_world_meas_mps``, ``nees``); a run stored before these existed skips
them with a note.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.stats import chi2

from bench.report.data import RunData, method_label
from bench.report.figures import (
    FigureSkipped,
    _state_series,
    _time_s,
    color,
    linestyle,
    log_axis,
    log_series,
    new_figure,
    not_shown,
    save,
    slug,
    traj_title,
)

#: Degrees of freedom of the stored NEES (p, v, attitude).
NEES_DOF = 9
_V_IDX = (3, 4)  # dv_x, dv_y in the error state's diagonal


def fig_velocity_error(run: RunData, traj: str, log: str, out_dir: Path) -> list[Path]:
    """Fused planar velocity error over time per method and axis, inside the filter's
    own ``+-3 sigma`` (``sqrt(P_vv)``), with the raw measurement's error as dots."""
    series = {m: s for m, s in _state_series(log_series(run, log), "P_diag").items()
              if "gt_v_world_mps" in s and "est_v_world_mps" in s}
    if not series:
        raise FigureSkipped(f"no stored covariance and velocity for log {log}")
    methods = list(series)
    t0 = min(int(s["t_ns"][0]) for s in series.values())
    with new_figure(figsize=(9, 1.7 * len(methods) + 0.8)) as fig:
        axs = fig.subplots(len(methods), 2, sharex=True, squeeze=False)
        for r, m in enumerate(methods):
            s = series[m]
            t = _time_s(s, t0)
            for c, name in enumerate("xy"):
                ax = axs[r, c]
                err = s["est_v_world_mps"][:, c] - s["gt_v_world_mps"][:, c]
                sig3 = 3.0 * np.sqrt(np.clip(s["P_diag"][:, _V_IDX[c]], 0.0, None))
                inside = float(np.mean(np.abs(err) <= sig3)) if len(err) else float("nan")
                ax.fill_between(t, -sig3, sig3, color=color(m, methods), alpha=0.18,
                                linewidth=0, label="fused +-3 sigma")
                if "v_world_meas_mps" in s:
                    raw = s["v_world_meas_mps"][:, c] - s["gt_v_world_mps"][:, c]
                    ax.plot(t, raw, ".", ms=1.5, color="0.55", label="raw measurement")
                ax.plot(t, err, color=color(m, methods), lw=1.0, label="fused error")
                ax.axhline(0.0, color="black", lw=0.6)
                ax.set_ylabel(f"{method_label(m)}\nv_{name} error (m/s)")
                ax.set_title(f"v_{name}: {100 * inside:.0f} % inside 3 sigma", fontsize=8)
                if r == 0 and c == 0:
                    ax.legend(loc="upper right", fontsize=7)
        for c in range(2):
            axs[-1, c].set_xlabel("time (s)")
        fig.suptitle(f"{traj_title(traj)}, log {log}: fused velocity error and the filter's "
                     f"3-sigma envelope (expected inside: 99.7 %)"
                     + not_shown(run, log, methods))
        return save(fig, out_dir, f"velocity_error_{slug(log)}")


def fig_nees(run: RunData, traj: str, log: str, out_dir: Path) -> list[Path]:
    """Per-frame NEES (9 dof) of every method over time against the two-sided 95 % band."""
    series = _state_series(log_series(run, log), "nees")
    if not series:
        raise FigureSkipped(f"no stored per-frame NEES for log {log}")
    methods = list(series)
    t0 = min(int(s["t_ns"][0]) for s in series.values())
    lo, hi = chi2.ppf([0.025, 0.975], NEES_DOF)
    # wide: the legend (one line per method) sits right of the axes, not on the data
    with new_figure(figsize=(10.5, 3.4)) as fig:
        ax = fig.subplots()
        ax.axhspan(lo, hi, color="0.85", label=f"95 % band ({lo:.1f}-{hi:.1f})")
        ax.axhline(NEES_DOF, color="black", lw=0.8, ls="--", label=f"expected ({NEES_DOF})")
        for m in methods:
            s = series[m]
            n = s["nees"]
            ok = np.isfinite(n) & (n > 0)
            if not ok.any():
                continue
            frac = float(np.mean((n[ok] >= lo) & (n[ok] <= hi)))
            ax.plot(_time_s(s, t0)[ok], n[ok], color=color(m, methods), lw=1.0,
                    ls=linestyle(m, methods),
                    label=f"{method_label(m)}: mean {np.mean(n[ok]):.3g}, "
                          f"{100 * frac:.0f} % in band")
        log_axis(ax, "y")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("NEES (p, v, attitude)")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0)
        ax.set_title(f"{traj_title(traj)}, log {log}: NEES over time"
                     + not_shown(run, log, methods))
        return save(fig, out_dir, f"nees_{slug(log)}")
