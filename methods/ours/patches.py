"""Vectorised patch extraction around keypoints (thesis 2.6.1).

A patch is the ``size x size`` window whose top-left pixel is
``(round(v) - size // 2, round(u) - size // 2)``: for the even size 32 the keypoint's
pixel is the lower-right of the four central pixels. Windows that cross the image
border read the image reflected (``BORDER_REFLECT_101``, by index arithmetic for those
windows only: the frame is never padded), so every keypoint gets a full patch. Each
patch is then normalised to zero mean and unit variance, in float32.
"""

from __future__ import annotations

import numpy as np

from bench.errors import BenchError

#: Floor of the per-patch standard deviation: a flat patch becomes all zeros, not NaN.
STD_FLOOR = 1e-3


def extract_patches(image: np.ndarray, points_px: np.ndarray, *, size: int = 32,
                    normalise: bool = True) -> np.ndarray:
    """Patches of ``image`` around ``points_px``.

    Args:
        image: ``(H, W)`` grayscale image (uint8 or float).
        points_px: ``(N, 2)`` keypoint positions ``(u, v)`` in pixels (sub-pixel allowed).
        size: patch side in pixels.
        normalise: subtract each patch's mean and divide by its standard deviation.

    Returns:
        ``(N, size, size)`` patches, float32 when normalised, else in the image's dtype
        (``N = 0`` for no points).

    Raises:
        BenchError: the image is not 2-D or the points are not ``(N, 2)`` finite values.
    """
    if image.ndim != 2:
        raise BenchError(f"extract_patches needs a 2-D grayscale image, got shape {image.shape}")
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if np.asarray(points_px).size and not np.all(np.isfinite(pts)):
        raise BenchError("extract_patches: keypoint coordinates must be finite")
    if pts.shape[0] == 0:
        return np.zeros((0, size, size), np.float32 if normalise else image.dtype)
    h, w = image.shape
    img = np.ascontiguousarray(image)
    half = size // 2
    # Points outside the image (never returned by ORB) are clamped onto the border.
    col = np.clip(np.rint(pts[:, 0]).astype(np.intp), 0, w - 1) - half
    row = np.clip(np.rint(pts[:, 1]).astype(np.intp), 0, h - 1) - half
    inside = (col >= 0) & (row >= 0) & (col <= w - size) & (row <= h - size)
    if h >= size and w >= size:
        # Interior windows: one gather over a strided view of the image itself (no
        # padded copy of the frame); windows that cross the border are filled below.
        windows = np.lib.stride_tricks.sliding_window_view(img, (size, size))
        patches = windows[np.clip(row, 0, h - size), np.clip(col, 0, w - size)]
    else:
        patches = np.empty((len(pts), size, size), img.dtype)
        inside[:] = False
    out = np.flatnonzero(~inside)
    if out.size:
        # BORDER_REFLECT_101 by index arithmetic, for the few border keypoints only
        ar = np.arange(size)
        rr = _reflect_101(row[out, None] + ar, h)
        cc = _reflect_101(col[out, None] + ar, w)
        patches[out] = img[rr[:, :, None], cc[:, None, :]]
    return normalise_patches(patches) if normalise else patches


def _reflect_101(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices reflected into ``[0, n)`` like ``cv2.BORDER_REFLECT_101`` (dcb|abcd|cba)."""
    if n == 1:
        return np.zeros_like(idx)
    period = 2 * (n - 1)
    idx = np.abs(idx) % period
    return np.where(idx >= n, period - idx, idx)


def normalise_patches(patches: np.ndarray) -> np.ndarray:
    """``(N, S, S)`` raw patches -> float32, each with zero mean and unit variance.

    Float32 throughout, in place on one copy: convert, subtract the mean, divide by the
    standard deviation (floored at :data:`STD_FLOOR`). No BLAS call (whose own threads
    are not always pinned) and no float64 temporaries.
    """
    n = patches.shape[0]
    x = patches.astype(np.float32)  # the one copy
    flat = x.reshape(n, -1)
    inv_m = np.float32(1.0 / flat.shape[1])
    mean = np.add.reduce(flat, axis=1) * inv_m
    flat -= mean[:, None]
    var = np.einsum("ij,ij->i", flat, flat) * inv_m  # two-pass variance: flat -> exact 0
    flat *= (1.0 / np.maximum(np.sqrt(var), np.float32(STD_FLOOR)))[:, None]
    return x
