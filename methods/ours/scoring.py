"""Scoring backends for the patch CNN: eager PyTorch, channels-last PyTorch, ONNX Runtime.

All three compute the same function; a backend is accepted only if its scores match the
eager reference to :data:`AGREE_TOL` on a fixed probe batch (checked when it is built).
``"auto"`` takes the fastest one that passes: ONNX Runtime, else channels-last.
"""

from __future__ import annotations

import io
import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from bench.errors import ParameterError
from methods.ours.model import PATCH_SIZE, FeatureScoreNet, ModelError

log = logging.getLogger(__name__)

BACKENDS = ("auto", "onnx", "channels_last", "eager")
AGREE_TOL = 1e-5  # max |score difference| against eager PyTorch


def export_onnx(model: FeatureScoreNet, path: str | Path | io.BytesIO) -> None:
    """Write ``model`` as ONNX (input ``patches (N, 1, 32, 32)``, output ``scores (N,)``)."""
    x = torch.zeros(2, 1, PATCH_SIZE, PATCH_SIZE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter is deprecated, still exact
        torch.onnx.export(model.eval(), (x,), path, input_names=["patches"],
                          output_names=["scores"], opset_version=17, dynamo=False,
                          dynamic_axes={"patches": {0: "n"}, "scores": {0: "n"}})


def probe_patches(n: int = 64, seed: int = 0) -> np.ndarray:
    """``(n, 32, 32)`` fixed normalised random patches for the agreement check."""
    x = np.random.default_rng(seed).standard_normal((n, PATCH_SIZE, PATCH_SIZE))
    return x.astype(np.float32)


class PatchScorer:
    """Scores ``(N, 32, 32)`` normalised patches with one backend.

    Args:
        model: the network (put in eval mode; not modified).
        backend: one of :data:`BACKENDS`.
        threads: ONNX Runtime intra-op threads (the PyTorch backends use torch's setting).
        onnx_path: ONNX file of the same weights; exported in memory when None or absent.
    """

    def __init__(self, model: FeatureScoreNet, *, backend: str = "auto", threads: int = 1,
                 onnx_path: str | Path | None = None) -> None:
        if backend not in BACKENDS:
            raise ParameterError(f"ours.backend must be one of {', '.join(BACKENDS)}, "
                                 f"got {backend!r}")
        self._eager = model.eval()
        self._threads = max(1, int(threads))
        self._onnx_path = Path(onnx_path) if onnx_path else None
        reference = self._score_eager(probe_patches())
        candidates = ("onnx", "channels_last") if backend == "auto" else (backend,)
        for name in candidates:
            try:
                self._setup(name)
                err = float(np.max(np.abs(self.score(probe_patches()) - reference)))
            except Exception as exc:  # an optional backend may be missing or broken
                if backend != "auto":
                    raise ModelError(f"scoring backend {name} is unavailable: {exc}") from exc
                log.warning("scoring backend %s unavailable (%s)", name, exc)
                continue
            if err <= AGREE_TOL:
                self.backend, self.max_abs_diff = name, err
                return
            if backend != "auto":
                raise ModelError(f"scoring backend {name} differs from eager by {err:.2e}")
            log.warning("scoring backend %s differs from eager by %.2e; skipped", name, err)
        self._setup("eager")
        self.backend, self.max_abs_diff = "eager", 0.0

    def _setup(self, name: str) -> None:
        if name == "eager":
            self._fn = self._score_eager
        elif name == "channels_last":
            cl = FeatureScoreNet().eval()
            cl.load_state_dict(self._eager.state_dict())
            self._cl = cl.to(memory_format=torch.channels_last)
            self._fn = self._score_channels_last
        elif name == "onnx":
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = self._threads
            opts.inter_op_num_threads = 1
            opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            if self._onnx_path is not None and self._onnx_path.is_file():
                src: str | bytes = str(self._onnx_path)
            else:
                buf = io.BytesIO()
                export_onnx(self._eager, buf)
                src = buf.getvalue()
            self._sess = ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])
            self._fn = self._score_onnx
        else:  # pragma: no cover - guarded in __init__
            raise ParameterError(name)

    def score(self, patches: np.ndarray) -> np.ndarray:
        """``(N, 32, 32)`` float32 normalised patches -> ``(N,)`` float32 scores in [0, 1]."""
        if patches.shape[0] == 0:
            return np.zeros(0, np.float32)
        return self._fn(np.ascontiguousarray(patches, dtype=np.float32))

    def _score_eager(self, patches: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self._eager(torch.from_numpy(patches)[:, None]).numpy()

    def _score_channels_last(self, patches: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(patches)[:, None].contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            return self._cl(x).numpy()

    def _score_onnx(self, patches: np.ndarray) -> np.ndarray:
        out = self._sess.run(None, {"patches": patches[:, None]})[0]
        return np.asarray(out, np.float32).reshape(-1)
