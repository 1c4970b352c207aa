"""Tables beyond the thesis's: every result of the run, and real-time replays."""

from __future__ import annotations

import json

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




def _per_log_mean(d: pd.DataFrame, method: str, col: str) -> tuple[float, float, int]:
    """``(mean over trials, sample std over trials, n trials)`` of ``col`` for ``method``."""
    ok = d[(d["method"] == method) & (d["status"] == "ok")]
    v = pd.to_numeric(ok[col], errors="coerce").dropna() if col in ok else pd.Series([])
    if v.empty:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, int(len(v))


def selection_tables(run: RunData) -> list[Table]:
    """``ours`` against ``orb_lk`` and the selection controls, one table per log.

    The controls keep the same number of candidates from the same ORB proposals and
    track them with the same LK, so a row difference is the selector's doing. The
    verdict compares ``ours`` with ``sel_random`` and ``sel_response`` on the fused
    velocity RMSE: a difference counts only beyond the spread, the sample std of
    ``sel_random`` over trials (its seed is the trial), or of ``ours`` over trials where
    larger (over its training seeds where its trials used distinct weights).
    """
    from bench.report.data import CONTROLS

    d = run.accuracy
    if d.empty or "ours" not in set(d["method"]) or not set(CONTROLS) & set(d["method"]):
        return []
    pos = run.first_key(POS_KEYS) or POS_KEYS[-1]
    vel = run.first_key(VEL_KEYS) or VEL_KEYS[0]
    meas = run.column(("meas_vel_rmse_mps",)) or vel[0]
    order = ["orb_lk", "ours", *CONTROLS]
    out = []
    for log in dict.fromkeys(d["log"]):
        dl = d[d["log"] == log]
        notes = Notes()
        rows = []
        for m in [m for m in order if m in set(dl["method"])]:
            g = Group.of(dl[dl["method"] == m])
            rows.append([method_label(m), g.cell(pos[0], notes, 3), g.cell(vel[0], notes, 3),
                         g.cell(meas, notes, 3), g.cell("n_selected_mean", notes, 0),
                         g.cell("n_tracked_mean", notes, 0), g.cell("time_mean_ms", notes, 2)])
        caption = [f"Pos.: {pos[1]}; Vel.: {vel[1]} of the fused estimate; Meas.: the camera "
                   "measurement alone. Kept: candidates selected per frame (Oracle-k: all "
                   "are tracked, the n_keep nearest the exact flow are used); Tracked: "
                   "features in the eq. 15 mean."]
        caption.append(_verdict(dl, vel[0]))
        out.append(Table(f"selection_{log}", f"Selection controls: {log}",
                         ["Method", "Pos. RMSE (m)", "Vel. RMSE (m/s)", "Meas. Vel. (m/s)",
                          "Kept", "Tracked", "Comp. Time (ms)"], rows, caption,
                         notes.lines(), tex=False))
    return out


#: Smallest velocity-RMSE difference the verdict calls a difference (m/s).
VERDICT_FLOOR_MPS = 1e-4


def _verdict(dl: pd.DataFrame, col: str) -> str:
    spread, parts = verdict_parts(dl, col)
    if not parts:
        return "Verdict: not available (ours or the controls failed)."
    seeds = ours_weights(dl)
    over = ("the larger sample std over trials of Random-k and Ours" if len(seeds) < 2 else
            f"the larger sample std of Random-k over trials and of Ours over its "
            f"{len(seeds)} training seeds ({', '.join(seeds)})")
    return (f"Verdict on Vel. RMSE (spread {spread:.4f} m/s = {over}, at least 1e-4): "
            + "; ".join(f"vs {method_label(n)}: {d:+.4f} m/s ({w})" for n, d, w in parts) + ".")


def ours_weights(dl: pd.DataFrame) -> list[str]:
    """The distinct weight files (identity ``weights``, told apart by their state hash
    where stored) of ``ours``' ok results in ``dl``: several = its trials are training
    seeds, so its spread is over seeds, not over repeats of one deterministic network."""
    ok = dl[(dl["method"] == "ours") & (dl["status"] == "ok")]
    seen: dict[str, str] = {}
    for _, r in ok.iterrows():
        try:
            ident = json.loads(r["identity"]) if isinstance(r.get("identity"), str) else {}
        except ValueError:
            ident = {}
        name = ident.get("weights") or r.get("weights")
        if isinstance(name, str) and name:
            seen.setdefault(str(ident.get("weights_state_sha256") or name),
                            name.removesuffix(".pt"))
    return sorted(set(seen.values()))


def verdict_parts(dl: pd.DataFrame, col: str) -> tuple[float, list[tuple[str, float, str]]]:
    """``(spread, [(control, its error minus ours', word)])`` of one log's verdict."""
    ours, s_ours, n_ours = _per_log_mean(dl, "ours", col)
    rnd, s_rnd, n_rnd = _per_log_mean(dl, "sel_random", col)
    # 1e-4 m/s floor: the table's resolution, so two equal columns never read as a win
    spread = max(s_ours if n_ours > 1 else 0.0, s_rnd if n_rnd > 1 else 0.0, VERDICT_FLOOR_MPS)
    parts = []
    for name in ("sel_random", "sel_response"):
        other, _, n = _per_log_mean(dl, name, col)
        if n == 0 or not np.isfinite(ours):
            continue
        diff = other - ours  # > 0: ours has the lower error
        if n_rnd < 2 and n_ours < 2:
            word = "no spread measured (run --trials 3)"
        elif abs(diff) <= spread:
            word = "within the spread"
        else:
            word = "ours better" if diff > 0 else "ours worse"
        parts.append((name, diff, word))
    return spread, parts


def verdict_tally(d: pd.DataFrame, col: str) -> str:
    """One line: on how many logs ``ours`` is better / within / worse than each control."""
    counts: dict[str, dict[str, int]] = {}
    for log in dict.fromkeys(d["log"]):
        for name, _, word in verdict_parts(d[d["log"] == log], col)[1]:
            c = counts.setdefault(name, {})
            c[word] = c.get(word, 0) + 1
    out = []
    for name, c in counts.items():
        n = sum(c.values())
        out.append(f"vs {method_label(name)}: ours better on {c.get('ours better', 0)} of {n} "
                   f"logs, within the spread on {c.get('within the spread', 0)}, worse on "
                   f"{c.get('ours worse', 0)}")
    if not out:
        return "no verdict available."
    per_log = [ours_weights(d[d["log"] == log]) for log in dict.fromkeys(d["log"])]
    seeds = sorted({w for ws in per_log if len(ws) > 1 for w in ws})
    tail = (f" Ours' spread is over its {len(seeds)} training seeds ({', '.join(seeds)})."
            if len(seeds) > 1 else "")
    return "; ".join(out) + "." + tail


def condition_tables(run: RunData) -> list[Table]:
    """Vel. RMSE of every method per phenomenon set and per camera rate (where varied)."""
    vel = run.first_key(VEL_KEYS) or VEL_KEYS[0]
    d = run.accuracy
    out = []
    for cond, title, unit in (("phenomena", "Velocity RMSE by phenomenon", ""),
                              ("camera_hz", "Velocity RMSE by camera rate", " Hz")):
        if cond not in d or d[cond].dropna().nunique() < 2:
            continue
        values = sorted(d[cond].dropna().unique(), key=str)
        notes = Notes()
        rows = []
        for m in run.methods(d):
            row = [method_label(m)]
            for v in values:
                sel = d[(d["method"] == m) & (d[cond] == v)]
                g = Group.of(sel)
                per_log = g.ok.groupby("log")[vel[0]].mean() if vel[0] in g.ok else \
                    pd.Series([], dtype=float)
                row.append(Group(per_log.to_frame(vel[0]).assign(status="ok"), g.failed)
                           .cell(vel[0], notes, 3))
            rows.append(row)
        header = ["Method"] + [f"{v}{unit}" for v in values]
        out.append(Table(f"by_{cond}", title, header, rows,
                         [f"{vel[1]} (m/s) of the fused estimate, mean over the logs with each "
                          f"{cond.replace('_', ' ')} value (± std across logs)."],
                         notes.lines(), tex=False))
    return out
