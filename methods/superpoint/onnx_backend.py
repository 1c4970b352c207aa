"""Dense inference back-ends: eager PyTorch and ONNX Runtime, and the choice between them.

Both return the same two arrays for one ``(H, W)`` float32 image in [0, 1]: the
``(H, W)`` corner heatmap and the ``(1, 256, H/8, W/8)`` coarse descriptors. Keypoint
extraction is shared (:func:`~methods.superpoint.model.extract_keypoints`), so the two
paths can differ only by the network's floating-point rounding; :func:`choose_backend`
takes ONNX Runtime only when it is faster AND gives exactly the same keypoints.
"""

from __future__ import annotations

import io
import time
import warnings
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from bench.errors import BenchError
from methods.superpoint.model import SuperPointNet


class DenseBackend(Protocol):
    name: str

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(H, W)`` float32 -> (``(H, W)`` heatmap, ``(1, 256, H/8, W/8)`` descriptors)."""


class TorchBackend:
    """Eager PyTorch on the CPU with ``threads`` intra-op threads."""

    name = "torch"

    def __init__(self, net: SuperPointNet, *, threads: int) -> None:
        self.net = net.eval()
        self.threads = threads

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        torch.set_num_threads(self.threads)
        with torch.inference_mode():
            heat, desc = self.net(torch.from_numpy(image)[None, None])
        return heat[0].numpy(), desc.numpy()


def export_onnx(net: SuperPointNet) -> bytes:
    """The dense net as an ONNX model (opset 17) with dynamic image height and width."""
    buf = io.BytesIO()
    dummy = torch.zeros(1, 1, 64, 64)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        # the TorchScript exporter needs no onnxscript; dynamic axes keep one model for all sizes
        torch.onnx.export(net.eval(), (dummy,), buf, input_names=["image"],
                          output_names=["heatmap", "descriptors"], opset_version=17,
                          dynamic_axes={"image": {2: "h", 3: "w"}, "heatmap": {1: "h", 2: "w"},
                                        "descriptors": {2: "hc", 3: "wc"}},
                          dynamo=False)
    return buf.getvalue()


class OnnxBackend:
    """ONNX Runtime CPU session (``threads`` intra-op, 1 inter-op, full graph optimisation)."""

    name = "onnx"

    def __init__(self, net: SuperPointNet, *, threads: int) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(export_onnx(net), sess_options=opts,
                                            providers=["CPUExecutionProvider"])

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        heat, desc = self.session.run(None, {"image": image[None, None]})
        return heat[0], desc


def time_ms(backend: DenseBackend, image: np.ndarray, *, repeats: int = 5) -> float:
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


def choose_backend(net: SuperPointNet, image: np.ndarray, *, prefer: str, threads: int,
                   keypoints_of, min_agreement: float = 0.99, repeats: int = 3) -> BackendChoice:
    """Pick the dense back-end for images like ``image``.

    Args:
        prefer: ``"torch"``, ``"onnx"`` (forced), or ``"auto"``: ONNX Runtime if it is
            faster and ``keypoints_of(heatmap)`` gives the same points on ``image`` (at
            least ``min_agreement`` of them identical: rounding differences of ~1e-8 can
            flip a near-tie at the NMS or top-k boundary).
        keypoints_of: heatmap -> ``(N, 2)`` keypoints (the estimator's extraction).
    """
    if prefer not in ("auto", "torch", "onnx"):
        raise BenchError(f"superpoint.backend must be auto, torch or onnx, got '{prefer}'")
    eager = TorchBackend(net, threads=threads)
    if prefer == "torch":
        return BackendChoice(eager, {"backend": "torch", "backend_reason": "forced"})
    ort_backend = OnnxBackend(net, threads=threads)
    if prefer == "onnx":
        return BackendChoice(ort_backend, {"backend": "onnx", "backend_reason": "forced"})
    heat_t, _ = eager(image)
    heat_o, _ = ort_backend(image)
    kp_t, kp_o = keypoints_of(heat_t), keypoints_of(heat_o)
    agreement = keypoint_agreement(kp_t, kp_o)
    agree = agreement >= min_agreement
    ms_t = time_ms(eager, image, repeats=repeats)
    ms_o = time_ms(ort_backend, image, repeats=repeats)
    report = {"keypoints_agree": agree, "keypoint_agreement": round(agreement, 4),
              "heatmap_max_abs_diff": float(np.abs(heat_t - heat_o).max()),
              "torch_ms": round(ms_t, 2), "onnx_ms": round(ms_o, 2)}
    use_onnx = agree and ms_o < ms_t
    reason = ("onnx faster, same keypoints" if use_onnx else
              "keypoints differ" if not agree else "torch faster")
    return BackendChoice(ort_backend if use_onnx else eager,
                         {"backend": "onnx" if use_onnx else "torch", "backend_reason": reason,
                          **report})
