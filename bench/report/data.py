"""A stored run directory as one tidy DataFrame, plus the grouping rules the report uses.

Everything here reads :class:`bench.results.ResultStore` only; nothing runs a method.
The DataFrame has one row per stored result (log x method x trial) with the columns of
:func:`bench.results.flatten_result` plus:

* ``align``: trajectory alignment the metrics were computed with;
* ``log_path``: where the log was when the run read it (for figure 24's image);
* ``mode``: ``"accuracy"`` or ``"realtime"`` (real-time replays carry no metrics);
* ``n_params``, ``flops_per_inference``, ``flops_per_frame``, ``backend``, ``weights``:
  optional keys of the method's identity (NaN / None where a method has none);
* ``host``: the machine the result was timed on (``cpu`` names its CPU model);
* ``run``: label of the run directory the row came from (its folder name);
* ``traj_order``, ``traj_label``, ``method_label``, ``method_order``: display helpers.

:func:`load_runs` merges several run directories into one :class:`RunData` (a plug-in
author's run beside a stored baseline): logs are matched by content hash (column
``log_hash``), see its docstring for the rules.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bench.errors import BenchError
from bench.results import ResultStore, flatten_result

log_ = logging.getLogger(__name__)

#: Display names and order of the thesis's methods (chapter 3.7); plug-ins follow by name.
METHOD_LABELS = {"orb_lk": "ORB", "fpc": "FPC", "superpoint": "SuperPoint", "ours": "Ours",
                 "sel_random": "Random-k", "sel_response": "Response-k",
                 "sel_mineig": "MinEig-k", "sel_grid": "Grid-k", "sel_oracle": "Oracle-k"}
#: The selection controls of ``ours`` (same candidates and LK, a rule-based selector).
CONTROLS = ("sel_random", "sel_response", "sel_mineig", "sel_grid", "sel_oracle")
_METHOD_ORDER = {name: i for i, name in enumerate(METHOD_LABELS)}

#: (substring of the trajectory tag, thesis trajectory number, thesis name), first match wins.
_TRAJ_RULES = (("1d", 1, "1D back-and-forth"), ("2d", 2, "2D back-and-forth"),
               ("circ", 3, "circular"), ("spiral", 4, "cylindrical spiral"),
               ("helix", 4, "cylindrical spiral"))

IDENTITY_KEYS = ("n_params", "flops_per_inference", "flops_per_frame", "backend", "weights")
#: Position RMSE column of the thesis tables: planar if the metrics give it (the thesis's
#: text calls Tables 7-9 "planar position RMSE"), else the 3-D RMSE of eq. 30.
POS_KEYS = (("pos_rmse_xy_m", "planar position RMSE"), ("pos_rmse_m", "3-D position RMSE (eq. 30)"))
VEL_KEYS = (("vel_rmse_mps", "planar velocity RMSE"),)
AXIS_KEYS = {"pos_x": ("pos_rmse_x_m",), "pos_y": ("pos_rmse_y_m",), "pos_z": ("pos_rmse_z_m",),
             "vel_x": ("vel_rmse_x_mps", "vel_rmse_x"), "vel_y": ("vel_rmse_y_mps", "vel_rmse_y")}


def trajectory_info(tag: str) -> tuple[int, str]:
    """Thesis trajectory number (99 if unknown) and display name of a trajectory tag."""
    low = tag.lower()
    for sub, num, label in _TRAJ_RULES:
        if sub in low:
            return num, label
    return 99, tag


def method_label(name: str) -> str:
    """Display name; ``method@run`` (a merged report's second result set) keeps its run."""
    base, at, run = name.partition("@")
    return METHOD_LABELS.get(base, base) + (f"@{run}" if at else "")


def is_spiral(tag: str) -> bool:
    return trajectory_info(tag)[0] == 4


@dataclass
class RunData:
    """One run directory: raw results, the tidy table and cached series."""

    run_dir: Path
    store: ResultStore
    df: pd.DataFrame
    _series: dict[str, dict[str, np.ndarray] | None] = field(default_factory=dict, repr=False)
    #: Further stores of a merged report (series are looked up in each, in order).
    extra_stores: list[ResultStore] = field(default_factory=list)
    #: What merging changed or could not check (printed and shown in the HTML report).
    notes: list[str] = field(default_factory=list)

    @property
    def run_dirs(self) -> list[Path]:
        return [self.run_dir] + [s.run_dir for s in self.extra_stores]

    @property
    def accuracy(self) -> pd.DataFrame:
        """Rows of the accuracy pass (real-time replays excluded: they have no metrics)."""
        return self.df[self.df["mode"] != "realtime"]

    def series(self, key: str) -> dict[str, np.ndarray] | None:
        """Per-frame series of one result, or None (logged) if it is not stored."""
        if key not in self._series:
            self._series[key] = None
            stores = [self.store, *self.extra_stores]
            store = next((s for s in stores if s.series_path(key).exists()), self.store)
            try:
                self._series[key] = store.load_series(key)
            except BenchError as exc:
                if store.series_path(key).exists():  # there but unreadable: say which
                    print(f"warning: {exc}", file=sys.stderr)
                else:  # results stored without series (older runs): nothing to say
                    log_.info("%s", exc)
            except (OSError, ValueError) as exc:  # a damaged npz: report, do not crash
                log_.warning("%s: unreadable series (%s)", store.series_path(key), exc)
        return self._series[key]

    def methods(self, df: pd.DataFrame | None = None) -> list[str]:
        d = self.df if df is None else df
        return sorted(d["method"].dropna().unique(), key=_method_key)

    def trajectories(self, df: pd.DataFrame | None = None) -> list[str]:
        d = self.accuracy if df is None else df
        return sorted(d["trajectory"].dropna().unique(),
                      key=lambda t: (trajectory_info(t)[0], t))

    def first_key(self, candidates: Sequence[tuple[str, str]]) -> tuple[str, str] | None:
        """The first (column, description) of ``candidates`` with any value in the run."""
        for col, desc in candidates:
            if col in self.df and self.df[col].notna().any():
                return col, desc
        return None

    def column(self, candidates: Sequence[str]) -> str | None:
        for col in candidates:
            if col in self.df and self.df[col].notna().any():
                return col
        return None

    def aligns(self) -> str:
        vals = sorted({str(a) for a in self.accuracy["align"].dropna()})
        return ", ".join(vals) if vals else "unknown"

    def n_trials(self) -> int:
        d = self.accuracy
        return int(d["trial"].nunique()) if len(d) else 0


def _method_key(name: str) -> tuple[int, str]:
    return _METHOD_ORDER.get(name.partition("@")[0], len(_METHOD_ORDER)), name


def load_run(run_dir: str | Path) -> RunData:
    """Read every stored result of ``run_dir``.

    Raises:
        BenchError: the folder does not exist or holds no results.
    """
    store, results = _read_store(run_dir)
    return RunData(run_dir=store.run_dir, store=store, df=_tidy(_rows(results, store)))


def _read_store(run_dir: str | Path) -> tuple[ResultStore, list[dict[str, Any]]]:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise BenchError(f"{run_dir}: no such run directory")
    store = ResultStore(run_dir)
    results = store.all()
    if not results:
        raise BenchError(f"{run_dir}: no results (expected results/*.json from `bench run`)")
    return store, results


def _rows(results: Sequence[dict[str, Any]], store: ResultStore) -> list[dict[str, Any]]:
    rows = []
    for r in results:
        row = flatten_result(r)
        row["align"] = r.get("align")
        row["log_path"] = (r.get("log") or {}).get("path")
        row["mode"] = "realtime" if r.get("mode") == "realtime" else "accuracy"
        row["host"] = (r.get("machine") or {}).get("host")
        row["run"] = store.run_dir.name
        ident = (r.get("method") or {}).get("identity") or {}
        for k in IDENTITY_KEYS:
            row[k] = ident.get(k)
        row["_raw_log"] = r.get("log") or {}
        rows.append(row)
    return rows


def _tidy(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """The report's DataFrame of flattened result rows (module docstring)."""
    for row in rows:
        row.pop("_raw_log", None)
    df = pd.DataFrame(rows)
    if "trajectory" not in df:
        df["trajectory"] = None
    # A log without a trajectory tag is its own "trajectory" (named after the log).
    df["trajectory"] = df["trajectory"].where(df["trajectory"].notna(), df["log"])
    for col in ("speed_mps", "lighting", "n_params", "flops_per_inference", "flops_per_frame"):
        if col not in df:
            df[col] = None
    for col in ("n_params", "flops_per_inference", "flops_per_frame", "speed_mps"):
        df[col] = pd.to_numeric(df[col], errors="coerce")
    df["traj_order"] = [trajectory_info(str(t))[0] for t in df["trajectory"]]
    df["traj_label"] = [trajectory_info(str(t))[1] for t in df["trajectory"]]
    df["method_label"] = [method_label(str(m)) for m in df["method"]]
    df["method_order"] = [_method_key(str(m))[0] for m in df["method"]]
    df = df.sort_values(["traj_order", "trajectory", "log", "method_order", "method", "trial"],
                        kind="stable").reset_index(drop=True)
    return df


def log_hash(log: dict[str, Any], _cache: dict[str, tuple[str, str]] | None = None
             ) -> tuple[str, str]:
    """``(content hash, how it was found)`` of a result's log record.

    ``stored``: the run recorded the log's fingerprint (``log.fingerprint``);
    ``file``: the log is still at its recorded path and is hashed now with
    :func:`bench.results.log_fingerprint` (the hash the run keyed the result with, if the
    log is unchanged since); ``name``: neither, so the name, frame count and tags stand
    in for the content.
    """
    from bench.results import log_fingerprint, stable_hash

    if log.get("fingerprint"):
        return str(log["fingerprint"]), "stored"
    path = log.get("path")
    cache = {} if _cache is None else _cache
    if path and path in cache:
        return cache[path]
    out = (stable_hash(["name", log.get("name"), log.get("n_frames"), log.get("tags")]),
           "name")
    if path and Path(path, "meta.json").is_file():
        with contextlib.suppress(OSError, ValueError):  # unreadable now: fall back to name
            out = (log_fingerprint(Path(path)), "file")
    if path:
        cache[path] = out
    return out


def load_runs(run_dirs: Sequence[str | Path]) -> RunData:
    """Several run directories as one report (one directory: :func:`load_run`).

    Rules, in the order of ``run_dirs`` (the first is the reference):

    * Logs are matched by content hash (:func:`log_hash`), not by name: a log with the
      same content under another name takes the first run's name; a log whose name is
      taken by different content is shown as ``name@run`` (a note says so).
    * The same result file (same key) in two runs is shown once.
    * A (log, method, trial) already present from an earlier run with another key (other
      parameters or code) is shown as method ``method@run``, beside the earlier one.
    * Timing columns from different CPU models are flagged (see
      :mod:`bench.report.machines`), never silently mixed.

    Raises:
        BenchError: a directory does not exist or holds no results.
    """
    if len(run_dirs) == 1:
        return load_run(run_dirs[0])
    stores: list[ResultStore] = []
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    cache: dict[str, tuple[str, str]] = {}
    name_of_hash: dict[str, str] = {}
    hash_of_name: dict[str, str] = {}
    seen_keys: set[str] = set()
    seen_cells: set[tuple[str, str, int]] = set()
    labels: list[str] = []
    how_counts: dict[str, int] = {}
    for run_dir in run_dirs:
        store, results = _read_store(run_dir)
        label = store.run_dir.name
        if label in labels:  # two folders of one name: tell them apart by position
            label = f"{label}{len(labels) + 1}"
        labels.append(label)
        stores.append(store)
        renamed: dict[str, str] = {}
        for row in _rows(results, store):
            row["run"] = label
            h, how = log_hash(row["_raw_log"], cache)
            how_counts[how] = how_counts.get(how, 0) + 1
            name = str(row["log"])
            if h in name_of_hash:
                shown = name_of_hash[h]
            elif name in hash_of_name:  # same name, other content
                shown = f"{name}@{label}"
                name_of_hash[h] = shown
            else:
                shown = name
                name_of_hash[h] = shown
            hash_of_name.setdefault(shown, h)
            if shown != name:
                renamed[name] = shown
            row["log"], row["log_hash"] = shown, h
            key = str(row.get("key"))
            if key in seen_keys:
                continue
            seen_keys.add(key)
            cell = (h, str(row["method"]), int(row.get("trial") or 0))
            if cell in seen_cells:
                row["method"] = f"{row['method']}@{label}"
                cell = (h, str(row["method"]), cell[2])
            seen_cells.add(cell)
            rows.append(row)
        for old, new in renamed.items():
            why = ("its content differs from the log of that name in an earlier run"
                   if new.startswith(old + "@") else f"same content as {new}")
            notes.append(f"{label}: log {old} shown as {new} ({why})")
    renamed_methods = sorted({str(r["method"]) for r in rows if "@" in str(r["method"])})
    if renamed_methods:
        notes.append("results of a method already present (same log and trial, other "
                     "parameters or code) are shown beside it as: " + ", ".join(renamed_methods))
    if how_counts.get("name"):
        notes.append(f"{how_counts['name']} result(s) name logs that are neither stored with "
                     "a fingerprint nor present at their recorded path: matched by name, "
                     "frame count and tags")
    df = _tidy(rows)
    merged = RunData(run_dir=stores[0].run_dir, store=stores[0], df=df,
                     extra_stores=stores[1:], notes=notes)
    return merged


def nominal_logs(run: RunData, trajectory: str) -> list[str]:
    """Logs of ``trajectory`` at the nominal condition: normal light (if the run has it) and
    the commanded speed nearest the median of those present (0.5 m/s in the thesis suite)."""
    d = run.accuracy[run.accuracy["trajectory"] == trajectory]
    light = d["lighting"].dropna()
    if (light == "normal").any():
        d = d[d["lighting"] == "normal"]
    speeds = d["speed_mps"].dropna().unique()
    if len(speeds) > 1:
        mid = float(np.median(speeds))
        best = speeds[np.argmin(np.abs(speeds - mid))]
        d = d[d["speed_mps"] == best]
    return list(dict.fromkeys(d["log"]))


def figure_logs(run: RunData) -> dict[str, str]:
    """One representative log per trajectory (the first nominal one), for time plots."""
    out = {}
    for t in run.trajectories():
        logs = nominal_logs(run, t)
        if logs:
            out[t] = logs[0]
    return out


def ok_rows(df: pd.DataFrame) -> pd.DataFrame:
    return df[df["status"] == "ok"]


def identity_of(run: RunData, method: str) -> dict[str, Any]:
    """The first non-empty identity dict stored for ``method`` (parsed from JSON)."""
    for text in run.df.loc[run.df["method"] == method, "identity"]:
        try:
            ident = json.loads(text) if isinstance(text, str) else {}
        except ValueError:
            continue
        if ident:
            return ident
    return {}
