"""The IMU profiles under the shared back-end: docs/synthetic.md's ``imu-ab`` block.

Two fused comparisons, orb_lk and fpc, with the back-end at this checkout:

* the default suite with the ``datasheet`` IMU (the named suite) and the same suite with
  ``imu_profile: in_flight`` (a copy of its manifest named ``default``, so every log has
  the same seed and the same frames: only the IMU and calib.json's stated spec differ);
* EuRoC V1_01's recorded pose and recorded IMU under a synthetic camera (two 20 s
  windows), without and with the pre-flight gyro calibration (``imu_rest_s: 4``);
  skipped when ``../shared/data/euroc_v1_01`` is absent.

::

    python scripts/imu_ab.py --work /tmp/imu_ab --json docs/data/imu_ab.json   (runs)
    python scripts/imu_ab.py --from-json docs/data/imu_ab.json --doc docs/synthetic.md

The runs and the generated logs go under ``--work`` (about 15 minutes on 2 cores from
nothing; a re-run reuses what is stored).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
EUROC = ROOT.parent / "shared" / "data" / "euroc_v1_01"
METHODS = "orb_lk,fpc"
_LOGS_EUROC = ((40.0, "mat_eval"), (90.0, "grass"))
CASES = ("datasheet", "in_flight", "euroc_recorded", "euroc_recorded_rest4")


def _manifests(work: Path) -> dict[str, str]:
    """Write the manifests; ``{label: suite argument}``."""
    from bench.suites import _manifest_path

    out = {"datasheet": "default"}
    d = yaml.safe_load(_manifest_path("default").read_text())
    d["defaults"]["imu_profile"] = "in_flight"
    (work / "in_flight").mkdir(parents=True, exist_ok=True)
    p = work / "in_flight" / "default.yaml"  # stem 'default': the same seeds
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    out["in_flight"] = str(p)
    if EUROC.is_dir():
        for label, rest in (("euroc_recorded", None), ("euroc_recorded_rest4", 4.0)):
            logs = []
            for start, scene in _LOGS_EUROC:
                motion = {"replay": str(EUROC / "groundtruth_20hz.csv"), "format": "euroc",
                          "imu": str(EUROC / "imu0.csv"), "start_s": start,
                          "duration_s": 20.0}
                if rest is not None:
                    motion["imu_rest_s"] = rest
                logs.append({"name": f"euroc_{int(start)}s", "scene": scene,
                             "motion": motion})
            m = {"name": label, "description": "EuRoC V1_01 pose + recorded IMU, synthetic "
                 "camera", "defaults": {"imu_profile": "in_flight", "lighting": "normal",
                                        "phenomena": ["shadow", "flicker"],
                                        "flicker_depth": 0.05,
                                        "camera": {"width": 640, "height": 400, "fx": 525.0,
                                                   "fy": 525.0, "cx": 320.0, "cy": 200.0,
                                                   "rate_hz": 30.0}},
                 "logs": logs}
            p = work / f"{label}.yaml"
            p.write_text(yaml.safe_dump(m, sort_keys=False))
            out[label] = str(p)
    return out


def measure(work: Path) -> dict:
    from bench.results import ResultStore

    work.mkdir(parents=True, exist_ok=True)
    rows = []
    commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()
    for label, suite in _manifests(work).items():
        out = work / "runs" / label
        cmd = [str(ROOT / ".venv/bin/bench"), "run", "--methods", METHODS, "--suite", suite,
               "--out", str(out), "--no-progress", "--no-report"]
        rc = subprocess.run(cmd, cwd=ROOT, env=os.environ.copy()).returncode
        if rc not in (0, 3):
            raise SystemExit(f"{' '.join(cmd)}: exit {rc}")
        for r in ResultStore(out).all():
            if r.get("status") != "ok" or r.get("trial", 0) != 0:
                continue
            m = r["metrics"]
            rows.append({"case": label, "log": r["log"]["name"], "method": r["method"]["name"],
                         "pos_rmse_xy_mm": round(1e3 * m["pos_rmse_xy_m"], 1),
                         "vel_rmse_mmps": round(1e3 * m["vel_rmse_mps"], 1),
                         "meas_vel_rmse_mmps": round(1e3 * m["meas_vel_rmse_mps"], 1),
                         "nees_per_dof": round(m["nees_mean"] / 9, 2),
                         "nees_in95": round(m["nees_frac_in_95"], 2),
                         "cam_reject_frac": round(m["cam_reject_frac"], 3),
                         "fused_at": r["fused_by"]["git_commit"][:12]
                         if r.get("fused_by") else r["machine"]["git_commit"][:12]})
    rows.sort(key=lambda x: (x["case"], x["log"], x["method"]))
    return {"measured_at": commit, "methods": METHODS, "rows": rows}


def render(data: dict) -> str:
    commits = sorted({r["fused_at"] for r in data["rows"]})
    lines = ["Generated by `python scripts/imu_ab.py --from-json docs/data/imu_ab.json --doc "
             "docs/synthetic.md` from the runs of `python scripts/imu_ab.py --work DIR --json "
             f"docs/data/imu_ab.json` (fused at {', '.join(commits)}). `datasheet` / "
             "`in_flight`: the default suite's logs (the same frames) with either IMU profile; "
             "`euroc_recorded`: EuRoC V1_01's recorded pose and IMU under a synthetic camera, "
             "`_rest4` with the pre-flight gyro calibration. NEES / dof: mean over (p, v, "
             "attitude) / 9, with the fraction of frames in the 95 % band.", "",
             "| case | log | method | planar RMSE (mm) | vel. RMSE (mm/s) | raw vel. RMSE "
             "(mm/s) | NEES / dof (in 95 %) | rejected |", "|---|---|---|---|---|---|---|---|"]
    order = {c: i for i, c in enumerate(CASES)}
    for r in sorted(data["rows"], key=lambda x: (order.get(x["case"], 99), x["log"],
                                                 x["method"])):
        lines.append(f"| {r['case']} | {r['log']} | `{r['method']}` | {r['pos_rmse_xy_mm']:.0f} "
                     f"| {r['vel_rmse_mmps']:.0f} | {r['meas_vel_rmse_mmps']:.0f} | "
                     f"{r['nees_per_dof']:.2f} ({100 * r['nees_in95']:.0f} %) | "
                     f"{100 * r['cam_reject_frac']:.1f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, help="folder for manifests, logs' runs (measure)")
    ap.add_argument("--json", type=Path, help="store the measurement here")
    ap.add_argument("--from-json", type=Path, help="render a stored measurement (no runs)")
    ap.add_argument("--doc", type=Path, help="write the 'imu-ab' block of this doc")
    a = ap.parse_args(argv)
    if a.from_json is None and a.work is None:
        ap.error("give --work DIR (to measure) or --from-json FILE")
    sys.path.insert(0, str(ROOT))
    from bench.report.snippet import stored_block

    stored_block("imu-ab", render, from_json=a.from_json, measure=lambda: measure(a.work),
                 json_out=a.json, doc=a.doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
