"""The report's tables, built from a run's tidy DataFrame.

Each builder returns :class:`Table` objects (plain strings in cells) that the Markdown
(:mod:`bench.report.markdown`) and LaTeX (:mod:`bench.report.latex`) renderers share.
Failed results become ``FAILED (a)`` with the reason in a footnote; a group that failed
only partly shows its value with a footnote saying so. With several trials, cells are
``mean ± std`` (sample std across trials).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from bench.report.data import (
    AXIS_KEYS,
    POS_KEYS,
    VEL_KEYS,
    RunData,
    identity_of,
    is_spiral,
    method_label,
    nominal_logs,
    trajectory_info,
)

#: Section 3.6 thresholds of the lightweight claim.
MAX_PARAMS = 2e5
MAX_FLOPS_ORDER = 1e7  # "on the order of 1e6": below the next decade
MIN_HZ = 30.0


@dataclass
class Table:
    """A rendered-agnostic table: ``header`` and ``rows`` of strings, caption and notes."""

    name: str
    title: str
    header: list[str]
    rows: list[list[str]]
    caption: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    #: Leading text columns (left-aligned); the rest are numbers (right-aligned).
    n_text_cols: int = 1
    #: Also in the LaTeX document (False for tables too long for one page).
    tex: bool = True

    @property
    def align(self) -> str:
        return "l" * self.n_text_cols + "r" * (len(self.header) - self.n_text_cols)


class Notes:
    """Footnote letters for one table; identical texts share a letter."""

    def __init__(self) -> None:
        self.texts: list[str] = []

    def mark(self, text: str) -> str:
        if text not in self.texts:
            self.texts.append(text)
        i = self.texts.index(text)
        return f"({chr(ord('a') + i % 26)}{'' if i < 26 else i // 26})"

    def lines(self) -> list[str]:
        return [f"{self.mark(t)} {t}" for t in self.texts]


def _one_line(err: object) -> str:
    text = " ".join(str(err or "unknown error").split())
    return text if len(text) <= 240 else text[:237] + "..."


@dataclass
class Group:
    """The results of one cell group (e.g. a log x method), over trials and/or logs."""

    ok: pd.DataFrame
    failed: pd.DataFrame

    @classmethod
    def of(cls, df: pd.DataFrame) -> Group:
        return cls(df[df["status"] == "ok"], df[df["status"] != "ok"])

    def failure_text(self) -> str:
        """``Method: error`` (distinct errors joined); the log is in the table's context."""
        errs = list(dict.fromkeys(_one_line(e) for e in self.failed["error"]))
        more = f" (and {len(errs) - 2} other errors)" if len(errs) > 2 else ""
        return f"{method_label(self.failed.iloc[0]['method'])}: {' | '.join(errs[:2])}{more}"

    def cell(self, col: str | None, notes: Notes, digits: int, *, hz: bool = False) -> str:
        """``mean[ ± std]`` of ``col`` over the ok rows, or FAILED / n/a."""
        if self.ok.empty:
            return "FAILED " + notes.mark(self.failure_text()) if len(self.failed) else "n/a"
        if col is None or col not in self.ok:
            return "n/a"
        vals = pd.to_numeric(self.ok[col], errors="coerce").to_numpy(float)
        vals = vals[np.isfinite(vals)]
        if len(vals) == 0:
            return "n/a"
        if hz:  # thesis: f = 1000 / T_ms of the mean time; spread of the per-trial rates
            mean, spread = 1000.0 / vals.mean(), np.std(1000.0 / vals, ddof=1) if len(
                vals) > 1 else 0.0
        else:
            mean, spread = vals.mean(), np.std(vals, ddof=1) if len(vals) > 1 else 0.0
        text = f"{mean:.{digits}f}" + (f" ± {spread:.{digits}f}" if len(vals) > 1 else "")
        if len(self.failed):
            text += " " + notes.mark(f"{len(self.failed)} failed result(s) excluded from this "
                                     f"value; first: {self.failure_text()}")
        return text


CONSISTENCY_HEADER = "NEES / dof (in 95 %)"
CONSISTENCY_CAPTION = ("NEES / dof: the filter's mean NEES over (p, v, attitude) divided by "
                       "its 9 degrees of freedom (1 = consistent; the target band is 0.5-2), "
                       "with the fraction of frames inside the two-sided 95 % chi-square "
                       "band (expected 95 %); n/a where the result has no covariance or "
                       "was aligned.")


def consistency_cell(g: Group, notes: Notes) -> str:
    """``NEES/9 (in 95 %)`` of a group, e.g. ``1.3 (88 %)``."""
    if g.ok.empty or "nees_mean" not in g.ok:
        return g.cell("nees_mean", notes, 2)
    nees = pd.to_numeric(g.ok["nees_mean"], errors="coerce").to_numpy(float) / 9.0
    frac = (pd.to_numeric(g.ok["nees_frac_in_95"], errors="coerce").to_numpy(float)
            if "nees_frac_in_95" in g.ok else np.full(len(nees), np.nan))
    ok = np.isfinite(nees)
    if not ok.any():
        return "n/a"
    x = float(nees[ok].mean())
    text = f"{x:.2f}" if x < 10 else f"{x:.0f}"
    if np.isfinite(frac[ok]).any():
        text += f" ({100 * np.nanmean(frac[ok]):.0f} %)"
    return text


def _failed_row(row: list[str]) -> list[str]:
    """A wholly failed method: FAILED (with its note) once, dashes in the other columns."""
    return row[:2] + ["-"] * (len(row) - 2) if row[1].startswith("FAILED") else row


def _trial_caption(run: RunData) -> str:
    n = run.n_trials()
    if n > 1:
        return f"{n} trials per log and method: mean ± sample std across trials."
    return "1 trial per log and method (no spread available)."


def _align_caption(run: RunData, pos_desc: str) -> str:
    return (f"RMSE (m): {pos_desc} against motion capture, alignment: {run.aligns()} "
            "('none' = known initial pose, the thesis's setting).")


#: Speed labels: a generated flight's commanded speed (meta ``speed_mps``), and an
#: imported recording's mean planar ground-truth speed (meta ``speed_measured_mps``,
#: written by the importers; a recording has no commanded speed).
COMMANDED, MEASURED = "commanded speed", "mean speed (measured)"


@functools.lru_cache(maxsize=1024)
def _measured_speed(log_path: str) -> float:
    """``speed_measured_mps`` of the log's ``meta.json`` at its recorded path, or NaN."""
    try:
        v = json.loads((Path(log_path) / "meta.json").read_text()).get("speed_measured_mps")
        return float(v) if v is not None else float("nan")
    except (OSError, ValueError, TypeError, AttributeError):
        return float("nan")


def with_speed(d: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    """``d`` with a ``speed`` column (m/s) and what it is (:data:`COMMANDED` or :data:`MEASURED`).

    The commanded speed where the logs have one (generated flights); otherwise, for
    imported logs, the measured mean speed read from their ``meta.json``. The two are
    never mixed on one axis: with any commanded speed, logs without one have none here.
    """
    if d["speed_mps"].notna().any() or "log_path" not in d:
        return d.assign(speed=d["speed_mps"]), COMMANDED
    paths = d["log_path"].astype(str)
    return d.assign(speed=[_measured_speed(p) for p in paths]), MEASURED


def _log_condition(run: RunData, log: str) -> str:
    r = run.accuracy[run.accuracy["log"] == log].iloc[0]
    parts = [f"log {log}"]
    if pd.notna(r.get("speed_mps")):
        parts.append(f"{r['speed_mps']:.2f} m/s commanded")
    elif np.isfinite(measured := _measured_speed(str(r.get("log_path")))):
        parts.append(f"{measured:.2f} m/s {MEASURED}")
    if isinstance(r.get("lighting"), str):
        parts.append(f"{r['lighting']} light")
    if isinstance(r.get("scene"), str):
        parts.append(f"scene {r['scene']}")
    derived = [p[8:] for p in str(r.get("phenomena", "")).split("+") if p.startswith("derived:")]
    if derived:  # streams synthesised from mocap at import (bench.importers.derive)
        parts.append(f"DERIVED SENSORS: {', '.join(derived)} from mocap")
    return ", ".join(parts)


def trajectory_tables(run: RunData, *, extended: bool = False,
                      velocity: bool = False) -> list[Table]:
    """Thesis Tables 7-9 (and the spiral), one per nominal log of each trajectory.

    Columns ``Method | RMSE (m) | Comp. Time (ms) | Freq. (Hz)``; ``velocity`` adds the
    fused and the raw measurement's velocity RMSE and the filter's consistency (as the
    README's table has it); ``extended`` adds the same, median and p95 per-frame time
    and EKF time.
    """
    velocity = velocity and not extended
    pos = run.first_key(POS_KEYS) or (POS_KEYS[-1][0], POS_KEYS[-1][1])
    vel = run.first_key(VEL_KEYS) or (VEL_KEYS[0][0], VEL_KEYS[0][1])
    meas = run.column(("meas_vel_rmse_mps",))
    out = []
    for traj in run.trajectories():
        num, label = trajectory_info(traj)
        logs = nominal_logs(run, traj)
        for log in logs:
            d = run.accuracy[run.accuracy["log"] == log]
            notes = Notes()
            header = ["Method", "RMSE (m)"] + (["Vel. RMSE (m/s)", "Raw Vel. RMSE (m/s)",
                                                 CONSISTENCY_HEADER] if velocity else [])
            if extended:
                header += ["Vel. RMSE (m/s)", "Meas. Vel. RMSE (m/s)", CONSISTENCY_HEADER]
            header += ["Comp. Time (ms)", "Freq. (Hz)"]
            if extended:
                header += ["Median (ms)", "p95 (ms)", "EKF (ms)"]
            rows = []
            for m in run.methods(d):
                g = Group.of(d[d["method"] == m])
                row = [method_label(m), g.cell(pos[0], notes, 3)]
                if velocity or extended:
                    row += [g.cell(vel[0], notes, 3), g.cell(meas, notes, 3),
                            consistency_cell(g, notes)]
                row += [g.cell("time_mean_ms", notes, 2), g.cell("time_mean_ms", notes, 1, hz=True)]
                if extended:
                    row += [g.cell("time_median_ms", notes, 2), g.cell("time_p95_ms", notes, 2),
                            g.cell("ekf_ms_per_frame", notes, 2)]
                rows.append(_failed_row(row))
            name = f"trajectory_{traj}" + (f"_{log}" if len(logs) > 1 else "")
            title = (f"Trajectory {num} ({label})" if num < 99 else f"Trajectory {label}")
            caption = [f"{_log_condition(run, log)}.", _align_caption(run, pos[1])]
            if velocity:
                caption.append(f"Vel. RMSE (m/s): {vel[1]} of the fused (EKF) estimate; Raw: "
                               "the camera measurement alone, before fusion. "
                               + CONSISTENCY_CAPTION)
            if extended:
                caption.append(f"Vel. RMSE (m/s): {vel[1]} of the fused (EKF) estimate; Meas. "
                               "Vel. RMSE: the camera measurement alone, chained to the world "
                               "before fusion. EKF (ms): fusion time per frame, not included "
                               "in Comp. Time. " + CONSISTENCY_CAPTION)
            caption += ["Comp. Time: mean per-frame time of the method alone (image in memory "
                        "-> velocity out); Freq. = 1000 / Comp. Time, as the thesis computes it.",
                        _trial_caption(run)]
            out.append(Table(name + ("_ext" if extended else ""),
                             title + (" (extended)" if extended else ""), header, rows,
                             caption, notes.lines()))
    return out


def spiral_axis_table(run: RunData) -> Table | None:
    """Per-axis position and velocity RMSE on the spiral (the thesis quotes x, y, z)."""
    spirals = [t for t in run.trajectories() if is_spiral(t)]
    if not spirals:
        return None
    cols = [("RMSE x (m)", AXIS_KEYS["pos_x"]), ("RMSE y (m)", AXIS_KEYS["pos_y"]),
            ("RMSE z (m)", AXIS_KEYS["pos_z"]), ("RMSE 3-D (m)", ("pos_rmse_m",)),
            ("Vel. RMSE x (m/s)", AXIS_KEYS["vel_x"]), ("Vel. RMSE y (m/s)", AXIS_KEYS["vel_y"]),
            ("Comp. Time (ms)", ("time_mean_ms",))]
    notes = Notes()
    rows = []
    logs = [lg for t in spirals for lg in nominal_logs(run, t)]
    d = run.accuracy[run.accuracy["log"].isin(logs)]
    for m in run.methods(d):
        g = Group.of(d[d["method"] == m])
        rows.append(_failed_row([method_label(m)] + [
            g.cell(run.column(keys), notes, 3 if "RMSE" in h else 2) for h, keys in cols]))
    caption = [f"Cylindrical spiral, {'; '.join(_log_condition(run, lg) for lg in logs)}.",
               f"Per-axis RMSE in the world frame (z up), alignment: {run.aligns()}.",
               _trial_caption(run)]
    return Table("spiral_axes", "Cylindrical spiral: per-axis RMSE",
                 ["Method"] + [h for h, _ in cols], rows, caption, notes.lines())


def _by_condition(run: RunData, d: pd.DataFrame, cond: str, values: Sequence,
                  metrics: Sequence[tuple[str, str, str]], title: str, name: str,
                  caption: list[str]) -> Table:
    """Rows = methods; one column per (metric, condition value): mean over logs of the
    per-log trial mean."""
    notes = Notes()
    header = ["Method"] + [f"{lab} {_cond_label(cond, v)} ({unit})"
                           for lab, _, unit in metrics for v in values]
    rows = []
    for m in run.methods(d):
        row = [method_label(m)]
        for _, col, _ in metrics:
            for v in values:
                sel = d[(d["method"] == m) & (d[cond] == v)]
                g = Group.of(sel)
                per_log = g.ok.groupby("log")[col].mean() if col in g.ok else pd.Series([])
                agg = Group(per_log.to_frame(col).assign(status="ok"), g.failed)
                row.append(agg.cell(col, notes, 3))
        rows.append(row)
    return Table(name, title, header, rows, caption, notes.lines())


def _cond_label(cond: str, v: object) -> str:
    return f"@ {float(v):.1f} m/s" if cond in ("speed_mps", "speed") else str(v)


def robustness_tables(run: RunData) -> list[Table]:
    """Position/velocity RMSE by speed (commanded; imported logs: measured mean speed,
    to 0.1 m/s) and by lighting (each skipped if only one value)."""
    pos = run.first_key(POS_KEYS) or POS_KEYS[-1]
    vel = run.first_key(VEL_KEYS) or VEL_KEYS[0]
    metrics = [("Pos. RMSE", pos[0], "m"), ("Vel. RMSE", vel[0], "m/s")]
    d = run.accuracy
    out = []
    ds, what = with_speed(d)
    if what == MEASURED:  # continuous: grouped to 0.1 m/s, as the column labels print
        ds = ds.assign(speed=ds["speed"].round(1))
    speeds = sorted(ds["speed"].dropna().unique())
    if len(speeds) > 1:
        normal = ds["lighting"] == "normal"
        ds_l = ds[normal] if normal.any() else ds
        trajs = ", ".join(run.trajectories(ds_l))
        cap = [f"Mean over the logs at each {what} (trajectories: {trajs}; "
               f"{'normal light' if normal.any() else 'all lighting'}); each log's value is "
               "its trial mean; ± is the sample std across those logs.",
               f"Pos. RMSE: {pos[1]}; Vel. RMSE: {vel[1]}; alignment: {run.aligns()}."]
        if what == MEASURED:
            cap.append("Imported logs have no commanded speed: the speed is the mean planar "
                       "ground-truth speed over the kept frames (meta speed_measured_mps), "
                       "rounded to 0.1 m/s.")
        out.append(_by_condition(run, ds_l, "speed", speeds, metrics,
                                 f"Robustness to {what}", "robustness_speed", cap))
    lights = sorted(d["lighting"].dropna().unique(), key=lambda s: (s != "normal", s))
    if len(lights) > 1:
        # Like for like: only (trajectory, speed) pairs flown under every lighting level.
        pairs = d.groupby(["trajectory", d["speed_mps"].fillna(-1)])["lighting"].nunique()
        full = {p for p, n in pairs.items() if n == len(lights)}
        dl = d[[(t, s if pd.notna(s) else -1) in full
                for t, s in zip(d["trajectory"], d["speed_mps"], strict=True)]]
        cap = [f"Mean over the {len(full)} (trajectory, speed) pairs flown under every "
               "lighting level; each log's value is its trial mean; ± is the sample std "
               "across those logs.",
               f"Pos. RMSE: {pos[1]}; Vel. RMSE: {vel[1]}; alignment: {run.aligns()}."]
        out.append(_by_condition(run, dl, "lighting", lights, metrics,
                                 "Robustness to lighting", "robustness_lighting", cap))
    return out


def _fmt_sci(x: float) -> str:
    if not np.isfinite(x):
        return "n/a"
    exp = int(np.floor(np.log10(abs(x)))) if x else 0
    return f"{x / 10 ** exp:.2f}e{exp}" if abs(exp) >= 4 else f"{x:,.0f}"


def _fmt_int(x: float) -> str:
    return f"{x:,.0f}" if np.isfinite(x) else "n/a"


def lightweight_table(run: RunData) -> Table:
    """Section 3.6's lightweight criteria per method: P < 2e5, FLOPs ~1e6, > 30 Hz."""
    d = run.accuracy
    notes = Notes()
    rows = []
    for m in run.methods(d):
        ident = identity_of(run, m)
        p = float(ident["n_params"]) if ident.get("n_params") is not None else np.nan
        f_inf = (float(ident["flops_per_inference"])
                 if ident.get("flops_per_inference") is not None else np.nan)
        f_frame = (float(ident["flops_per_frame"])
                   if ident.get("flops_per_frame") is not None else np.nan)
        g = Group.of(d[d["method"] == m])
        per_log = g.ok.groupby("log")["time_mean_ms"].mean() if "time_mean_ms" in g.ok else None
        if per_log is None or per_log.dropna().empty:
            hz_mean = hz_min = "FAILED " + notes.mark(g.failure_text()) if len(g.failed) else "n/a"
            hz_ok = "n/a"
        else:
            ms = per_log.dropna().to_numpy(float)
            hz_mean, hz_min = f"{1000.0 / ms.mean():.1f}", f"{1000.0 / ms.max():.1f}"
            hz_ok = "yes" if 1000.0 / ms.max() > MIN_HZ else "no"
            if len(g.failed):
                hz_min += " " + notes.mark(f"failed results excluded: {g.failure_text()}")

        def check(v: float, limit: float) -> str:
            return "n/a" if not np.isfinite(v) else ("yes" if v < limit else "no")

        rows.append([method_label(m), _fmt_int(p), check(p, MAX_PARAMS), _fmt_sci(f_inf),
                     check(f_inf, MAX_FLOPS_ORDER), _fmt_sci(f_frame), hz_mean, hz_min, hz_ok,
                     str(ident.get("backend") or "n/a")])
    header = ["Method", "Params", "P < 2e5", "FLOPs / inference", "FLOPs ~1e6",
              "FLOPs / frame", "Freq. mean (Hz)", "Freq. min (Hz)", "> 30 Hz", "Backend"]
    caption = ["Lightweight criteria of thesis section 3.6: trainable parameters P < 2e5; "
               "FLOPs per inference on the order of 1e6 (pass: < 1e7); processing rate > 30 Hz "
               "(pass: slowest log's 1000 / mean ms above 30).",
               "n/a: the method has no network (or does not report the figure). Freq. mean: "
               "1000 / mean over logs of the per-log mean ms; Freq. min: the slowest log.",
               "Rates were measured on this run's machine "
               f"({machine_text(run)}), not on the thesis's embedded board."]
    return Table("lightweight", "Lightweight criteria (thesis 3.6)", header, rows, caption,
                 notes.lines())


def machine_text(run: RunData) -> str:
    cpu = run.df["cpu"].dropna() if "cpu" in run.df else pd.Series([], dtype=object)
    thr = run.df["threads"].dropna() if "threads" in run.df else pd.Series([], dtype=object)
    parts = [str(cpu.iloc[0]) if len(cpu) else "CPU unknown"]
    if len(thr):
        parts.append(f"threads {thr.iloc[0]}")
    return ", ".join(parts)


def all_tables(run: RunData) -> list[Table]:
    """Every table of the report, in reading order."""
    from bench.report.tables_extra import (
        all_results_table,
        condition_tables,
        realtime_tables,
        selection_tables,
    )

    out = trajectory_tables(run) + trajectory_tables(run, extended=True)
    spiral = spiral_axis_table(run)
    if spiral is not None:
        out.append(spiral)
    light = [lightweight_table(run)] if not run.accuracy.empty else []
    every = [all_results_table(run)] if not run.accuracy.empty else []
    return (out + robustness_tables(run) + condition_tables(run) + selection_tables(run)
            + light + every + realtime_tables(run))
