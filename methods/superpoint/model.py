"""SuperPoint network (DeTone et al. 2018): shared VGG encoder, detector and descriptor heads.

One module serves both public layouts (see :mod:`methods.superpoint.weights`): every conv
layer is a :class:`ConvBlock` ``conv -> ReLU -> BatchNorm``; with ``batch_norm=False`` the
norm is the identity (Magic Leap's original net), with ``batch_norm=True`` it is a
BatchNorm with eps 1e-3 after the activation (the rpautrat port, and our own weights).

Post-processing (cell softmax, depth-to-space, NMS, border removal, threshold, top-k,
descriptor sampling) lives in plain functions so the eager and ONNX paths share it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as fn
from torch import nn

CELL = 8  # the encoder downsamples by 8 (three 2x2 max-pools)
DESC_DIM = 256

#: (name, c_in, c_out, kernel, relu, max-pool after) in forward order.
LAYERS: tuple[tuple[str, int, int, int, bool, bool], ...] = (
    ("conv1a", 1, 64, 3, True, False), ("conv1b", 64, 64, 3, True, True),
    ("conv2a", 64, 64, 3, True, False), ("conv2b", 64, 64, 3, True, True),
    ("conv3a", 64, 128, 3, True, False), ("conv3b", 128, 128, 3, True, True),
    ("conv4a", 128, 128, 3, True, False), ("conv4b", 128, 128, 3, True, False),
    ("convPa", 128, 256, 3, True, False), ("convPb", 256, CELL * CELL + 1, 1, False, False),
    ("convDa", 128, 256, 3, True, False), ("convDb", 256, DESC_DIM, 1, False, False),
)
ENCODER = tuple(layer[0] for layer in LAYERS[:8])


class ConvBlock(nn.Module):
    """``conv -> (ReLU) -> (BatchNorm eps 1e-3 | identity)``, 'same' padding."""

    def __init__(self, c_in: int, c_out: int, kernel: int, *, relu: bool, batch_norm: bool):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel, padding=kernel // 2)
        self.relu = relu
        self.bn: nn.Module = nn.BatchNorm2d(c_out, eps=1e-3) if batch_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        return self.bn(fn.relu(x) if self.relu else x)


class SuperPointNet(nn.Module):
    """The dense network: image -> detector logits and L2-normalised coarse descriptors.

    Args:
        batch_norm: BatchNorm after every activation (True) or none (Magic Leap layout).
    """

    def __init__(self, *, batch_norm: bool = True) -> None:
        super().__init__()
        self.batch_norm = batch_norm
        for name, c_in, c_out, k, relu, _ in LAYERS:
            self.add_module(name, ConvBlock(c_in, c_out, k, relu=relu, batch_norm=batch_norm))
        self._pool_after = {name for name, *_, pool in LAYERS if pool}

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, 1, H, W)`` in [0, 1] -> ``(B, 128, H/8, W/8)`` shared features."""
        x = image
        for name in ENCODER:
            x = getattr(self, name)(x)
            if name in self._pool_after:
                x = fn.max_pool2d(x, 2, 2)
        return x

    def detector_logits(self, feat: torch.Tensor) -> torch.Tensor:
        """``(B, 128, Hc, Wc)`` -> ``(B, 65, Hc, Wc)`` cell logits (64 positions + dustbin)."""
        return self.convPb(self.convPa(feat))

    def descriptors(self, feat: torch.Tensor) -> torch.Tensor:
        """``(B, 128, Hc, Wc)`` -> ``(B, 256, Hc, Wc)`` L2-normalised coarse descriptors."""
        return fn.normalize(self.convDb(self.convDa(feat)), p=2, dim=1)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 1, H, W)`` (H, W multiples of 8) -> (``(B, H, W)`` heatmap, descriptors)."""
        feat = self.encode(image)
        return logits_to_heatmap(self.detector_logits(feat)), self.descriptors(feat)


class HeatmapNet(nn.Module):
    """The detector path of a :class:`SuperPointNet` only: ``(B, 1, H, W)`` -> ``(B, H, W)``.

    For LK tracking the descriptors are never used; leaving their head out of the graph
    saves its 3x3 256-channel convolution (about 7 % of the FLOPs at 640x400).
    """

    def __init__(self, net: SuperPointNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return logits_to_heatmap(self.net.detector_logits(self.net.encode(image)))


def logits_to_heatmap(logits: torch.Tensor) -> torch.Tensor:
    """Cell softmax, dustbin dropped, depth-to-space: ``(B, 65, Hc, Wc)`` -> ``(B, 8Hc, 8Wc)``.

    Channel ``c = 8 * dy + dx`` of cell ``(i, j)`` is pixel ``(8i + dy, 8j + dx)``.
    """
    prob = torch.softmax(logits, dim=1)[:, :-1]
    return fn.pixel_shuffle(prob, CELL)[:, 0]


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


def flops_per_frame(net: nn.Module, height: int, width: int) -> int:
    """FLOPs (2 per multiply-add, as torch's FlopCounterMode counts) of one forward pass."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        net(torch.zeros(1, 1, height, width))
    return int(counter.get_total_flops())


@dataclass(frozen=True)
class Keypoints:
    """Detections in the network's input image.

    Attributes:
        points_px: ``(N, 2)`` float32 ``(u, v)`` pixel positions, best score first.
        scores: ``(N,)`` float32 heatmap values.
    """

    points_px: np.ndarray
    scores: np.ndarray


def extract_keypoints(heatmap: np.ndarray, *, nms_radius: int, border_px: int,
                      threshold: float, top_k: int) -> Keypoints:
    """Local maxima of a heatmap: NMS, border removal, threshold, top-k.

    Args:
        heatmap: ``(H, W)`` float32 corner probabilities.
        nms_radius: a kept point is the maximum of its ``(2r+1)^2`` window (0: no NMS).
        border_px: points closer than this to the image edge are dropped.
        threshold: minimum heatmap value.
        top_k: keep at most this many, by score (<= 0: all).
    """
    heat = np.ascontiguousarray(heatmap, dtype=np.float32)
    if nms_radius > 0:
        kernel = np.ones((2 * nms_radius + 1,) * 2, np.uint8)
        keep = heat >= cv2.dilate(heat, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    else:
        keep = np.ones(heat.shape, bool)
    keep &= heat > threshold
    if border_px > 0:
        b = border_px
        keep[:b], keep[-b:], keep[:, :b], keep[:, -b:] = False, False, False, False
    v, u = np.nonzero(keep)
    s = heat[v, u]
    # stable sort on (-score, v, u) makes the order, and so top-k, deterministic on ties
    order = np.lexsort((u, v, -s))
    if top_k > 0:
        order = order[:top_k]
    pts = np.stack([u[order], v[order]], axis=1).astype(np.float32)
    return Keypoints(points_px=pts, scores=s[order].astype(np.float32))


def sample_descriptors(desc: torch.Tensor, points_px: np.ndarray) -> np.ndarray:
    """Bilinear descriptors at pixel positions of the input image.

    Args:
        desc: ``(1, D, Hc, Wc)`` coarse descriptors of an ``(8Hc, 8Wc)`` image.
        points_px: ``(N, 2)`` ``(u, v)`` positions in that image.

    Returns:
        ``(N, D)`` float32 L2-normalised descriptors.
    """
    _, d, hc, wc = desc.shape
    if len(points_px) == 0:
        return np.zeros((0, d), np.float32)
    # coarse cell centres sit at pixel 8j + 3.5; align_corners=False maps pixel edges
    pts = torch.from_numpy(np.asarray(points_px, np.float32))
    grid = (pts + 0.5) / torch.tensor([wc * CELL, hc * CELL]) * 2 - 1
    out = fn.grid_sample(desc, grid.view(1, 1, -1, 2), mode="bilinear", align_corners=False)
    return fn.normalize(out[0, :, 0].T, p=2, dim=1).numpy()
