"""SuperPoint's dense network on the core's inference layer (:mod:`bench.inference`).

A backend maps one ``(H, W)`` float32 image in [0, 1] to the ``(H, W)`` corner heatmap
and, for the full net, the ``(1, 256, H/8, W/8)`` coarse descriptors (None for the
detector-only net, :class:`~methods.superpoint.model.HeatmapNet`, which LK tracking
uses). Keypoint extraction is shared (:func:`~methods.superpoint.model.extract_keypoints`)
and runs on the runtime's own output buffer. :func:`choose_backend` accepts a backend
(reduced precision included) only if its top-k keypoints agree with eager f32's on at
least ``min_agreement`` (95 %) of the points on every probe image, and takes the
fastest that passes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from bench.errors import BenchError

if TYPE_CHECKING:  # torch is imported on use: the estimator module imports this one
    from methods.superpoint.model import SuperPointNet

#: superpoint.backend values (``auto`` = the fastest that agrees).
BACKENDS = ("auto", "torch", "torch_bf16", "onnx", "openvino", "openvino_bf16")
AUTO_CANDIDATES = ("openvino_bf16", "torch_bf16", "openvino", "onnx", "torch")
MIN_AGREEMENT = 0.95


def net_spec(net: SuperPointNet, height: int, width: int, *, descriptors: bool = True) -> Any:
    """:class:`bench.inference.NetSpec` of the dense net (or its detector path) for
    ``(1, 1, height, width)`` inputs (ONNX dynamic in H, W; OpenVINO compiled static)."""
    import torch

    from bench.inference import NetSpec
    from methods.superpoint.model import HeatmapNet

    module = net.eval() if descriptors else HeatmapNet(net.eval()).eval()
    outs = ("heatmap", "descriptors") if descriptors else ("heatmap",)
    axes = {"image": {2: "h", 3: "w"}, "heatmap": {1: "h", 2: "w"}}
    if descriptors:
        axes["descriptors"] = {2: "hc", 3: "wc"}
    return NetSpec(name="superpoint" if descriptors else "superpoint-det", module=module,
                   example=torch.zeros(1, 1, 64, 64), input_name="image", output_names=outs,
                   dynamic_axes=axes, static_shape=(1, 1, height, width))


class DenseBackend:
    """``(H, W)`` float32 image -> (``(H, W)`` heatmap, descriptors or None)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name, self.precision, self.threads = inner.name, inner.precision, inner.threads

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        outs = self.inner(image[None, None])
        return outs[0][0], (outs[1] if len(outs) > 1 else None)


def make_dense_backend(net: SuperPointNet, name: str, *, height: int, width: int,
                       threads: int = 0, descriptors: bool = True) -> DenseBackend:
    from bench.inference import make_backend

    return DenseBackend(make_backend(net_spec(net, height, width, descriptors=descriptors),
                                     name, threads=threads))


def TorchBackend(net: SuperPointNet, *, threads: int) -> DenseBackend:  # noqa: N802
    """Eager f32 PyTorch, full net (heatmap + descriptors), any image size."""
    return make_dense_backend(net, "torch", height=64, width=64, threads=threads)


def OnnxBackend(net: SuperPointNet, *, threads: int) -> DenseBackend:  # noqa: N802
    """ONNX Runtime, full net, any image size (the ONNX model has dynamic H, W)."""
    return make_dense_backend(net, "onnx", height=64, width=64, threads=threads)


def time_ms(backend: Any, image: np.ndarray, *, repeats: int = 5) -> float:
    """Median wall time of one dense forward pass, ms (after one warm-up call)."""
    backend(image)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        backend(image)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


@dataclass(frozen=True)
class BackendChoice:
    """The chosen back-end and why (goes into the estimator's ``identity()``)."""

    backend: DenseBackend
    report: dict[str, Any]


def keypoint_agreement(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the points ``a`` ``(N, 2)`` found exactly in ``b`` ``(M, 2)`` (1 if both empty)."""
    if len(a) == 0 and len(b) == 0:
        return 1.0
    common = {tuple(p) for p in a.tolist()} & {tuple(p) for p in b.tolist()}
    return len(common) / max(len(a), len(b))


def probe_images(image: np.ndarray) -> list[np.ndarray]:
    """``image`` and a photograph (skimage ``gravel``) of its size, ``(H, W)`` float32."""
    import cv2
    import skimage.data as data

    h, w = image.shape
    out = [np.ascontiguousarray(image, np.float32)]
    try:
        photo = cv2.resize(data.gravel(), (w, h), interpolation=cv2.INTER_AREA)
        out.append(photo.astype(np.float32) * np.float32(1 / 255))
    except Exception:  # a data file that needs a download: the frame alone
        pass
    return out


def choose_backend(net: SuperPointNet, image: np.ndarray, *, prefer: str, threads: int,
                   keypoints_of, min_agreement: float = MIN_AGREEMENT, repeats: int = 3,
                   descriptors: bool = True) -> BackendChoice:
    """Pick the dense back-end for images like ``image`` ``(H, W)`` float32.

    Args:
        prefer: one of :data:`BACKENDS`; a forced backend is still checked and refused
            (:class:`~bench.errors.BenchError`) if its keypoints disagree.
        threads: 0 = the run's pinned count.
        keypoints_of: heatmap -> ``(N, 2)`` keypoints (the estimator's extraction: top-k).
        min_agreement: least share of identical top-k keypoints on every probe image.
        descriptors: serve the full net (True) or the detector path only.
    """
    from bench.inference import InferenceError
    from bench.inference import choose_backend as choose

    if prefer not in BACKENDS:
        raise BenchError(f"superpoint.backend must be one of {', '.join(BACKENDS)}, "
                         f"got '{prefer}'")
    h, w = image.shape
    spec = net_spec(net, h, w, descriptors=descriptors)

    def agreement(ref: list, got: list) -> dict[str, Any]:
        shares = [keypoint_agreement(keypoints_of(r[0][0]), keypoints_of(g[0][0]))
                  for r, g in zip(ref, got, strict=True)]
        diff = max(float(np.max(np.abs(r[0] - g[0]))) for r, g in zip(ref, got, strict=True))
        return {"ok": bool(min(shares) >= min_agreement), "keypoint_agreement": round(
            min(shares), 4), "heatmap_max_abs_diff": diff}

    probes = [p[None, None] for p in probe_images(image)]
    try:
        choice = choose(spec, prefer, candidates=AUTO_CANDIDATES, probes=probes,
                        agreement=agreement, timing_input=probes[0], threads=threads,
                        repeats=repeats, fallback="torch")
    except InferenceError as exc:
        raise BenchError(f"superpoint: {exc}") from exc
    rep = dict(choice.report)
    cand = rep["backend_candidates"].get(choice.backend.name, {})
    rep.update({k: cand[k] for k in ("keypoint_agreement", "heatmap_max_abs_diff") if k in cand})
    rep["keypoints_agree"] = bool(cand.get("ok", True))
    rep["descriptors"] = descriptors
    for name, c in rep["backend_candidates"].items():
        if "ms" in c:
            rep[f"{name}_ms"] = c["ms"]
    return BackendChoice(DenseBackend(choice.backend), rep)
