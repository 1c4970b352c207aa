"""Training phases 2 and 3: homographic adaptation and joint detector/descriptor training.

Both use ground-texture crops of the TRAINING scenes only (``bench.synth.scenes``); the
evaluation scenes (gravel, brick, grass, mat_eval) never enter training.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as fn

from methods.superpoint import shapes
from methods.superpoint.homography import photometric, sample_homography, texture_crops, warp_points
from methods.superpoint.model import CELL, SuperPointNet, extract_keypoints

log = logging.getLogger(__name__)


def train_textures(size: int = 768, seed: int = 0) -> list[np.ndarray]:
    """Albedo maps ``(size, size)`` float32 of every training scene."""
    from bench.synth.scenes import TRAIN_SCENES, scene_texture

    return [scene_texture(name, size, seed=seed)[0] for name in TRAIN_SCENES]


def adapted_heatmap(heatmap_of, img: np.ndarray, rng: np.random.Generator,
                    n_warps: int) -> np.ndarray:
    """Homographic adaptation: mean of the un-warped heatmaps of ``n_warps`` warps of ``img``.

    ``heatmap_of``: ``(H, W)`` float32 image in [0, 1] -> ``(H, W)`` heatmap. The first warp
    is the identity. Returns ``(H, W)`` float32.
    """
    h, w = img.shape
    Hs = [np.eye(3)] + [sample_homography(rng, h, w) for _ in range(n_warps - 1)]
    acc = np.zeros((h, w), np.float32)
    cnt = np.zeros((h, w), np.float32)
    ones = np.ones((h, w), np.float32)
    for H in Hs:
        warped = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT)
        hm = heatmap_of(warped.astype(np.float32) / 255.0)
        Hinv = np.linalg.inv(H)
        acc += cv2.warpPerspective(hm, Hinv, (w, h), flags=cv2.INTER_LINEAR)
        cnt += cv2.warpPerspective(ones, Hinv, (w, h), flags=cv2.INTER_NEAREST)
    return acc / np.maximum(cnt, 1.0)


def pseudo_labels(net: SuperPointNet, n_images: int, *, seed: int, height: int, width: int,
                  n_warps: int, threshold: float, top_k: int, path: Path,
                  texture_size: int = 768) -> dict:
    """Phase 2: crops of training textures with their adapted keypoints, saved to ``path``."""
    if path.exists():
        return dict(np.load(path, allow_pickle=False))
    from methods.superpoint.onnx_backend import OnnxBackend

    ort = OnnxBackend(net, threads=1)  # inference only: ~4x faster than eager torch here
    rng = np.random.default_rng(seed + 17)
    t0 = time.monotonic()
    imgs = texture_crops(train_textures(texture_size, seed), n_images, rng, height, width)
    labels = np.empty((n_images, height // CELL, width // CELL), np.int64)
    counts = np.empty(n_images, np.int64)
    for i, img in enumerate(imgs):
        heat = adapted_heatmap(lambda x: ort(x)[0], img, rng, n_warps)
        kp = extract_keypoints(heat, nms_radius=4, border_px=4, threshold=threshold, top_k=top_k)
        labels[i] = shapes.cell_labels(kp.points_px, height, width)
        counts[i] = len(kp.points_px)
        if (i + 1) % 50 == 0:
            log.info("adapt %d/%d images, %.1f keypoints/image, %.0f s", i + 1, n_images,
                     counts[: i + 1].mean(), time.monotonic() - t0)
    out = {"images": imgs, "labels": labels, "counts": counts,
           "elapsed_s": np.float64(time.monotonic() - t0)}
    np.savez_compressed(path, **out)
    return out


def warp_labels(labels: np.ndarray, H: np.ndarray, height: int, width: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Cell labels ``(Hc, Wc)`` of an image -> labels of its warp by ``H`` and a validity mask.

    A warped cell is valid when all its pixels come from inside the original image.
    """
    ij = np.argwhere(labels < 64)
    c = labels[ij[:, 0], ij[:, 1]]
    pts = np.column_stack([ij[:, 1] * CELL + c % CELL, ij[:, 0] * CELL + c // CELL]).astype(float)
    new = shapes.cell_labels(warp_points(H, pts), height, width)
    ones = cv2.warpPerspective(np.ones((height, width), np.float32), H, (width, height),
                               flags=cv2.INTER_NEAREST)
    valid = cv2.erode(ones, np.ones((3, 3), np.uint8)).reshape(
        height // CELL, CELL, width // CELL, CELL).min(axis=(1, 3))
    return new, valid


def descriptor_loss(d_a: torch.Tensor, d_b: torch.Tensor, H: torch.Tensor, valid_b: torch.Tensor,
                    *, pos_margin: float = 1.0, neg_margin: float = 0.2, lambda_d: float = 250.0
                    ) -> torch.Tensor:
    """SuperPoint's hinge loss between the coarse descriptors of an image and its warp.

    Cells ``a`` of image A and ``b`` of image B correspond when ``H`` maps a's centre
    within 8 px of b's centre. ``d_*`` ``(B, D, Hc, Wc)``, ``H`` ``(B, 3, 3)``,
    ``valid_b`` ``(B, Hc, Wc)``.
    """
    b, _, hc, wc = d_a.shape
    yy, xx = torch.meshgrid(torch.arange(hc), torch.arange(wc), indexing="ij")
    centres = torch.stack([xx, yy], -1).reshape(-1, 2).double() * CELL + (CELL - 1) / 2
    homog = torch.cat([centres, torch.ones(len(centres), 1, dtype=torch.float64)], 1)
    warped = homog @ H.transpose(1, 2)  # (B, N, 3)
    warped = warped[..., :2] / warped[..., 2:3]
    s = (torch.cdist(warped, centres[None].expand(b, -1, -1)) <= CELL).float()  # (B, Na, Nb)
    dot = torch.einsum("bdn,bdm->bnm", d_a.reshape(b, -1, hc * wc), d_b.reshape(b, -1, hc * wc))
    loss = lambda_d * s * fn.relu(pos_margin - dot) + (1 - s) * fn.relu(dot - neg_margin)
    mask = valid_b.reshape(b, 1, -1)
    return (loss * mask).sum() / (mask.sum() * hc * wc).clamp(min=1)


def joint_batch(data: dict, step: int, seed: int, batch: int
                ) -> tuple[torch.Tensor, ...]:
    """Pairs (crop, photometric + homographic warp) with their labels and validity masks."""
    rng = np.random.default_rng(seed * 1_000_003 + 7 * step + 1)
    imgs, labels = data["images"], data["labels"]
    n, h, w = imgs.shape
    idx = rng.integers(0, n, batch)
    a, b, la, lb, vb, Hs = [], [], [], [], [], []
    for i in idx:
        H = sample_homography(rng, h, w)
        warped = cv2.warpPerspective(imgs[i], H, (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT)
        lab_b, valid = warp_labels(labels[i], H, h, w)
        a.append(photometric(rng, imgs[i]))
        b.append(photometric(rng, warped))
        la.append(labels[i])
        lb.append(lab_b)
        vb.append(valid)
        Hs.append(H)
    t = lambda x: torch.from_numpy(np.stack(x).astype(np.float32) / 255.0)[:, None]  # noqa: E731
    return (t(a), t(b), torch.from_numpy(np.stack(la)), torch.from_numpy(np.stack(lb)),
            torch.from_numpy(np.stack(vb).astype(np.float32)), torch.from_numpy(np.stack(Hs)))
