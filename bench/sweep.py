"""Parameter sweeps: a grid of method parameters run over suites, then one table and one
heat map per metric with the best setting marked.

A grid is ``--grid method.param=v1,v2,...`` axes; the settings are their Cartesian
product. Every setting is an ordinary run (same runner or Dask executor, same hash-keyed
store), so a sweep resumes, reuses every result it already has, and its results can be
reported like any run. Sweeps tune, so they refuse logs that are not ``split: train``
unless told otherwise (``allow_eval``): nobody tunes on evaluation flights by accident.

Pooling over logs (each log's value is its mean over trials first):

* ``meas_vel_rmse_mps``: ``sqrt(sum n_i rmse_i^2 / sum n_i)`` over the logs' camera
  measurements (``n_meas``), as the former ``scripts/sweep_baselines.py`` chose defaults;
* every other metric: the mean over logs.

A setting with a failed result is shown with its failure count and is never "best"
(it would win by skipping the logs it failed).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bench.config import Overrides, merge
from bench.errors import BenchError, ParameterError

#: ``(column, label, lower is better)`` of the sweep table, in order.
METRICS: tuple[tuple[str, str, bool], ...] = (
    ("meas_vel_rmse_mps", "Meas. vel. RMSE (m/s)", True),
    ("vel_rmse_mps", "Vel. RMSE (m/s)", True),
    ("pos_rmse_m", "Pos. RMSE (m)", True),
    ("valid_frac", "Valid frames", False),
    ("time_mean_ms", "Time (ms/frame)", True),
)
BEST_MARK = "*"
#: A setting within this fraction of the best value is a tie (marked :data:`TIE_MARK`):
#: another draw of flights could reorder them, so prefer the cheaper or the default.
TIE_MARGIN = 0.02
TIE_MARK = "~"
#: A tied setting replaces the best only if it saves at least this fraction of its cost.
CHEAPER = 0.20
#: ... and keeps at least this fraction of the best's valid frames.
MIN_VALID = 0.99


def choose_default(rows: Sequence[Mapping[str, Any]], base: int | None = None) -> int:
    """Index of the setting a train-suite sweep makes the default.

    On the pooled camera-measurement velocity RMSE (``meas_vel_rmse_mps``): the settings
    with no failed result within :data:`TIE_MARGIN` of the best, keeping at least
    :data:`MIN_VALID` of its valid frames, are equally good on these flights; the cheapest
    of them (``time_mean_ms``) is taken if it costs at least :data:`CHEAPER` less than the
    best, else the best. ``base`` (a reference setting, e.g. the current default) counts as
    the best whenever it is itself within the tie.
    """
    clean = [i for i, r in enumerate(rows) if r["n_failed"] == 0]
    best = min(clean, key=lambda i: rows[i]["meas_vel_rmse_mps"])
    if base is not None and rows[base]["meas_vel_rmse_mps"] <= \
            rows[best]["meas_vel_rmse_mps"] * (1 + TIE_MARGIN):
        best = base
    b = rows[best]
    tied = [i for i in clean
            if rows[i]["meas_vel_rmse_mps"] <= b["meas_vel_rmse_mps"] * (1 + TIE_MARGIN)
            and rows[i]["valid_frac"] >= MIN_VALID * b["valid_frac"]]
    cheapest = min(tied, key=lambda i: rows[i]["time_mean_ms"])
    return cheapest if rows[cheapest]["time_mean_ms"] <= (1 - CHEAPER) * b["time_mean_ms"] \
        else best


@dataclass(frozen=True)
class Axis:
    """One grid axis: ``section.key`` over ``values``."""

    section: str
    key: str
    values: tuple[Any, ...]

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"


def parse_grid(items: Sequence[str]) -> list[Axis]:
    """``["orb_lk.n_features=500,1000"]`` -> axes (values as YAML scalars, like ``--set``).

    Raises:
        ParameterError: a malformed item, an empty or repeated value list, a repeated axis.
    """
    import yaml

    from bench.config import load_yaml

    axes: list[Axis] = []
    for item in items:
        key, sep, raw = item.partition("=")
        section, dot, param = key.strip().partition(".")
        if not sep or not dot or not section or not param or not raw.strip():
            raise ParameterError(f"--grid expects method.param=v1,v2,..., got {item!r}")
        try:
            values = tuple(load_yaml(v) for v in raw.split(","))
        except yaml.YAMLError as exc:
            raise ParameterError(f"--grid {item!r}: cannot parse a value") from exc
        if len(set(map(json.dumps, values))) != len(values):
            raise ParameterError(f"--grid {item!r}: a value is repeated")
        if any(a.name == f"{section}.{param}" for a in axes):
            raise ParameterError(f"--grid {section}.{param} is given twice")
        axes.append(Axis(section, param, values))
    if not axes:
        raise ParameterError("bench sweep needs at least one --grid method.param=v1,v2")
    return axes


def settings(axes: Sequence[Axis]) -> list[dict[str, Any]]:
    """Every grid point as ``{"section.key": value}``, first axis slowest."""
    return [dict(zip([a.name for a in axes], combo, strict=True))
            for combo in itertools.product(*(a.values for a in axes))]


def setting_overrides(base: Overrides, setting: Mapping[str, Any]) -> Overrides:
    """``base`` with the setting's values on top."""
    over: Overrides = {}
    for name, value in setting.items():
        section, _, key = name.partition(".")
        over.setdefault(section, {})[key] = value
    return merge(base, over)


def check_train_split(logs: Sequence[Path], *, allow_eval: bool) -> None:
    """Refuse logs whose ``meta.json`` does not say ``split: train`` (unless allowed).

    Raises:
        BenchError: naming how many logs and one of them.
    """
    if allow_eval:
        return
    from bench.logio import open_log

    bad = []
    for p in logs:
        try:
            split = open_log(p).meta.get("split")
        except BenchError:
            continue  # an unreadable log becomes a failed result, as in a run
        if split != "train":
            bad.append((Path(p).name, split))
    if bad:
        name, split = bad[0]
        raise BenchError(f"sweep: {len(bad)} of {len(logs)} logs are not split=train (e.g. "
                         f"{name}: split={split}); tune on training logs, or pass --allow-eval")


def group_by_setting(results: Sequence[Mapping[str, Any]], methods: Sequence[Any],
                     overrides: Sequence[Overrides]) -> list[list[Mapping[str, Any]]]:
    """The results of each setting, matched by the method's effective parameters (one per
    log, method and trial: the last one given wins)."""
    from bench.results import stable_hash
    from bench.runner import method_conf

    out: list[list[Mapping[str, Any]]] = []
    for ov in overrides:
        confs = {m.name: stable_hash(method_conf(m, ov)) for m in methods if m.available}
        mine: dict[tuple, Mapping[str, Any]] = {}
        for r in results:
            m = r.get("method", {})
            if m.get("name") in confs and stable_hash(m.get("params", {})) == confs[m["name"]]:
                mine[(r["log"]["path"], m["name"], r.get("trial", 0))] = r
        out.append(list(mine.values()))
    return out


def sweep_table(results: Sequence[Sequence[Mapping[str, Any]]],
                grid: Sequence[Mapping[str, Any]]) -> pd.DataFrame:
    """One row per setting: its grid values, pooled metrics, result and failure counts.

    ``results[i]`` are the stored results of ``grid[i]`` (every log and trial).
    """
    rows = []
    for setting, res in zip(grid, results, strict=True):
        ok = [r for r in res if r.get("status") == "ok"]
        row: dict[str, Any] = {**setting, "n_results": len(res), "n_failed": len(res) - len(ok)}
        per_log: dict[str, list[dict[str, float]]] = {}
        for r in ok:
            vals = {**(r.get("metrics") or {}), **(r.get("features") or {}),
                    **{k: v for k, v in (r.get("timing") or {}).items()
                       if not isinstance(v, Mapping)}}
            per_log.setdefault(r["log"]["path"], []).append(
                {k: float(v) for k, v in vals.items() if isinstance(v, int | float)})
        logs = [{k: np.nanmean([t.get(k, np.nan) for t in trials])
                 for k in {k for t in trials for k in t}} for trials in per_log.values()]
        for col, _, _ in METRICS:
            vals = np.array([lg.get(col, np.nan) for lg in logs], float)
            if col == "meas_vel_rmse_mps":
                n = np.array([lg.get("n_meas", np.nan) for lg in logs], float)
                keep = np.isfinite(vals) & np.isfinite(n) & (n > 0)
                row[col] = (math.sqrt(float((n[keep] * vals[keep] ** 2).sum() / n[keep].sum()))
                            if keep.any() else np.nan)
            else:
                row[col] = float(np.nanmean(vals)) if np.isfinite(vals).any() else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def best_rows(table: pd.DataFrame) -> dict[str, int | None]:
    """``{metric: row index of the best setting}`` among settings with no failed result."""
    out: dict[str, int | None] = {}
    clean = table[table["n_failed"] == 0]
    for col, _, lower in METRICS:
        vals = pd.to_numeric(clean[col], errors="coerce").dropna() if col in clean else None
        if vals is None or vals.empty:
            out[col] = None
            continue
        out[col] = int(vals.idxmin() if lower else vals.idxmax())
    return out


def ties(table: pd.DataFrame, col: str, best: int | None) -> list[int]:
    """Rows (no failures, not the best) within :data:`TIE_MARGIN` of the best ``col``."""
    if best is None:
        return []
    lower = {c: lo for c, _, lo in METRICS}[col]
    b = float(table.loc[best, col])
    vals = pd.to_numeric(table[col], errors="coerce")
    near = (vals <= b + TIE_MARGIN * abs(b)) if lower else (vals >= b - TIE_MARGIN * abs(b))
    return [int(i) for i in table.index[near & (table["n_failed"] == 0)] if i != best]


def _cell(v: Any, col: str) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "n/a"
        return f"{v:.2f}" if col == "time_mean_ms" else f"{v:.4f}"
    return str(v)


def table_markdown(table: pd.DataFrame, axes: Sequence[Axis], *,
                   notes: Sequence[str] = ()) -> str:
    """The sweep table in Markdown; the best setting per metric carries :data:`BEST_MARK`."""
    best = best_rows(table)
    tied = {col: ties(table, col, best.get(col)) for col, _, _ in METRICS}
    names = [a.name for a in axes]
    header = names + [lab for _, lab, _ in METRICS] + ["Failed"]
    lines = ["| " + " | ".join(header) + " |",
             "|" + "---|" * len(names) + "---:|" * (len(header) - len(names))]
    for i in table.index:
        row = table.loc[i].to_dict()  # (iterrows would make the grid's ints floats)
        cells = [str(table.at[i, n]) for n in names]
        for col, _, _ in METRICS:
            c = _cell(row.get(col, np.nan), col)
            mark = (f" {BEST_MARK}" if best.get(col) == i
                    else f" {TIE_MARK}" if i in tied[col] else "")
            cells.append(c + mark)
        cells.append(f"{int(row['n_failed'])}/{int(row['n_results'])}")
        lines.append("| " + " | ".join(cells) + " |")
    out = "\n".join(lines)
    foot = [f"{BEST_MARK} best setting per metric (lowest; highest for valid frames), among "
            f"settings with no failed result; {TIE_MARK} within {TIE_MARGIN:.0%} of it (a tie). "
            "Meas. vel. RMSE is pooled over the logs' camera "
            "measurements; the other metrics are means over logs of the per-log trial mean."]
    return out + "\n\n" + "\n".join(foot + list(notes)) + "\n"


def heatmaps(table: pd.DataFrame, axes: Sequence[Axis], out_dir: Path) -> list[Path]:
    """One heat map per metric (PNG): rows = the first axis, columns = the others'
    combinations; the best cell outlined. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    best = best_rows(table)
    first, rest = axes[0], list(axes[1:])
    col_keys = list(itertools.product(*(a.values for a in rest))) if rest else [()]
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for col, label, lower in METRICS:
        if col not in table or not pd.to_numeric(table[col], errors="coerce").notna().any():
            continue
        grid = np.full((len(first.values), len(col_keys)), np.nan)
        where: dict[int, tuple[int, int]] = {}
        for idx, row in table.iterrows():
            i = first.values.index(row[first.name])
            j = col_keys.index(tuple(row[a.name] for a in rest))
            grid[i, j] = float(row[col])
            where[idx] = (i, j)
        fig, ax = plt.subplots(figsize=(1.6 + 1.1 * len(col_keys), 1.4 + 0.6 * len(first.values)))
        im = ax.imshow(grid, cmap="viridis_r" if lower else "viridis", aspect="auto")
        fig.colorbar(im, ax=ax, label=label)
        for (i, j), v in np.ndenumerate(grid):
            r, g, b, _ = im.cmap(im.norm(v)) if np.isfinite(v) else (0, 0, 0, 1)
            ax.text(j, i, _cell(float(v), col), ha="center", va="center", fontsize=8,
                    color="k" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "w")
        if best.get(col) is not None:
            i, j = where[best[col]]
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="red", lw=2.5))
        ax.set_yticks(range(len(first.values)), [str(v) for v in first.values])
        ax.set_ylabel(first.name)
        ax.set_xticks(range(len(col_keys)),
                      [", ".join(str(v) for v in k) or "-" for k in col_keys])
        ax.set_xlabel(", ".join(a.name for a in rest) or "")
        ax.set_title(f"{label}: best outlined")
        fig.tight_layout()
        p = out_dir / f"sweep_{col}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
