"""``bench evaluate GT EST``: metrics of any estimated trajectory file against ground truth."""

from __future__ import annotations

import json
import math

ALIGN_HELP = ("none: initial pose known (the thesis's setting, default); origin: first pose "
              "matched; posyaw: 4-DoF position + yaw (right for visual-inertial); se3; sim3")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="evaluate a trajectory file (TUM / EuRoC) against ground truth",
        description="Position RMSE (3-D, planar, per axis), planar velocity RMSE, drift per "
        "travelled metre, after the chosen alignment. Ground truth is interpolated to the "
        "estimate's timestamps (linear / slerp). Files: TUM text (seconds, qx qy qz qw), "
        "EuRoC CSV (ns, qw qx qy qz, optional velocity), or an ofbench log folder as GT.")
    p.add_argument("gt", help="ground truth: TUM .txt, EuRoC .csv or an ofbench log folder")
    p.add_argument("est", help="estimate: TUM .txt or EuRoC .csv")
    p.add_argument("--align", default="none",
                   choices=("none", "origin", "posyaw", "se3", "sim3"), help=ALIGN_HELP)
    p.add_argument("--max-gap", type=float, default=0.05, metavar="S",
                   help="drop estimate samples whose bracketing GT samples are farther "
                   "than S seconds (default 0.05)")
    p.add_argument("--gt-frame", default="world", choices=("world", "mocap"),
                   help="frame of the metrics for a log folder given as GT: world (default; "
                   "calib.json's mocap alignment applied) or mocap (groundtruth.csv as "
                   "stored). Files are always read as stored, wherever they lie")
    p.add_argument("--gt-format", default="auto", choices=("auto", "tum", "euroc"))
    p.add_argument("--est-format", default="auto", choices=("auto", "tum", "euroc"))
    p.add_argument("--derive-velocity", action="store_true",
                   help="differentiate positions (Savitzky-Golay) where a file has no velocity")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.errors import BenchError
    from bench.metrics import evaluate_trajectories
    from bench.trajio import describe_source, read_trajectory

    if not (args.max_gap > 0 and math.isfinite(args.max_gap)):
        raise BenchError(f"--max-gap must be a positive number of seconds, got {args.max_gap}")
    gt = read_trajectory(args.gt, args.gt_format, frame=args.gt_frame)
    est = read_trajectory(args.est, args.est_format)
    if args.derive_velocity:
        gt, est = _with_velocity(gt), _with_velocity(est)
    m = evaluate_trajectories(est, gt, align=args.align, max_gap_s=args.max_gap)
    m = {k: v for k, v in m.items() if not k.startswith(("nees", "meas_", "n_meas"))}
    source = describe_source(args.gt, args.gt_frame)
    if args.json:
        m = {**m, "gt_frame": args.gt_frame, "gt_source": source}
        print(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v)
                          for k, v in m.items()}, indent=2))
        return 0
    print(f"estimate {args.est} vs ground truth {args.gt}  (align: {m['align']})")
    print(f"  ground truth: {source}")
    for k, v in m.items():
        if k == "align":
            continue
        text = "n/a" if isinstance(v, float) and math.isnan(v) else (
            f"{int(v)}" if k == "n_samples" else f"{v:.6g}")
        print(f"  {k:<18} {text}")
    return 0


def _with_velocity(traj):
    from bench.logio import derive_velocity
    from bench.trajectory import Trajectory

    if traj.v_world_mps is not None or len(traj) < 3:
        return traj
    return Trajectory(traj.t_ns, traj.p_world_m, traj.q_world_body,
                      derive_velocity(traj.t_ns, traj.p_world_m))
