"""Lens distortion before/after: docs/importers.md's ``distortion`` block, from a stored JSON.

Generated flights through a strong barrel lens (k1 = -0.3) and the same flights through
a pinhole lens, measured four ways per method:

* ``pinhole``: the pinhole flight (the reference);
* ``ignored``: the barrel flight with the method told the lens is a pinhole (what the
  methods did before they read the distortion; the back-end still undistorts per-feature
  data where a method gives them), through a wrapper class that zeroes the distortion the
  method sees (:func:`lens_ignored`);
* ``in-method``: the barrel flight as recorded, the methods undistorting (the default);
* ``--undistort``: the barrel flight re-imported with ``bench import log --undistort``.

::

    flock /tmp/s/cpu.lock python scripts/distortion_table.py --json docs/data/distortion.json
    python scripts/distortion_table.py --from-json docs/data/distortion.json --doc docs/importers.md

``tests/test_import_distortion.py`` (slow tier) runs :func:`measure` on a small floor and
checks the directions.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Any

import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("orb_lk", "fpc")
SEEDS = (1, 2)
LENSES = ("pinhole", "ignored", "in-method", "undistort")
LABELS = {"pinhole": "pinhole lens", "ignored": "k1 = -0.3, ignored by the method",
          "in-method": "k1 = -0.3, undistorted in the method",
          "undistort": "k1 = -0.3, `--undistort` at import"}
FLIGHT = {"trajectory": "line2d", "speed_mps": 0.8, "duration_s": 2.0, "width": 240,
          "height": 160, "f_px": 150.0, "k1": -0.3, "scene": "mat_eval"}


def lens_ignored(cls: type) -> type:
    """``cls`` whose estimator sees the log's camera without distortion (the former
    behaviour); named ``<name>_lens_ignored``."""

    class LensIgnored(cls):
        name = f"{cls.name}_lens_ignored"
        description = f"{cls.name}, told the lens is a pinhole"

        def reset(self, calib):
            super().reset(dataclasses.replace(calib, distortion=(0.0,) * 5))

    return LensIgnored


def _wrapped(name: str) -> type:
    from bench.registry import resolve

    return lens_ignored(resolve([name])[0].load())


OrbLkLensIgnored = _wrapped("orb_lk")
FpcLensIgnored = _wrapped("fpc")


def _flight(root: Path, k1: float, seed: int, name: str) -> Path:
    from bench.synth.generate import FlightSpec, generate_log
    from bench.synth.motion import MotionParams
    from bench.synth.render import CameraParams

    f = FLIGHT
    cam = CameraParams(width=f["width"], height=f["height"], fx=f["f_px"], fy=f["f_px"],
                       cx=f["width"] / 2, cy=f["height"] / 2, k1=k1, k2=0.0)
    spec = FlightSpec(name=name, motion=MotionParams(f["trajectory"], f["speed_mps"],
                                                     f["duration_s"], hover_s=0.1,
                                                     ramp_s=0.3),
                      scene=f["scene"], camera=cam, seed=seed)
    return generate_log(spec, root / name)


def measure(work: Path) -> dict[str, Any]:
    """Generate, import and run everything under ``work``; the table's numbers."""
    from bench.cli import main

    logs, barrel = work / "logs", work / "barrel"
    for seed in SEEDS:
        _flight(logs, 0.0, seed, f"pinhole{seed}")
        src = _flight(barrel, -0.3, seed, f"in-method{seed}")
        if main(["import", "log", str(src), str(logs / f"undistort{seed}"), "--undistort",
                 "--name", f"undistort{seed}", "--no-progress", "--force"]) != 0:
            raise SystemExit("bench import log --undistort failed")
        link = logs / f"in-method{seed}"
        if not link.exists():
            link.symlink_to(src, target_is_directory=True)
    common = ["--no-progress", "--no-report", "--warmup", "0"]
    ignored = ",".join(f"scripts.distortion_table:{c}"
                       for c in ("OrbLkLensIgnored", "FpcLensIgnored"))
    for args in (["--methods", ",".join(METHODS), "--suite", str(logs), "--out",
                  str(work / "run")],
                 ["--methods", ignored, "--suite", str(barrel), "--out",
                  str(work / "run_ignored")]):
        if main(["run", *args, *common]) not in (0,):
            raise SystemExit(f"bench run {' '.join(args)} failed")
    res = pd.concat([pd.read_csv(work / "run" / "results.csv"),
                     pd.read_csv(work / "run_ignored" / "results.csv")])
    res = res[res["status"] == "ok"]
    res["lens"] = res["log"].str.rstrip("0123456789")
    ign = res["method"].str.endswith("_lens_ignored")
    res.loc[ign, "lens"] = "ignored"
    res["method"] = res["method"].str.replace("_lens_ignored", "", regex=False)
    cols = ["vel_rmse_mps", "meas_vel_rmse_mps", "nees_mean"]
    tab = res.groupby(["method", "lens"])[cols].mean()
    n = res.groupby(["method", "lens"]).size()
    rows = {m: {lens: {**{c: float(tab.loc[(m, lens), c]) for c in cols},
                       "n_logs": int(n.loc[(m, lens)])}
                for lens in LENSES if (m, lens) in tab.index} for m in METHODS}
    from bench.machine import cpu_model, git_commit

    return {"flight": FLIGHT, "seeds": list(SEEDS), "rows": rows,
            "machine": {"commit": git_commit(), "cpu": cpu_model(),
                        "date": time.strftime("%Y-%m-%d", time.gmtime())}}


def render(data: dict[str, Any]) -> str:
    f, m = data["flight"], data["machine"]
    lines = [f"Generated by `python scripts/distortion_table.py --from-json "
             f"docs/data/distortion.json --doc docs/importers.md` from a measurement at commit "
             f"{m['commit']} ({m['date']}). Flights: {f['trajectory']} {f['speed_mps']} m/s, "
             f"{f['duration_s']} s, {f['width']}x{f['height']}, f {f['f_px']:g} px, scene "
             f"{f['scene']}, seeds {', '.join(map(str, data['seeds']))}; cells: fused velocity "
             "RMSE (m/s), mean over the flights; in brackets the raw camera measurement's "
             "velocity RMSE before fusion (m/s) and the filter's mean 9-state NEES (9 for a "
             "consistent filter).", ""]
    lines += ["| method | " + " | ".join(LABELS[k] for k in LENSES) + " |",
              "|---|" + "---|" * len(LENSES)]
    for meth, by in data["rows"].items():
        cells = [f"{by[k]['vel_rmse_mps']:.4f} ({by[k]['meas_vel_rmse_mps']:.3f}; "
                 f"{by[k]['nees_mean']:.1f})" if k in by else "-" for k in LENSES]
        lines.append(f"| {meth} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=ROOT / "reports" / "distortion",
                   help="flights and runs (default: reports/distortion)")
    p.add_argument("--json", type=Path, help="store the measurement here")
    p.add_argument("--from-json", type=Path, help="render a stored --json; measure nothing")
    p.add_argument("--doc", type=Path, help="write the 'distortion' block of this doc")
    a = p.parse_args(argv)
    from bench.report.snippet import stored_block

    stored_block("distortion", render, from_json=a.from_json, measure=lambda: measure(a.work),
                 json_out=a.json, doc=a.doc)


if __name__ == "__main__":
    if str(ROOT) not in sys.path:  # `scripts.distortion_table` for the runner's import
        sys.path.insert(0, str(ROOT))
    os.chdir(ROOT)
    main()
