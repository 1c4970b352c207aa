"""Camera-to-IMU / camera-to-mocap clock offset from rotation rates (physics.md, mocap).

Optical flow of a downward camera sees the camera's rotation rate: at the image centre
``xdot = -vx / h - wy`` and ``ydot = -vy / h + wx`` (normalised coordinates), and a turn
about the optical axis rotates the image by ``-wz dt``. Per frame pair a robust
similarity transform fitted to tracked corners gives ``(du, dv)`` at the principal point
and the in-plane angle, hence a camera-frame rate ``w_obs = (dv / fy, -du / fx, -theta) / dt``
whose x/y parts also hold ``v / h`` (slow for a quadrotor; a high-pass removes most of it).

The reference (gyro, or the mocap attitude's rate) is rotated into the camera frame and
averaged over each frame interval shifted by a candidate offset ``d`` (exactly, through
its cumulative integral); ``d`` maximises the normalised correlation of the high-passed
signals, refined to sub-step by a parabola. ``d > 0``: the reference stamps are late.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from bench.calib import CameraCalib
from bench.errors import LogError


@dataclass(frozen=True)
class FlowRates:
    """Rotation rates seen by optical flow, one per frame interval.

    Attributes:
        t0_ns, t1_ns: ``(N,)`` interval ends (previous frame, this frame).
        w_cam_radps: ``(N, 3)`` camera-frame rate estimate (x/y include ``v / h``).
        valid: ``(N,)`` whether the fit succeeded.
    """

    t0_ns: np.ndarray
    t1_ns: np.ndarray
    w_cam_radps: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class OffsetEstimate:
    """Result of :func:`estimate_offset`.

    Attributes:
        offset_ns: the reference stream's lag behind the camera clock.
        peak_corr: normalised correlation at the peak (1 = identical shapes).
        n_intervals: frame intervals used.
        offsets_s: ``(D,)`` candidate offsets searched, ``corr``: ``(D,)`` their correlation.
    """

    offset_ns: int
    peak_corr: float
    n_intervals: int
    offsets_s: np.ndarray
    corr: np.ndarray


def flow_rates(images: Iterable[np.ndarray], t_ns: np.ndarray, calib: CameraCalib, *,
               max_side: int = 320, n_corners: int = 300, progress: bool = False) -> FlowRates:
    """Camera rotation rates from consecutive ``(H, W)`` uint8 frames stamped ``t_ns (F,)``.

    Frames are downscaled so the longer side is at most ``max_side`` (rates do not depend
    on scale); one frame is held at a time.
    """
    from tqdm import tqdm

    t = np.asarray(t_ns, np.int64)
    s = min(1.0, max_side / max(calib.width, calib.height))
    fx, fy, cx, cy = calib.fx * s, calib.fy * s, calib.cx * s, calib.cy * s
    lk = {"winSize": (21, 21), "maxLevel": 3,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    w = np.zeros((max(len(t) - 1, 0), 3))
    valid = np.zeros(len(w), bool)
    prev = None
    n = 0
    for i, img in enumerate(tqdm(images, total=len(t), desc="offset: flow", unit="frame",
                                 disable=None if progress else True, leave=False)):
        n = i + 1
        if i >= len(t):
            break
        cur = img if s == 1.0 else cv2.resize(img, None, fx=s, fy=s,
                                                interpolation=cv2.INTER_AREA)
        if prev is not None:
            res = _similarity(prev, cur, n_corners, lk)
            if res is not None:
                M = res
                du, dv = M @ np.array([cx, cy, 1.0]) - np.array([cx, cy])
                theta = float(np.arctan2(M[1, 0], M[0, 0]))
                dt = (t[i] - t[i - 1]) * 1e-9
                w[i - 1] = (dv / fy / dt, -du / fx / dt, -theta / dt)
                valid[i - 1] = True
        prev = cur
    if n != len(t):
        raise LogError(f"offset estimation: {len(t)} frame stamps but {n} images")
    return FlowRates(t[:-1], t[1:], w, valid)


def _similarity(prev: np.ndarray, cur: np.ndarray, n_corners: int, lk: dict) -> np.ndarray | None:
    """``(2, 3)`` similarity mapping ``prev`` pixels to ``cur`` pixels, or None."""
    p0 = cv2.goodFeaturesToTrack(prev, n_corners, 0.01, 5)
    if p0 is None or len(p0) < 8:
        return None
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **lk)
    ok = st.ravel() == 1
    if ok.sum() < 8:
        return None
    M, _ = cv2.estimateAffinePartial2D(p0[ok], p1[ok], method=cv2.RANSAC,
                                       ransacReprojThreshold=1.0)
    return M


def mocap_body_rates(t_ns: np.ndarray, q_mocap_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame rates from mocap attitudes ``(K, 4) wxyz`` -> ``(t_mid_ns (K-1,), (K-1, 3))``."""
    R = Rotation.from_quat(np.asarray(q_mocap_body)[:, [1, 2, 3, 0]])
    dt = np.diff(t_ns) * 1e-9
    w = (R[:-1].inv() * R[1:]).as_rotvec() / dt[:, None]
    return t_ns[:-1] + np.diff(t_ns) // 2, w


def _interval_means(t_ref_s: np.ndarray, cum: np.ndarray, t0_s: np.ndarray,
                    t1_s: np.ndarray) -> np.ndarray:
    """Mean of the reference over ``[t0, t1]`` for arrays of any shape -> ``(..., 3)``."""
    g0 = np.stack([np.interp(t0_s, t_ref_s, cum[:, k]) for k in range(3)], axis=-1)
    g1 = np.stack([np.interp(t1_s, t_ref_s, cum[:, k]) for k in range(3)], axis=-1)
    return (g1 - g0) / (t1_s - t0_s)[..., None]


def _highpass(x: np.ndarray, win: int) -> np.ndarray:
    """Remove the centred moving average (length ``win`` samples) along axis -2."""
    return x - uniform_filter1d(x, size=win, axis=-2, mode="nearest") if win > 1 else x


def estimate_offset(flow: FlowRates, t_ref_ns: np.ndarray, w_ref_cam_radps: np.ndarray, *,
                    max_offset_s: float = 0.2, step_s: float = 5e-4, highpass_s: float = 0.5,
                    min_corr: float = 0.3, what: str = "imu") -> OffsetEstimate:
    """The lag of a reference rate stream behind the camera clock.

    Args:
        flow: rates seen by the camera (:func:`flow_rates`).
        t_ref_ns: ``(M,)`` reference stamps; ``w_ref_cam_radps``: ``(M, 3)`` its rates
            already rotated into the camera frame.
        max_offset_s: search ``[-max, +max]`` in steps of ``step_s``.
        highpass_s: moving-average length removed from both signals (drops ``v / h``).
        min_corr: below this peak correlation the estimate is refused.

    Raises:
        LogError: too few intervals, too little rotation, or the peak at the search edge.
    """
    t0 = (flow.t0_ns[flow.valid] - t_ref_ns[0]) * 1e-9
    t1 = (flow.t1_ns[flow.valid] - t_ref_ns[0]) * 1e-9
    obs = flow.w_cam_radps[flow.valid]
    t_ref = (np.asarray(t_ref_ns) - t_ref_ns[0]) * 1e-9
    # Only intervals that stay inside the reference for every candidate shift.
    inside = (t0 - max_offset_s >= t_ref[0]) & (t1 + max_offset_s <= t_ref[-1])
    t0, t1, obs = t0[inside], t1[inside], obs[inside]
    if len(t0) < 20:
        raise LogError(f"time offset ({what}): only {len(t0)} frame intervals overlap the "
                       f"{what} stream within +-{max_offset_s} s (need 20)")
    w = np.asarray(w_ref_cam_radps, float)
    cum = np.vstack([np.zeros((1, 3)),
                     np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t_ref)[:, None], axis=0)])
    offsets = np.arange(-max_offset_s, max_offset_s + step_s / 2, step_s)
    win = max(1, int(round(highpass_s / float(np.median(t1 - t0)))))
    a = _highpass(obs, win).ravel()
    a = (a - a.mean()) / (np.linalg.norm(a - a.mean()) + 1e-300)
    corr = np.empty(len(offsets))
    for lo in range(0, len(offsets), 64):  # chunks bound memory: (64, N, 3)
        d = offsets[lo:lo + 64, None]
        pred = _highpass(_interval_means(t_ref, cum, t0[None] + d, t1[None] + d), win)
        pred = pred.reshape(len(d), -1)
        pred = pred - pred.mean(axis=1, keepdims=True)
        corr[lo:lo + 64] = pred @ a / (np.linalg.norm(pred, axis=1) + 1e-300)
    k = int(np.argmax(corr))
    if k in (0, len(offsets) - 1):
        raise LogError(f"time offset ({what}): best match at the edge of +-{max_offset_s} s; "
                       "widen --max-offset-s or give the offset")
    if corr[k] < min_corr:
        raise LogError(f"time offset ({what}): rotation seen by the camera and by {what} "
                       f"correlate only {corr[k]:.2f} (< {min_corr}): too little rotation, or an "
                       f"offset beyond +-{max_offset_s} s")
    c0, c1, c2 = corr[k - 1: k + 2]
    den = c0 - 2 * c1 + c2
    frac = 0.5 * (c0 - c2) / den if den < 0 else 0.0
    off_s = offsets[k] + float(np.clip(frac, -1, 1)) * step_s
    return OffsetEstimate(int(round(off_s * 1e9)), float(corr[k]), len(t0), offsets, corr)
