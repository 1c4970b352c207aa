"""Random homographies and texture crops: homographic adaptation, joint training, evaluation."""

from __future__ import annotations

import cv2
import numpy as np


def sample_homography(rng: np.random.Generator, height: int, width: int, *,
                      perspective: float = 0.1, rotation_rad: float = 0.35,
                      scale: tuple[float, float] = (0.8, 1.25), translation: float = 0.1
                      ) -> np.ndarray:
    """``(3, 3)`` homography mapping pixel ``(u, v, 1)`` of an image to its warped copy.

    Corner jitter (``perspective`` x size), then a rotation, scaling and shift about the
    centre, as in SuperPoint's homographic adaptation (moderate ranges: a downward
    camera sees mostly in-plane motion).
    """
    src = np.float32([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]])
    dst = src + rng.uniform(-perspective, perspective, (4, 2)) * [width, height]
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    a = rng.uniform(-rotation_rad, rotation_rad)
    s = np.exp(rng.uniform(np.log(scale[0]), np.log(scale[1])))
    R = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t = rng.uniform(-translation, translation, 2) * [width, height]
    dst = (dst - c) @ R.T + c + t
    return cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``(N, 2)`` ``(u, v)`` through ``H`` (3, 3) -> ``(N, 2)`` float64."""
    if len(pts) == 0:
        return np.zeros((0, 2))
    p = np.column_stack([pts, np.ones(len(pts))]) @ H.T
    return p[:, :2] / p[:, 2:3]


def inside(pts: np.ndarray, height: int, width: int, margin: float = 0.0) -> np.ndarray:
    """``(N,)`` bool: points within the image, ``margin`` px from its edges."""
    return ((pts[:, 0] >= margin) & (pts[:, 0] <= width - 1 - margin)
            & (pts[:, 1] >= margin) & (pts[:, 1] <= height - 1 - margin))


def texture_crops(textures: list[np.ndarray], n: int, rng: np.random.Generator,
                  height: int, width: int, *, zoom: tuple[float, float] = (0.6, 1.6)
                  ) -> np.ndarray:
    """``(n, height, width)`` uint8 random crops (random zoom and rotation) of textures.

    ``textures`` are float albedo maps in [0, 1] (``bench.synth.scenes.scene_texture``).
    """
    out = np.empty((n, height, width), np.uint8)
    for i in range(n):
        tex = textures[int(rng.integers(len(textures)))]
        z = rng.uniform(*zoom)
        a = np.degrees(rng.uniform(-np.pi, np.pi))
        side = int(np.ceil(np.hypot(height, width) / z)) + 2
        y0, x0 = rng.integers(0, tex.shape[0] - side), rng.integers(0, tex.shape[1] - side)
        M = cv2.getRotationMatrix2D((x0 + side / 2, y0 + side / 2), a, z)
        M[:, 2] += [width / 2 - (x0 + side / 2), height / 2 - (y0 + side / 2)]
        img = cv2.warpAffine(tex, M, (width, height), flags=cv2.INTER_LINEAR)
        out[i] = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    return out


def photometric(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Random brightness, contrast, blur and noise of a uint8 image (training only)."""
    x = img.astype(np.float32)
    x = (x - 128) * rng.uniform(0.7, 1.3) + 128 + rng.uniform(-30, 30)
    if rng.uniform() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    x += rng.normal(0, rng.uniform(0, 6), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)
