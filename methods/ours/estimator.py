"""The proposed method: ORB candidates, CNN pruning with the adaptive threshold, LK.

Per frame (thesis 2.5-2.8): ORB candidates in the previous frame -> normalised 32x32
patches -> CNN scores ``s_i`` -> keep ``s_i > tau_k`` -> pyramidal LK into the current
frame -> mean displacement (eq. 15); then ``tau_{k+1}`` from the number kept
(Algorithm 1). ORB and LK are built as orb_lk builds them but with this method's own
defaults (500 candidates for the CNN's cost; LK 31 px / 2 levels), which differ from
orb_lk's train-suite sweep: see docs/ours.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.estimator import Frame, Measurement, VelocityEstimator
from methods.orb_lk.estimator import lk_params, orb_detector
from methods.ours.patches import extract_patches
from methods.ours.threshold import AdaptiveThreshold

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "ours_v1.pt"


class CnnPrunedOrbEstimator(VelocityEstimator):
    name = "ours"
    description = ("ORB candidates pruned by a 136k-parameter CNN with an adaptive "
                   "threshold, then LK (the thesis's method)")
    default_conf = {
        # ORB candidates: orb_lk's detector settings, but 500 candidates instead of its
        # 2000: the CNN costs ~28 us per patch (one core), so 2000 would add ~55 ms/frame.
        "n_features": 500,
        "fast_threshold": 10,
        "scale_factor": 1.4,
        "n_levels": 1,
        # LK: orb_lk's defaults.
        "lk_window": 31,
        "lk_levels": 2,
        "lk_max_iter": 10,
        "lk_eps": 0.03,
        "lk_min_eig": 1e-4,
        "min_tracked": 8,
        # Adaptive threshold (Algorithm 1); defaults chosen on the train suite (docs/ours.md).
        "tau0": 0.5,
        "n_target": 50,
        "alpha": 2e-4,
        "tau_min": 0.5,
        "tau_max": 0.8,
        # Network: "" = the shipped weights; backend auto = fastest that matches eager.
        "weights": "",
        "backend": "auto",
        "threads": 0,  # ONNX Runtime intra-op threads; 0 = its default (physical cores)
        "keep_candidates": True,  # all candidate positions/scores in extras (figures)
    }
    trainer = "methods.ours.train:main"

    def reset(self, calib) -> None:
        super().reset(calib)
        c = self.conf
        if not hasattr(self, "_scorer"):  # the network is loaded once per instance
            self._load_scorer()
        self._orb = orb_detector(c)
        self._lk = lk_params(c)
        self._thr = AdaptiveThreshold(tau0=c["tau0"], n_target=c["n_target"], alpha=c["alpha"],
                                      tau_min=c["tau_min"], tau_max=c["tau_max"])
        self._prev: np.ndarray | None = None

    def _load_scorer(self) -> None:
        # torch / onnxruntime are imported here, not at module import (bench list stays fast).
        from methods.ours.model import file_sha256, load_weights
        from methods.ours.scoring import PatchScorer

        path = Path(self.conf["weights"]) if self.conf["weights"] else SHIPPED_WEIGHTS
        model, self._weights_meta = load_weights(path)
        onnx_path = path.with_suffix(".onnx")
        self._scorer = PatchScorer(model, backend=self.conf["backend"],
                                   threads=self.conf["threads"],
                                   onnx_path=onnx_path if onnx_path.is_file() else None)
        self._weights_path = path
        self._weights_sha = file_sha256(path)

    def score_candidates(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ORB candidates of ``image`` and their CNN scores: ``(N, 2)`` px, ``(N,)``."""
        kps = self._orb.detect(image, None)
        pts = cv2.KeyPoint_convert(kps).reshape(-1, 2) if kps else np.zeros((0, 2), np.float32)
        return pts, self._scorer.score(extract_patches(image, pts))

    def process(self, frame: Frame) -> Measurement:
        prev, self._prev = self._prev, frame.image
        tau = self._thr.tau
        if prev is None:
            return Measurement.invalid(frame.t_ns, diagnostics={"tau": tau})
        pts, scores = self.score_candidates(prev)
        keep = scores > tau
        n_det, n_sel = int(pts.shape[0]), int(keep.sum())
        self._thr.update(n_sel)
        extras: dict[str, Any] = {}
        if self.conf["keep_candidates"]:
            extras = {"candidates_px": pts, "candidate_scores": scores}
        counts = {"n_detected": n_det, "n_selected": n_sel, "diagnostics": {"tau": tau},
                  "extras": extras}
        if n_sel == 0:
            return Measurement.invalid(frame.t_ns, **counts)
        p0 = np.ascontiguousarray(pts[keep], np.float32).reshape(-1, 1, 2)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, frame.image, p0, None, **self._lk)
        ok = status.ravel() == 1
        n_tr = int(ok.sum())
        if n_tr < self.conf["min_tracked"]:
            return Measurement.invalid(frame.t_ns, n_tracked=n_tr, **counts)
        flow = (p1 - p0)[ok, 0]
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=flow.mean(axis=0),
                           n_tracked=n_tr, points_px=p0[ok, 0], flow_px=flow,
                           scores=scores[keep][ok], **counts)

    def identity(self) -> dict[str, Any]:
        if not hasattr(self, "_scorer"):
            self._load_scorer()
        from methods.ours.model import N_PARAMS, flops_per_patch

        if not hasattr(self, "_flops_per_patch"):
            self._flops_per_patch = flops_per_patch()
        # Size and cost for the lightweight-criteria table (thesis 3.6): one inference is
        # one patch; a frame costs n_features patches at most.
        return {"n_params": N_PARAMS, "flops_per_inference": self._flops_per_patch,
                "flops_per_frame": self._flops_per_patch * self.conf["n_features"],
                "weights": self._weights_path.name, "weights_sha256": self._weights_sha,
                "backend": self._scorer.backend}
