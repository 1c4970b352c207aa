"""Rendered synthetic shapes with known corners: the MagicPoint training data.

Lines, polygons, checkerboards, stars and ellipses (no corners) over a smooth random
background, drawn with OpenCV, then blurred and noised. Corners hidden by a later shape
are dropped, so the labels are the corners that are visible in the image.
"""

from __future__ import annotations

import cv2
import numpy as np

KINDS = ("lines", "polygon", "checkerboard", "star", "ellipses")


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    small = rng.uniform(0, 255, (max(2, h // 24), max(2, w // 24))).astype(np.float32)
    bg = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(bg, (0, 0), 3.0)


def _colour(rng: np.random.Generator, bg: float) -> int:
    # at least 40 grey levels away from the local background, so corners are visible
    c = rng.uniform(0, 255)
    while abs(c - bg) < 40:
        c = rng.uniform(0, 255)
    return int(c)


class _Canvas:
    """An image with its list of visible corners; filled shapes occlude earlier corners."""

    def __init__(self, img: np.ndarray) -> None:
        self.img = img
        self.pts = np.zeros((0, 2), np.float32)

    def add(self, mask: np.ndarray, colour: int, pts: np.ndarray) -> None:
        if len(self.pts):
            r = np.clip(np.round(self.pts).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
            self.pts = self.pts[mask[r[:, 1], r[:, 0]] == 0]
        self.img[mask > 0] = colour
        self.pts = np.concatenate([self.pts, np.asarray(pts, np.float32).reshape(-1, 2)])


def _polygon_pts(rng: np.random.Generator, h: int, w: int, n: int) -> np.ndarray:
    c = rng.uniform([0.2 * w, 0.2 * h], [0.8 * w, 0.8 * h])
    r = rng.uniform(0.1, 0.35) * min(h, w)
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    # a minimum angular spacing avoids degenerate, nearly straight vertices
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(-0.3, 0.3, n) + ang[0]
    rad = r * rng.uniform(0.6, 1.0, n)
    return c + np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)


def _draw(kind: str, rng: np.random.Generator, cv: _Canvas) -> None:
    h, w = cv.img.shape
    bg = float(cv.img.mean())
    mask = np.zeros((h, w), np.uint8)
    if kind == "lines":
        for _ in range(rng.integers(1, 4)):
            p = rng.uniform([0, 0], [w - 1, h - 1], (2, 2))
            if np.linalg.norm(p[0] - p[1]) < 0.15 * min(h, w):
                continue
            mask[:] = 0
            cv2.line(mask, tuple(map(int, p[0])), tuple(map(int, p[1])), 255,
                     int(rng.integers(1, 4)))
            cv.add(mask, _colour(rng, bg), p)
    elif kind == "polygon":
        pts = _polygon_pts(rng, h, w, int(rng.integers(3, 6)))
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 255)
        cv.add(mask, _colour(rng, bg), pts)
    elif kind == "star":
        n = int(rng.integers(3, 6))
        c = rng.uniform([0.25 * w, 0.25 * h], [0.75 * w, 0.75 * h])
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 2 * np.pi)
        rad = rng.uniform(0.15, 0.4, n) * min(h, w)
        tips = c + np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
        col = _colour(rng, bg)
        for t in tips:
            cv2.line(mask, tuple(map(int, c)), tuple(map(int, t)), 255, int(rng.integers(1, 3)))
        cv.add(mask, col, np.vstack([c, tips]))
    elif kind == "checkerboard":
        rows, cols = rng.integers(2, 5, 2)
        size = rng.uniform(0.1, 0.2) * min(h, w)
        gx, gy = np.meshgrid(np.arange(cols + 1) * size, np.arange(rows + 1) * size)
        grid = np.stack([gx.ravel(), gy.ravel()], 1)
        # random similarity + perspective warp of the board
        src = np.float32([[0, 0], [cols * size, 0], [cols * size, rows * size], [0, rows * size]])
        off = rng.uniform([0, 0], [max(1, w - cols * size), max(1, h - rows * size)])
        jitter = rng.uniform(-0.15, 0.15, (4, 2)) * size * max(rows, cols)
        dst = (src + off + jitter).astype(np.float32)
        H = cv2.getPerspectiveTransform(src, dst)
        warped = cv2.perspectiveTransform(grid[None].astype(np.float32), H)[0]
        warped = warped.reshape(rows + 1, cols + 1, 2)
        c1, c2 = _colour(rng, bg), _colour(rng, bg)
        while abs(c1 - c2) < 40:
            c2 = _colour(rng, bg)
        for i in range(rows):
            for j in range(cols):
                mask[:] = 0
                quad = np.array([warped[i, j], warped[i, j + 1], warped[i + 1, j + 1],
                                 warped[i + 1, j]])
                cv2.fillPoly(mask, [np.round(quad).astype(np.int32)], 255)
                cv.add(mask, c1 if (i + j) % 2 == 0 else c2, quad)
        # a corner shared by cells was added once per cell: keep one copy
        cv.pts = np.unique(np.round(cv.pts, 2), axis=0)
    elif kind == "ellipses":
        for _ in range(rng.integers(1, 4)):
            mask[:] = 0
            c = tuple(map(int, rng.uniform([0, 0], [w, h])))
            axes = tuple(map(int, rng.uniform(0.05, 0.25, 2) * min(h, w)))
            cv2.ellipse(mask, c, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
            cv.add(mask, _colour(rng, bg), np.zeros((0, 2)))


def render(rng: np.random.Generator, height: int = 120, width: int = 160,
           kind: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One synthetic image with its visible corners.

    Returns:
        ``(H, W)`` uint8 image and ``(N, 2)`` float32 ``(u, v)`` corner positions.
    """
    kind = kind or KINDS[int(rng.integers(len(KINDS)))]
    cv = _Canvas(_background(rng, height, width))
    _draw(kind, rng, cv)
    img = cv2.GaussianBlur(cv.img, (0, 0), float(rng.uniform(0.3, 1.2)))
    img = img + rng.normal(0, rng.uniform(0, 8), img.shape)
    pts = cv.pts
    inside = ((pts[:, 0] >= 0) & (pts[:, 0] <= width - 1)
              & (pts[:, 1] >= 0) & (pts[:, 1] <= height - 1))
    return np.clip(img, 0, 255).astype(np.uint8), pts[inside]


def cell_labels(points_px: np.ndarray, height: int, width: int) -> np.ndarray:
    """Corner positions to per-cell classes: ``(H/8, W/8)`` int64, 0..63 or 64 (no corner).

    A cell with several corners keeps one (the last), as in SuperPoint's training.
    """
    lab = np.full((height // 8, width // 8), 64, np.int64)
    if len(points_px):
        p = np.round(points_px).astype(np.int64)
        p = p[(p[:, 0] >= 0) & (p[:, 0] < width) & (p[:, 1] >= 0) & (p[:, 1] < height)]
        lab[p[:, 1] // 8, p[:, 0] // 8] = (p[:, 1] % 8) * 8 + p[:, 0] % 8
    return lab


def batch(seed: int, n: int, height: int = 120, width: int = 160
          ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """``n`` images from one seed: ``(n, H, W)`` uint8, ``(n, H/8, W/8)`` labels, corners."""
    rng = np.random.default_rng(seed)
    imgs, labs, pts = [], [], []
    for _ in range(n):
        img, p = render(rng, height, width)
        imgs.append(img)
        labs.append(cell_labels(p, height, width))
        pts.append(p)
    return np.stack(imgs), np.stack(labs), pts
