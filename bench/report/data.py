"""A stored run directory as one tidy DataFrame, plus the grouping rules the report uses.

Everything here reads :class:`bench.results.ResultStore` only; nothing runs a method.
The DataFrame has one row per stored result (log x method x trial) with the columns of
:func:`bench.results.flatten_result` plus:

* ``align``: trajectory alignment the metrics were computed with;
* ``log_path``: where the log was when the run read it (for figure 24's image);
* ``mode``: ``"accuracy"`` or ``"realtime"`` (real-time replays carry no metrics);
* ``n_params``, ``flops_per_inference``, ``flops_per_frame``, ``backend``, ``weights``:
  optional keys of the method's identity (NaN / None where a method has none);
* ``traj_order``, ``traj_label``, ``method_label``, ``method_order``: display helpers.
"""

from __future__ import annotations

import json
import logging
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
    return METHOD_LABELS.get(name, name)


def is_spiral(tag: str) -> bool:
    return trajectory_info(tag)[0] == 4


@dataclass
class RunData:
    """One run directory: raw results, the tidy table and cached series."""

    run_dir: Path
    store: ResultStore
    df: pd.DataFrame
    _series: dict[str, dict[str, np.ndarray] | None] = field(default_factory=dict, repr=False)

    @property
    def accuracy(self) -> pd.DataFrame:
        """Rows of the accuracy pass (real-time replays excluded: they have no metrics)."""
        return self.df[self.df["mode"] != "realtime"]

    def series(self, key: str) -> dict[str, np.ndarray] | None:
        """Per-frame series of one result, or None (logged) if it is not stored."""
        if key not in self._series:
            try:
                self._series[key] = self.store.load_series(key)
            except BenchError as exc:
                log_.info("%s", exc)
                self._series[key] = None
            except (OSError, ValueError) as exc:  # a damaged npz: report, do not crash
                log_.warning("%s: unreadable series (%s)", self.store.series_path(key), exc)
                self._series[key] = None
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
    return _METHOD_ORDER.get(name, len(_METHOD_ORDER)), name


def load_run(run_dir: str | Path) -> RunData:
    """Read every stored result of ``run_dir``.

    Raises:
        BenchError: the folder does not exist or holds no results.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise BenchError(f"{run_dir}: no such run directory")
    store = ResultStore(run_dir)
    results = store.all()
    if not results:
        raise BenchError(f"{run_dir}: no results (expected results/*.json from `bench run`)")
    rows = []
    for r in results:
        row = flatten_result(r)
        row["align"] = r.get("align")
        row["log_path"] = (r.get("log") or {}).get("path")
        row["mode"] = "realtime" if r.get("mode") == "realtime" else "accuracy"
        ident = (r.get("method") or {}).get("identity") or {}
        for k in IDENTITY_KEYS:
            row[k] = ident.get(k)
        rows.append(row)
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
    return RunData(run_dir=run_dir, store=store, df=df)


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
