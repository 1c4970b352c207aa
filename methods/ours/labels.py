"""Survival labels from the deployed pipeline (thesis 2.6.1, 2.6.3).

For a start frame ``s`` the deployed detector (``ours``' effective ORB parameters, via
:func:`bench.tracking.orb_detector` / :func:`~bench.tracking.detect_orb`) gives the
candidates; each is tracked forward with the deployed LK (:func:`~bench.tracking.lk_params`,
:func:`~bench.tracking.track_lk`, status including the minimum-eigenvalue test) through
frames ``s+1 .. s+L``. A candidate *survives* (label 1) if every step succeeds "without
exceeding a predefined reprojection error threshold" (thesis 2.6.1):

* **exact flow** (generated logs with ``truth.npz``, :class:`bench.exactflow.ExactFlow`):
  the drift ``|q_j - F_{s->s+j}(p)|`` of the track from the start point's true track
  (the generator's noise-free poses and scene geometry: floor and box heights,
  distortion) stays below ``drift_max_px`` at every step. Over L frames that bounds the
  feature's mean flow error, i.e. its bias in eq. 15 (see :data:`DRIFT_MAX_PX`), while
  LK's zero-mean per-step noise only grows as sqrt(L). Features on the drone's or a
  person's shadow, a highlight, a moving object, a box edge (parallax, occlusion) or an
  aliasing dot grid move unlike the surface under them and fail; so do LK losses and
  drifts in low texture.
* **forward-backward** (logs without exact flow: imported recordings, EuRoC): the
  round-trip error of each step (track ``q_j`` back into frame ``j-1``) stays below
  ``fb_max_px``. No ground truth is needed, as the thesis says.

A track whose reference position (exact flow, else LK's) comes within ``border_px`` of
the image border before it fails is *censored* and dropped: leaving the view says
nothing about the patch. Tracking stores per-step errors, not labels, so the cache
(:mod:`methods.ours.train`) is keyed by the tracking parameters only and the thresholds
are applied when labels are read (:func:`labels_of`).

Patches are kept raw (uint8) so that training normalises them with the very function
the estimator uses.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import DatasetError
from bench.tracking import detect_orb, lk_params, orb_detector, track_lk, tracker_conf
from methods.ours.patches import extract_patches

#: Cumulative drift bound over the L = 5 frames (px), i.e. a mean flow error (bias) of
#: 0.3 px/frame. Eq. 15 averages the features' flows, so a feature's per-frame error
#: ``e`` moves the measured velocity by ``e * Z * rate / f``: 1 px/frame = 0.057 m/s at
#: Z = 1 m, f = 525 px, 30 Hz. The differences between methods are about 0.03 m/s
#: (0.5 px/frame, which the old 4 px bound let through: it passes 0.8 px/frame). 0.3
#: px/frame = 0.017 m/s, about half of those differences. A tighter bound (1 px: 0.2
#: px/frame) fails a third of the candidates on smooth scenes through LK's zero-mean
#: per-step noise alone (MODEL_CARD.md), which is no longer a bias eq. 15 keeps.
DRIFT_MAX_PX = 1.5
#: Forward-backward bound per step for logs without exact flow (px round trip).
FB_MAX_PX = 0.25
#: Start-point surface codes (``Tracks.surface``).
SURF_UNKNOWN, SURF_FLOOR = -2, -1  # >= 0: index of the box the ray hits

#: ``(i, j, (N, 2) px of frame i) -> (N, 2) px of frame j`` (exact or mocap flow).
Mapper = Callable[[int, int, np.ndarray], np.ndarray]


def deployed_tracker(conf: Mapping[str, Any] | None = None) -> tuple[tuple[str, Any], ...]:
    """ORB + LK parameters of ``ours`` with ``conf`` overrides (its effective conf)."""
    from methods.ours.estimator import CnnPrunedOrbEstimator

    eff = CnnPrunedOrbEstimator(dict(conf or {})).conf  # validated like a run's
    return tuple(sorted(tracker_conf(eff).items()))


@dataclass(frozen=True)
class LabelConf:
    """Label parameters. ``tracker``: the deployed ORB + LK parameters (never copied).

    Attributes:
        horizon: L, frames a feature must survive.
        drift_max_px: exact-flow drift bound at every step (px, cumulative).
        fb_max_px: forward-backward error bound per step (px), logs without exact flow.
        border_px: a reference position this close to the border censors the track; the
            default keeps LK's window inside the image (half of ``lk_window``).
        stride: a window starts every ``stride`` frames.
    """

    horizon: int = 5
    drift_max_px: float = DRIFT_MAX_PX
    fb_max_px: float = FB_MAX_PX
    border_px: float = 10.0
    stride: int = 3
    tracker: tuple[tuple[str, Any], ...] = field(default_factory=deployed_tracker)

    def tracker_conf(self) -> dict[str, Any]:
        return dict(self.tracker)

    def track_key(self) -> str:
        """Stable key of what tracking depends on (the label cache key; no thresholds)."""
        d = asdict(self)
        d.pop("drift_max_px"), d.pop("fb_max_px")
        return "v2," + ",".join(f"{k}={v}" for k, v in sorted(d.items()))

    def key(self) -> str:
        """Stable key of every label parameter."""
        return ",".join(f"{k}={v}" for k, v in sorted(asdict(self).items()))


@dataclass
class Tracks:
    """Candidates of one or more windows, tracked L steps: everything labels need.

    Attributes:
        patches: ``(N, 32, 32)`` uint8 raw patches from the start frames.
        points_px: ``(N, 2)`` float32 keypoints ``(u, v)`` in the start frames.
        window: ``(N,)`` int32 start-frame index of each candidate's window.
        response: ``(N,)`` float32 ORB (Harris) response.
        err_ref: ``(N, L)`` float32 drift from the start point's reference track (px;
            exact or mocap flow) after each step, ``inf`` from an LK failure on, NaN
            after the track left the view and everywhere when there is no reference.
        err_fb: ``(N, L)`` float32 per-step forward-backward error (px), same conventions.
        exit_step: ``(N,)`` int8 first step (1..L) at which the reference position is
            within ``border_px`` of the border; L + 1 = never.
        surface: ``(N,)`` int8 surface under the start point (:data:`SURF_FLOOR`, a box
            index, :data:`SURF_UNKNOWN`).
        box_edge: ``(N,)`` bool, the 32x32 patch spans more than one surface.
        ref: "exact", "mocap" or "" (which reference ``err_ref`` holds).
    """

    patches: np.ndarray
    points_px: np.ndarray
    window: np.ndarray
    response: np.ndarray
    err_ref: np.ndarray
    err_fb: np.ndarray
    exit_step: np.ndarray
    surface: np.ndarray
    box_edge: np.ndarray
    ref: str = ""

    ARRAYS = ("patches", "points_px", "window", "response", "err_ref", "err_fb",
              "exit_step", "surface", "box_edge")

    def __len__(self) -> int:
        return int(len(self.window))

    @classmethod
    def empty(cls, horizon: int, ref: str = "") -> Tracks:
        return cls(np.zeros((0, 32, 32), np.uint8), np.zeros((0, 2), np.float32),
                   np.zeros(0, np.int32), np.zeros(0, np.float32),
                   np.zeros((0, horizon), np.float32), np.zeros((0, horizon), np.float32),
                   np.zeros(0, np.int8), np.zeros(0, np.int8), np.zeros(0, bool), ref)

    @classmethod
    def concat(cls, parts: Sequence[Tracks], horizon: int, ref: str = "") -> Tracks:
        if not parts:
            return cls.empty(horizon, ref)
        return cls(*(np.concatenate([getattr(p, a) for p in parts]) for a in cls.ARRAYS),
                   ref=parts[0].ref)

    def subset(self, idx: np.ndarray) -> Tracks:
        return Tracks(*(getattr(self, a)[idx] for a in self.ARRAYS), ref=self.ref)


#: Failure reasons (``labels_of``): survived, LK lost it, error bound exceeded.
REASON_OK, REASON_LK, REASON_ERR = 0, 1, 2


def labels_of(tr: Tracks, conf: LabelConf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels of tracked candidates under ``conf``'s thresholds.

    The exact-flow error is used when the tracks have it, else forward-backward (a mocap
    reference adds its gross cumulative check to forward-backward).

    Returns:
        ``(labels (N,) uint8, censored (N,) bool, reason (N,) int8)``; ``reason`` is the
        cause of the first failing step (:data:`REASON_LK` / :data:`REASON_ERR`).
    """
    L = tr.err_ref.shape[1]
    if tr.ref == "exact":
        err, thr = tr.err_ref, conf.drift_max_px
    else:
        err, thr = tr.err_fb, conf.fb_max_px
    steps = np.arange(1, L + 1)
    live = steps[None, :] < tr.exit_step[:, None]  # steps before the track left the view
    bad = live & ~(err < thr)  # inf (LK lost) and over-threshold steps
    if tr.ref == "mocap":
        bad |= live & ~(tr.err_ref < MOCAP_CUM_MAX_PX)
    first_bad = np.where(bad.any(1), bad.argmax(1) + 1, L + 1)
    censored = (tr.exit_step <= L) & (first_bad >= tr.exit_step)
    labels = ((first_bad > L) & ~censored).astype(np.uint8)  # censored: dropped, not 1
    fb = np.take_along_axis(err, np.clip(first_bad - 1, 0, L - 1)[:, None], 1)[:, 0]
    reason = np.where(first_bad > L, REASON_OK,
                      np.where(np.isinf(fb), REASON_LK, REASON_ERR)).astype(np.int8)
    return labels, censored, reason


#: Gross cumulative bound against the mocap ground plane (only where exact flow is
#: missing but mocap exists and bench.exactflow is unavailable): mocap noise ~1 px.
MOCAP_CUM_MAX_PX = 4.0


def _surfaces(flow: Any, s: int, p0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface under each start point and whether its 32x32 patch spans two surfaces."""
    if flow is None or not hasattr(flow, "surface_points"):
        return np.full(len(p0), SURF_UNKNOWN, np.int8), np.zeros(len(p0), bool)
    R, c = flow.R_world_camera[s], flow.c_world_m[s]
    _, centre = flow.surface_points(R, c, p0)
    off = np.array([(dx, dy) for dx in (-15, 0, 15) for dy in (-15, 0, 15)], np.float64)
    grid = (p0[:, None, :] + off[None]).reshape(-1, 2)
    _, w = flow.surface_points(R, c, grid)
    w = w.reshape(len(p0), len(off))
    return centre.astype(np.int8), (w != w[:, :1]).any(1)


def track_window(frames: Sequence[np.ndarray], conf: LabelConf, *, start: int = 0,
                 orb: Any = None, flow: Any = None, ref: str = "") -> Tracks:
    """Track the deployed candidates of ``frames[0]`` through ``frames[1:]``.

    Args:
        frames: ``L + 1`` consecutive ``(H, W)`` uint8 frames.
        start: index of ``frames[0]`` in its sequence (for ``flow`` and ``window``).
        orb: the deployed detector (built from ``conf.tracker`` when None).
        flow: reference with ``map(i, j, (N, 2)) -> (N, 2)`` (an ExactFlow or a mocap
            GroundReprojector), or None.
        ref: "exact" or "mocap" (what ``flow`` is; "" without one).

    Raises:
        DatasetError: not ``L + 1`` frames.
    """
    L = conf.horizon
    if len(frames) != L + 1:
        raise DatasetError(f"track_window needs {L + 1} frames, got {len(frames)}")
    tc = conf.tracker_conf()
    cand = detect_orb(orb or orb_detector(tc), frames[0])
    n = len(cand)
    if n == 0:
        return Tracks.empty(L, ref)
    lk = lk_params(tc)
    h, w = frames[0].shape
    lo, hi = conf.border_px, np.array([w - 1, h - 1]) - conf.border_px
    p0 = cand.points_px.astype(np.float32)
    err_ref = np.full((n, L), np.nan, np.float32)
    err_fb = np.full((n, L), np.nan, np.float32)
    exit_step = np.full(n, L + 1, np.int8)
    lost = np.zeros(n, bool)
    p = p0.copy()
    for j in range(1, L + 1):
        a, b = frames[j - 1], frames[j]
        idx = np.flatnonzero(~lost & (exit_step > L))  # live tracks only
        if idx.size == 0:
            break
        q, ok = track_lk(a, b, p[idx], lk)
        r, ok_b = track_lk(b, a, q, lk)
        fb = np.linalg.norm(r - p[idx], axis=1)
        err_fb[idx, j - 1] = np.where(ok & ok_b, fb, np.inf)
        if flow is not None:
            ref_pos = flow.map(start, start + j, p0[idx])  # the start point's true track
            e = np.linalg.norm(q - ref_pos, axis=1)  # cumulative drift from it
            err_ref[idx, j - 1] = np.where(ok & np.isfinite(e), e, np.inf)
        else:
            ref_pos = q
        outside = ~np.all((ref_pos >= lo) & (ref_pos <= hi), axis=1)  # NaN: outside too
        exit_step[idx[outside]] = j
        err_ref[idx[outside], j - 1] = np.nan
        err_fb[idx[outside], j - 1] = np.nan
        newly_lost = idx[~ok & ~outside]
        lost[newly_lost] = True
        err_ref[newly_lost, j:] = np.inf if flow is not None else np.nan
        err_fb[newly_lost, j:] = np.inf
        p[idx] = q
    surface, box_edge = _surfaces(flow if ref == "exact" else None, start, p0)
    return Tracks(extract_patches(frames[0], p0, normalise=False), p0,
                  np.full(n, start, np.int32), cand.response.astype(np.float32),
                  err_ref, err_fb, exit_step, surface, box_edge, ref)


def window_starts(n_frames: int, conf: LabelConf, max_windows: int | None) -> np.ndarray:
    """Start frames: every ``stride`` frames, an evenly spaced subset of ``max_windows``."""
    starts = np.arange(0, n_frames - conf.horizon, conf.stride)
    if max_windows is not None and len(starts) > max_windows:
        starts = starts[np.linspace(0, len(starts) - 1, max_windows).round().astype(int)]
    return starts


def sequence_tracks(read: Callable[[int], np.ndarray], n_frames: int, conf: LabelConf, *,
                    max_windows: int | None = None, flow: Any = None, ref: str = "") -> Tracks:
    """:func:`track_window` over one sequence (windows from :func:`window_starts`).

    Args:
        read: ``index -> (H, W) uint8`` frame reader.
        n_frames: frames in the sequence.
        flow, ref: reference flow of the sequence (see :func:`track_window`).
    """
    orb = orb_detector(conf.tracker_conf())
    cache: dict[int, np.ndarray] = {}
    parts = []
    for s in window_starts(n_frames, conf, max_windows):
        idx = range(int(s), int(s) + conf.horizon + 1)
        cache = {i: cache[i] if i in cache else read(i) for i in idx}  # reuse overlaps
        parts.append(track_window([cache[i] for i in idx], conf, start=int(s), orb=orb,
                                  flow=flow, ref=ref))
    return Tracks.concat(parts, conf.horizon, ref)


def euroc_reader(root: str | Path) -> tuple[Callable[[int], np.ndarray], int, str]:
    """Frame reader of an EuRoC-format sequence (``mav0/cam0/data.csv`` + ``data/*.png``).

    ``root`` may be the sequence folder, its ``mav0`` or its ``mav0/cam0``.

    Returns:
        ``(read, n_frames, name)``.

    Raises:
        DatasetError: the folder is not an EuRoC camera sequence.
    """
    import cv2

    root = Path(root)
    cam = next((c for c in (root / "mav0" / "cam0", root / "cam0", root)
                if (c / "data.csv").is_file()), None)
    if cam is None:
        raise DatasetError(f"{root}: no mav0/cam0/data.csv (not an EuRoC-format sequence)")
    with open(cam / "data.csv", newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    files = [cam / "data" / r[1].strip() for r in rows if len(r) >= 2]
    missing = [f for f in files if not f.is_file()]
    if not files or missing:
        raise DatasetError(f"{cam}: data.csv lists {len(files)} images, "
                           f"{len(missing)} missing (first: {missing[:1]})")

    def read(i: int) -> np.ndarray:
        img = cv2.imread(str(files[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DatasetError(f"{files[i]}: unreadable image")
        return img

    name = root.resolve().name if root.name not in ("mav0", "cam0") else str(root)
    return read, len(files), name
