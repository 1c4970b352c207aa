"""A synthetic twin of a real log (``bench twin REAL_LOG OUT``, issue 30).

The twin flies the real log's trajectory (its ground truth, attitude included: a replay
with ``attitude: file``) under a synthetic camera with the real one's calibration
(intrinsics, distortion, mounting ``R_body_camera``) and frame rate, over a floor
mosaicked from the real log's own frames, with the real log's stated IMU and range specs.
So what differs between the real log and its twin is what the generator does not model
(the real sensor's noise, blur and exposure beyond the generator's model, calibration
and timing errors, the floor's relief, dropouts), and the gap per method measures that.

Mosaic: every ``frame_step``-th frame is undistorted (the log's calibration), divided by
its own mean (the exposure changes), and projected onto the floor plane z = 0 through
its ground-truth pose (interpolated at the frame's timestamp) and the calibration; a
texel is the mean of the frames that see it (a few pixels of each frame's border left
out), a texel no frame saw gets the mosaic's mean. The mosaic is only as sharp as the
calibration and the poses are right: a wrong mounting or time offset blurs it.

Not taken from the real log (the generator's defaults instead): exposure, gain and
noise (the AE model of :class:`bench.synth.render.CameraParams`, its exposure capped at
the frame period), the camera's lever arm, irregular frame timing (the twin's frames are
uniform at the median rate), and the floor's lighting beyond what the mosaic holds.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from bench.errors import DatasetError
from bench.synth.render import homography_img_ground

#: Frames at the start and end of the real log the twin keeps away from (replay fit).
_EDGE_S = 0.1


def _poses_at(log, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R_world_body (N, 3, 3), p_world_m (N, 3))`` of the ground truth at ``t_ns``."""
    gt = log.groundtruth
    t = (gt.t_ns - gt.t_ns[0]) * 1e-9
    tq = np.clip((np.asarray(t_ns) - gt.t_ns[0]) * 1e-9, t[0], t[-1])
    q = gt.q_world_body[:, [1, 2, 3, 0]]  # wxyz -> xyzw
    R = Slerp(t, Rotation.from_quat(q))(tq).as_matrix()
    p = np.stack([np.interp(tq, t, gt.p_world_m[:, i]) for i in range(3)], 1)
    return R, p


def build_mosaic(log, out_png: Path, *, texel_m: float = 0.002, frame_step: int = 4,
                 border_px: int = 4) -> dict:
    """Write the floor mosaic of ``log`` (16-bit PNG + JSON); returns the JSON's content."""
    cam = log.calib.camera
    K = cam.K
    R_bc = np.asarray(cam.R_body_camera)
    t_bc = np.asarray(cam.t_body_camera_m)
    idx = np.arange(0, len(log), frame_step)
    R_wb, p_wb = _poses_at(log, log.frame_t_ns[idx])
    R_wc = R_wb @ R_bc
    c_w = p_wb + R_wb @ t_bc
    # Floor footprint of the frames: their corners through each pose, onto z = 0.
    corners = np.array([[0, 0], [cam.width, 0], [0, cam.height], [cam.width, cam.height]],
                       float)
    rays = np.c_[(corners - [cam.cx, cam.cy]) / [cam.fx, cam.fy], np.ones(4)]
    pts = []
    for R, c in zip(R_wc, c_w, strict=True):
        d = rays @ R.T
        ok = d[:, 2] < -1e-3
        if ok.all():
            pts.append(c[:2] + d[:, :2] * (-c[2] / d[:, 2])[:, None])
    if not pts:
        raise DatasetError(f"{log.path}: no frame looks down at the floor z = 0 (mounting?)")
    pts = np.concatenate(pts)
    lo, hi = np.percentile(pts, 1, 0) - 0.05, np.percentile(pts, 99, 0) + 0.05
    n_xy = np.ceil((hi - lo) / texel_m).astype(int) + 1
    if n_xy.prod() > 64e6:
        raise DatasetError(f"{log.path}: floor footprint {hi - lo} m too large for a mosaic at "
                           f"{texel_m} m texels")
    A = np.array([[texel_m, 0, lo[0]], [0, texel_m, lo[1]], [0, 0, 1.0]])
    acc = np.zeros((n_xy[1], n_xy[0]), np.float64)
    cnt = np.zeros_like(acc)
    maps = cam.undistort_maps() if cam.has_distortion else None
    valid = np.zeros((cam.height, cam.width), np.uint8)
    valid[border_px:-border_px, border_px:-border_px] = 1
    if maps is not None:  # the undistorted image's own invalid border
        valid = cv2.remap(valid, *maps, cv2.INTER_NEAREST)
    for k, i in enumerate(idx.tolist()):
        img = log.read_image(i).astype(np.float32)
        if maps is not None:
            img = cv2.remap(img, *maps, cv2.INTER_LINEAR)
        m = img[valid > 0].mean()
        if m <= 1.0:
            continue  # a black frame
        H = homography_img_ground(K, R_wc[k], c_w[k]) @ A  # mosaic texel -> pixel
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        warped = cv2.warpPerspective(img / m, H, (n_xy[0], n_xy[1]), flags=flags)
        w = cv2.warpPerspective(valid.astype(np.float32), H, (n_xy[0], n_xy[1]),
                                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
        acc += warped * w
        cnt += w
    seen = cnt > 0
    if seen.mean() < 0.05:
        raise DatasetError(f"{log.path}: the frames cover almost none of the floor mosaic")
    mosaic = np.where(seen, acc / np.maximum(cnt, 1), 0.0)
    # Relative brightness -> albedo: the frames' mean at about the generator's mid-grey.
    mosaic = np.clip(mosaic * 0.45, 0.0, 1.0)
    mosaic[~seen] = mosaic[seen].mean()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), np.rint(mosaic * 65535).astype(np.uint16))
    meta = {"texel_m": texel_m, "x0_m": float(lo[0]), "y0_m": float(lo[1]),
            "size_px": [int(n_xy[0]), int(n_xy[1])], "frames_used": int(len(idx)),
            "coverage": round(float(seen.mean()), 4),
            "frames_per_texel_median": float(np.median(cnt[seen]))}
    out_png.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def twin_spec(log, out: Path, mosaic_png: Path):
    """The :class:`~bench.synth.generate.FlightSpec` of the twin (writes its trajectory)."""
    from bench.synth.generate import FlightSpec
    from bench.synth.render import CameraParams
    from bench.synth.replay import ReplayParams

    gt = log.groundtruth
    t_s = (gt.t_ns - gt.t_ns[0]) * 1e-9
    traj = out / "trajectory.tum"
    q = gt.q_world_body[:, [1, 2, 3, 0]]
    np.savetxt(traj, np.c_[t_s, gt.p_world_m, q], fmt="%.9f",
               header="t x y z qx qy qz qw (world, the real log's ground truth)")
    f0 = (log.frame_t_ns[0] - gt.t_ns[0]) * 1e-9
    f1 = (log.frame_t_ns[-1] - gt.t_ns[0]) * 1e-9
    cal = log.calib
    c = cal.camera
    dist = list(c.distortion) + [0.0] * 5
    if any(dist[5:]):
        raise DatasetError(f"{log.path}: a twin takes the 5-coefficient distortion model only "
                           f"(the log has {len(c.distortion)} non-zero terms)")
    rate = float(1e9 / np.median(np.diff(log.frame_t_ns)))
    cam = CameraParams(width=c.width, height=c.height, fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy,
                       k1=dist[0], k2=dist[1], p1=dist[2], p2=dist[3], k3=dist[4],
                       rate_hz=round(rate, 3),
                       R_body_camera=np.asarray(c.R_body_camera).round(12).tolist())
    motion = ReplayParams(str(traj), format="tum", start_s=round(f0 - _EDGE_S, 6),
                          duration_s=round(f1 - f0 + 2 * _EDGE_S, 6), altitude_m=None,
                          recentre=False, attitude="file")
    return FlightSpec(name=f"{log.path.resolve().name}_twin", motion=motion,
                      scene=f"mosaic:{mosaic_png}", camera=cam, imu=replace(cal.imu),
                      range=replace(cal.range), mocap_rate_hz=float(cal.mocap.rate_hz),
                      phenomena=(), seed=0)


def build_twin(real_log: str | Path, out: str | Path, *, texel_m: float = 0.002,
               frame_step: int = 4, progress=None) -> Path:
    """Mosaic, trajectory, ``twin.json`` (the spec) and the rendered twin log
    ``OUT/<name>_twin``."""
    from bench.logio import open_log
    from bench.synth.generate import generate_log

    log = open_log(real_log)
    if log.groundtruth is None or len(log.groundtruth) < 10:
        raise DatasetError(f"{real_log}: a twin needs the log's ground truth (groundtruth.csv)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mosaic_png = (out / "floor_mosaic.png").resolve()
    mosaic = build_mosaic(log, mosaic_png, texel_m=texel_m, frame_step=frame_step)
    spec = twin_spec(log, out.resolve(), mosaic_png)
    from bench.synth.generate import T0_NS
    from bench.synth.replay import FIT_PAD_S

    # The twin's clock starts at the replay window's start (kept FIT_PAD_S inside the
    # ground truth): the real log's time of the twin's T0_NS, to pair frames by time.
    w0_s = max(spec.motion.start_s, FIT_PAD_S)
    real_t0_ns = int(log.groundtruth.t_ns[0] + round(w0_s * 1e9))
    (out / "twin.json").write_text(json.dumps(
        {"real_log": str(Path(real_log).resolve()), "mosaic": mosaic,
         "real_t_ns_minus_twin_t_ns": real_t0_ns - T0_NS, "spec": spec.to_dict()},
        indent=1) + "\n")
    return generate_log(spec, out / spec.name, progress=progress)
