"""Does Algorithm 1 regulate on evaluation flights? tau statistics and traces from runs.

Reads ``ours``' per-frame series (``diag_tau``: the threshold used on a frame's
candidates; ``n_selected``: how many it kept) from stored run directories, writes one
row per log (tau mean and standard deviation, fraction of frames at each bound, kept
count mean and standard deviation) to a JSON file, renders that JSON as a Markdown table
into a doc's ``<!-- bench:results tau -->`` block, and draws tau traces (thesis fig. 27)
for one representative log per run: the log whose tau standard deviation is the median
of that run's, so the figure is neither the best nor the worst case::

    python -m methods.ours.trace reports/default reports/hard reports/thesis \\
        --json reports/reference/tau_trace.json --figure docs/img/ours_tau_trace.png \\
        --doc docs/ours.md
    python -m methods.ours.trace --from-json reports/reference/tau_trace.json --doc docs/ours.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

#: tau within this of a bound counts as "at the bound" (Algorithm 1 clips exactly).
AT_BOUND_TOL = 1e-6


def log_rows(run_dir: Path, method: str = "ours") -> list[dict[str, Any]]:
    """One row per log of ``run_dir`` where ``method`` has an ok result with a tau series."""
    from bench.results import ResultStore

    store = ResultStore(run_dir)
    rows = []
    seen: set[str] = set()  # front-end passes: a pass re-fused under new fusion settings
    for p in sorted((run_dir / "results").glob("*.json")):  # is in two results, one tau
        res = store.get(p.stem)
        if (res is None or res.get("status") != "ok" or res["method"]["name"] != method
                or res.get("trial") or not store.series_path(p.stem).is_file()
                or res.get("mkey", p.stem) in seen):
            continue
        seen.add(res.get("mkey", p.stem))
        z = store.load_series(p.stem)
        if "diag_tau" not in z:
            continue
        tau, kept, t_ns = z["diag_tau"], z["n_selected"], z["t_ns"]
        ok = np.isfinite(tau)
        tau, kept_ok = tau[ok], kept[ok]
        params = res["method"]["params"]
        lo, hi = params["tau_min"], params["tau_max"]
        rows.append({
            "run": run_dir.name, "log": res["log"]["name"], "n_frames": int(ok.sum()),
            "tau_mean": float(tau.mean()), "tau_sd": float(tau.std()),
            "at_min_frac": float(np.mean(tau <= lo + AT_BOUND_TOL)),
            "at_max_frac": float(np.mean(tau >= hi - AT_BOUND_TOL)),
            "kept_mean": float(kept_ok.mean()), "kept_sd": float(kept_ok.std()),
            "n_target": int(params["n_target"]), "alpha": float(params["alpha"]),
            "tau_bounds": [lo, hi],
            "trace": {"t_s": ((t_ns[ok] - t_ns[0]) * 1e-9).round(4).tolist(),
                      "tau": tau.round(5).tolist(), "kept": kept_ok.astype(int).tolist()},
        })
    return rows


def representative(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per run, the log whose tau standard deviation is that run's median."""
    out = []
    for run in dict.fromkeys(r["run"] for r in rows):
        rs = sorted((r for r in rows if r["run"] == run), key=lambda r: r["tau_sd"])
        out.append(rs[(len(rs) - 1) // 2])
    return out


def render(rows: list[dict[str, Any]]) -> str:
    """Markdown: a summary line per run and the per-log table."""
    if not rows:
        return "(no ours result with a tau series in these runs)\n"
    r0 = rows[0]
    lines = [f"N_target {r0['n_target']}, alpha {r0['alpha']:g}, tau bounds "
             f"[{r0['tau_bounds'][0]:g}, {r0['tau_bounds'][1]:g}]. Per run: frames with tau "
             "strictly inside its bounds (all logs pooled).", ""]
    for run in dict.fromkeys(r["run"] for r in rows):
        rs = [r for r in rows if r["run"] == run]
        n = sum(r["n_frames"] for r in rs)
        inside = sum(r["n_frames"] * (1 - r["at_min_frac"] - r["at_max_frac"]) for r in rs)
        lines.append(f"- `{run}`: {len(rs)} logs, tau inside its bounds in "
                     f"{inside / max(n, 1):.0%} of {n} frames")
    lines += ["", "| run | log | tau mean | tau sd | at 0.5 | at 0.8 | kept/frame | kept sd |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['log']} | {r['tau_mean']:.3f} | {r['tau_sd']:.3f} | "
                     f"{r['at_min_frac']:.0%} | {r['at_max_frac']:.0%} | "
                     f"{r['kept_mean']:.0f} | {r['kept_sd']:.0f} |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    """tau and the kept count over time for each representative log (fig. 27)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reps = representative(rows)
    fig, axs = plt.subplots(len(reps), 1, figsize=(8, 2.3 * len(reps) + 0.6), squeeze=False)
    for ax, r in zip(axs[:, 0], reps, strict=True):
        tr = r["trace"]
        la = ax.plot(tr["t_s"], tr["tau"], color="tab:red", lw=1.2, label="threshold tau")
        ax.set_ylim(r["tau_bounds"][0] - 0.02, r["tau_bounds"][1] + 0.02)
        ax.set_ylabel("tau")
        ax2 = ax.twinx()
        lb = ax2.plot(tr["t_s"], tr["kept"], color="black", lw=0.8, alpha=0.6,
                      label="kept candidates")
        ax2.axhline(r["n_target"], color="black", ls=":", lw=0.8)
        ax2.set_ylabel("kept")
        ax2.set_ylim(bottom=0)
        ax.set_title(f"{r['run']}: {r['log']} (median tau sd of the run, "
                     f"{r['tau_sd']:.3f})", loc="left", fontsize=9)
        ax.legend(la + lb, [x.get_label() for x in la + lb], loc="upper right", fontsize=8,
                  frameon=False, ncol=2)
    axs[-1, 0].set_xlabel("time (s)")
    fig.suptitle("ours: adaptive threshold (Algorithm 1) and kept count; dotted: N_target")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="*", type=Path, help="run directories (with series/)")
    p.add_argument("--from-json", type=Path, help="render a stored --json; read no run")
    p.add_argument("--json", type=Path, help="write the per-log rows (with traces) here")
    p.add_argument("--figure", type=Path, help="write the trace figure (PNG) here")
    p.add_argument("--doc", type=Path, help="write the table into this doc's 'tau' block")
    a = p.parse_args(argv)
    if a.from_json:
        rows = json.loads(a.from_json.read_text())
    else:
        rows = [r for run in a.runs for r in log_rows(run)]
    if a.json and not a.from_json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rows))
    if a.figure and rows:
        figure(rows, a.figure)
    table = render(rows)
    print(table)
    if a.doc:
        from bench.report.snippet import replace_block

        replace_block(a.doc, "tau", table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
