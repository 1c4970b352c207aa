"""rlof's train-suite sweep and its default, written into docs/baselines.md (block
``rlof-sweep``) from a stored JSON.

Three steps, each its own flag::

    flock /tmp/s/cpu.lock python scripts/rlof_sweep.py --run --json docs/data/rlof_sweep.json
    flock /tmp/s/cpu.lock python scripts/rlof_sweep.py --time --json docs/data/rlof_sweep.json
    python scripts/rlof_sweep.py --from-json docs/data/rlof_sweep.json --doc docs/baselines.md

``--run`` runs the rounds below with ``bench sweep`` (train flights only, the first
:data:`MAX_FRAMES` frames; results in ``reports/sweeps/rlof_<round>``, so a rerun reuses
them) and stores every table row. ``--time`` times the former and the new default
round-robin in one process on the same frames (:func:`time_defaults`). ``--doc`` renders
the stored JSON; nothing in the block is typed.

The rule that picks the default (:func:`choose`), on the pooled camera-measurement
velocity RMSE (``meas_vel_rmse_mps``, as for the other baselines' sweeps): the settings
within ``bench sweep``'s tie margin (2 %) of the best one, with no failed result and at
least 99 % of the best's valid frames, are equally good on these flights; of those the
cheapest is taken if it costs at least 20 % less than the best, else the best. Round 1
is a grid over what drives the cost (candidates tracked, the global motion prior's
RANSAC, the support window); round 2 varies the remaining options one at a time around
round 1's choice, each alternative judged against that base by the same rule; the
alternatives taken are then run together, and if together they fall out of the tie with
the base, only the one that was most accurate alone is kept.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TRAIN = ROOT / "datasets" / "cache" / "train"
#: The flights of the dis / shitomasi_lk sweeps (docs/baselines.md), all split=train.
FLIGHTS = ("astronaut_line1d_1.0mps_normal", "horse_spiral_0.5mps_low",
           "motorcycle_left_circle_0.5mps_normal", "page_aggressive_1.5mps_normal")
MAX_FRAMES = 80
TIE = 0.02  # bench.sweep.TIE_MARGIN (also the rule's, bench.sweep.choose_default)
#: The default before the sweep (OpenCV's documented values, levels = the shared LK's).
FORMER = {"n_features": 1000, "global_motion_prior": True, "large_window": 21,
          "solver": "bilinear", "support_region": "fixed", "illumination_model": True,
          "max_iter": 30, "levels": 3, "small_window": 9}
#: (round, grid axes) of round 1: one Cartesian grid.
ROUND1 = ["rlof.n_features=300,1000", "rlof.global_motion_prior=true,false",
          "rlof.large_window=15,21"]
#: Round 2: one axis at a time, around round 1's choice (its value first).
ROUND2 = {"solver": ["bilinear", "standard"], "support_region": ["fixed", "cross"],
          "illumination_model": [True, False], "max_iter": [30, 10], "levels": [3, 4],
          "n_features": [300, 150]}


def _bench() -> str:
    return str(Path(sys.executable).parent / "bench")


def _sweep(out: Path, grid: list[str], fixed: dict[str, Any]) -> list[dict[str, Any]]:
    cmd = [_bench(), "sweep", "--out", str(out), "--max-frames", str(MAX_FRAMES),
           "--no-progress", "--no-figures"]
    for f in FLIGHTS:
        cmd += ["--suite", str(TRAIN / f)]
    for g in grid:
        cmd += ["--grid", g]
    for k, v in fixed.items():
        cmd += ["--set", f"rlof.{k}={json.dumps(v)}"]
    print("+", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    import pandas as pd

    rows = pd.read_csv(out / "sweep.csv").to_dict("records")
    for r in rows:  # grid columns "rlof.x" -> "x", values as YAML scalars
        for k in [k for k in r if k.startswith("rlof.")]:
            r[k[5:]] = r.pop(k)
    return [{k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()} for r in rows]


def choose(rows: list[dict[str, Any]], base: int | None = None) -> int:
    """Index of the chosen row (module docstring's rule, :func:`bench.sweep.choose_default`);
    ``base``: round 2's reference, which a tied alternative replaces only if it is at least
    20 % cheaper."""
    from bench.sweep import choose_default

    return choose_default(rows, base)


def run_rounds() -> dict[str, Any]:
    r1 = _sweep(ROOT / "reports" / "sweeps" / "rlof_r1", ROUND1, {})
    keys1 = [a.split("=")[0][5:] for a in ROUND1]
    c1 = choose(r1)
    base = {k: r1[c1][k] for k in keys1}
    r2: list[dict[str, Any]] = []
    chosen = dict(base)
    for key, values in ROUND2.items():
        fixed = {k: v for k, v in base.items() if k != key}
        start = values[0] if key not in base else base[key]
        vals = [start] + [v for v in values if v != start]
        rows = _sweep(ROOT / "reports" / "sweeps" / "rlof_r2", [
            f"rlof.{key}=" + ",".join(json.dumps(v) for v in vals)], fixed)
        for r in rows:
            r["axis"] = key
        pick = choose(rows, base=0)
        if pick != 0:
            chosen[key] = rows[pick][key]
        r2 += rows
    changed = {k: v for k, v in chosen.items() if k not in base or base[k] != v}
    final, kept = None, dict(changed)
    if len(changed) > 1:  # the round-2 choices together, judged against the base again
        first = next(iter(changed))
        rows = _sweep(ROOT / "reports" / "sweeps" / "rlof_r2", [
            f"rlof.{first}=" + json.dumps(changed[first])],
            {k: v for k, v in chosen.items() if k != first})
        final = rows[0]
        base_row = r2[0]  # every round-2 sweep lists the base first
        if final["meas_vel_rmse_mps"] > base_row["meas_vel_rmse_mps"] * (1 + TIE):
            # together they leave the tie: keep the one change that was most accurate alone
            one = min((r for r in r2 if r["axis"] in changed and r[r["axis"]] ==
                       changed[r["axis"]]), key=lambda r: r["meas_vel_rmse_mps"])
            kept = {one["axis"]: changed[one["axis"]]}
    chosen = {**base, **kept}
    return {"round1": {"axes": keys1, "rows": r1, "chosen": c1},
            "round2": {"base": base, "rows": r2, "alternatives_taken": changed},
            "combined": final, "choice": chosen,
            "flights": list(FLIGHTS), "max_frames": MAX_FRAMES, "machine": _machine()}


def _machine() -> dict[str, Any]:
    from bench.machine import cpu_model, git_commit

    return {"cpu": cpu_model(), "commit": git_commit(), "loadavg_1m": os.getloadavg()[0],
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                        time.gmtime())}


def time_defaults(choice: dict[str, Any], *, rounds: int = 3, n_frames: int = MAX_FRAMES,
                  threads: int = 2) -> dict[str, Any]:
    """ms/frame of ``process()`` (wall clock, OpenCV on ``threads`` threads) of the former
    and the new default, frame by frame alternately on the same frames of the sweep
    flights, so load drifts hit both alike; medians over frames and rounds."""
    import cv2

    from bench.logio import open_log
    from methods.rlof import RlofEstimator

    cv2.setNumThreads(threads)
    new = {k: v for k, v in choice.items()}
    ms: dict[str, list[float]] = {"former": [], "new": []}
    for name in FLIGHTS[:2]:
        log = open_log(TRAIN / name)
        frames = list(log.iter_frames(stop=n_frames))
        for _ in range(rounds):
            ests = {"former": RlofEstimator(FORMER), "new": RlofEstimator(new)}
            for e in ests.values():
                e.reset(log.calib.camera)
            for f in frames:
                for label, e in ests.items():
                    t = time.perf_counter()
                    e.process(f)
                    if f.index > 0:
                        ms[label].append((time.perf_counter() - t) * 1e3)
    med = {k: float(np.median(v)) for k, v in ms.items()}
    return {"flights": list(FLIGHTS[:2]), "frames": n_frames, "rounds": rounds,
            "threads": threads, "median_ms": med, "ratio": med["new"] / med["former"],
            "machine": _machine()}


def _v(x: Any, col: str) -> str:
    if isinstance(x, float):
        return f"{x:.1f}" if col == "time_mean_ms" else f"{x:.4f}" if col != "valid_frac" \
            else f"{x:.3f}"
    return str(x).lower() if isinstance(x, bool) else str(x)


COLS = [("meas_vel_rmse_mps", "meas. RMSE (m/s)"), ("vel_rmse_mps", "fused vel. RMSE (m/s)"),
        ("valid_frac", "valid"), ("time_mean_ms", "ms/frame")]


def render(data: dict[str, Any]) -> str:
    r1, r2 = data["round1"], data["round2"]
    m = data["machine"]
    lines = [f"Generated by `python scripts/rlof_sweep.py --from-json docs/data/rlof_sweep.json "
             f"--doc docs/baselines.md` from `--run` at commit {m['commit']} ({m['date']}, "
             f"{m['cpu']}, load average {m['loadavg_1m']:.1f} at the end). Flights (train): "
             f"{', '.join(data['flights'])}; first {data['max_frames']} frames each. Meas. "
             "RMSE pooled over the flights' camera measurements; the other columns are means "
             "over the flights; ms/frame is the run's mean under that load (compare within "
             "the table only). Chosen rows in bold.", "",
             "**Round 1** (grid):", ""]
    hdr = [*r1["axes"], *(lab for _, lab in COLS)]
    lines += ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for i, r in enumerate(r1["rows"]):
        cells = [_v(r[k], k) for k in r1["axes"]] + [_v(r[c], c) for c, _ in COLS]
        if i == r1["chosen"]:
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    base = ", ".join(f"{k}={_v(v, k)}" for k, v in r2["base"].items())
    lines += ["", f"**Round 2** (one option at a time around round 1's choice, {base}):", "",
              "| option | value | " + " | ".join(lab for _, lab in COLS) + " |",
              "|" + "---|" * (2 + len(COLS))]
    choice = data["choice"]
    for r in r2["rows"]:
        k = r["axis"]
        cells = [k, _v(r[k], k)] + [_v(r[c], c) for c, _ in COLS]
        is_base = k in r2["base"] and r[k] == r2["base"][k] or \
            k not in r2["base"] and r[k] == FORMER[k]
        if choice.get(k, FORMER.get(k)) == r[k] and not is_base:
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    if data.get("combined"):
        c = data["combined"]
        taken = ", ".join(f"{k}={_v(v, k)}" for k, v in r2.get("alternatives_taken", {}).items())
        vals = ", ".join(f"{lab} {_v(c[col], col)}" for col, lab in COLS)
        lines += ["", f"Round 2's alternatives taken ({taken}) together: {vals}."]
    new = {k: v for k, v in choice.items() if FORMER.get(k) != v}
    lines += ["", "New default (changed from the former): " + ", ".join(
        f"`{k}` {_v(FORMER[k], k)} -> {_v(v, k)}" for k, v in new.items()) + "."]
    t = data.get("timing")
    if t:
        lines += ["", f"Per-frame cost, former vs new default, timed frame by frame "
                  f"alternately in one process ({', '.join(t['flights'])}, {t['frames']} "
                  f"frames x {t['rounds']} rounds, {t['threads']} threads, wall clock, load "
                  f"average {t['machine']['loadavg_1m']:.1f}, commit {t['machine']['commit']}):"
                  f" median {t['median_ms']['former']:.1f} -> {t['median_ms']['new']:.1f} "
                  f"ms/frame (x{t['ratio']:.2f})."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="store_true", help="run the sweep rounds (bench sweep)")
    p.add_argument("--time", action="store_true", help="time former vs new default")
    p.add_argument("--json", type=Path, help="store (with --run / --time) here")
    p.add_argument("--from-json", type=Path, help="read a stored --json")
    p.add_argument("--doc", type=Path, help="write the 'rlof-sweep' block of this doc")
    a = p.parse_args(argv)
    data: dict[str, Any] = {}
    src = a.from_json or (a.json if a.json and a.json.exists() and not a.run else None)
    if src:
        data = json.loads(src.read_text())
    if a.run:
        data = {**run_rounds(), **({"timing": data["timing"]} if "timing" in data else {})}
    if a.time:
        data["timing"] = time_defaults(data["choice"])
    if a.json and (a.run or a.time):
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(data, indent=1, default=str) + "\n")
        print(f"wrote {a.json}")
    text = render(data)
    if a.doc:
        sys.path.insert(0, str(ROOT))
        from bench.report.snippet import replace_block

        replace_block(a.doc, "rlof-sweep", text)
        print(f"wrote block 'rlof-sweep' of {a.doc}")
    else:
        print(text)


if __name__ == "__main__":
    main()
