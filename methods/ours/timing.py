"""Per-frame time of ``ours`` against ``orb_lk`` on the same frames, and ours' trace.

Both estimators see every frame of the log in one run, interleaved (the order
alternates per frame so neither always runs on a warm cache); each ``process`` call is
timed with ``perf_counter``. Reported: medians over frames, the ratio, the rate, ours'
stage breakdown (detect, patches, score, select, track; from the same calls)
and, per frame, candidates / kept / tracked / tau (the thesis's fig. 25 and 27).

    python -m methods.ours.timing LOG [--frames N] [--csv trace.csv] [--png trace.png]
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import cv2
import numpy as np

from bench.estimator import VelocityEstimator
from bench.logio import open_log
from bench.registry import resolve
from bench.tracking import stage_summary
from methods.ours.estimator import CnnPrunedOrbEstimator


def interleaved_times(flight, ours: CnnPrunedOrbEstimator, base: VelocityEstimator,
                      n_frames: int | None = None):
    """``(t_ours_s, t_base_s, measurements_ours)`` per frame, first frame excluded."""
    ours.reset(flight.calib.camera)
    base.reset(flight.calib.camera)
    t_o, t_b, ms = [], [], []
    for frame in flight.iter_frames(stop=n_frames):
        order = (ours, base) if frame.index % 2 else (base, ours)
        for est in order:
            t0 = time.perf_counter()
            m = est.process(frame)
            dt = time.perf_counter() - t0
            if frame.index > 0:
                (t_o if est is ours else t_b).append(dt)
            if est is ours:
                ms.append(m)
    return np.array(t_o), np.array(t_b), ms


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m methods.ours.timing", description=__doc__)
    p.add_argument("log", type=Path)
    p.add_argument("--frames", type=int, default=None, help="first N frames only")
    p.add_argument("--csv", type=Path, default=None, help="per-frame trace of ours")
    p.add_argument("--png", type=Path, default=None, help="plot of counts and tau")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="ours parameters, e.g. threads=1 backend=onnx")
    p.add_argument("--base-set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="orb_lk parameters, e.g. n_features=500")
    args = p.parse_args(argv)
    import yaml

    def parse(items: list[str]) -> dict:
        return {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in items)}

    flight = open_log(args.log)
    base_cls = resolve(["orb_lk"])[0].load()  # through the registry, as a run does
    ours, base = CnnPrunedOrbEstimator(parse(args.set)), base_cls(parse(args.base_set))
    t_o, t_b, ms = interleaved_times(flight, ours, base, args.frames)
    mo, mb = np.median(t_o) * 1e3, np.median(t_b) * 1e3
    print(f"{flight.name}: {len(t_o)} frames {flight.calib.camera.width}x"
          f"{flight.calib.camera.height}, backend {ours._scorer.backend}, "
          f"cv2 threads {cv2.getNumThreads()}, orb_lk n_features {base.conf['n_features']}")
    print(f"per-frame median: ours {mo:.2f} ms ({1e3 / mo:.0f} Hz), orb_lk {mb:.2f} ms "
          f"({1e3 / mb:.0f} Hz), ratio {mo / mb:.2f}x; p90 ours "
          f"{np.percentile(t_o, 90) * 1e3:.2f} ms, orb_lk {np.percentile(t_b, 90) * 1e3:.2f} ms")
    stages = stage_summary(ms)
    print("ours stages (median ms): " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
    rows = [(i, m.t_ns, m.n_detected, m.n_selected, m.n_tracked, m.diagnostics["tau"])
            for i, m in enumerate(ms) if i > 0]
    arr = np.array(rows, float)
    print(f"candidates {arr[:, 2].mean():.0f}, kept {arr[:, 3].mean():.0f} "
          f"(min {arr[:, 3].min():.0f}, max {arr[:, 3].max():.0f}), tracked "
          f"{arr[:, 4].mean():.0f}; tau mean {arr[:, 5].mean():.3f} "
          f"[{arr[:, 5].min():.3f}, {arr[:, 5].max():.3f}]")
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "t_ns", "n_detected", "n_selected", "n_tracked", "tau"])
            w.writerows(rows)
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = (arr[:, 1] - arr[0, 1]) * 1e-9
        fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(7, 4.5))
        a1.plot(t, arr[:, 2], label="ORB candidates")
        a1.plot(t, arr[:, 3], label="kept (s > tau)")
        a1.axhline(ours.conf["n_target"], ls="--", c="k", lw=0.8, label="N_target")
        a1.set_ylabel("features")
        a1.legend(fontsize=8)
        a2.plot(t, arr[:, 5], c="C3")
        a2.set_ylim(0.45, 0.85)
        a2.set_ylabel("tau")
        a2.set_xlabel("time (s)")
        a1.set_title(f"ours on {flight.name}")
        fig.tight_layout()
        fig.savefig(args.png, dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
