"""A synthetic twin of a real log (``bench twin REAL_LOG OUT``, issue 30).

The twin flies the real log's ground truth (attitude included: a replay with
``attitude: file``) under a synthetic camera with the real one's calibration (intrinsics,
distortion, mounting ``R_body_camera``), image size and frame clock, over a floor
mosaicked from the real log's own frames, with the real log's stated IMU and range specs;
exposure, brightness, noise and vignetting are estimated from the real frames. What then
differs between the real log and its twin is what the generator does not model (the real
sensor's noise beyond shot + read noise, its auto-exposure, the lens's blur, calibration
and timing errors, the floor's relief and shine, the IMU's real error), and the gap per
method measures that.

Floor: the generator's floor is z = 0; the real floor is at the height the calibration
estimated (``bench calibrate``: the derived range's ``floor_z_m`` in meta.json's
provenance, else 0), so the twin's world is the real one moved down by it.

Mosaic: every ``frame_step``-th frame is flat-fielded (divided by the mean of all frames,
smoothed: the real lens's vignetting, re-applied by the renderer where it matches),
undistorted (the log's calibration), divided by its own mean (the exposure changes) and
projected onto the floor through its ground-truth pose (interpolated at the frame's
timestamp) and the calibration (the plane homography, cv2.warpPerspective); a texel is
the weighted mean of the frames that see it (a few pixels of each frame's border left
out; a frame weighs less the more its estimated motion blur), a texel no frame saw gets
the mosaic's mean. The mosaic is only as sharp as the calibration
and the poses are right: a wrong mounting, scale or time offset blurs it, and the real
frames' own motion blur stays in it.

Camera estimates (:func:`camera_estimates`):

* exposure time from motion blur: the sharpness of each frame (variance of the Laplacian
  of its centre over its squared mean) against its image speed (px/s, from the mocap
  poses through the calibration); the blur a length ``L`` does to this floor is measured
  on the slowest frames by blurring them (a box along the motion, as the renderer's
  sub-frames; the frames' noise added back after the blur, as the camera does), and
  the exposure is the ``T`` whose blur lengths ``speed x T`` best explain the frames'
  log sharpness (least squares, log depth as a covariate: a higher
  camera sees a finer floor; ``exposure_range_s``: the ``T`` within 2 % of the best);
* brightness: the frames' median mean grey level (the renderer's AE target);
* noise: the median of a Laplacian-type noise estimate (Immerkaer 1996) over the flattest
  8x8 blocks of the frames, turned into the renderer's read noise at that exposure and
  brightness; the shot noise at the renderer's light level is the least it can do
  (below it, noise off, 8-bit quantisation only, where that is nearer);
* vignetting: on when the mean frame's border-to-centre fall-off is nearer the
  renderer's cos^4 than flat.

The twin's frames are rendered at the real frames' times (``generate_log(...,
frame_times_s)``; those within the replay's margins of the ground truth's ends), so every
method sees the same frame gaps and stalls. Not taken from the real log: the real
camera's auto-exposure changes (the twin holds the brightness), the camera's lever arm,
the real IMU's errors (the twin's IMU is the generator's, drawn at the log's stated
spec; ris_flight's own IMU is itself derived from mocap, see its meta.json), lighting
beyond what the mosaic holds.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from bench.errors import DatasetError
from bench.logio import stated_floor_z_m
from bench.synth.render import LIGHT_EPS, homography_img_ground

#: Seconds of replay before the first and after the last real frame.
_EDGE_S = 0.1
#: The renderer's mean albedo of a mosaic (relative brightness -> albedo).
_ALBEDO_MEAN = 0.45
#: Candidate exposure times of the blur fit (s), capped at the frame period.
_T_GRID_S = np.arange(0.0, 0.0301, 0.00025)


def floor_z_m(log) -> float:
    """Height of the real floor in the log's world frame: the derived range's floor
    (``bench calibrate`` estimates it), else 0 (a synthetic log's floor)."""
    return stated_floor_z_m(log.meta)


def _poses_at(log, t_ns: np.ndarray, floor_m: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """``(R_world_camera (N, 3, 3), c_world_m (N, 3))`` of the ground truth at ``t_ns``,
    the floor moved to z = 0."""
    gt = log.groundtruth
    t = (gt.t_ns - gt.t_ns[0]) * 1e-9
    tq = np.clip((np.asarray(t_ns) - gt.t_ns[0]) * 1e-9, t[0], t[-1])
    q = gt.q_world_body[:, [1, 2, 3, 0]]  # wxyz -> xyzw
    R_wb = Slerp(t, Rotation.from_quat(q))(tq).as_matrix()
    p = np.stack([np.interp(tq, t, gt.p_world_m[:, i]) for i in range(3)], 1)
    p[:, 2] -= floor_m
    cam = log.calib.camera
    return R_wb @ np.asarray(cam.R_body_camera), p + R_wb @ np.asarray(cam.t_body_camera_m)


def image_speed_px_s(log, idx: np.ndarray, floor_m: float, *, h_s: float = 0.004
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(speed px/s (N,), depth m (N,))``: mean image speed of the floor over a 3x3 grid of
    the image's centre half (ideal pinhole pixels) at frames ``idx``, from the mocap poses."""
    cam = log.calib.camera
    K = cam.K
    t = log.frame_t_ns[idx]
    Ra, ca = _poses_at(log, t - int(h_s * 1e9), floor_m)
    Rb, cb = _poses_at(log, t + int(h_s * 1e9), floor_m)
    gx, gy = np.meshgrid(np.linspace(0.25, 0.75, 3) * cam.width,
                         np.linspace(0.25, 0.75, 3) * cam.height)
    g = np.stack([gx.ravel(), gy.ravel(), np.ones(9)])
    speed, depth = np.empty(len(idx)), np.empty(len(idx))
    for k in range(len(idx)):
        Ha, Hb = homography_img_ground(K, Ra[k], ca[k]), homography_img_ground(K, Rb[k], cb[k])
        X = np.linalg.solve(Ha, g)
        u = Hb @ X
        speed[k] = np.linalg.norm(u[:2] / u[2] - g[:2], axis=0).mean() / (2 * h_s)
        depth[k] = ca[k, 2] / max(-Ra[k][2, 2], 1e-3)
    return speed, depth


def _centre(img: np.ndarray) -> np.ndarray:
    h, w = img.shape
    return img[h // 4: h - h // 4, w // 4: w - w // 4]


def sharpness(img: np.ndarray) -> float:
    """Variance of the Laplacian of the image's centre over its squared mean (exposure-free)."""
    c = _centre(img).astype(np.float32)
    return float(cv2.Laplacian(c, cv2.CV_32F).var() / max(float(c.mean()), 1.0) ** 2)


def _box_blur(img: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """Mean of sub-pixel shifted copies along a line of ``length_px`` (a linear motion)."""
    n = int(np.ceil(length_px / 0.5)) + 1
    if length_px <= 0 or n < 2:
        return img
    d = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    acc = np.zeros_like(img, np.float32)
    for s in np.linspace(-0.5, 0.5, n) * length_px:
        M = np.float32([[1, 0, s * d[0]], [0, 1, s * d[1]]])
        acc += cv2.warpAffine(img, M, img.shape[::-1], flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT)
    return acc / n


def _blocks(a: np.ndarray, block: int) -> np.ndarray:
    """Means of the ``block`` x ``block`` blocks of ``a``."""
    hb, wb = a.shape[0] // block, a.shape[1] // block
    return a[:hb * block, :wb * block].reshape(hb, block, wb, block).mean((1, 3))


def noise_sigma_dn(images: list[np.ndarray], *, block: int = 8, flat_frac: float = 0.1
                   ) -> float:
    """Temporal noise (grey levels) from the flattest blocks: Immerkaer's Laplacian-type
    operator (zero on planes), its mean absolute response per ``block`` x ``block`` block,
    median over the ``flat_frac`` least textured unsaturated blocks of all images."""
    M = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    est, tex = [], []
    for img in images:
        f = img.astype(np.float32)
        r = np.abs(cv2.filter2D(f, -1, M, borderType=cv2.BORDER_REFLECT))[1:-1, 1:-1]
        g = cv2.Sobel(cv2.GaussianBlur(f, (0, 0), 1.5), cv2.CV_32F, 1, 0) ** 2 + cv2.Sobel(
            cv2.GaussianBlur(f, (0, 0), 1.5), cv2.CV_32F, 0, 1) ** 2
        g, f = g[1:-1, 1:-1], f[1:-1, 1:-1]
        mean = _blocks(f, block)
        ok = (mean > 12) & (mean < 243) & (_blocks((f >= 254).astype(np.float32), block) == 0)
        est.append(_blocks(r, block)[ok] * np.sqrt(np.pi / 2) / 6)
        tex.append(_blocks(g, block)[ok])
    est, tex = np.concatenate(est), np.concatenate(tex)
    if len(est) < 10:
        raise DatasetError("no unsaturated flat blocks to estimate the camera noise")
    flat = tex <= np.quantile(tex, flat_frac)
    return float(np.median(est[flat]))


def _blur_response(slow: list[np.ndarray], lengths: np.ndarray, noise_dn: float
                   ) -> np.ndarray:
    """Mean sharpness of the ``slow`` frames blurred by each length, relative to unblurred
    (4 directions: the floor's texture need not be isotropic). The camera adds its noise
    after the blur, so ``noise_dn`` of noise is added back to each blurred frame: blurring
    a frame's own noise away would credit the blur with the noise's share of the
    Laplacian (without it a 12 ms exposure was found as 6 ms)."""
    rng = np.random.default_rng(0)
    base = np.array([sharpness(s) for s in slow])
    out = []
    for L in lengths:
        r = []
        for s, b in zip(slow, base, strict=True):
            for a in np.deg2rad([0, 45, 90, 135]):
                blurred = _box_blur(s, L, a) if L > 0 else s
                if L > 0 and noise_dn > 0:
                    blurred = blurred + rng.normal(0.0, noise_dn, s.shape).astype(np.float32)
                r.append(sharpness(blurred) / b)
        out.append(float(np.mean(r)))
    return np.array(out)


def exposure_from_blur(log, floor_m: float, *, n_frames: int = 160) -> dict:
    """The exposure time that explains the frames' sharpness by their motion blur."""
    cam = log.calib.camera
    idx = np.unique(np.linspace(0, len(log) - 1, min(n_frames, len(log))).astype(int))
    speed, depth = image_speed_px_s(log, idx, floor_m)
    ok = depth > 0.05
    if ok.sum() < 12:
        raise DatasetError(f"{log.path}: too few frames above the floor to fit the exposure")
    idx, speed, depth = idx[ok], speed[ok], depth[ok]
    imgs = [log.read_image(int(i)).astype(np.float32) for i in idx]
    noise_dn = noise_sigma_dn([im.astype(np.uint8) for im in imgs[:: max(1, len(imgs) // 40)]])
    s = np.array([sharpness(im) for im in imgs])
    y = np.log(np.maximum(s, 1e-12))
    order = np.argsort(speed)
    slow = [_centre(imgs[i]) for i in order[:max(8, len(idx) // 7)]]
    rate = float(1e9 / np.median(np.diff(log.frame_t_ns)))
    grid = _T_GRID_S[np.less_equal(_T_GRID_S, 0.95 / rate)]
    lengths = np.arange(0.0, float(speed.max() * grid[-1]) + 1.0, 0.5)
    logf = np.log(_blur_response(slow, lengths, noise_dn))
    X = np.c_[np.ones(len(idx)), np.log(depth)]
    cost = []
    for T in grid:
        res = y - np.interp(speed * T, lengths, logf)
        beta = np.linalg.lstsq(X, res, rcond=None)[0]
        cost.append(float(np.mean((res - X @ beta) ** 2)))
    cost = np.array(cost)
    best = int(cost.argmin())
    near = grid[cost <= cost[best] * 1.02]
    return {"exposure_s": float(grid[best]), "exposure_range_s": [float(near.min()),
                                                                 float(near.max())],
            "mse_at_best": float(cost[best]), "mse_at_zero": float(cost[0]),
            "n_frames": int(len(idx)), "speed_px_s_median": float(np.median(speed)),
            "speed_px_s_max": float(speed.max()),
            "spearman_sharpness_speed": float(_spearman(s, speed)),
            "blur_at_median_speed_px": float(np.median(speed) * grid[best]),
            "image_size": [cam.width, cam.height]}


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def _vignetting(log, idx: np.ndarray) -> tuple[np.ndarray, dict]:
    """(flat field (H, W) of mean 1, stats): the mean frame, smoothed, and whether its
    border-to-centre fall-off is nearer the renderer's cos^4 than flat."""
    cam = log.calib.camera
    mean = np.mean([log.read_image(int(i)).astype(np.float32) for i in idx], 0)
    flat = cv2.GaussianBlur(mean, (0, 0), 0.08 * cam.width)
    flat /= flat.mean()
    uu, vv = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                         np.arange(cam.height, dtype=np.float64))
    und = cam.undistort_points_px(np.c_[uu.ravel(), vv.ravel()])
    xn, yn = (und[:, 0] - cam.cx) / cam.fx, (und[:, 1] - cam.cy) / cam.fy
    cos4 = (1.0 / (1.0 + xn**2 + yn**2) ** 2).reshape(cam.height, cam.width)
    r = np.hypot((uu - cam.width / 2) / (cam.width / 2), (vv - cam.height / 2) / (cam.height / 2))
    centre, border = r < 0.3, r > 0.9
    fall_real = float(flat[border].mean() / flat[centre].mean())
    fall_cos4 = float(cos4[border].mean() / cos4[centre].mean())
    on = abs(fall_real - fall_cos4) < abs(fall_real - 1.0)
    return flat, {"border_over_centre": round(fall_real, 4),
                  "cos4_border_over_centre": round(fall_cos4, 4), "vignetting": bool(on)}


def camera_estimates(log, floor_m: float, *, n_frames: int = 160) -> dict:
    """Exposure (from blur), brightness, noise and vignetting of the log's frames."""
    idx = np.unique(np.linspace(0, len(log) - 1, min(n_frames, len(log))).astype(int))
    imgs = [log.read_image(int(i)) for i in idx[:: max(1, len(idx) // 40)]]
    means = np.array([log.read_image(int(i)).mean() for i in idx])
    _, vig = _vignetting(log, idx)
    return {"exposure": exposure_from_blur(log, floor_m, n_frames=n_frames),
            "brightness_dn_median": float(np.median(means)),
            "brightness_dn_p5_p95": [float(np.percentile(means, 5)),
                                     float(np.percentile(means, 95))],
            "saturated_frac": float(np.mean([(im >= 255).mean() for im in imgs])),
            "noise_sigma_dn": noise_sigma_dn(imgs), "vignetting": vig}


def twin_camera(log, est: dict, mosaic_mean_albedo: float):
    """The renderer's :class:`~bench.synth.render.CameraParams` for the estimates: the
    real calibration and rate, the estimated exposure held fixed, a full well that puts
    the real brightness at gain 1, and the read noise that gives the real noise there."""
    from bench.synth.render import CameraParams

    c = log.calib.camera
    dist = list(c.distortion) + [0.0] * 5
    if any(dist[5:]):
        raise DatasetError(f"{log.path}: a twin takes the 5-coefficient distortion model only "
                           f"(the log has {len(c.distortion)} non-zero terms)")
    rate = float(1e9 / np.median(np.diff(log.frame_t_ns)))
    T = max(est["exposure"]["exposure_s"], 2e-5)
    mu = max(est["brightness_dn_median"], 1.0)
    # Signal electrons of a mean pixel at the generator's normal light (vignetting aside).
    e_mean = mosaic_mean_albedo * LIGHT_EPS["normal"] * T
    sigma = est["noise_sigma_dn"]
    read_e = float(np.sqrt(max(sigma**2 * e_mean**2 / mu**2 - e_mean, 0.0)))
    # Below the shot noise at this light the renderer cannot go; then noise off (8-bit
    # quantisation only, 1/sqrt(12) grey levels) where that is nearer the estimate.
    shot_dn = mu / np.sqrt(e_mean)
    noise = abs(shot_dn - sigma) <= abs(1 / np.sqrt(12) - sigma) or read_e > 0
    return CameraParams(width=c.width, height=c.height, fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy,
                        k1=dist[0], k2=dist[1], p1=dist[2], p2=dist[3], k3=dist[4],
                        rate_hz=round(rate, 3),
                        vignetting=est["vignetting"]["vignetting"], noise=bool(noise),
                        full_well_e=round(255.0 * e_mean / mu, 3),
                        read_noise_e=round(read_e, 3), ae_target=round(mu / 255.0, 4),
                        exposure_min_s=round(T, 6), exposure_max_s=round(T, 6),
                        R_body_camera=np.asarray(c.R_body_camera).round(12).tolist())


def build_mosaic(log, out_png: Path, *, floor_m: float = 0.0, texel_m: float = 0.001,
                 frame_step: int = 4, border_px: int = 4, exposure_s: float = 0.0,
                 blur_ref_px: float = 1.0) -> dict:
    """Write the floor mosaic of ``log`` (16-bit PNG + JSON); returns the JSON's content.

    Each frame weighs ``1 / (1 + (b / blur_ref_px)^2)``, ``b`` its motion blur (image
    speed x ``exposure_s``): the sharp frames make the texture, the blurred ones fill in.
    """
    cam = log.calib.camera
    K = cam.K
    idx = np.arange(0, len(log), frame_step)
    R_wc, c_w = _poses_at(log, log.frame_t_ns[idx], floor_m)
    # Floor footprint of the frames: their corners through each pose, onto z = 0.
    corners = np.array([[0, 0], [cam.width, 0], [0, cam.height], [cam.width, cam.height]],
                       float)
    rays = np.c_[(corners - [cam.cx, cam.cy]) / [cam.fx, cam.fy], np.ones(4)]
    pts = []
    for R, c in zip(R_wc, c_w, strict=True):
        d = rays @ R.T
        if (d[:, 2] < -1e-3).all() and c[2] > 0:
            pts.append(c[:2] + d[:, :2] * (-c[2] / d[:, 2])[:, None])
    if not pts:
        raise DatasetError(f"{log.path}: no frame looks down at the floor (mounting?)")
    pts = np.concatenate(pts)
    lo, hi = np.percentile(pts, 1, 0) - 0.05, np.percentile(pts, 99, 0) + 0.05
    n_xy = np.ceil((hi - lo) / texel_m).astype(int) + 1
    if n_xy.prod() > 64e6:
        raise DatasetError(f"{log.path}: floor footprint {hi - lo} m too large for a mosaic at "
                           f"{texel_m} m texels")
    A = np.array([[texel_m, 0, lo[0]], [0, texel_m, lo[1]], [0, 0, 1.0]])
    acc = np.zeros((n_xy[1], n_xy[0]), np.float64)
    cnt = np.zeros_like(acc)
    flat, _ = _vignetting(log, idx)
    maps = cam.undistort_maps() if cam.has_distortion else None
    valid = np.zeros((cam.height, cam.width), np.uint8)
    valid[border_px:-border_px, border_px:-border_px] = 1
    if maps is not None:  # the undistorted image's own invalid border
        valid = cv2.remap(valid, *maps, cv2.INTER_NEAREST)
    blur_px = image_speed_px_s(log, idx, floor_m)[0] * exposure_s
    weight = 1.0 / (1.0 + (blur_px / blur_ref_px) ** 2)
    n_used = 0
    for k, i in enumerate(idx.tolist()):
        if c_w[k, 2] <= 0.02:
            continue  # on (or under) the floor
        img = log.read_image(i).astype(np.float32) / flat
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
        acc += warped * (w * weight[k])
        cnt += w * weight[k]
        n_used += 1
    seen = cnt > 0
    if seen.mean() < 0.05:
        raise DatasetError(f"{log.path}: the frames cover almost none of the floor mosaic")
    mosaic = np.where(seen, acc / np.maximum(cnt, 1e-9), 0.0)
    # Relative brightness -> albedo: the frames' mean at about the generator's mid-grey.
    mosaic = np.clip(mosaic * _ALBEDO_MEAN, 0.0, 1.0)
    mosaic[~seen] = mosaic[seen].mean()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), np.rint(mosaic * 65535).astype(np.uint16))
    meta = {"texel_m": texel_m, "x0_m": float(lo[0]), "y0_m": float(lo[1]),
            "size_px": [int(n_xy[0]), int(n_xy[1])], "frames_used": n_used,
            "floor_z_m": floor_m, "coverage": round(float(seen.mean()), 4),
            "weight_per_texel_median": float(np.median(cnt[seen])),
            "blur_px_median": float(np.median(blur_px)),
            "mean_albedo": round(float(mosaic.mean()), 4)}
    out_png.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def twin_spec(log, out: Path, mosaic_png: Path, camera, floor_m: float = 0.0):
    """The :class:`~bench.synth.generate.FlightSpec` of the twin (writes its trajectory,
    the real ground truth with the floor moved to z = 0)."""
    from bench.synth.generate import FlightSpec
    from bench.synth.replay import ReplayParams

    gt = log.groundtruth
    t_s = (gt.t_ns - gt.t_ns[0]) * 1e-9
    traj = out / "trajectory.tum"
    q = gt.q_world_body[:, [1, 2, 3, 0]]
    p = gt.p_world_m - [0.0, 0.0, floor_m]
    np.savetxt(traj, np.c_[t_s, p, q], fmt="%.9f",
               header=f"t x y z qx qy qz qw (world, the real log's ground truth, z - {floor_m})")
    f0 = (log.frame_t_ns[0] - gt.t_ns[0]) * 1e-9
    f1 = (log.frame_t_ns[-1] - gt.t_ns[0]) * 1e-9
    cal = log.calib
    motion = ReplayParams(str(traj), format="tum", start_s=round(f0 - _EDGE_S, 6),
                          duration_s=round(f1 - f0 + 2 * _EDGE_S, 6), altitude_m=None,
                          recentre=False, attitude="file")
    return FlightSpec(name=f"{log.path.resolve().name}_twin", motion=motion,
                      scene=f"mosaic:{mosaic_png}", camera=camera, imu=replace(cal.imu),
                      range=replace(cal.range), mocap_rate_hz=float(cal.mocap.rate_hz),
                      phenomena=(), seed=0)


def _band(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float64)
    return cv2.GaussianBlur(x, (0, 0), 1.0) - cv2.GaussianBlur(x, (0, 0), 6.0)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised correlation of the band-passed images (texture, not shading)."""
    a, b = _band(a), _band(b)
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def frame_pairs(real, twin, real_minus_twin_ns: int) -> list[tuple[int, int]]:
    """(real frame, twin frame) at the same time (within 1 ms)."""
    t_real = twin.frame_t_ns + real_minus_twin_ns
    i = np.abs(real.frame_t_ns[None, :] - t_real[:, None]).argmin(1)
    ok = np.abs(real.frame_t_ns[i] - t_real) < 1e6
    return [(int(a), int(b)) for a, b in zip(i[ok], np.flatnonzero(ok), strict=True)]


def fidelity(real, twin, real_minus_twin_ns: int, *, n: int = 60) -> dict:
    """How alike the twin's frames are to the real ones at the same time: band-passed
    correlation, sharpness ratio, mean grey level and the same noise estimate."""
    pairs = frame_pairs(real, twin, real_minus_twin_ns)
    if not pairs:
        raise DatasetError("the twin shares no frame time with the real log")
    sel = pairs[:: max(1, len(pairs) // n)]
    r = [real.read_image(i) for i, _ in sel]
    t = [twin.read_image(j) for _, j in sel]
    return {"pairs": len(pairs),
            "ncc_median": float(np.median([ncc(a, b) for a, b in zip(r, t, strict=True)])),
            "sharpness_twin_over_real_median": float(np.median(
                [sharpness(b) / max(sharpness(a), 1e-12) for a, b in zip(r, t, strict=True)])),
            "brightness_dn_real": float(np.median([a.mean() for a in r])),
            "brightness_dn_twin": float(np.median([b.mean() for b in t])),
            "noise_sigma_dn_real": noise_sigma_dn(r), "noise_sigma_dn_twin": noise_sigma_dn(t)}


def build_twin(real_log: str | Path, out: str | Path, *, texel_m: float = 0.001,
               frame_step: int = 4, keep_gaps: bool = True, progress=None) -> Path:
    """Mosaic, camera estimates, trajectory, ``twin.json`` and the rendered twin log
    ``OUT/<name>_twin`` (its frames at the real log's frame times when ``keep_gaps``)."""
    from bench.logio import open_log
    from bench.synth.generate import T0_NS, generate_log
    from bench.synth.replay import FIT_PAD_S

    log = open_log(real_log)
    if log.groundtruth is None or len(log.groundtruth) < 10:
        raise DatasetError(f"{real_log}: a twin needs the log's ground truth (groundtruth.csv)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    floor_m = floor_z_m(log)
    est = camera_estimates(log, floor_m)
    mosaic_png = (out / "floor_mosaic.png").resolve()
    mosaic = build_mosaic(log, mosaic_png, floor_m=floor_m, texel_m=texel_m,
                          frame_step=frame_step, exposure_s=est["exposure"]["exposure_s"])
    camera = twin_camera(log, est, mosaic["mean_albedo"])
    spec = twin_spec(log, out.resolve(), mosaic_png, camera, floor_m)
    # The twin's clock starts at the replay window's start (kept FIT_PAD_S inside the
    # ground truth): the real log's time of the twin's T0_NS, to pair frames by time.
    w0_s = max(spec.motion.start_s, FIT_PAD_S)
    real_minus_twin_ns = int(log.groundtruth.t_ns[0] + round(w0_s * 1e9)) - T0_NS
    doc = {"real_log": str(Path(real_log).resolve()), "floor_z_m": floor_m, "mosaic": mosaic,
           "camera_estimates": est, "real_t_ns_minus_twin_t_ns": real_minus_twin_ns,
           "imu": {"source": log.calib.imu.model, "twin": "drawn by the generator at the "
                   "real log's stated spec"}, "spec": spec.to_dict()}
    frame_times_s = None
    if keep_gaps:  # the real frames' times on the twin's clock (T0_NS: window start)
        from bench.synth.replay import ReplayMotion

        ft = (log.frame_t_ns - real_minus_twin_ns - T0_NS) * 1e-9
        # Frames the replay cannot fly (within its margins of the ground truth's ends).
        inside = (ft >= _EDGE_S / 2) & (ft <= ReplayMotion(spec.motion).duration_s - _EDGE_S / 2)
        frame_times_s = ft[inside]
        doc["frames"] = {"real": int(len(ft)), "twin": int(inside.sum()),
                         "real_outside_twin": int((~inside).sum()),
                         "at": "the real frames' times"}
    path = generate_log(spec, out / spec.name, progress=progress,
                        frame_times_s=frame_times_s)
    doc["fidelity"] = fidelity(log, open_log(path), real_minus_twin_ns)
    (out / "twin.json").write_text(json.dumps(doc, indent=1) + "\n")
    return path
