"""Vectorised patch extraction around keypoints (thesis 2.6.1).

A patch is the ``size x size`` window whose top-left pixel is
``(round(v) - size // 2, round(u) - size // 2)``: for the even size 32 the keypoint's
pixel is the lower-right of the four central pixels. Windows that cross the image
border read a reflected copy of the image (``BORDER_REFLECT_101``), so every keypoint
gets a full patch. Each patch is then normalised to zero mean and unit variance.
"""

from __future__ import annotations

import cv2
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
    half = size // 2
    # Half a patch of padding covers any keypoint inside the image; points outside it
    # (never returned by ORB) are clamped onto the border.
    pad = half
    padded = cv2.copyMakeBorder(np.ascontiguousarray(image), pad, pad, pad, pad,
                                cv2.BORDER_REFLECT_101)
    h, w = image.shape
    col = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1) - half + pad
    row = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1) - half + pad
    windows = np.lib.stride_tricks.sliding_window_view(padded, (size, size))
    patches = windows[row, col]  # one fancy-index gather (a copy), (N, size, size)
    return normalise_patches(patches) if normalise else patches


def normalise_patches(patches: np.ndarray) -> np.ndarray:
    """``(N, S, S)`` raw patches -> float32, each with zero mean and unit variance."""
    x = patches.astype(np.float32)
    mean = x.mean(axis=(1, 2), keepdims=True)
    std = x.std(axis=(1, 2), keepdims=True)
    return (x - mean) / np.maximum(std, STD_FLOOR)
