"""Per-stage cost of each method: one stacked bar per method (median ms per frame).

Reads each result's ``timing.stages_ms`` ({stage: median ms}, written by the runner);
for a result without it, the medians of its stored per-frame ``diag_stage_<name>_ms``
series. Bars are the medians over the run's logs; ``rest`` is the method's median
``process`` time minus the stages (wrapper, aggregation, and whatever is not clocked).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.report.data import RunData, method_label

#: Drawing order (bottom to top); other stages follow by name, ``rest`` last.
STAGE_ORDER = ("detect", "network", "nms", "patches", "score", "select", "track")
PREFIX, SUFFIX = "diag_stage_", "_ms"


def result_stages(run: RunData, result: dict, key: str | None = None) -> dict[str, float]:
    """``{stage: median ms}`` of one stored result (plus ``rest``), {} if none recorded."""
    timing = result.get("timing") or {}
    stages = dict(timing.get("stages_ms") or {})
    if not stages:
        key = key or result.get("key")
        series = run.series(key) if key else None
        for col, v in (series or {}).items():
            if col.startswith(PREFIX) and col.endswith(SUFFIX):
                vals = np.asarray(v, float)
                vals = vals[np.isfinite(vals)]
                if vals.size:
                    stages[col[len(PREFIX):-len(SUFFIX)]] = float(np.median(vals))
    stages = {k: float(v) for k, v in stages.items() if k not in ("rest", "setup")}
    total = timing.get("time_median_ms")
    if stages and total is not None:
        stages["rest"] = max(0.0, float(total) - sum(stages.values()))
    return stages


def method_stages(run: RunData) -> dict[str, dict[str, float]]:
    """``{method: {stage: median over logs of the per-result medians}}``."""
    per: dict[str, dict[str, list[float]]] = {}
    import json

    for p in sorted((Path(run.store.run_dir) / "results").glob("*.json")):
        try:
            r = json.loads(p.read_text())
        except ValueError:
            continue
        method = (r.get("method") or {}).get("name") if isinstance(r.get("method"), dict) \
            else r.get("method")
        if not method or r.get("error"):
            continue
        for k, v in result_stages(run, r, p.stem).items():
            per.setdefault(str(method), {}).setdefault(k, []).append(v)
    return {m: {k: float(np.median(v)) for k, v in st.items()} for m, st in per.items()}


def fig_stages(run: RunData, out_dir: Path) -> list[Path]:
    """Stacked bars: median ms per frame of each stage, one bar per method."""
    from bench.report.figures import FigureSkipped, new_figure, save

    data = method_stages(run)
    if not data:
        raise FigureSkipped("no per-stage timing stored (stages_ms / diag_stage_*_ms)")
    methods = sorted(data)
    names = [s for s in STAGE_ORDER if any(s in data[m] for m in methods)]
    names += sorted({s for m in methods for s in data[m]} - set(names) - {"rest"}) + ["rest"]
    with new_figure(figsize=(1.6 + 1.3 * len(methods), 4.0)) as fig:
        ax = fig.add_subplot(111)
        bottom = np.zeros(len(methods))
        import matplotlib

        cmap = matplotlib.colormaps["tab10"]
        for i, s in enumerate(names):
            h = np.array([data[m].get(s, 0.0) for m in methods])
            ax.bar(range(len(methods)), h, bottom=bottom, label=s,
                   color="0.8" if s == "rest" else cmap(i % 10), edgecolor="white")
            bottom += h
        ax.set_xticks(range(len(methods)), [method_label(m) for m in methods])
        ax.set_ylabel("median ms per frame")
        ax.set_title("Per-stage cost (median over logs)")
        ax.legend(fontsize=8, loc="upper left", frameon=False)
        return save(fig, Path(out_dir), "stages")
