"""The patch CNN behind the core's inference layer (:mod:`bench.inference`).

Backends: ``eager`` (f32 PyTorch, the reference), ``channels_last``, ``torch_bf16``,
``onnx`` (ONNX Runtime), ``openvino``, ``openvino_bf16``, ``onnx_int8`` / ``openvino_int8``
(statically quantised, calibrated on train-suite patches: :func:`calibration_batches`).
A backend is accepted only if it
agrees with the eager f32 reference on probe batches of real photograph patches
(:func:`probe_batches`): at every operating threshold ``tau`` in :data:`THRESHOLDS` (the
adaptive threshold's range) the kept set ``s > tau`` must agree on at least
:data:`MIN_KEPT_AGREEMENT` of the candidates; the maximum score difference is reported.
``"auto"`` considers a reduced-precision backend only where the stored pipeline check
(``scripts/accept_backends.py``, docs/benchmarks.md) accepted it on this CPU class, and
takes the fastest that passes on this machine, timed on
:data:`TIMING_PATCHES` patches (the shared tracker's candidate count), and records why.
"""

from __future__ import annotations

import io
import logging
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import ParameterError
from methods.ours.model import PATCH_SIZE, FeatureScoreNet, ModelError

log = logging.getLogger(__name__)

#: User-facing names -> :mod:`bench.inference` names.
ALIASES = {"eager": "torch", "channels_last": "torch_cl", "torch_bf16": "torch_bf16",
           "onnx": "onnx", "openvino": "openvino", "openvino_bf16": "openvino_bf16",
           "onnx_int8": "onnx_int8", "openvino_int8": "openvino_int8"}
BACKENDS = ("auto", *ALIASES)
_NAMES = {v: k for k, v in ALIASES.items()}
#: What ``auto`` tries; channels-last PyTorch (4-5x slower than ONNX Runtime here) is
#: the fallback when no compiled runtime is available.
AUTO_CANDIDATES = ("openvino_bf16", "openvino_int8", "onnx_int8", "torch_bf16", "openvino",
                   "onnx")
#: int8 calibration: ORB candidates' patches on the first frames of every train flight.
CALIB_FRAMES_PER_LOG = (0, 20)
CALIB_PER_FRAME = 100
#: Probe patches per photograph (10 photographs: a 1000-patch check).
PROBE_PER_PHOTO = 100
#: Operating thresholds of the agreement check: Algorithm 1 keeps tau in [0.5, 0.8].
THRESHOLDS = (0.5, 0.6, 0.7, 0.8)
MIN_KEPT_AGREEMENT = 0.99
#: Patches per timing call: the shared tracker's default candidate count.
TIMING_PATCHES = 1000
#: f32 backends must match eager to this (only rounding differs); kept for the tests.
AGREE_TOL = 1e-5


def net_spec(model: FeatureScoreNet) -> Any:
    """:class:`bench.inference.NetSpec` of the patch CNN (``patches (N,1,32,32)`` -> ``scores``)."""
    import torch

    from bench.inference import NetSpec

    return NetSpec(name="ours-patch-cnn", module=model.eval(),
                   example=torch.zeros(2, 1, PATCH_SIZE, PATCH_SIZE), input_name="patches",
                   output_names=("scores",),
                   dynamic_axes={"patches": {0: "n"}, "scores": {0: "n"}},
                   calibration=calibration_batches,
                   calibration_id=f"train ORB patches {CALIB_FRAMES_PER_LOG} x {CALIB_PER_FRAME}")


def calibration_batches() -> list[np.ndarray]:
    """int8 calibration batches ``(n, 1, 32, 32)``: the strongest :data:`CALIB_PER_FRAME`
    ORB candidates' patches (the tracker's detector) on frames :data:`CALIB_FRAMES_PER_LOG`
    of every train-suite flight: the network's training distribution, never the probe
    photographs the agreement check uses.

    Raises:
        bench.errors.DatasetError: the train suite is not generated
            (``bench datasets generate train``).
    """
    import cv2

    from bench.logio import open_log
    from bench.suites import suite_logs
    from methods.ours.patches import extract_patches

    orb = cv2.ORB_create(nfeatures=TIMING_PATCHES, scaleFactor=1.4, nlevels=1, fastThreshold=10)
    out = []
    for path in suite_logs("train", generate=False, progress=False):
        for f in open_log(path).iter_frames(stop=max(CALIB_FRAMES_PER_LOG) + 1):
            if f.index not in CALIB_FRAMES_PER_LOG:
                continue
            kps = sorted(orb.detect(f.image, None), key=lambda k: -k.response)
            if kps:
                pts = cv2.KeyPoint_convert(kps[:CALIB_PER_FRAME]).reshape(-1, 2)
                out.append(np.ascontiguousarray(extract_patches(f.image, pts)[:, None],
                                                np.float32))
    return out


def export_onnx(model: FeatureScoreNet, path: str | Path | io.BytesIO) -> None:
    """Write ``model`` as ONNX (input ``patches (N, 1, 32, 32)``, output ``scores (N,)``),
    tagged with its weights' hash so a stale file beside retrained weights is not used."""
    from bench.inference import export_onnx as _export

    _export(net_spec(model), path)


@lru_cache(maxsize=1)
def _photo_patches() -> tuple[np.ndarray, ...]:
    """Per photograph, ``(N_i, 32, 32)`` normalised patches at its ORB candidates (the
    tracker's detector settings), 640x400 grey versions of ``skimage.data`` photographs."""
    import cv2
    import skimage.data as data

    from methods.ours.patches import extract_patches

    out = []
    orb = cv2.ORB_create(nfeatures=TIMING_PATCHES, scaleFactor=1.4, nlevels=1,
                         fastThreshold=10)
    for name in ("camera", "astronaut", "coffee", "chelsea", "rocket", "brick", "grass",
                 "gravel", "coins", "moon"):
        try:
            img = getattr(data, name)()
        except Exception:  # a data file that needs a download: skip it
            continue
        if img.ndim == 3:
            img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
        img = cv2.resize(img.astype(np.uint8), (640, 400), interpolation=cv2.INTER_AREA)
        kps = orb.detect(img, None)
        if kps:
            kps = sorted(kps, key=lambda k: -k.response)  # the strongest, as the tracker
            pts = cv2.KeyPoint_convert(kps).reshape(-1, 2)
            out.append(extract_patches(img, pts))
    if not out:  # pragma: no cover - skimage ships camera with the wheel
        raise ModelError("no skimage.data photograph available for the probe batches")
    return tuple(out)


def probe_batches() -> tuple[np.ndarray, ...]:
    """The agreement check's batches: ``(N_i, 32, 32)`` float32 patches, one per photograph."""
    return tuple(p[:PROBE_PER_PHOTO] for p in _photo_patches())


def probe_patches(n: int = 64, seed: int = 0) -> np.ndarray:
    """``(n, 32, 32)`` float32 real photograph patches (a fixed random draw for ``seed``)."""
    pool = np.concatenate(_photo_patches())
    idx = np.random.default_rng(seed).choice(len(pool), size=n, replace=n > len(pool))
    return np.ascontiguousarray(pool[idx])


_REFERENCE: dict[str, list] = {}  # state hash -> eager f32 outputs on the probe batches


def _reference(spec: Any, probes: list[np.ndarray]) -> list:
    """Eager f32 scores on the probe batches, computed once per weights in a process."""
    from bench.inference import make_backend, state_sha256

    key = state_sha256(spec.module)
    if key not in _REFERENCE:
        ref = make_backend(spec, "torch")
        _REFERENCE[key] = [tuple(np.array(o, copy=True) for o in ref(p)) for p in probes]
    return _REFERENCE[key]


def kept_set_agreement(ref: list, got: list, thresholds: tuple[float, ...] = THRESHOLDS
                       ) -> dict[str, Any]:
    """Agreement of candidate scores with the reference's, over all probe batches.

    Returns ``ok`` (kept sets agree on >= :data:`MIN_KEPT_AGREEMENT` of the candidates at
    every threshold), ``kept_agreement`` (the worst threshold's share), ``max_score_diff``.
    """
    r = np.concatenate([o[0].reshape(-1) for o in ref])
    g = np.concatenate([o[0].reshape(-1) for o in got])
    share = min(float(np.mean((r > t) == (g > t))) for t in thresholds)
    diff = float(np.max(np.abs(r - g))) if len(r) else 0.0
    return {"ok": bool(share >= MIN_KEPT_AGREEMENT and np.isfinite(diff)),
            "kept_agreement": round(share, 5), "max_score_diff": diff,
            "n_probe": int(len(r))}


class PatchScorer:
    """Scores ``(N, 32, 32)`` normalised patches with one backend.

    Args:
        model: the network (put in eval mode; not modified).
        backend: one of :data:`BACKENDS`.
        threads: inference threads; 0 = the run's pinned count (``bench.machine``).
        onnx_path: ONNX file of the same weights; used only if it carries their hash,
            else exported once (per-user cache).

    Attributes:
        backend: the user-facing name of the backend in use.
        report: backend, precision, threads, agreement figures of every candidate, reason.
        max_abs_diff: the backend's max score difference to eager on the probe batches.
    """

    def __init__(self, model: FeatureScoreNet, *, backend: str = "auto", threads: int = 0,
                 onnx_path: str | Path | None = None) -> None:
        from bench.inference import InferenceError, choose_backend

        if backend not in BACKENDS:
            raise ParameterError(f"ours.backend must be one of {', '.join(BACKENDS)}, "
                                 f"got {backend!r}")
        spec = net_spec(model)
        probes = [p[:, None] for p in probe_batches()]
        timing = np.ascontiguousarray(probe_patches(TIMING_PATCHES, seed=1)[:, None])
        try:
            choice = choose_backend(
                spec, "auto" if backend == "auto" else ALIASES[backend],
                candidates=AUTO_CANDIDATES, probes=probes, agreement=kept_set_agreement,
                timing_input=timing, threads=threads, onnx_beside=onnx_path, repeats=3,
                fallback="torch_cl", reference=_reference(spec, probes), require_pipeline=True,
                cache_key=("ours kept set", THRESHOLDS, MIN_KEPT_AGREEMENT))  # reused per log
        except InferenceError as exc:
            raise ModelError(f"scoring backend {backend}: {exc}") from exc
        self._fn = choice.backend
        self.backend = _NAMES[choice.backend.name]
        self.precision = choice.backend.precision
        self.threads = choice.backend.threads
        self.report = {**choice.report, "backend": self.backend}
        cand = choice.report["backend_candidates"].get(choice.backend.name, {})
        self.max_abs_diff = float(cand.get("max_score_diff", 0.0))

    def score(self, patches: np.ndarray) -> np.ndarray:
        """``(N, 32, 32)`` float32 normalised patches -> ``(N,)`` float32 scores in [0, 1]."""
        if patches.shape[0] == 0:
            return np.zeros(0, np.float32)
        x = np.ascontiguousarray(patches, dtype=np.float32)[:, None]
        # a copy: runtime output buffers are reused by the next call
        return np.array(self._fn(x)[0], np.float32, copy=True).reshape(-1)
