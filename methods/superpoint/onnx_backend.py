"""SuperPoint's dense network on the core's inference layer (:mod:`bench.inference`).

A backend maps one ``(H, W)`` float32 image in [0, 1] to the ``(H, W)`` corner heatmap
and, for the full net, the ``(1, 256, H/8, W/8)`` coarse descriptors (None for the
detector-only net, :class:`~methods.superpoint.model.HeatmapNet`, which LK tracking
uses). Keypoint extraction is shared (:func:`~methods.superpoint.model.extract_keypoints`)
and runs on the runtime's own output buffer. :func:`choose_backend` accepts a backend
(reduced precision included) only if its top-k keypoints agree with eager f32's on at
least ``min_agreement`` (95 %) of the points on every probe image, a keypoint matching
when one of the other set lies within :data:`MATCH_TOL_PX` (the repeatability criterion
of the detector literature), and, for reduced precision under ``auto``, the stored
pipeline check accepted it on this CPU class (docs/benchmarks.md); it takes the fastest
that passes.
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
BACKENDS = ("auto", "torch", "torch_bf16", "onnx", "openvino", "openvino_bf16", "onnx_int8",
            "openvino_int8")
AUTO_CANDIDATES = ("openvino_bf16", "openvino_int8", "onnx_int8", "torch_bf16", "openvino",
                   "onnx", "torch")
MIN_AGREEMENT = 0.95
#: A keypoint agrees when the other set has one within this distance (network px).
MATCH_TOL_PX = 1.0
#: int8 calibration: frames 0 and 20 of every train-suite flight at the network's size.
CALIB_FRAMES = (0, 20)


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
                   dynamic_axes=axes, static_shape=(1, 1, height, width),
                   calibration=lambda: calibration_images(height, width),
                   calibration_id=f"train frames {CALIB_FRAMES} at {width}x{height}")


def calibration_images(height: int, width: int) -> list[np.ndarray]:
    """int8 calibration inputs ``(1, 1, height, width)`` in [0, 1]: frames
    :data:`CALIB_FRAMES` of every train-suite flight, resized as the estimator does.

    Raises:
        bench.errors.DatasetError: the train suite is not generated.
    """
    import cv2

    from bench.logio import open_log
    from bench.suites import suite_logs

    out = []
    for path in suite_logs("train", generate=False, progress=False):
        for f in open_log(path).iter_frames(stop=max(CALIB_FRAMES) + 1):
            if f.index in CALIB_FRAMES:
                small = cv2.resize(f.image, (width, height), interpolation=cv2.INTER_AREA)
                out.append((small.astype(np.float32) * np.float32(1 / 255))[None, None])
    return out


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


def keypoint_agreement(a: np.ndarray, b: np.ndarray, tol_px: float = MATCH_TOL_PX) -> float:
    """Repeatability of ``a`` ``(N, 2)`` and ``b`` ``(M, 2)``: the share of the points of
    both sets that have a point of the other within ``tol_px`` (1 if both are empty;
    ``tol_px=0``: identical positions only)."""
    if len(a) == 0 and len(b) == 0:
        return 1.0
    if len(a) == 0 or len(b) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    a, b = np.asarray(a, float).reshape(-1, 2), np.asarray(b, float).reshape(-1, 2)
    tol = tol_px + 1e-9  # a point exactly tol_px away counts
    hit_a = np.isfinite(cKDTree(b).query(a, distance_upper_bound=tol)[0])
    hit_b = np.isfinite(cKDTree(a).query(b, distance_upper_bound=tol)[0])
    return float((hit_a.sum() + hit_b.sum()) / (len(a) + len(b)))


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
                   descriptors: bool = True, cache_key: Any = None) -> BackendChoice:
    """Pick the dense back-end for images like ``image`` ``(H, W)`` float32.

    Args:
        prefer: one of :data:`BACKENDS`; a forced backend is still checked and refused
            (:class:`~bench.errors.BenchError`) if its keypoints disagree.
        threads: 0 = the run's pinned count.
        keypoints_of: heatmap -> ``(N, 2)`` keypoints (the estimator's extraction: top-k).
        min_agreement: least share of top-k keypoints matched within :data:`MATCH_TOL_PX`
            on every probe image.
        descriptors: serve the full net (True) or the detector path only.
        cache_key: what determines ``keypoints_of`` (e.g. its parameters); given, the
            choice is made once per process and reused (:func:`bench.inference.choose_backend`).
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
                        repeats=repeats, fallback="torch", require_pipeline=True,
                        cache_key=None if cache_key is None else
                        ("superpoint keypoints", cache_key, min_agreement, MATCH_TOL_PX))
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
