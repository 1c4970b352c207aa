"""``bench twin REAL_LOG OUT``: a synthetic twin of a real log (bench.synth.twin)."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "twin", help="render a synthetic twin of a real log (its trajectory, camera, floor)",
        description="Fly the real log's ground-truth trajectory (attitude included) under a "
        "synthetic camera with its calibration, distortion, mounting, image size and frame "
        "clock, its exposure (from motion blur), brightness, noise and vignetting estimated "
        "from its frames, over a floor mosaicked from its own frames through its poses and "
        "calibration, with its stated IMU and range specs. Writes OUT/floor_mosaic.png "
        "(+ .json), OUT/trajectory.tum, OUT/twin.json (estimates, frame matching, fidelity) "
        "and the twin log OUT/<name>_twin; run both with `bench run --suite`.")
    p.add_argument("real_log", type=Path, metavar="REAL_LOG", help="a log folder with frames "
                   "and ground truth (e.g. from `bench import`)")
    p.add_argument("out", type=Path, metavar="OUT", help="output folder (outside the repo "
                   "for a real recording: the mosaic is made of its frames)")
    p.add_argument("--texel-mm", type=float, default=1.0, help="mosaic texel size (mm)")
    p.add_argument("--frame-step", type=int, default=4, help="use every n-th frame in the "
                   "mosaic")
    p.add_argument("--uniform-frames", action="store_true", help="keep every frame of the "
                   "twin's uniform clock (default: only those the real camera delivered)")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    import sys

    from bench.errors import BenchError
    from bench.synth.twin import build_twin

    if args.texel_mm <= 0 or args.frame_step < 1:
        raise BenchError("--texel-mm must be > 0 and --frame-step >= 1")
    path = build_twin(args.real_log, args.out, texel_m=args.texel_mm / 1e3,
                      frame_step=args.frame_step, keep_gaps=not args.uniform_frames)
    doc = json.loads((args.out / "twin.json").read_text())
    est, fid = doc["camera_estimates"], doc["fidelity"]
    print(f"twin of {args.real_log}: {path}\n  exposure {est['exposure']['exposure_s'] * 1e3:.2f}"
          f" ms (from blur), brightness {est['brightness_dn_median']:.1f}, noise "
          f"{est['noise_sigma_dn']:.2f} grey levels; twin vs real frames: correlation "
          f"{fid['ncc_median']:.2f}, sharpness ratio {fid['sharpness_twin_over_real_median']:.2f}"
          f", noise {fid['noise_sigma_dn_twin']:.2f} vs {fid['noise_sigma_dn_real']:.2f}",
          file=sys.stderr)
    return 0
