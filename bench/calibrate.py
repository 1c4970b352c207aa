"""``bench calibrate LOG``: what a recording does not state, estimated from the log itself.

The tracked feature flow (the shared tracker, :mod:`bench.tracking`: ORB candidates and
pyramidal LK with a forward-backward check) is fitted against the flow that the motion
capture predicts over a flat floor (docs/real_flights.md). For a feature seen at pixel
``p0`` of frame ``k``:

1. undistort ``p0`` (OpenCV's radial model, :meth:`bench.exactflow.ExactFlow.undistort`)
   into a ray of the camera at ``t_k``, whose pose is the mocap body pose at ``t_k + d``
   (``d``: the mocap stamps' lateness, the docs/importers.md convention) times the
   mounting ``R_body_camera``;
2. intersect the ray with the floor ``z = floor_z`` (world frame): the surface point;
3. project that point into the camera at ``t_{k+1}`` and distort it back: the predicted
   ``p1``. The residual is predicted minus tracked ``p1`` (px).

Estimated: the ground-truth attitude's convention (as stated, or conjugated, and
turned by a multiple of 90 degrees about the vertical: recordings that state qx qy qz
only, or whose attitude is in another frame than their positions, need it), the mounting
(the best of the 24 axis-aligned rotations, then refined by a small rotation), ``d``,
the focal length (``fx`` and ``fy`` scaled together, their ratio kept), the principal
point, radial ``k1`` and ``k2`` and the floor height (it sets the metric scale of the
translation flow, so it cannot be assumed). The refinement is
:func:`scipy.optimize.least_squares` with a soft-L1 loss (1 px scale); frame pairs whose
median residual is over 3x the median pair's (a wrong stamp, a moving object) are left
out and the fit repeated (up to 3 times). Uncertainties are 1 sigma from a sandwich
covariance clustered by blocks of consecutive frame pairs: features of one pair, and
pairs close in time, share their timing and motion errors, so treating them as
independent would overstate what the fit knows. A clock check then fits the offset per
window of frames: a window far from the global offset has stamps no single offset
explains, and ``--crop`` keeps the longest run of consistent windows.
"""

from __future__ import annotations

import itertools
import json
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation, Slerp

from bench.calib import CameraCalib
from bench.errors import BenchError, LogError
from bench.exactflow import ExactFlow
from bench.logio import FlightLog, open_log, stated_floor_z_m
from bench.results import atomic_write_bytes
from bench.tracking import TRACKER_DEFAULTS, detect_orb, lk_params, orb_detector, track_lk

#: Parameter names of the refinement, in the order of the parameter vector.
PARAMS = ("rot_x_rad", "rot_y_rad", "rot_z_rad", "offset_s", "f_px", "cx_px", "cy_px", "k1",
          "k2", "floor_z_m")
#: Consecutive frame pairs per cluster of the sandwich covariance (:func:`_cluster_cov`).
CLUSTER_PAIRS = 10
#: Ground-truth smoothing before the motion is interpolated (:class:`MotionModel`), s.
MOCAP_SMOOTH_S = 0.1
#: A clock-check window is consistent when its own offset is within this of the global
#: one and its median error at the global offset at most ``CROP_ERR_RATIO`` times the
#: fit's (:func:`consistent_frames`).
CROP_OFFSET_S = 0.025
CROP_ERR_RATIO = 2.0
#: Groups ``--fix`` accepts, and the parameters each holds at its initial value.
FIXABLE = {"mounting": ("rot_x_rad", "rot_y_rad", "rot_z_rad"), "offset": ("offset_s",),
           "focal": ("f_px",), "pp": ("cx_px", "cy_px"), "k1": ("k1",), "k2": ("k2",),
           "floor": ("floor_z_m",)}


def axis_rotations() -> list[np.ndarray]:
    """The 24 proper rotations whose matrices are signed permutations."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def nearest_axis_rotation(R: np.ndarray) -> np.ndarray:
    """The axis-aligned rotation closest to ``R`` (smallest angle between them)."""
    return min(axis_rotations(), key=lambda A: _angle_rad(A.T @ R))


def _angle_rad(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


@dataclass
class TrackedPairs:
    """Features tracked between consecutive frames (observed, distorted pixels).

    Attributes:
        t0_ns, t1_ns: ``(P,)`` stamps of the two frames of each pair.
        frame0: ``(P,)`` index of each pair's first frame in the log.
        pair: ``(N,)`` pair index of each feature.
        p0_px, p1_px: ``(N, 2)`` the feature in the first / second frame.
    """

    t0_ns: np.ndarray
    t1_ns: np.ndarray
    frame0: np.ndarray
    pair: np.ndarray
    p0_px: np.ndarray
    p1_px: np.ndarray

    def subset(self, keep_pairs: np.ndarray) -> TrackedPairs:
        """Only the pairs where ``keep_pairs`` ``(P,)`` is True (renumbered)."""
        new = np.cumsum(keep_pairs) - 1
        f = keep_pairs[self.pair]
        return TrackedPairs(self.t0_ns[keep_pairs], self.t1_ns[keep_pairs],
                            self.frame0[keep_pairs], new[self.pair[f]], self.p0_px[f],
                            self.p1_px[f])


def track_pairs(log: FlightLog, *, max_features: int = 64, grid: int = 4,
                start: int = 0, stop: int | None = None, stride: int = 1) -> TrackedPairs:
    """Track ORB candidates of frame ``k`` into ``k + 1`` with the shared LK.

    Up to ``max_features`` per pair, the strongest ORB responses of each cell of a
    ``grid`` x ``grid`` partition of the image (a spread over the frame is what lets
    the fit see the lens); forward-backward checked (0.5 px).
    """
    conf = dict(TRACKER_DEFAULTS)
    orb, lk = orb_detector(conf), lk_params(conf)
    cam = log.calib.camera
    stop = len(log) - 1 if stop is None else min(stop, len(log) - 1)
    per_cell = max(1, max_features // (grid * grid))
    t0, t1, fr, pair, a, b = [], [], [], [], [], []
    prev = log.read_image(start) if start < stop else None
    for k in range(start, stop):
        cur = log.read_image(k + 1)
        if (k - start) % stride == 0:
            cand = detect_orb(orb, prev)
            if len(cand):
                cell = (np.clip((cand.points_px[:, 0] * grid / cam.width).astype(int), 0,
                                grid - 1) * grid
                        + np.clip((cand.points_px[:, 1] * grid / cam.height).astype(int), 0,
                                  grid - 1))
                order = np.lexsort((-cand.response, cell))
                rank = np.arange(len(order)) - np.searchsorted(cell[order], cell[order])
                sel = order[rank < per_cell]
                p0 = cand.points_px[sel]
                p1, ok = track_lk(prev, cur, p0, lk, fb_check=True, fb_max_px=0.5)
                if ok.sum() >= 4:
                    t0.append(int(log.frame_t_ns[k]))
                    t1.append(int(log.frame_t_ns[k + 1]))
                    fr.append(k)
                    pair.append(np.full(int(ok.sum()), len(t0) - 1))
                    a.append(p0[ok])
                    b.append(p1[ok])
        prev = cur
    if len(t0) < 10:
        raise LogError(f"{log.path}: only {len(t0)} frame pairs with tracked features; "
                       "calibration needs at least 10")
    return TrackedPairs(np.asarray(t0, np.int64), np.asarray(t1, np.int64),
                        np.asarray(fr), np.concatenate(pair),
                        np.concatenate(a).astype(np.float64),
                        np.concatenate(b).astype(np.float64))


def attitude_frames() -> list[tuple[np.ndarray, bool]]:
    """``(R, conjugate)`` conventions a recording's attitude may silently use, relative to
    its positions: the quaternion as stated or conjugated (a mocap <- body quaternion
    read as body <- mocap, or a qw sign chosen wrongly), left-multiplied by one of the 8
    axis-aligned rotations that keep the vertical vertical (a yaw by a multiple of 90
    degrees, with or without z flipped)."""
    vert = [R for R in axis_rotations() if abs(R[2, 2]) == 1.0]
    vert.sort(key=lambda R: _angle_rad(R))  # the identity first
    return [(R, c) for c in (False, True) for R in vert]


class MotionModel:
    """Body poses from the log's ground truth at any time (slerp, linear position).

    ``R_att`` and ``conjugate``: the attitude convention (:func:`attitude_frames`):
    ``R_world_body = R_att @ R(q)`` with ``q`` conjugated first if asked.
    """

    def __init__(self, log: FlightLog, R_att: np.ndarray | None = None,
                 conjugate: bool = False, smooth_s: float = MOCAP_SMOOTH_S) -> None:
        from scipy.signal import savgol_filter

        gt = log.groundtruth
        self.t0_ns = int(gt.t_ns[0])
        self.t_s = (gt.t_ns - self.t0_ns) * 1e-9
        self.p_m = np.asarray(gt.p_world_m, float)
        q = np.asarray(gt.q_world_body, float).copy()
        q[np.cumprod(np.r_[1.0, np.sign(np.sum(q[1:] * q[:-1], axis=1) + 1e-300)]) < 0] *= -1
        win = int(round(smooth_s / float(np.median(np.diff(self.t_s))))) | 1
        if win >= 5 and len(q) > win:
            # Per-sample mocap noise (0.3 mm, 1 mrad) moves the predicted flow between
            # frames 1/60 s apart by about as much as LK's own error: a cubic fit over
            # ``smooth_s`` keeps the motion and drops most of the noise.
            self.p_m = savgol_filter(self.p_m, win, 3, axis=0)
            q = savgol_filter(q, win, 3, axis=0)
        rot = Rotation.from_quat(q[:, [1, 2, 3, 0]])
        if conjugate:
            rot = rot.inv()
        if R_att is not None:
            rot = Rotation.from_matrix(R_att) * rot
        self.R_att = np.eye(3) if R_att is None else np.asarray(R_att, float)
        self.conjugate = conjugate
        self._slerp = Slerp(self.t_s, rot)

    def pose(self, t_ns: np.ndarray, offset_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(R_world_body (N, 3, 3), p_world_m (N, 3))`` at ``t_ns + offset_s``."""
        s = np.clip((np.asarray(t_ns) - self.t0_ns) * 1e-9 + offset_s, self.t_s[0],
                    self.t_s[-1])
        p = np.column_stack([np.interp(s, self.t_s, self.p_m[:, k]) for k in range(3)])
        return self._slerp(s).as_matrix(), p


@dataclass
class Model:
    """The prediction of tracked flow from mocap, for a parameter vector (:data:`PARAMS`)."""

    pairs: TrackedPairs
    motion: MotionModel
    camera: CameraCalib
    R_axis: np.ndarray  # the axis-aligned mounting the small rotation refines
    fy_over_fx: float = 1.0

    def predict(self, x: np.ndarray) -> np.ndarray:
        """``(N, 2)`` predicted pixels of each feature in the second frame of its pair."""
        rot, d, f, cx, cy, k1, k2, zf = x[:3], x[3], x[4], x[5], x[6], x[7], x[8], x[9]
        cam = self.camera
        dist = np.array([k1, k2, *np.asarray(cam.distortion, float)[2:5]])
        K = np.array([[f, 0.0, cx], [0.0, f * self.fy_over_fx, cy], [0.0, 0.0, 1.0]])
        lens = ExactFlow(frame_t_ns=np.zeros(1, np.int64), R_world_camera=np.eye(3)[None],
                         c_world_m=np.zeros((1, 3)), K=K, distortion=dist,
                         image_size=(cam.width, cam.height))
        R_bc = self.R_axis @ Rotation.from_rotvec(rot).as_matrix()
        t_bc = np.asarray(cam.t_body_camera_m, float)
        pr = self.pairs
        Ra, pa = self.motion.pose(pr.t0_ns, d)
        Rb, pb = self.motion.pose(pr.t1_ns, d)
        Rwc_a, Rwc_b = Ra @ R_bc, Rb @ R_bc
        ca, cb = pa + Ra @ t_bc, pb + Rb @ t_bc
        i = pr.pair
        xy = lens.undistort(pr.p0_px)
        ray = np.einsum("nij,nj->ni", Rwc_a[i], np.c_[xy, np.ones(len(xy))])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (zf - ca[i, 2]) / ray[:, 2]
            X = ca[i] + np.where(s > 0, s, np.nan)[:, None] * ray
            Xc = np.einsum("nji,nj->ni", Rwc_b[i], X - cb[i])
            z = np.where(Xc[:, 2] > 1e-6, Xc[:, 2], np.nan)
            return lens.distort(Xc[:, :2] / z[:, None])

    def residual(self, x: np.ndarray) -> np.ndarray:
        """``(2N,)`` predicted minus tracked pixels (a feature off the model: 50 px)."""
        r = self.predict(x) - self.pairs.p1_px
        return np.nan_to_num(r, nan=50.0, posinf=50.0, neginf=50.0).ravel()


def _robust_cost(r: np.ndarray) -> float:
    """Median feature error (px): a cost that a wrong mounting cannot hide in outliers."""
    return float(np.median(np.hypot(r[0::2], r[1::2])))


@dataclass
class Estimate:
    """One estimated quantity: value, 1-sigma uncertainty, value before calibration."""

    name: str
    value: float
    sigma: float
    initial: float
    unit: str
    fixed: bool = False


@dataclass
class CalibrationResult:
    """What :func:`calibrate` found (and what :func:`write` applies)."""

    log: str
    R_body_camera: np.ndarray
    R_axis: np.ndarray
    R_att: np.ndarray
    conjugate: bool
    refine_deg: float
    refine_sigma_deg: float
    candidates: list[tuple[float, np.ndarray, bool, np.ndarray, float]]
    estimates: dict[str, Estimate]
    n_pairs: int
    n_features: int
    n_pairs_dropped: int
    rms_px: float
    median_px: float
    rms_initial_px: float
    median_initial_px: float
    camera: CameraCalib
    windows: list[dict[str, float]]
    seconds: float
    notes: list[str] = field(default_factory=list)

    @property
    def attitude_ok(self) -> bool:
        """True when the ground-truth attitude fits as stated (no convention change)."""
        return not self.conjugate and np.allclose(self.R_att, np.eye(3))

    def to_dict(self) -> dict[str, Any]:
        return {"log": self.log, "R_body_camera": self.R_body_camera.tolist(),
                "R_axis": self.R_axis.tolist(), "attitude_R": self.R_att.tolist(),
                "attitude_conjugated": self.conjugate, "refine_deg": self.refine_deg,
                "refine_sigma_deg": self.refine_sigma_deg,
                "estimates": {k: {"value": e.value, "sigma": e.sigma, "initial": e.initial,
                                  "unit": e.unit, "fixed": e.fixed}
                              for k, e in self.estimates.items()},
                "n_pairs": self.n_pairs, "n_features": self.n_features,
                "n_pairs_dropped": self.n_pairs_dropped, "rms_px": self.rms_px,
                "median_px": self.median_px, "rms_initial_px": self.rms_initial_px,
                "median_initial_px": self.median_initial_px, "windows": self.windows,
                "seconds": self.seconds, "notes": self.notes}


def _initial(log: FlightLog, floor_z_m: float | None) -> np.ndarray:
    cam = log.calib.camera
    dist = list(cam.distortion) + [0.0] * 5
    if floor_z_m is None:
        floor_z_m = stated_floor_z_m(log.meta)
    return np.array([0.0, 0.0, 0.0, 0.0, cam.fx, cam.cx, cam.cy, dist[0], dist[1],
                     floor_z_m])


def _spread(n: int, k: int) -> np.ndarray:
    """``(n,)`` mask choosing about ``k`` of ``n`` items evenly."""
    keep = np.zeros(n, bool)
    keep[np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int))] = True
    return keep


def calibrate(path: str | Path, *, max_offset_s: float = 0.25, fix: tuple[str, ...] = (),
              floor_z_m: float | None = None, max_features: int = 64, stride: int = 1,
              start: int = 0, stop: int | None = None, window: int = 60,
              pairs: TrackedPairs | None = None) -> CalibrationResult:
    """Estimate mounting, mocap time offset, focal length, principal point, k1, k2 and
    the floor height of the log at ``path`` from its own images and ground truth.

    Args:
        max_offset_s: half-width of the coarse time-offset search.
        fix: groups of :data:`FIXABLE` held at their initial values (calib.json's, 0 s).
            ``mounting`` also holds the attitude convention as stated.
        floor_z_m: initial floor height (default: the derived range's, else 0).
        max_features, stride, start, stop: which features and frame pairs to track.
        window: frames per window of the clock check (the offset fitted per window).
        pairs: already tracked pairs (skips the tracking pass).
    """
    t_start = time.perf_counter()
    bad = sorted(set(fix) - set(FIXABLE))
    if bad:
        raise BenchError(f"--fix: unknown group '{bad[0]}' (known: {', '.join(FIXABLE)})")
    log = open_log(path)
    cam = log.calib.camera
    if pairs is None:
        pairs = track_pairs(log, max_features=max_features, start=start, stop=stop,
                            stride=stride)
    x_init = _initial(log, floor_z_m)
    fy_fx = cam.fy / cam.fx
    notes: list[str] = []

    def model(R_axis: np.ndarray, motion: MotionModel, pr: TrackedPairs = pairs) -> Model:
        return Model(pr, motion, cam, R_axis, fy_fx)

    # 1. Attitude convention x axis-aligned mounting, each at its best coarse offset, on
    #    about 120 pairs spread over the log.
    few = pairs.subset(_spread(len(pairs.t0_ns), 120))
    offsets = np.zeros(1) if "offset" in fix else \
        np.arange(-max_offset_s, max_offset_s + 1e-9, 0.02)
    if "mounting" in fix:
        combos = [(np.eye(3), False, np.asarray(cam.R_body_camera, float))]
    else:
        combos = [(Ra, c, R) for Ra, c in attitude_frames() for R in axis_rotations()]
    motions: dict[tuple[bytes, bool], MotionModel] = {}
    cands = []
    for R_att, conj, R in combos:
        key = (R_att.tobytes(), conj)
        if key not in motions:
            motions[key] = MotionModel(log, R_att, conj)
        m = model(R, motions[key], few)
        cost, d = min((_robust_cost(m.residual(np.r_[x_init[:3], d, x_init[4:]])), d)
                      for d in offsets)
        cands.append((cost, R_att, conj, R, float(d)))
    cands.sort(key=lambda c: c[0])
    _, R_att, conj, R_axis, d0 = cands[0]
    motion = motions[(R_att.tobytes(), conj)]
    x0 = x_init.copy()
    if "offset" not in fix:  # 2. the offset, finer, at that choice
        m = model(R_axis, motion)
        fine = d0 + np.arange(-0.02, 0.0201, 0.001)
        x0[3] = min(fine, key=lambda d: _robust_cost(m.residual(np.r_[x0[:3], d, x0[4:]])))
    r_init = model(R_axis, motion).residual(x0)
    # 3. Everything together; pairs the fit cannot explain (over 3x the median pair's
    #    error: a wrong stamp, a moving object) left out and the fit repeated, 3 times.
    free = np.array([not any(p in FIXABLE[g] for g in fix) for p in PARAMS])
    keep = np.ones(len(pairs.t0_ns), bool)
    x = x0
    for _ in range(3):
        x = _refine(model(R_axis, motion, pairs.subset(keep)), x, free)
        per_pair = _pair_median(model(R_axis, motion).residual(x), pairs)
        new = per_pair <= max(3.0 * float(np.median(per_pair[keep])), 0.5)
        if (new == keep).all():
            break
        keep = new
    pairs_kept = pairs.subset(keep)
    m = model(R_axis, motion, pairs_kept)
    r = m.residual(x)
    cov = _cluster_cov(m, x, free, r, pairs_kept.pair)
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    R_bc = R_axis @ Rotation.from_rotvec(x[:3]).as_matrix()
    if not np.allclose(nearest_axis_rotation(R_bc), R_axis):
        notes.append("the refined mounting is nearer another axis-aligned rotation")
    ang = float(np.linalg.norm(x[:3]))
    axis = x[:3] / ang if ang > 0 else np.zeros(3)
    rot_cov = cov[:3, :3]
    ang_sig = float(np.sqrt(max(axis @ rot_cov @ axis, 0.0))) if ang > 0 else \
        float(np.sqrt(np.trace(rot_cov) / 3))
    units = {"offset_s": ("time offset (mocap late by)", "ms", 1e3),
             "f_px": ("focal length fx", "px", 1.0), "cx_px": ("principal point cx", "px", 1.0),
             "cy_px": ("principal point cy", "px", 1.0), "k1": ("radial k1", "", 1.0),
             "k2": ("radial k2", "", 1.0), "floor_z_m": ("floor height z", "m", 1.0)}
    est = {}
    for i, p in enumerate(PARAMS[3:], start=3):
        label, unit, sc = units[p]
        est[p] = Estimate(label, float(x[i] * sc), float(sig[i] * sc),
                          float(x_init[i] * sc), unit, fixed=not free[i])
    dist = list(cam.distortion) + [0.0] * (5 - len(cam.distortion))
    dist[0], dist[1] = float(x[7]), float(x[8])
    new_cam = replace(cam, fx=float(x[4]), fy=float(x[4] * fy_fx), cx=float(x[5]),
                      cy=float(x[6]), distortion=tuple(dist), R_body_camera=R_bc)
    windows = _clock_check(model(R_axis, motion), x, pairs, window)
    e0, e = np.hypot(r_init[0::2], r_init[1::2]), np.hypot(r[0::2], r[1::2])
    return CalibrationResult(
        log=str(path), R_body_camera=R_bc, R_axis=R_axis, R_att=R_att, conjugate=conj,
        refine_deg=float(np.degrees(ang)), refine_sigma_deg=float(np.degrees(ang_sig)),
        candidates=cands, estimates=est, n_pairs=len(pairs.t0_ns),
        n_features=len(pairs.pair), n_pairs_dropped=int((~keep).sum()),
        rms_px=float(np.sqrt(np.mean(e ** 2))), median_px=float(np.median(e)),
        rms_initial_px=float(np.sqrt(np.mean(e0 ** 2))), median_initial_px=float(np.median(e0)),
        camera=new_cam, windows=windows, seconds=time.perf_counter() - t_start, notes=notes)


def _clock_check(m: Model, x: np.ndarray, pairs: TrackedPairs,
                 window: int) -> list[dict[str, float]]:
    """Per window of ``window`` frames: the time offset that fits it best, the rest held
    at the estimate (a 1 ms grid within +-0.3 s of it). A window far from the global
    offset has stamps that no single clock offset explains (a stalling capture loop, a
    logger that shows frame ids late); its median error at the global offset says how
    much it costs."""
    out = []
    grid = x[3] + np.arange(-0.3, 0.3001, 0.001)
    lo = int(pairs.frame0.min())
    for a in range(lo, int(pairs.frame0.max()) + 1, window):
        sel = (pairs.frame0 >= a) & (pairs.frame0 < a + window)
        if sel.sum() < 5:
            continue
        mw = replace(m, pairs=pairs.subset(sel))
        costs = np.array([_robust_cost(mw.residual(np.r_[x[:3], d, x[4:]])) for d in grid])
        k = int(np.argmin(costs))
        out.append({"first_frame": a, "last_frame": min(a + window, int(pairs.frame0.max()) + 1)
                    - 1, "offset_ms": float(grid[k] * 1e3), "median_px": float(costs[k]),
                    "median_at_global_px": float(_robust_cost(mw.residual(x)))})
    return out


def _refine(m: Model, x0: np.ndarray, free: np.ndarray) -> np.ndarray:
    def fun(z: np.ndarray) -> np.ndarray:
        x = x0.copy()
        x[free] = z
        return m.residual(x)

    scale = np.array([1e-2, 1e-2, 1e-2, 1e-3, 1.0, 1.0, 1.0, 1e-2, 1e-2, 1e-2])[free]
    sol = least_squares(fun, x0[free], loss="soft_l1", f_scale=1.0, x_scale=scale,
                        method="trf", max_nfev=200)
    x = x0.copy()
    x[free] = sol.x
    return x


def _pair_median(r: np.ndarray, pairs: TrackedPairs) -> np.ndarray:
    e = np.hypot(r[0::2], r[1::2])
    order = np.argsort(pairs.pair, kind="stable")
    bounds = np.searchsorted(pairs.pair[order], np.arange(len(pairs.t0_ns) + 1))
    return np.array([np.median(e[order[a:b]]) if b > a else np.inf
                     for a, b in zip(bounds[:-1], bounds[1:], strict=True)])


def _cluster_cov(m: Model, x: np.ndarray, free: np.ndarray, r: np.ndarray,
                 pair: np.ndarray) -> np.ndarray:
    """``(10, 10)`` sandwich covariance of the soft-L1 fit, clustered by blocks of
    :data:`CLUSTER_PAIRS` consecutive frame pairs (zero rows and columns for fixed
    parameters). The clock check shows the timing error wanders over tens of frames; a
    cluster per pair would count each of its frames as independent evidence."""
    idx = np.flatnonzero(free)
    steps = np.array([1e-5, 1e-5, 1e-5, 1e-5, 1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5])
    J = np.empty((len(r), len(idx)))
    for j, i in enumerate(idx):
        xp, xm = x.copy(), x.copy()
        xp[i] += steps[i]
        xm[i] -= steps[i]
        J[:, j] = (m.residual(xp) - m.residual(xm)) / (2 * steps[i])
    w = 1.0 / np.sqrt(1.0 + r ** 2)  # soft-L1 IRLS weights, f_scale 1 px
    A = J.T @ (w[:, None] * J)
    g = J * (w * r)[:, None]
    cluster = np.repeat(pair // CLUSTER_PAIRS, 2)
    G = np.zeros((int(cluster.max()) + 1, len(idx)))
    np.add.at(G, cluster, g)
    Ainv = np.linalg.pinv(A)
    cov = np.zeros((len(PARAMS), len(PARAMS)))
    cov[np.ix_(idx, idx)] = Ainv @ (G.T @ G) @ Ainv
    return cov


def _mat(R: np.ndarray, fmt: str = "+.0f") -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:{fmt}}" for v in row) + "]" for row in R) + "]"


def format_result(res: CalibrationResult) -> str:
    """The report ``bench calibrate`` prints."""
    lines = [f"bench calibrate {res.log}",
             f"  {res.n_pairs} frame pairs, {res.n_features} tracked features (ORB + LK, "
             f"bench/tracking.py); {res.n_pairs_dropped} pairs left out of the final fit "
             "(median error over 3x the median pair's)"]
    c = res.candidates
    att = ("as stated" if res.attitude_ok else
           f"{'conjugated, ' if res.conjugate else ''}then rotated by {_mat(res.R_att)}")
    lines.append(f"  ground-truth attitude convention: {att}")
    if not res.attitude_ok:
        keys = (["quaternion_w_sign: (the other sign), or quaternion_convention: jpl"]
                if res.conjugate else []) + ["attitude_frame: " + _mat(res.R_att, "+.0f")
                                             .replace("+", "")]
        lines.append("    -> re-import with the mapping's mocap entry: " + "; ".join(keys)
                     + " (the estimates below assume it)")
    nxt = f"; next best {c[1][0]:.2f} px" if len(c) > 1 else " (held: --fix mounting)"
    lines.append("  mounting R_body_camera, best axis-aligned: " + _mat(res.R_axis)
                 + f" (median error {c[0][0]:.2f} px at its best offset{nxt})")
    lines.append(f"  refined by {res.refine_deg:.2f} +- {res.refine_sigma_deg:.2f} deg: "
                 + _mat(res.R_body_camera, "+.4f"))
    lines.append(f"  {'parameter':<33} {'before':>10} {'estimate':>10} {'+- 1 sigma':>10}")
    for e in res.estimates.values():
        name = e.name + (f" ({e.unit})" if e.unit else "")
        tail = "  (fixed)" if e.fixed else ""
        lines.append(f"  {name:<33} {e.initial:>10.4g} {e.value:>10.4g} {e.sigma:>10.2g}{tail}")
    lines.append(f"  fit residual (predicted - tracked): median {res.median_px:.3f} px, rms "
                 f"{res.rms_px:.3f} px over the pairs kept (before the refinement: median "
                 f"{res.median_initial_px:.3f} px, rms {res.rms_initial_px:.3f} px)")
    if res.windows:
        lines.append("  clock check, the offset fitted per window of frames (others held):")
        lines.append(f"    {'frames':>11} {'offset (ms)':>11} {'median (px)':>11} "
                     f"{'at global (px)':>14}")
        for w in res.windows:
            lines.append(f"    {w['first_frame']:>5}-{w['last_frame']:<5} "
                         f"{w['offset_ms']:>11.1f} {w['median_px']:>11.2f} "
                         f"{w['median_at_global_px']:>14.2f}")
    lines.extend(f"  note: {n}" for n in res.notes)
    return "\n".join(lines)


def consistent_frames(res: CalibrationResult) -> tuple[int, int] | None:
    """``(first, last)`` frame of the longest run of consistent clock-check windows, or
    None when every window is consistent (nothing to crop)."""
    d = res.estimates["offset_s"].value / 1e3
    ok = [abs(w["offset_ms"] / 1e3 - d) <= CROP_OFFSET_S
          and w["median_at_global_px"] <= CROP_ERR_RATIO * res.median_px for w in res.windows]
    if all(ok) or not any(ok):
        return None
    best, run = (0, -1), None
    for i, good in enumerate(ok + [False]):
        if good and run is None:
            run = i
        elif not good and run is not None:
            if i - run > best[1] - best[0] + 1:
                best = (run, i - 1)
            run = None
    return res.windows[best[0]]["first_frame"], res.windows[best[1]]["last_frame"] + 1


def make_truth_case(path: str | Path, duration_s: float = 4.0) -> np.ndarray:
    """A generated log whose calib.json is wrong the way a recording's is, for tests and
    docs: a spiral through a k1 = -0.3 lens (240x160, f = 240 px, 30 Hz), its calib.json
    stating the mounting turned by 90 degrees about z and off by a small rotation, a focal
    length 5 % too long and no distortion, its ground truth stamped 20 ms late. Returns
    the true mounting."""
    from bench.synth.generate import FlightSpec, generate_log
    from bench.synth.motion import MotionParams
    from bench.synth.render import CameraParams

    spec = FlightSpec(
        name="calibrate_truth", scene="gravel", seed=5,
        motion=MotionParams(kind="spiral", speed_mps=0.6, duration_s=duration_s,
                            altitude_m=0.8, hover_s=0.3, ramp_s=0.5, spiral_dz_m=0.3,
                            spiral_period_s=4.0, jitter_att_rad=0.03, seed=1),
        camera=CameraParams(width=240, height=160, fx=240.0, fy=240.0, cx=120.0, cy=80.0,
                            k1=-0.3, k2=0.0, rate_hz=30.0))
    log = generate_log(spec, path)
    doc = json.loads((log / "calib.json").read_text())
    cam = doc["camera"]
    R_true = np.array(cam["R_body_camera"])
    cam["R_body_camera"] = (Rotation.from_euler("z", 90, degrees=True).as_matrix() @ R_true
                            @ Rotation.from_rotvec([0.02, -0.015, 0.01]).as_matrix()).tolist()
    cam["fx"], cam["fy"] = 1.05 * cam["fx"], 1.05 * cam["fy"]
    cam["distortion"] = [0.0] * 5
    (log / "calib.json").write_text(json.dumps(doc))
    lines = (log / "groundtruth.csv").read_text().splitlines()
    rows = [f"{int(t) + TRUTH_OFFSET_NS},{rest}"
            for t, rest in (ln.split(",", 1) for ln in lines[1:])]
    (log / "groundtruth.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    return R_true


#: The truth case's injected mocap lateness (:func:`make_truth_case`).
TRUTH_OFFSET_NS = 20_000_000


def _backup(path: Path) -> Path:
    """A free ``<name>.before-calibrate[.N]`` beside ``path``; ``path`` copied there."""
    k = 0
    while True:
        dst = path.with_name(path.name + ".before-calibrate" + (f".{k}" if k else ""))
        if not dst.exists():
            shutil.copy2(path, dst)
            return dst
        k += 1


def write(res: CalibrationResult, *, crop: bool = False) -> list[str]:
    """Apply the estimate to the log: calib.json's camera, and the time offset to the
    streams on the mocap clock (ground truth, and sensors derived from it); with
    ``crop``, keep only the frames of :func:`consistent_frames`. The old files are kept
    beside the new (``*.before-calibrate``). Returns what was done.

    Raises:
        LogError: the attitude convention must change (that needs a re-import: the
            derived sensors depend on it), or the result does not validate.
    """
    from bench.calib import LogCalib

    if not res.attitude_ok:
        raise LogError(f"{res.log}: the ground-truth attitude fits only "
                       + ("conjugated and " if res.conjugate else "")
                       + f"rotated by {_mat(res.R_att)}; re-import with the mapping's mocap."
                       + ("quaternion_w_sign (or quaternion_convention) and mocap."
                          if res.conjugate else "") + "attitude_frame set accordingly "
                       "(docs/real_flights.md), then calibrate again")
    folder = Path(res.log)
    log = open_log(folder)
    done = []
    if crop:
        span = consistent_frames(res)
        if span is not None:
            p = folder / "frames.csv"
            lines = p.read_text().splitlines()
            rows = lines[1:][span[0]:span[1]]
            _backup(p)
            _atomic_write(p, "\n".join([lines[0], *rows]) + "\n")
            done.append(f"frames.csv: kept frames {span[0]}-{span[1] - 1} of {len(log)}, the "
                        "longest run whose clock is consistent (the clock check)")
    calib_path = folder / "calib.json"
    doc = json.loads(calib_path.read_text())
    doc["camera"] = res.camera.to_dict()
    LogCalib.from_dict(doc)  # refuse to write what would not load
    done.append(f"calib.json updated (old: {_backup(calib_path).name})")
    _atomic_write(calib_path, json.dumps(doc, indent=2) + "\n")
    d_ns = int(round(res.estimates["offset_s"].value * 1e6))
    if d_ns and not res.estimates["offset_s"].fixed:
        derived = log.meta.get("provenance", {}).get("derived", {}) or {}
        streams = ["groundtruth.csv"] + [f"{s}.csv" for s in ("imu", "range")
                                         if any(k in derived for k in
                                                (("gyro", "accel") if s == "imu" else (s,)))]
        for name in streams:
            p = folder / name
            lines = p.read_text().splitlines()
            out = [lines[0]]
            for line in lines[1:]:
                t, rest = line.split(",", 1)
                out.append(f"{int(t) - d_ns},{rest}")
            _backup(p)
            _atomic_write(p, "\n".join(out) + "\n")
        done.append(f"{', '.join(streams)}: stamps moved by {-d_ns / 1e6:+.3f} ms (the mocap "
                    "clock's lateness removed)")
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text())
    derived = meta.get("provenance", {}).get("derived", {}) or {}
    floor = res.estimates["floor_z_m"]
    if isinstance(derived.get("range"), dict) and not floor.fixed:
        done.append(_rederive_range(folder, derived["range"], floor.value, doc))
        _atomic_write(calib_path, json.dumps(doc, indent=2) + "\n")
    meta.setdefault("provenance", {}).setdefault("calibrated", []).append(
        {**res.to_dict(), "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    _atomic_write(meta_path, json.dumps(meta, indent=2) + "\n")
    try:
        open_log(folder)
    except LogError as exc:
        raise LogError(f"{folder}: the calibrated log does not validate ({exc}); the "
                       "previous files are beside it (*.before-calibrate)") from exc
    return done


def _rederive_range(folder: Path, prov: dict, floor_z_m: float, doc: dict) -> str:
    """range.csv derived again from the (shifted) ground truth at the estimated floor
    height; ``prov`` (meta.json's provenance.derived.range) and ``doc`` (calib.json)
    updated in place."""
    from bench.importers.derive import DeriveOptions, derive_range
    from bench.logio import GT_COLUMNS, GT_VEL_COLUMNS, RANGE_COLUMNS, open_log

    log = open_log(folder)
    gt_t = log.groundtruth.t_ns
    raw = np.loadtxt(folder / "groundtruth.csv", delimiter=",", skiprows=1, ndmin=2)
    assert raw.shape[1] in (len(GT_COLUMNS), len(GT_COLUMNS) + len(GT_VEL_COLUMNS))
    mc = log.calib.mocap
    opts = DeriveOptions(streams=("range",), range_rate_hz=float(prov["range_rate_hz"]),
                         range_sigma_m=float(prov["range_sigma_m"]), floor_z_m=floor_z_m,
                         seed=int(prov["seed"]))
    t, r = derive_range(gt_t, raw[:, 1:], mc.R_world_mocap, mc.t_world_mocap_m,
                        np.asarray(log.calib.range.axis_body, float), opts)
    if len(t) == 0:
        raise LogError(f"{folder}: no range sample hits the floor at z = {floor_z_m:.3f} m")
    p = folder / "range.csv"
    if not (folder / "range.csv.before-calibrate").exists():
        _backup(p)
    rows = [",".join(RANGE_COLUMNS)] + [f"{int(a)},{b:.6f}" for a, b in zip(t, r, strict=True)]
    _atomic_write(p, "\n".join(rows) + "\n")
    old = float(prov.get("floor_z_m", 0.0))
    prov["floor_z_m"] = float(floor_z_m)
    doc["range"]["max_m"] = max(float(doc["range"].get("max_m", 0.0)), float(r.max()) * 1.1)
    return (f"range.csv: derived again from mocap at the estimated floor z = {floor_z_m:.4f} "
            f"m (was {old:g} m)")


def _atomic_write(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())
