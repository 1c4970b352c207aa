"""``bench twin REAL_LOG OUT``: a synthetic twin of a real log (bench.synth.twin)."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "twin", help="render a synthetic twin of a real log (its trajectory, camera, floor)",
        description="Fly the real log's ground-truth trajectory (attitude included) under a "
        "synthetic camera with its calibration, distortion, mounting and rate, over a floor "
        "mosaicked from its own frames through its poses and calibration, with its stated "
        "IMU and range specs. Writes OUT/floor_mosaic.png (+ .json), OUT/trajectory.tum, "
        "OUT/twin.json and the twin log OUT/<name>_twin; run both with `bench run --suite`.")
    p.add_argument("real_log", type=Path, metavar="REAL_LOG", help="a log folder with frames "
                   "and ground truth (e.g. from `bench import`)")
    p.add_argument("out", type=Path, metavar="OUT", help="output folder (outside the repo "
                   "for a real recording: the mosaic is made of its frames)")
    p.add_argument("--texel-mm", type=float, default=2.0, help="mosaic texel size (mm)")
    p.add_argument("--frame-step", type=int, default=4, help="use every n-th frame in the "
                   "mosaic")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from bench.errors import BenchError
    from bench.synth.twin import build_twin

    if args.texel_mm <= 0 or args.frame_step < 1:
        raise BenchError("--texel-mm must be > 0 and --frame-step >= 1")
    path = build_twin(args.real_log, args.out, texel_m=args.texel_mm / 1e3,
                      frame_step=args.frame_step)
    print(f"twin of {args.real_log}: {path}", file=sys.stderr)
    return 0
