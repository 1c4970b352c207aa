"""SuperPoint's network input scale, chosen on the train suite, written into
docs/superpoint.md (block ``superpoint-scale``) from a stored JSON.

The network costs ~43 GFLOP per frame at the native 640x400 and is most of the main
job (``bench run --methods all``). Its keypoints only seed the shared full-resolution
LK, so the detector's resolution decides where features are, not how precisely they
are tracked. Each scale runs over every train flight (first 60 frames)::

    for s in 0.5 1.0; do bench run --methods superpoint --suite train --max-frames 60 \\
        --set superpoint.input_scale=$s --out reports/sweeps/sp_scale_$s --no-measurements; done
    python scripts/superpoint_scale.py reports/sweeps/sp_scale_* \
        --json docs/data/superpoint_scale.json
    python scripts/superpoint_scale.py --from-json docs/data/superpoint_scale.json \
        --doc docs/superpoint.md

The rule is the baselines' sweeps' (:func:`bench.sweep.choose_default`): the settings
within 2 % of the best pooled camera-measurement velocity RMSE, with no failed result
and 99 % of its valid frames, are equally good; the cheapest of them is the default if
it saves at least 20 % of the cost.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BLOCK = "superpoint-scale"
#: The swept parameters; the default before this sweep: the native resolution.
AXES = ("input_scale", "nms_radius", "border_px")
FORMER = (1.0, 4, 4)
COLS = [("meas_vel_rmse_mps", "meas. RMSE (m/s)"), ("vel_rmse_mps", "fused vel. RMSE (m/s)"),
        ("valid_frac", "valid"), ("n_tracked_mean", "tracked"),
        ("gflop_per_frame", "network GFLOP/frame"), ("time_mean_ms", "ms/frame")]


def collect(runs: list[Path]) -> dict[str, Any]:
    """Pooled rows per setting of :data:`AXES` from the run directories' stored results."""
    from bench.sweep import choose_default, sweep_table

    by_scale: dict[tuple, list[dict[str, Any]]] = {}
    machines = set()
    for run in runs:
        for f in sorted((run / "results").glob("*.json")):
            r = json.loads(f.read_text())
            if r.get("method", {}).get("name") != "superpoint":
                continue
            key = tuple(type(f)(r["method"]["params"][a]) for a, f in zip(AXES, FORMER,
                                                                             strict=True))
            by_scale.setdefault(key, []).append(r)
            m = r.get("machine", {})
            machines.add((m.get("cpu"), m.get("threads"), m.get("git_commit"), m.get("date",
                                                                                    "")[:10]))
    scales = sorted(by_scale)
    # compare on the flights every scale has
    common = set.intersection(*({r["log"]["name"] for r in v} for v in by_scale.values()))
    by_scale = {s: [r for r in v if r["log"]["name"] in common] for s, v in by_scale.items()}
    table = sweep_table([by_scale[s] for s in scales],
                        [dict(zip(AXES, s, strict=True)) for s in scales])
    rows = []
    for s, (_, row) in zip(scales, table.iterrows(), strict=True):
        d = {k: (float(v) if isinstance(v, int | float) else v) for k, v in row.items()}
        sizes = {(r["method"]["identity"].get("input_width"),
                  r["method"]["identity"].get("input_height")) for r in by_scale[s]}
        d["input_sizes"] = sorted(f"{w}x{h}" for w, h in sizes)
        ok = [r for r in by_scale[s] if r.get("status") == "ok"]
        d["n_tracked_mean"] = float(np.mean([r["features"]["n_tracked_mean"] for r in ok]))
        # the network's counted cost: independent of what else ran on the machine
        d["gflop_per_frame"] = float(np.mean([r["method"]["identity"]["flops_per_frame"]
                                              for r in ok])) / 1e9
        d["logs"] = sorted({r["log"]["name"] for r in by_scale[s]})
        # per flight, so the pooled figure (carried by flights where LK fails) hides nothing
        d["meas_by_log"] = {r["log"]["name"]: r["metrics"]["meas_vel_rmse_mps"] for r in ok}
        rows.append(d)
    chosen = choose_default(rows, base=scales.index(FORMER) if FORMER in scales else None)
    first = by_scale[scales[0]][0]
    return {"rows": rows, "chosen": chosen, "axes": list(AXES),
            "former": dict(zip(AXES, FORMER, strict=True)),
            "max_frames": int(first["log"]["n_frames"]),
            "n_logs": len(rows[0]["logs"]),
            "machines": [dict(zip(("cpu", "threads", "commit", "date"), m, strict=True))
                         for m in sorted(machines, key=str)]}


def _v(x: Any, col: str) -> str:
    if col == "time_mean_ms":
        return f"{x:.1f}"
    if col == "n_tracked_mean":
        return f"{x:.0f}"
    if col == "gflop_per_frame":
        return f"{x:.1f}"
    return f"{x:.3f}" if col == "valid_frac" else f"{x:.4f}"


def render(data: dict[str, Any]) -> str:
    ms = data["machines"]
    where = "; ".join(f"{m['cpu']}, {m['threads']} threads, commit {m['commit']}, {m['date']}"
                      for m in ms)
    lines = [f"Generated by `python scripts/superpoint_scale.py --from-json "
             f"docs/data/superpoint_scale.json --doc docs/superpoint.md` from the stored "
             f"runs ({where}). The {data['n_logs']} train flights every setting ran ("
             f"{', '.join(data['rows'][0]['logs'])}), first {data['max_frames']} frames each; "
             "meas. RMSE pooled over the flights' camera measurements, the "
             "other columns means over the flights; ms/frame is the run's mean (other jobs "
             "ran beside it: compare within the table only). The chosen row is in bold.", "",
             "| " + " | ".join(f"`{a}`" for a in data["axes"]) + " | network input | "
             + " | ".join(lab for _, lab in COLS) + " |",
             "|" + "---|" * (len(data["axes"]) + 1 + len(COLS))]
    for i, r in enumerate(data["rows"]):
        cells = [f"{r[a]:g}" for a in data["axes"]] + [", ".join(r["input_sizes"])]
        cells += [_v(r[c], c) for c, _ in COLS]
        if i == data["chosen"]:
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    c = data["rows"][data["chosen"]]
    f = next((r for r in data["rows"] if all(r[a] == data["former"][a] for a in data["axes"])),
             None)
    if f is not None and f is not c:
        ratio = np.array([c["meas_by_log"][k] / f["meas_by_log"][k] for k in f["meas_by_log"]])
        lines += ["", f"Per flight, the chosen setting's meas. RMSE against the former's: lower "
                  f"on {(ratio < 1).sum()} of {len(ratio)} flights, higher on "
                  f"{(ratio > 1).sum()}; ratio from {ratio.min():.2f} to {ratio.max():.2f}, "
                  f"geometric mean {np.exp(np.log(ratio).mean()):.2f}."]
    lines += ["", "Default: " + ", ".join(
        f"`{a}` {c[a]:g}" + ("" if c[a] == data["former"][a] else
                             f" (former {data['former'][a]:g})") for a in data["axes"]) + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="*", type=Path, help="run directories of the scales")
    p.add_argument("--json", type=Path, help="store the collected rows here")
    p.add_argument("--from-json", type=Path, help="read a stored --json")
    p.add_argument("--doc", type=Path, help=f"write the '{BLOCK}' block of this doc")
    a = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    if a.runs:
        data = collect(a.runs)
        if a.json:
            a.json.parent.mkdir(parents=True, exist_ok=True)
            a.json.write_text(json.dumps(data, indent=1) + "\n")
            print(f"wrote {a.json}")
    elif a.from_json:
        data = json.loads(a.from_json.read_text())
    else:
        p.error("give run directories or --from-json")
    text = render(data)
    if a.doc:
        from bench.report.snippet import replace_block

        replace_block(a.doc, BLOCK, text)
        print(f"wrote block '{BLOCK}' of {a.doc}")
    else:
        print(text)


if __name__ == "__main__":
    main()
