"""Automatic survival labels for the patch CNN (thesis 2.6.1, 2.6.3).

For a start frame k, ORB candidates (the estimator's detector) are tracked forward with
pyramidal LK (the estimator's parameters) through frames k+1 .. k+L. A candidate
*survives* (label 1) if every step succeeds: LK status ok both ways, a forward-backward
error below ``fb_max_px`` and, where the sequence has ground-truth poses (generated
logs), a reprojection error below ``reproj_max_px`` (the tracked point against the
start point carried through the ground plane by the true poses: this catches features
that track well but do not move with the floor, e.g. on the drone's shadow, a moving
highlight or a 3-D object). It fails (label 0) at the first step that does not. A live
track that reaches the image border is *censored* and dropped: leaving the field of
view says nothing about the patch's appearance.

Patches are kept raw (uint8) so that training normalises them with the very function
the estimator uses.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from bench.errors import DatasetError
from methods.ours.patches import extract_patches


@dataclass(frozen=True)
class LabelConf:
    """Label-builder parameters (detector and LK match ``ours``' defaults)."""

    horizon: int = 5  # L, frames a feature must survive
    fb_max_px: float = 0.25  # forward-backward error bound per step
    reproj_max_px: float = 4.0  # ground-truth reprojection bound (mocap noise ~1 px)
    border_px: float = 2.0  # a track within this margin of the border is censored
    stride: int = 3  # start a window every `stride` frames
    n_features: int = 500
    fast_threshold: int = 20
    scale_factor: float = 1.2
    n_levels: int = 8
    lk_window: int = 21
    lk_levels: int = 3
    lk_max_iter: int = 30
    lk_eps: float = 0.01

    def key(self) -> str:
        """Stable text key of the parameters (for label caches)."""
        return ",".join(f"{k}={v}" for k, v in sorted(asdict(self).items()))


@dataclass
class LabelSet:
    """Raw patches, labels and the count of censored tracks of one sequence.

    Attributes:
        patches: ``(N, 32, 32)`` uint8 patches from the start frames.
        labels: ``(N,)`` uint8, 1 = survived ``horizon`` frames.
        censored: tracks dropped because they left the image.
        points_px: ``(N, 2)`` keypoint positions ``(u, v)`` in the start frames.
    """

    patches: np.ndarray
    labels: np.ndarray
    censored: int = 0
    points_px: np.ndarray | None = None


def _tracker(conf: LabelConf) -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    kw = {"winSize": (conf.lk_window, conf.lk_window), "maxLevel": conf.lk_levels,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, conf.lk_max_iter,
                       conf.lk_eps)}

    def track(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p.reshape(-1, 1, 2), None, **kw)
        return q.reshape(-1, 2), st.ravel() == 1

    return track


Reprojector = Callable[[int, np.ndarray], np.ndarray]


def window_labels(frames: Sequence[np.ndarray], conf: LabelConf,
                  orb: cv2.ORB | None = None, reproject: Reprojector | None = None) -> LabelSet:
    """Labels of the candidates of ``frames[0]`` tracked through ``frames[1:]``.

    Args:
        frames: ``L + 1`` consecutive ``(H, W)`` uint8 frames.
        reproject: ``(j, (N, 2) px in frames[0]) -> (N, 2) px in frames[j]`` from ground
            truth, or None (no reprojection check).
    """
    if len(frames) != conf.horizon + 1:
        raise DatasetError(f"window_labels needs {conf.horizon + 1} frames, got {len(frames)}")
    orb = orb or cv2.ORB_create(nfeatures=conf.n_features, scaleFactor=conf.scale_factor,
                                nlevels=conf.n_levels, fastThreshold=conf.fast_threshold)
    kps = orb.detect(frames[0], None)
    if not kps:
        return LabelSet(np.zeros((0, 32, 32), np.uint8), np.zeros(0, np.uint8), 0,
                        np.zeros((0, 2), np.float32))
    p0 = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
    track = _tracker(conf)
    h, w = frames[0].shape
    lo, hi = conf.border_px, np.array([w - 1, h - 1]) - conf.border_px
    alive = np.ones(len(p0), bool)
    censored = np.zeros(len(p0), bool)
    p = p0.copy()
    for j in range(1, len(frames)):
        a, b = frames[j - 1], frames[j]
        idx = np.flatnonzero(alive)  # only live tracks are followed further
        if idx.size == 0:
            break
        q, ok_f = track(a, b, p[idx])
        r, ok_b = track(b, a, q)
        fb = np.linalg.norm(r - p[idx], axis=1)
        ok = ok_f & ok_b & (fb < conf.fb_max_px)
        if reproject is not None:
            ok &= np.linalg.norm(q - reproject(j, p0[idx]), axis=1) < conf.reproj_max_px
        outside = np.any((q < lo) | (q > hi), axis=1)
        censored[idx[outside]] = True  # left the view: neither survival nor failure
        alive[idx[~ok | outside]] = False
        p[idx] = q
    keep = ~censored
    patches = extract_patches(frames[0], p0[keep], normalise=False)
    return LabelSet(patches, alive[keep].astype(np.uint8), int(censored.sum()), p0[keep])


def sequence_labels(read: Callable[[int], np.ndarray], n_frames: int, conf: LabelConf,
                    *, max_windows: int | None = None,
                    mapper: Callable[[int, int, np.ndarray], np.ndarray] | None = None
                    ) -> LabelSet:
    """Labels over one sequence: a window of ``L + 1`` frames every ``stride`` frames.

    Args:
        read: ``index -> (H, W) uint8`` frame reader.
        n_frames: frames in the sequence.
        max_windows: evenly spaced subset of at most this many windows (None: all).
        mapper: ``(i, j, (N, 2) px of frame i) -> (N, 2) px of frame j`` from ground
            truth (:class:`~methods.ours.groundtruth.GroundReprojector`), or None.
    """
    starts = np.arange(0, n_frames - conf.horizon, conf.stride)
    if max_windows is not None and len(starts) > max_windows:
        starts = starts[np.linspace(0, len(starts) - 1, max_windows).round().astype(int)]
    orb = cv2.ORB_create(nfeatures=conf.n_features, scaleFactor=conf.scale_factor,
                         nlevels=conf.n_levels, fastThreshold=conf.fast_threshold)
    cache: dict[int, np.ndarray] = {}
    parts: list[LabelSet] = []
    for s in starts:
        idx = range(int(s), int(s) + conf.horizon + 1)
        cache = {i: cache[i] if i in cache else read(i) for i in idx}  # reuse overlaps
        rep = None if mapper is None else \
            (lambda j, pts, s0=int(s): mapper(s0, s0 + j, pts))
        parts.append(window_labels([cache[i] for i in idx], conf, orb, rep))
    if not parts:
        return LabelSet(np.zeros((0, 32, 32), np.uint8), np.zeros(0, np.uint8), 0,
                        np.zeros((0, 2), np.float32))
    return LabelSet(np.concatenate([q.patches for q in parts]),
                    np.concatenate([q.labels for q in parts]),
                    sum(q.censored for q in parts),
                    np.concatenate([q.points_px for q in parts]))


def euroc_reader(root: str | Path) -> tuple[Callable[[int], np.ndarray], int, str]:
    """Frame reader of an EuRoC-format sequence (``mav0/cam0/data.csv`` + ``data/*.png``).

    ``root`` may be the sequence folder, its ``mav0`` or its ``mav0/cam0``.

    Returns:
        ``(read, n_frames, name)``.

    Raises:
        DatasetError: the folder is not an EuRoC camera sequence.
    """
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
