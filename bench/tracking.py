"""The shared feature tracker: ORB candidates -> selection -> pyramidal LK -> eq. 15.

Every tracking method (``orb_lk``, ``ours``, ``superpoint``, the selection controls)
runs this one pipeline, so in a default run they differ only in what they plug in:

* the **detector** (ORB here; SuperPoint supplies its own candidates), and
* the **selector**: which candidates of a frame are tracked into the next one.

Per frame ``k`` (:class:`CandidateTracker.step`): LK tracks the points selected in
frame ``k-1`` into frame ``k`` and the mean displacement is the measurement (thesis
eq. 15); then candidates are detected in frame ``k`` and selected for the next step.
So each call costs one detection, one selection and one LK, and the work is done when a
real-time system would do it (on the frame's arrival).

The defaults (:data:`TRACKER_DEFAULTS`) are the single source of truth: plug-ins
include them by reference (``{**TRACKER_DEFAULTS, ...}``), never by copy.

Lens distortion: with a distorted camera (``calib.json`` coefficients not all zero) the
measurement is formed in ideal pinhole pixels: both ends of every tracked feature are
undistorted (``cv2.undistortPoints`` with ``P = K``) before the mean (eq. 15) and its
covariance, so ``disp_px`` is the displacement a pinhole camera with the same ``K``
would see. ``points_px`` / ``flow_px`` stay as observed (distorted image pixels): the
back-end undistorts them itself (:func:`bench.geometry.undistort_flow`). Without
distortion nothing is undistorted and the results are bit-identical to a pinhole run.

Stage times (``perf_counter``, ms) are returned in ``Measurement.diagnostics`` as
``stage_<name>_ms`` for ``detect``, ``select`` and ``track`` (a plug-in adds its own,
e.g. ``patches`` and ``score``); the runner summarises them per result.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Measurement, check_image
from bench.fusion.noise import mean_flow_cov_px2

#: ORB + LK parameters shared by every tracking method (orb_lk's train-suite sweep,
#: docs/baselines.md). Include by reference: ``{**TRACKER_DEFAULTS, ...}``.
TRACKER_DEFAULTS: Mapping[str, Any] = {
    # ORB (cv2.ORB_create)
    "n_features": 1000,  # candidates per frame (best Harris score over all levels)
    "fast_threshold": 10,  # FAST intensity threshold, grey levels
    "scale_factor": 1.4,  # ORB pyramid decimation ratio (inert with n_levels=1)
    "n_levels": 1,  # ORB pyramid levels
    # pyramidal LK (cv2.calcOpticalFlowPyrLK)
    "lk_window": 21,  # search window side, px (odd)
    "lk_levels": 3,  # pyramid levels above the base (0 = single level)
    "lk_max_iter": 10,  # termination: iterations per level ...
    "lk_eps": 0.03,  # ... or update below this many px
    "lk_min_eig": 1e-4,  # reject features whose gradient matrix is this degenerate
    "fb_check": False,  # forward-backward consistency check (off for the thesis method)
    "fb_max_px": 0.5,  # its maximal round-trip error, px
    # aggregation
    "min_tracked": 8,  # fewer tracked features -> invalid measurement
}

#: Keys of :data:`TRACKER_DEFAULTS` that configure LK (and so the tracking step).
LK_KEYS = ("lk_window", "lk_levels", "lk_max_iter", "lk_eps", "lk_min_eig", "fb_check",
           "fb_max_px")
#: Keys that configure the ORB candidates.
ORB_KEYS = ("n_features", "fast_threshold", "scale_factor", "n_levels")

#: The selection budget shared by ``ours`` (Algorithm 1's ``N_target``) and the controls
#: (features kept per frame), so that they keep the same number of candidates.
SELECTION_DEFAULTS: Mapping[str, Any] = {"n_keep": 200}  # tuned on train: docs/ours.md


def check_tracker_conf(c: Mapping[str, Any], owner: str) -> None:
    """Raise :class:`ParameterError` naming ``owner.key`` for an invalid tracker value."""
    checks = [
        (c["n_features"] > 0, "n_features must be > 0"),
        (c["fast_threshold"] > 0, "fast_threshold must be > 0"),
        (c["scale_factor"] > 1.0, "scale_factor must be > 1"),
        (c["n_levels"] >= 1, "n_levels must be >= 1"),
        (c["lk_window"] >= 3 and c["lk_window"] % 2 == 1, "lk_window must be odd and >= 3"),
        (c["lk_levels"] >= 0, "lk_levels must be >= 0"),
        (c["lk_max_iter"] >= 1, "lk_max_iter must be >= 1"),
        (c["lk_eps"] > 0, "lk_eps must be > 0"),
        (c["lk_min_eig"] >= 0, "lk_min_eig must be >= 0"),
        (c["fb_max_px"] > 0, "fb_max_px must be > 0"),
        (c["min_tracked"] >= 1, "min_tracked must be >= 1"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ParameterError(f"{owner}.{msg}")


def orb_detector(conf: Mapping[str, Any]) -> cv2.ORB:
    """OpenCV ORB from the :data:`ORB_KEYS` parameters."""
    return cv2.ORB_create(nfeatures=conf["n_features"], scaleFactor=conf["scale_factor"],
                          nlevels=conf["n_levels"], fastThreshold=conf["fast_threshold"])


def lk_params(conf: Mapping[str, Any]) -> dict[str, Any]:
    """Keyword arguments of ``cv2.calcOpticalFlowPyrLK`` from the ``lk_*`` parameters."""
    return {
        "winSize": (conf["lk_window"], conf["lk_window"]),
        "maxLevel": conf["lk_levels"],
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                     conf["lk_max_iter"], conf["lk_eps"]),
        "minEigThreshold": conf["lk_min_eig"],
    }


@dataclass
class Candidates:
    """Candidate features of one frame.

    Attributes:
        points_px: ``(N, 2)`` float32 ``(u, v)``, level-0 pixels.
        response: ``(N,)`` float32 detector response (ORB: Harris score), higher = stronger;
            None where nothing needs it (reading it costs a Python pass over keypoints).
        scores: ``(N,)`` float32 per-candidate scores of a selector (e.g. a CNN), or None.
    """

    points_px: np.ndarray
    response: np.ndarray | None
    scores: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points_px.shape[0])

    @classmethod
    def empty(cls) -> Candidates:
        return cls(np.zeros((0, 2), np.float32), np.zeros(0, np.float32))

    def subset(self, idx: np.ndarray) -> Candidates:
        return Candidates(self.points_px[idx],
                          None if self.response is None else self.response[idx],
                          None if self.scores is None else self.scores[idx])


def detect_orb(orb: cv2.ORB, image: np.ndarray, mask: np.ndarray | None = None, *,
               with_response: bool = True) -> Candidates:
    """ORB keypoints of a ``(H, W)`` uint8 image, with their responses if asked."""
    kps = orb.detect(image, mask)
    if not kps:
        return Candidates.empty()
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2)
    resp = np.fromiter((k.response for k in kps), np.float32, len(kps)) \
        if with_response else None
    return Candidates(np.ascontiguousarray(pts, np.float32), resp)


def track_lk(prev: np.ndarray, cur: np.ndarray, p0_px: np.ndarray, lk: Mapping[str, Any], *,
             fb_check: bool = False, fb_max_px: float = 0.5,
             init_px: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal LK of ``(N, 2)`` points from ``prev`` into ``cur``; ``init_px`` ``(N, 2)``:
    where to start the search in ``cur`` (``OPTFLOW_USE_INITIAL_FLOW``; default: at p0).

    Returns:
        ``(p1_px (N, 2) float32, ok (N,) bool)``; with ``fb_check`` a point is ok only if
        tracking it back lands within ``fb_max_px`` of where it started.
    """
    if len(p0_px) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(p0_px, np.float32).reshape(-1, 1, 2)
    if init_px is None:
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **lk)
    else:
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            prev, cur, p0, np.ascontiguousarray(init_px, np.float32).reshape(-1, 1, 2),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    ok = status.ravel().astype(bool)
    if fb_check and ok.any():
        p0b, status_b, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **lk)
        fb_err = np.linalg.norm((p0b - p0)[:, 0], axis=1)
        ok &= status_b.ravel().astype(bool) & (fb_err < fb_max_px)
    return p1.reshape(-1, 2), ok


#: An undistorted point that the lens model maps back farther than this from where it was
#: observed lies outside the region where the model is invertible (px).
LENS_ROUNDTRIP_PX = 0.05


def ideal_flow(points_px: np.ndarray, flow_px: np.ndarray, camera: CameraCalib | None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(points, flow, valid)``: ``(N, 2)`` float64 in ideal pinhole pixels of ``camera``'s
    ``K`` and ``(N,)`` bool, both ends within the lens model's invertible region.

    Both ends of each displacement are undistorted (:meth:`CameraCalib.undistort_points_px`,
    ``cv2.undistortPoints`` with ``P = K``). A strong barrel model folds back beyond some
    radius (k1 = -0.3: r = 0.70 in normalised units), and there the iteration converges
    to nothing meaningful: such a point is marked invalid when distorting its result
    again misses it by more than :data:`LENS_ROUNDTRIP_PX`. Without a camera or without
    distortion the inputs come back unchanged (the same objects) with ``valid = None``,
    so pinhole results stay bit-identical.
    """
    if camera is None or not camera.has_distortion or len(points_px) == 0:
        return points_px, flow_px, None
    n = len(points_px)
    obs = np.concatenate([points_px, points_px + flow_px]).astype(np.float64)
    both = camera.undistort_points_px(obs)
    K = camera.K
    rays = np.column_stack([(both - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(2 * n)])
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K,
                                np.asarray(camera.distortion, np.float64))
    ok = np.linalg.norm(back.reshape(-1, 2) - obs, axis=1) <= LENS_ROUNDTRIP_PX
    return both[:n], both[n:] - both[:n], ok[:n] & ok[n:]


def tracked_measurement(t_ns: int, p0_px: np.ndarray, p1_px: np.ndarray, ok: np.ndarray, *,
                        min_tracked: int, camera: CameraCalib | None = None,
                        n_detected: int | None = None,
                        scores: np.ndarray | None = None,
                        diagnostics: Mapping[str, float] | None = None,
                        extras: Mapping[str, Any] | None = None) -> Measurement:
    """Eq. 15 from tracked features: the mean displacement and the per-feature data.

    ``cov_disp_px2`` is the covariance of that mean from the flows' robust spread
    (:func:`bench.fusion.noise.mean_flow_cov_px2`), computed here once for every
    method on the shared tracker.

    With a distorted ``camera`` the mean, its covariance and the flow spread are those of
    the undistorted features (:func:`ideal_flow`); ``points_px`` / ``flow_px`` are kept
    as observed (the back-end undistorts them for exact derotation). A feature with an
    end outside the lens model's invertible region is dropped (not tracked), counted in
    ``diagnostics['n_outside_lens']``.

    Args:
        p0_px, p1_px: ``(N, 2)`` positions in the previous / current frame (image px).
        ok: ``(N,)`` bool, tracked successfully.
        min_tracked: fewer tracked features give an invalid measurement.
        camera: the log's camera (for its distortion); None: taken as pinhole.
        n_detected: candidates the ``N`` selected ones were chosen from (default ``N``).
        scores: ``(N,)`` per-feature scores of the detector or selector, if any.
    """
    diag = dict(diagnostics or {})
    pts = p0_px[ok].astype(np.float64)
    flow = p1_px[ok].astype(np.float64) - pts
    pts_i, flow_i, inside = ideal_flow(pts, flow, camera)  # eq. 15 in pinhole pixels
    if inside is not None:
        diag["n_outside_lens"] = int((~inside).sum())
        if not inside.all():
            ok = ok.copy()
            ok[np.flatnonzero(ok)[~inside]] = False
            pts, flow, pts_i, flow_i = pts[inside], flow[inside], pts_i[inside], flow_i[inside]
    n_sel, n_tr = len(p0_px), int(ok.sum())
    n_det = n_sel if n_detected is None else int(n_detected)
    counts = {"n_detected": n_det, "n_selected": n_sel, "n_tracked": n_tr,
              "diagnostics": diag, "extras": dict(extras or {})}
    if n_tr < min_tracked:
        return Measurement.invalid(t_ns, **counts)
    diag["flow_std_u_px"] = float(flow_i[:, 0].std())
    diag["flow_std_v_px"] = float(flow_i[:, 1].std())
    # covariance of the mean flow: robust spread about the affine flow field, over n
    return Measurement(t_ns=t_ns, valid=True, disp_px=flow_i.mean(axis=0), points_px=pts,
                       flow_px=flow, scores=None if scores is None else scores[ok],
                       cov_disp_px2=mean_flow_cov_px2(pts_i, flow_i), **counts)


class StageClock:
    """Accumulates ``perf_counter`` time per named stage of one frame, in ms."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        """Charge the time since the previous lap (or creation) to ``stage``."""
        t = time.perf_counter()
        self.ms[stage] = self.ms.get(stage, 0.0) + (t - self._t) * 1e3
        self._t = t

    def diagnostics(self) -> dict[str, float]:
        return {f"stage_{k}_ms": v for k, v in self.ms.items()}


#: ``(image, candidates, clock) -> (indices kept, per-frame diagnostics)``.
Selector = Callable[[np.ndarray, Candidates, StageClock], tuple[np.ndarray, dict[str, float]]]
#: ``(image) -> candidates``.
Detector = Callable[[np.ndarray], Candidates]
#: ``(frame index of p0, frame index of p1, p0 (N, 2), p1 (N, 2), ok (N,)) -> ok (N,)``:
#: a selection applied after tracking (the exact-flow oracle), or None.
PostSelector = Callable[[int, int, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class CandidateTracker:
    """Detect -> select -> LK -> eq. 15, one frame at a time (state: the previous frame).

    Args:
        conf: effective parameters holding :data:`TRACKER_DEFAULTS`' keys.
        detect: candidate detector; ORB from ``conf`` when None.
        select: selector; all candidates when None.
        post_select: optional selection after tracking (oracle control).
        with_response: the default detector reads ORB responses (for selectors using them).
        camera: the log's camera: with distortion, eq. 15 is formed on undistorted
            points (:func:`tracked_measurement`); None: pinhole.
    """

    def __init__(self, conf: Mapping[str, Any], *, detect: Detector | None = None,
                 select: Selector | None = None, post_select: PostSelector | None = None,
                 with_response: bool = False, camera: CameraCalib | None = None) -> None:
        self.conf = conf
        self.camera = camera
        if detect is None:
            orb = orb_detector(conf)
            detect = lambda image: detect_orb(orb, image,  # noqa: E731
                                              with_response=with_response)
        self._detect = detect
        self._select = select
        self._post = post_select
        self._lk = lk_params(conf)
        self.reset()

    def reset(self) -> None:
        self._prev: np.ndarray | None = None
        self._prev_index = -1
        self._sel = Candidates.empty()
        self._n_det = 0
        self._sel_diag: dict[str, float] = {}

    def step(self, index: int, t_ns: int, image: np.ndarray) -> Measurement:
        """Measurement from the previous frame to ``image``; then prepare ``image``'s points."""
        clock = StageClock()
        prev, sel, n_det, sel_diag = self._prev, self._sel, self._n_det, self._sel_diag
        prev_index = self._prev_index
        p1 = ok = None
        if prev is not None and len(sel):
            c = self.conf
            p1, ok = track_lk(prev, image, sel.points_px, self._lk, fb_check=c["fb_check"],
                              fb_max_px=c["fb_max_px"])
            if self._post is not None:
                ok = self._post(prev_index, index, sel.points_px, p1, ok)
            clock.lap("track")
        # Candidates of this frame, selected for the next step.
        cand = self._detect(image)
        clock.lap("detect")
        if self._select is None:
            keep, diag = np.arange(len(cand)), {}
        else:
            keep, diag = self._select(image, cand, clock)
            clock.lap("select")
        self._prev, self._prev_index = image, index
        self._sel, self._n_det, self._sel_diag = cand.subset(keep), len(cand), diag
        stages = clock.diagnostics()
        if p1 is None:
            return Measurement.invalid(t_ns, n_detected=n_det, n_selected=len(sel),
                                       diagnostics={**sel_diag, **stages})
        return tracked_measurement(t_ns, sel.points_px, p1, ok,
                                   min_tracked=self.conf["min_tracked"], camera=self.camera,
                                   n_detected=n_det,
                                   scores=sel.scores, diagnostics={**sel_diag, **stages})


def stage_summary(measurements: Sequence[Measurement],
                  times_ns: Sequence[int] | None = None) -> dict[str, float]:
    """Median ms per stage (``stage_*_ms`` diagnostics) over frames, the first excluded
    (it has no pair); with the per-frame ``process`` times, also the median of the rest."""
    ms = list(measurements[1:])
    keys = sorted({k for m in ms for k in m.diagnostics if k.startswith("stage_")})
    if not keys:
        return {}
    st = np.array([[float(m.diagnostics.get(k, 0.0)) for k in keys] for m in ms])
    out = {k[len("stage_"):-len("_ms")]: float(np.median(st[:, i])) for i, k in enumerate(keys)}
    if times_ns is not None:
        total = np.asarray(times_ns[1:len(ms) + 1], float) * 1e-6
        out["rest"] = float(np.median(np.clip(total - st.sum(axis=1), 0.0, None)))
    return out


def tracker_conf(conf: Mapping[str, Any]) -> dict[str, Any]:
    """The tracker part of a method's effective parameters (for parity checks)."""
    return {k: conf[k] for k in TRACKER_DEFAULTS if k in conf}


class TrackingEstimator:
    """Mixin for :class:`~bench.estimator.VelocityEstimator` s built on the shared tracker.

    A subclass sets ``default_conf = {**TRACKER_DEFAULTS, ...}`` and may override
    :meth:`make_selector` (and :meth:`make_detector`); ``process`` is the tracker's step.
    """

    conf: Mapping[str, Any]
    name: str
    #: The selector ranks by detector response (so the detector must read it).
    uses_response: bool = False

    def make_detector(self) -> Detector | None:
        return None  # ORB from the tracker parameters

    def make_selector(self) -> Selector | None:
        return None  # every candidate

    def make_post_selector(self) -> PostSelector | None:
        return None

    def build_tracker(self) -> CandidateTracker:
        check_tracker_conf(self.conf, self.name)
        self._shape: tuple[int, int] | None = None
        return CandidateTracker(self.conf, detect=self.make_detector(),
                                select=self.make_selector(),
                                post_select=self.make_post_selector(),
                                with_response=self.uses_response,
                                camera=getattr(self, "calib", None))

    def process(self, frame: Any) -> Measurement:
        """Track the previous frame's selection into ``frame``; select in it for the next."""
        if getattr(self, "calib", None) is None:
            raise BenchError(f"{self.name}: call reset(calib) before process()")
        check_image(frame.image, self._shape, owner=self.name, index=frame.index)
        self._shape = frame.image.shape
        return self._tracker.step(frame.index, frame.t_ns, frame.image)
