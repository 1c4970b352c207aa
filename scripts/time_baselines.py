"""Per-frame cost of the classical baselines, stage by stage, against the bare library calls.

For each resolution a pair of real-photo frames (scikit-image's gravel, tiled, one
exactly Fourier-shifted by a fractional amount) is processed alternately (a, b, a, ...)
so every timed call does real work. Reported: median and IQR of ``process()`` and of
each bare stage (the OpenCV / SciPy / NumPy calls the method wraps, written out
inline), and the wrapper's overhead relative to the sum of the stage medians. Also the
forward-transform candidates (numpy.fft, scipy.fft, cv2.dft). One thread everywhere.

    OMP_NUM_THREADS=1 python scripts/time_baselines.py [--repeats 200] [--sizes 640x400 1280x800]
        [--methods orb_lk fpc shitomasi_lk px4flow dis rlof] [--timer wall|process]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import scipy.fft as sfft
from scipy.ndimage import fourier_shift
from skimage import data

from bench.calib import CameraCalib
from bench.estimator import Frame, ImuBatch, VelocityEstimator
from methods.dis import DisEstimator, robust_inliers
from methods.dis.estimator import PRESETS
from methods.fpc import PhaseCorrelationEstimator, phasecorr
from methods.orb_lk import OrbLkEstimator
from methods.px4flow import Px4FlowEstimator, match_blocks
from methods.px4flow.blockmatch import lattice
from methods.rlof import RlofEstimator
from methods.rlof.estimator import rlof_parameters
from methods.shitomasi_lk import ShiTomasiLkEstimator


def frames(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Two ``(H, W)`` uint8 frames, the second shifted by (du, dv) = (-1.3, 0.4) px."""
    base = np.tile(data.gravel(), (height // 512 + 2, width // 512 + 2)).astype(np.float64)
    base = base[: height + 128, : width + 128]
    moved = np.fft.ifft2(fourier_shift(np.fft.fft2(base), (0.4, -1.3))).real
    crop = (slice(64, 64 + height), slice(64, 64 + width))
    a = base[crop].astype(np.uint8)
    b = np.clip(np.rint(moved[crop]), 0, 255).astype(np.uint8)
    return a, b


#: The clock of :func:`interleaved`: wall time by default; ``--timer process`` takes the
#: process's CPU time, which a heavily loaded machine perturbs far less (one thread).
CLOCK: list[Callable[[], float]] = [time.perf_counter]


def interleaved(timers: dict[str, Callable[[int], object]], repeats: int,
                warmup: int = 10) -> dict[str, tuple[float, float, float]]:
    """Median, IQR and minimum in ms of each timer, run in turn within every repeat.

    Interleaving exposes all timers to the same machine load, so their ratios (the
    wrapper overhead) are meaningful on a shared machine. ``i`` alternates the pair.
    """
    clock = CLOCK[0]
    t = np.empty((len(timers), repeats))
    for i in range(-warmup, repeats):
        for j, fn in enumerate(timers.values()):
            t0 = clock()
            fn(i)
            if i >= 0:
                t[j, i] = clock() - t0
    q1, med, q3 = np.percentile(t * 1e3, [25, 50, 75], axis=1)
    lo = t.min(axis=1) * 1e3
    return {k: (float(med[j]), float(q3[j] - q1[j]), float(lo[j])) for j, k in enumerate(timers)}


def process_timer(est: VelocityEstimator, pair: tuple[np.ndarray, np.ndarray]):
    h, w = pair[0].shape
    est.reset(CameraCalib(width=w, height=h, fx=w * 0.82, fy=w * 0.82, cx=w / 2, cy=h / 2))
    fr = [Frame(index=k, t_ns=k, image=pair[k], imu=ImuBatch.empty(), dt_s=0.01)
          for k in (0, 1)]
    est.process(fr[0])
    return lambda i: est.process(fr[(i + 1) % 2])


def orb_lk_stages(pair, conf) -> dict[str, Callable[[int], object]]:
    c = conf
    orb = cv2.ORB_create(nfeatures=c["n_features"], scaleFactor=c["scale_factor"],
                         nlevels=c["n_levels"], fastThreshold=c["fast_threshold"])
    lk = {"winSize": (c["lk_window"], c["lk_window"]), "maxLevel": c["lk_levels"],
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, c["lk_max_iter"],
                       c["lk_eps"]), "minEigThreshold": c["lk_min_eig"]}
    p0 = [cv2.KeyPoint_convert(orb.detect(im, None)).reshape(-1, 1, 2) for im in pair]
    res = [cv2.calcOpticalFlowPyrLK(pair[k], pair[1 - k], p0[k], None, **lk) for k in (0, 1)]

    def aggregate(i: int) -> np.ndarray:
        p1, st, _ = res[i % 2]
        ok = st.ravel() == 1
        return (p1[ok, 0] - p0[i % 2][ok, 0]).mean(axis=0)

    return {
        "detect": lambda i: cv2.KeyPoint_convert(orb.detect(pair[i % 2], None)),
        "track": lambda i: cv2.calcOpticalFlowPyrLK(pair[i % 2], pair[1 - i % 2],
                                                    p0[i % 2], None, **lk),
        "aggregate": aggregate,
    }


def fpc_stages(pair, conf) -> dict[str, Callable[[int], object]]:
    # the same central crop as the estimator (downscale not timed here: keep it 1)
    h0, w0 = pair[0].shape
    h, w = int(h0 * conf["crop"]), int(w0 * conf["crop"])
    y0, x0 = (h0 - h) // 2, (w0 - w) // 2
    pair = [im[y0:y0 + h, x0:x0 + w] for im in pair]
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    wsum = float(win.sum(dtype=np.float64))

    def window(i: int) -> np.ndarray:
        f = pair[i % 2].astype(np.float32) * win
        return cv2.scaleAdd(win, -float(f.sum(dtype=np.float64)) / wsum, f)

    fw = [window(k) for k in (0, 1)]
    F = [sfft.rfft2(x, workers=1) for x in fw]

    def cross(i: int) -> np.ndarray:
        R = F[i % 2] * np.conj(F[1 - i % 2])
        R /= np.abs(R) + np.finfo(np.float32).tiny
        return R

    R = cross(0)
    r = sfft.irfft2(R, s=(h, w), workers=1)
    return {
        "window": window,
        "fft": lambda i: sfft.rfft2(fw[i % 2], workers=1),
        "cross-power": cross,
        "ifft": lambda i: sfft.irfft2(R, s=(h, w), workers=1),
        "peak": lambda i: phasecorr.find_peak(r),
    }


def _lk(c) -> dict:
    return {"winSize": (c["lk_window"], c["lk_window"]), "maxLevel": c["lk_levels"],
            "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, c["lk_max_iter"],
                         c["lk_eps"]), "minEigThreshold": c["lk_min_eig"]}


def _aggregate(p0, res):
    def aggregate(i: int) -> np.ndarray:
        p1, st = res[i % 2][0], res[i % 2][1]
        ok = st.ravel() == 1
        return (p1.reshape(-1, 2)[ok] - p0[i % 2].reshape(-1, 2)[ok]).mean(axis=0)
    return aggregate


def shitomasi_lk_stages(pair, conf) -> dict[str, Callable[[int], object]]:
    c = conf
    lk = _lk(c)

    def detect(i: int) -> np.ndarray:
        return cv2.goodFeaturesToTrack(pair[i % 2], c["n_features"], c["quality_level"],
                                       c["min_distance"], blockSize=c["block_size"])

    p0 = [detect(k) for k in (0, 1)]
    res = [cv2.calcOpticalFlowPyrLK(pair[k], pair[1 - k], p0[k], None, **lk) for k in (0, 1)]
    return {
        "detect": detect,
        "track": lambda i: cv2.calcOpticalFlowPyrLK(pair[i % 2], pair[1 - i % 2],
                                                    p0[i % 2], None, **lk),
        "aggregate": _aggregate(p0, res),
    }


def rlof_stages(pair, conf) -> dict[str, Callable[[int], object]]:
    c = conf
    orb = cv2.ORB_create(nfeatures=c["n_features"], scaleFactor=c["scale_factor"],
                         nlevels=c["n_levels"], fastThreshold=c["fast_threshold"])
    param = rlof_parameters(c)
    fb = float(c["fb_threshold_px"])
    # (1, N, 2): the layout the binding reads correctly (methods/rlof)
    p0 = [cv2.KeyPoint_convert(orb.detect(im, None)).reshape(1, -1, 2) for im in pair]

    def track(i: int):
        return cv2.optflow.calcOpticalFlowSparseRLOF(pair[i % 2], pair[1 - i % 2], p0[i % 2],
                                                     None, rlofParam=param,
                                                     forwardBackwardThreshold=fb)

    res = [track(k) for k in (0, 1)]
    return {
        "detect": lambda i: cv2.KeyPoint_convert(orb.detect(pair[i % 2], None)),
        "track": track,
        "aggregate": _aggregate(p0, res),
    }


def dis_stages(pair, conf) -> dict[str, Callable[[int], object]]:
    c = conf
    dis = cv2.DISOpticalFlow_create(PRESETS[c["preset"]])
    if c["finest_scale"] >= 0:
        dis.setFinestScale(c["finest_scale"])
    if c["variational_iters"] >= 0:
        dis.setVariationalRefinementIterations(c["variational_iters"])
    h, w = pair[0].shape
    ch, cw = int(h * c["crop"]), int(w * c["crop"])
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    rows, cols = slice(y0, y0 + ch, c["stride"]), slice(x0, x0 + cw, c["stride"])
    flows = [dis.calc(pair[k], pair[1 - k], None) for k in (0, 1)]

    def reduce(i: int) -> np.ndarray:
        f = flows[i % 2][rows, cols].reshape(-1, 2).astype(np.float64)
        return f[robust_inliers(f, c["outlier_k"])].mean(axis=0)

    return {"flow": lambda i: dis.calc(pair[i % 2], pair[1 - i % 2], None), "reduce": reduce}


def px4flow_stages(pair, conf) -> dict[str, Callable[[int], object]]:
    c = conf
    s = c["downscale"]
    h, w = pair[0].shape[0] // s, pair[0].shape[1] // s

    def binned(i: int) -> np.ndarray:
        return cv2.resize(pair[i % 2][:h * s, :w * s], (w, h), interpolation=cv2.INTER_AREA)

    small = [binned(k) for k in (0, 1)]
    origins = lattice(small[0].shape, c["grid"], c["block_px"], c["spacing_px"])
    off = np.zeros_like(origins)
    return {
        "bin": binned,
        "match": lambda i: match_blocks(small[i % 2], small[1 - i % 2], origins, off,
                                        block_px=c["block_px"], search_px=c["search_px"],
                                        subpixel=c["subpixel"], min_texture=c["min_texture"],
                                        max_sad=c["max_sad"]),
    }


#: name -> (estimators timed, their bare stages)
TIMED: dict[str, tuple[Callable[[], list[VelocityEstimator]], Callable]] = {
    "orb_lk": (lambda: [OrbLkEstimator()], orb_lk_stages),
    "fpc": (lambda: [PhaseCorrelationEstimator(), PhaseCorrelationEstimator({"crop": 1.0})],
            fpc_stages),
    "shitomasi_lk": (lambda: [ShiTomasiLkEstimator()], shitomasi_lk_stages),
    "px4flow": (lambda: [Px4FlowEstimator()], px4flow_stages),
    "dis": (lambda: [DisEstimator()], dis_stages),
    "rlof": (lambda: [RlofEstimator()], rlof_stages),
}


def fft_candidates(pair) -> dict[str, Callable[[int], object]]:
    f = pair[0].astype(np.float32)
    return {"numpy.fft.rfft2": lambda i: np.fft.rfft2(f),
            "scipy.fft.rfft2 (float32)": lambda i: sfft.rfft2(f, workers=1),
            "cv2.dft (CCS packed)": lambda i: cv2.dft(f),
            "cv2.dft (complex out)": lambda i: cv2.dft(f, flags=cv2.DFT_COMPLEX_OUTPUT)}


def report(title: str, proc: tuple[float, float, float],
           stages: dict[str, tuple[float, float, float]]) -> dict:
    """Print one method's table; overhead = process() / sum of its bare stages - 1.
    Returns the row for ``--json``."""
    total = sum(m for m, _, _ in stages.values())
    total_min = sum(m for _, _, m in stages.values())
    print(f"  {title}: process() median {proc[0]:.3f} ms (IQR {proc[1]:.3f}, min {proc[2]:.3f})")
    for k, (m, iqr, lo) in stages.items():
        print(f"    {k:<12} {m:8.3f} ms (IQR {iqr:.3f}, min {lo:.3f})")
    print(f"    {'sum':<12} {total:8.3f} ms (min {total_min:.3f})   wrapper overhead: "
          f"{100 * (proc[0] / total - 1):+.1f} % on medians, "
          f"{100 * (proc[2] / total_min - 1):+.1f} % on minima")
    return {"method": title, "stages_ms": {k: m for k, (m, _, _) in stages.items()},
            "sum_ms": total, "process_ms": proc[0], "overhead_median": proc[0] / total - 1,
            "overhead_min": proc[2] / total_min - 1}


def render(data: dict) -> str:
    """The overhead table of a ``--json`` file (docs/baselines.md, block
    ``baseline-overhead``)."""
    lines = [f"Measured {data['date']} at {data['commit']} on {data['cpu']} by `python "
             f"scripts/time_baselines.py {data['args']} --json {data['json']} --doc "
             "docs/baselines.md` (re-render: `--from-json`); "
             f"{data['timer']} time, cv2 on 1 thread, {data['repeats']} interleaved repeats, "
             f"load average {data['load']:.1f} at the end. Median ms.", "",
             "| method | size | stages (bare calls) | sum | `process()` | overhead "
             "(medians / minima) |", "|---|---|---|---|---|---|"]
    for r in data["rows"]:
        st = ", ".join(f"{k} {v:.2f}" for k, v in r["stages_ms"].items())
        lines.append(f"| `{r['method']}` | {r['size']} | {st} | {r['sum_ms']:.2f} | "
                     f"{r['process_ms']:.2f} | {100 * r['overhead_median']:+.1f} % / "
                     f"{100 * r['overhead_min']:+.1f} % |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--sizes", nargs="+", default=["640x400", "1280x800"])
    ap.add_argument("--methods", nargs="+", default=list(TIMED), choices=list(TIMED))
    ap.add_argument("--timer", choices=("wall", "process"), default="wall",
                    help="wall: perf_counter; process: CPU time (for a loaded machine)")
    ap.add_argument("--json", type=Path, default=None, help="store the measured table here")
    ap.add_argument("--from-json", type=Path, default=None, help="re-render a stored table")
    ap.add_argument("--doc", type=Path, default=None,
                    help="write the table into this doc's block baseline-overhead")
    args = ap.parse_args(argv)
    if args.from_json is not None:
        return _write_doc(json.loads(args.from_json.read_text()), args.doc)
    rows: list[dict] = []
    if args.timer == "process":
        CLOCK[0] = time.process_time
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__}, NumPy {np.__version__}, threads: cv2=1, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"repeats={args.repeats}, timer={args.timer}")
    for size in args.sizes:
        w, h = (int(x) for x in size.split("x"))
        pair = frames(w, h)
        print(f"{w}x{h}")
        for name in args.methods:
            make, stages = TIMED[name]
            for est in make():
                res = interleaved({"process": process_timer(est, pair),
                                   **stages(pair, est.conf)}, args.repeats)
                diff = {k: v for k, v in est.conf.items() if est.default_conf[k] != v}
                row = report(f"{est.name}{diff or ''}", res.pop("process"), res)
                rows.append({**row, "size": size})
        if "fpc" in args.methods:
            print("  forward FFT candidates:")
            for k, (m, iqr, lo) in interleaved(fft_candidates(pair), args.repeats).items():
                print(f"    {k:<26} {m:8.3f} ms (IQR {iqr:.3f}, min {lo:.3f})")
    if args.json is None:
        return 0
    from bench.machine import cpu_model, git_commit

    argv_s = " ".join(f"--{k} {' '.join(v) if isinstance(v, list) else v}" for k, v in (
        ("sizes", args.sizes), ("repeats", args.repeats), ("timer", args.timer),
        ("methods", args.methods)))
    data = {"date": time.strftime("%Y-%m-%d", time.gmtime()), "commit": git_commit(),
            "cpu": cpu_model(), "timer": args.timer, "repeats": args.repeats,
            "load": os.getloadavg()[0], "args": argv_s, "json": str(args.json), "rows": rows}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(data, indent=1) + "\n")
    return _write_doc(data, args.doc)


def _write_doc(data: dict, doc: Path | None) -> int:
    text = render(data)
    if doc is None:
        print(text)
        return 0
    from bench.report.snippet import replace_block

    replace_block(doc, "baseline-overhead", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
