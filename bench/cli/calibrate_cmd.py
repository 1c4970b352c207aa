"""``bench calibrate LOG``: mounting, clock offset, intrinsics and lens from the log itself."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    from bench.calibrate import FIXABLE

    p = sub.add_parser(
        "calibrate", help="estimate a log's camera mounting, mocap time offset, focal "
        "length, principal point and radial distortion from its own images and mocap",
        description="Fits the tracked feature flow against the flow the mocap motion "
        "predicts over a flat floor and prints each estimate with its 1-sigma uncertainty "
        "and the fit residual (docs/real_flights.md).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("log", help="log folder")
    p.add_argument("--write", action="store_true", help="update the log: calib.json's "
                   "camera and the mocap-clock streams' stamps (old files kept beside, "
                   "*.before-calibrate)")
    p.add_argument("--crop", action="store_true", help="with --write: keep only the "
                   "longest run of frames whose clock the clock check finds consistent")
    p.add_argument("--fix", nargs="+", default=[], choices=sorted(FIXABLE),
                   help="hold these at calib.json's values (offset: 0)")
    p.add_argument("--max-offset-s", type=float, default=0.25,
                   help="half-width of the coarse time-offset search")
    p.add_argument("--floor-z", type=float, metavar="M", help="initial floor height (default: "
                   "the derived range's floor, else 0)")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame pair")
    p.add_argument("--max-features", type=int, default=64, help="features per frame pair")
    p.add_argument("--window", type=int, default=60, help="frames per clock-check window")
    p.add_argument("--json", metavar="PATH", help="also write the result as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from bench.calibrate import calibrate, format_result, write
    from bench.errors import BenchError

    if args.crop and not args.write:
        raise BenchError("--crop changes the log: give it with --write")
    for name in ("stride", "max_features", "window"):
        if getattr(args, name) < 1:
            raise BenchError(f"--{name.replace('_', '-')} must be >= 1")
    if not args.max_offset_s > 0:
        raise BenchError("--max-offset-s must be > 0")
    res = calibrate(args.log, max_offset_s=args.max_offset_s, fix=tuple(args.fix),
                    floor_z_m=args.floor_z, max_features=args.max_features,
                    stride=args.stride, window=args.window)
    print(format_result(res))
    if args.write:
        done = write(res, crop=args.crop)
        for line in done:
            print(f"  wrote: {line}")
        if any(line.startswith("frames.csv") for line in done):
            # The estimate above still saw the frames now left out: fit the kept ones.
            print("refit on the kept frames:")
            res = calibrate(args.log, max_offset_s=args.max_offset_s, fix=tuple(args.fix),
                            floor_z_m=None, max_features=args.max_features,
                            stride=args.stride, window=args.window)
            print(format_result(res))
            for line in write(res):
                print(f"  wrote: {line}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res.to_dict(), f, indent=2)
    return 0
