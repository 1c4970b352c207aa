"""Measure the generator against its own truth: ``python -m bench.synth.selfcheck``.

Prints (markdown) the LK-vs-homography displacement errors with the camera effects off
and on, the IMU's dead-reckoning drift from the true state, the range residual, and the
generation speed at both resolutions. Everything is computed, nothing is hard-coded.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from bench.frames import GRAVITY_WORLD_MPS2
from bench.logio import FlightLog, open_log
from bench.synth.generate import T0_NS, FlightSpec, generate_log
from bench.synth.motion import Motion, MotionParams
from bench.synth.render import CameraParams, homography_img_ground

FULL = {"width": 1280, "height": 800, "fx": 1050.0, "fy": 1050.0, "cx": 640.0, "cy": 400.0}


def lk_errors(log: FlightLog, motion, *, max_corners: int = 200) -> np.ndarray:
    """|pyramidal LK displacement - H_{k+1} H_k^-1 prediction| (px), consecutive frames.

    Features: Shi-Tomasi corners, forward-backward check (0.5 px). With distortion the
    prediction undistorts, maps through the homography and distorts again.
    """
    cam = log.calib.camera
    K, dist = cam.K, np.asarray(cam.distortion)
    t = (log.frame_t_ns - T0_NS) * 1e-9
    R_wc = motion.rotation(t).as_matrix() @ cam.R_body_camera
    c = motion.kinematics(t)[0]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    errs = []
    prev = log.read_image(0)
    for k in range(len(t) - 1):
        nxt_img = log.read_image(k + 1)
        pts = cv2.goodFeaturesToTrack(prev, max_corners, 0.01, 6)
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, nxt_img, pts, None, winSize=(21, 21),
                                              maxLevel=3)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(nxt_img, prev, nxt, None, winSize=(21, 21),
                                                maxLevel=3)
        ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - pts, axis=2)[:, 0] < 0.5)
        P = pts[ok, 0].astype(np.float64)
        und = cv2.undistortPoints(P[:, None], K, dist, None, None, K, crit)[:, 0] \
            if dist.any() else P
        H = homography_img_ground(K, R_wc[k + 1], c[k + 1]) @ np.linalg.inv(
            homography_img_ground(K, R_wc[k], c[k]))
        q = H @ np.c_[und, np.ones(len(und))].T
        q = (q[:2] / q[2]).T
        if dist.any():
            xn = (q - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
            q = cv2.projectPoints(np.c_[xn, np.ones(len(xn))], np.zeros(3), np.zeros(3), K,
                                  dist)[0][:, 0]
        errs.append(np.linalg.norm(nxt[ok, 0] - q, axis=1))
        prev = nxt_img
    return np.concatenate(errs) if errs else np.zeros(0)


def imu_drift(log: FlightLog, motion, horizon_s: float, *, n_starts: int = 8) -> np.ndarray:
    """Position error (m) after ``horizon_s`` of dead reckoning with the log's (noisy) IMU,
    started from the true state of ``motion`` and compared with its true position."""
    ti, vals = log.imu.t_ns, log.imu.values
    dt = 1e-9 * float(np.median(np.diff(ti)))
    n = int(round(horizon_s / dt))
    out = []
    for i0 in np.linspace(100, len(ti) - n - 100, n_starts).astype(int):
        t0 = (ti[i0] - T0_NS) * 1e-9
        p, v, _ = (x[0] for x in motion.kinematics(np.array([t0])))
        R = motion.rotation(np.array([t0]))[0]
        for k in range(i0, i0 + n):
            R_n = R * Rotation.from_rotvec(0.5 * (vals[k, :3] + vals[k + 1, :3]) * dt)
            a0 = R.apply(vals[k, 3:]) + GRAVITY_WORLD_MPS2
            a1 = R_n.apply(vals[k + 1, 3:]) + GRAVITY_WORLD_MPS2
            p = p + v * dt + (2 * a0 + a1) / 6 * dt**2
            v = v + 0.5 * (a0 + a1) * dt
            R = R_n
        p_true = motion.kinematics(np.array([(ti[i0 + n] - T0_NS) * 1e-9]))[0][0]
        out.append(np.linalg.norm(p - p_true))
    return np.asarray(out)


def _spec(name: str, cam: CameraParams, kind: str, **kw) -> FlightSpec:
    motion = MotionParams(kind, kw.pop("speed", 0.5), kw.pop("duration", 3.0), hover_s=0.0,
                          ramp_s=0.5)
    return FlightSpec(name, motion, camera=cam, **kw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="seconds per test flight")
    ap.add_argument("--skip-full", action="store_true", help="skip the 1280x800 timing")
    ap.add_argument("--skip-lk", action="store_true", help="skip the LK table")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="synth_selfcheck_") as d:
        _run(args, Path(d))
    return 0


def _run(args: argparse.Namespace, tmp: Path) -> None:
    ideal = CameraParams(k1=0.0, k2=0.0, blur=False, noise=False, vignetting=False)
    rows = []
    if not args.skip_lk:
        print("| camera | light | trajectory | scene | LK median (px) | LK p90 (px) | tracks |")
        print("|---|---|---|---|---|---|---|")
    for cam_name, cam in (("ideal", ideal), ("all effects", CameraParams())) * (not args.skip_lk):
        for light in ("normal", "low"):
            if cam_name == "ideal" and light == "low":
                continue
            for kind, scene in (("line2d", "brick"), ("circle", "grass"),
                                ("spiral", "mat_eval"), ("line1d", "gravel")):
                spec = _spec("lk", cam, kind, scene=scene, lighting=light,
                             duration=args.duration, sensor_noise=False)
                log = open_log(generate_log(spec, tmp / "lk"))
                e = lk_errors(log, Motion(spec.motion))
                print(f"| {cam_name} | {light} | {kind} | {scene} | {np.median(e):.3f} | "
                      f"{np.percentile(e, 90):.3f} | {len(e)} |", flush=True)
    spec = _spec("imu", CameraParams(), "circle", speed=0.7, duration=max(args.duration, 6.0),
                 scene="mat_eval")
    log = open_log(generate_log(spec, tmp / "imu"))
    for h in (0.1, 0.5, 1.0):
        d = imu_drift(log, Motion(spec.motion), h)
        rows.append(f"| IMU dead reckoning, noisy ADIS16448, {h:.1f} s | median "
                    f"{np.median(d) * 1e3:.2f} mm, max {d.max() * 1e3:.2f} mm |")
    m = Motion(spec.motion)
    t_r = (log.range.t_ns - T0_NS) * 1e-9
    cos_tilt = m.rotation(t_r).apply([0.0, 0.0, 1.0])[:, 2]
    res = log.range.values[:, 0] - m.kinematics(t_r)[0][:, 2] / cos_tilt
    rows.append(f"| range - h / cos(tilt) | mean {res.mean() * 1e3:.2f} mm, "
                f"std {res.std() * 1e3:.2f} mm |")
    for res_name, extra in (("640x400", {}), ("1280x800", FULL)):
        if args.skip_full and extra:
            continue
        for light in ("normal", "low"):
            cam = CameraParams(**extra)
            spec = _spec("speed", cam, "circle", scene="grass", lighting=light,
                         duration=args.duration, phenomena=("shadow", "flicker"))
            generate_log(spec.with_(motion=MotionParams("circle", 0.5, 0.5)), tmp / "warm")
            w0, c0 = time.perf_counter(), time.process_time()
            log = open_log(generate_log(spec, tmp / "speed"))
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            rows.append(f"| generation {res_name}, {light} light, shadow + flicker | "
                        f"{len(log) / cpu:.1f} frames/s of CPU time ({len(log) / wall:.1f} "
                        f"wall, shared machine); {len(log)} frames |")
    print()
    print("| check | result |\n|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    raise SystemExit(main())
