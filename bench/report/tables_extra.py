"""Tables beyond the thesis's: every result of the run, and real-time replays."""

from __future__ import annotations

import numpy as np
import pandas as pd

from bench.report.data import POS_KEYS, VEL_KEYS, RunData, method_label
from bench.report.tables import Group, Notes, Table, machine_text


def all_results_table(run: RunData) -> Table:
    """One row per (log, method) of the accuracy pass, trial mean ± std (Markdown only:
    too long for a LaTeX page in the thesis suite)."""
    pos = run.first_key(POS_KEYS) or POS_KEYS[-1]
    vel = run.first_key(VEL_KEYS) or VEL_KEYS[0]
    d = run.accuracy
    notes = Notes()
    rows = []
    for log in dict.fromkeys(d["log"]):
        dl = d[d["log"] == log]
        for m in run.methods(dl):
            g = Group.of(dl[dl["method"] == m])
            row = [log, method_label(m), g.cell(pos[0], notes, 3), g.cell(vel[0], notes, 3),
                   g.cell("time_mean_ms", notes, 2), g.cell("time_mean_ms", notes, 1, hz=True)]
            rows.append(row[:3] + ["-"] * 3 if row[2].startswith("FAILED") else row)
    return Table("all_results", "Every result of the run",
                 ["Log", "Method", "RMSE (m)", "Vel. RMSE (m/s)", "Comp. Time (ms)",
                  "Freq. (Hz)"], rows,
                 [f"RMSE: {pos[1]}; Vel. RMSE: {vel[1]}; alignment: {run.aligns()}.",
                  "Cells are trial means (± sample std with several trials)."],
                 notes.lines(), n_text_cols=2, tex=False)


def realtime_tables(run: RunData) -> list[Table]:
    """Real-time replay results (``rt_*`` keys), one table per log, if the run has them."""
    d = run.df[run.df["mode"] == "realtime"]
    if d.empty:
        return []
    present = [c for c in d.columns if c.startswith("rt_") and d[c].notna().any()]
    keys = [k for k in _RT_ORDER if k in present] + [k for k in present if k not in _RT_ORDER]
    header = ["Method"] + [_rt_label(k) for k in keys]
    out = []
    for log in dict.fromkeys(d["log"]):
        dl = d[d["log"] == log]
        notes = Notes()
        rows = [[method_label(m)] + [_rt_cell(Group.of(dl[dl["method"] == m]), k, notes)
                                     for k in keys] for m in run.methods(dl)]
        out.append(Table(f"realtime_{log}", f"Real-time replay: {log}", header, rows,
                         ["Capture thread keeps only the latest frame; processing thread runs "
                          "the method (thesis 2.11).", f"Machine: {machine_text(run)}."],
                         notes.lines()))
    return out


#: Column order of bench.realtime's keys (others follow alphabetically).
_RT_ORDER = ("rt_rate_hz", "rt_frames_offered", "rt_frames_processed", "rt_frames_dropped",
             "rt_drop_frac", "rt_achieved_hz", "rt_latency_median_ms", "rt_latency_p99_ms",
             "rt_process_mean_ms")


def _rt_cell(g: Group, key: str, notes: Notes) -> str:
    vals = g.ok[key].dropna() if key in g.ok else pd.Series([], dtype=object)
    if len(vals) and all(isinstance(v, bool | np.bool_) for v in vals):
        return "yes" if all(vals) else ("no" if not any(vals) else f"{int(sum(vals))}/{len(vals)}")
    digits = 0 if "frames" in key or key.endswith("dropped") else 2 if key.endswith("frac") else 1
    return g.cell(key, notes, digits)


def _rt_label(key: str) -> str:
    base = key.removeprefix("rt_")
    for suf, unit in (("_ms", "ms"), ("_hz", "Hz"), ("_s", "s")):
        if base.endswith(suf):
            return base.removesuffix(suf).replace("_", " ") + f" ({unit})"
    return base.replace("_", " ")


