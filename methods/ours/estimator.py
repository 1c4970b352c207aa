"""The proposed method: ORB candidates, CNN pruning with the adaptive threshold, LK.

Per frame (thesis 2.5-2.8) on the core's shared tracker (:mod:`bench.tracking`): ORB
candidates -> normalised 32x32 patches -> CNN scores ``s_i`` -> keep ``s_i > tau_k`` ->
pyramidal LK into the next frame -> mean displacement (eq. 15); then ``tau_{k+1}`` from
the number kept (Algorithm 1). ORB and LK are the shared tracker's parameters by
reference, so in a default run the selection step is the only difference from
``orb_lk``; ``n_target`` is the selection budget the controls keep too.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bench.calib import CameraCalib
from bench.estimator import Frame, Measurement, VelocityEstimator
from bench.tracking import (
    SELECTION_DEFAULTS,
    TRACKER_DEFAULTS,
    Candidates,
    StageClock,
    TrackingEstimator,
)
from methods.ours.patches import extract_patches
from methods.ours.threshold import AdaptiveThreshold

WEIGHTS_DIR = Path(__file__).parent / "weights"
SHIPPED_WEIGHTS = WEIGHTS_DIR / "ours_v2.pt"


def resolve_weights(entry: str) -> Path:
    """A ``weights_per_trial`` entry -> its file: a bare name is ``weights/NAME.pt``."""
    if "/" in entry or "\\" in entry or entry.endswith(".pt"):
        return Path(entry)
    return WEIGHTS_DIR / f"{entry}.pt"


class CnnPrunedOrbEstimator(TrackingEstimator, VelocityEstimator):
    """ORB candidates kept where the CNN scores them above the adaptive ``tau``, then LK.

    ``diagnostics['tau']`` is the threshold used on the previous frame's candidates (the
    ones tracked into this frame); ``n_detected`` / ``n_selected`` count them before /
    after pruning; ``scores`` are the tracked features' CNN scores.
    """

    name = "ours"
    description = ("ORB candidates pruned by a 136k-parameter CNN with an adaptive "
                   "threshold, then LK (the thesis's method)")
    default_conf = {
        **TRACKER_DEFAULTS,  # ORB candidates and LK: the shared tracker's, by reference
        # Adaptive threshold (Algorithm 1); defaults chosen on the train suite (docs/ours.md).
        "tau0": 0.5,
        "n_target": SELECTION_DEFAULTS["n_keep"],
        "alpha": 2e-4,
        "tau_min": 0.5,
        "tau_max": 0.8,
        # Network: weights "" = the shipped ones, trial i taking entry i mod len of
        # weights_per_trial (names in weights/ or .pt paths; "" = always ours_v2), so
        # --trials 3 spreads over the training seeds and trial 0 is seed 0; a file in
        # weights is used for every trial. Backend auto = the fastest that matches eager.
        "weights": "",
        "weights_per_trial": "ours_v2,ours_v2_s1,ours_v2_s2",
        "backend": "auto",
        "threads": 0,  # inference threads; 0 = the run's pinned thread count
        "keep_candidates": True,  # all candidate positions/scores in extras (figures)
    }
    trainer = "methods.ours.train:main"

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        self._thr = AdaptiveThreshold(tau0=c["tau0"], n_target=c["n_target"], alpha=c["alpha"],
                                      tau_min=c["tau_min"], tau_max=c["tau_max"])
        self._tracker = self.build_tracker()
        self._last_candidates: Candidates | None = None

    def weights_choices(self) -> list[Path]:
        """The weight files trials cycle through (one entry: every trial the same)."""
        if self.conf["weights"]:
            return [Path(self.conf["weights"])]
        entries = [e.strip() for e in self.conf["weights_per_trial"].split(",") if e.strip()]
        return [resolve_weights(e) for e in entries] or [SHIPPED_WEIGHTS]

    def weights_for_trial(self, trial: int) -> Path:
        """The weight file trial ``trial`` uses: entry ``trial mod len`` of the choices."""
        choices = self.weights_choices()
        return choices[trial % len(choices)]

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        # The runner sets self.trial after construction and before reset, so the trial's
        # weights are loaded here (once per instance unless the trial changes).
        path = self.weights_for_trial(self.trial)
        if getattr(self, "_weights_path", None) != path:
            self._load_scorer(path)
        self._thr.reset()
        self._tracker = self.build_tracker()
        self._last_candidates = None

    def _load_scorer(self, path: Path) -> None:
        # torch / the runtimes are imported here, not at module import (bench list stays fast).
        from bench.inference import state_sha256
        from methods.ours.model import file_sha256, load_weights
        from methods.ours.scoring import PatchScorer

        model, self._weights_meta = load_weights(path)
        self._weights_state_sha = state_sha256(model)
        # threads 0 = the run's pinned count; the .onnx beside is used only if it matches
        self._scorer = PatchScorer(model, backend=self.conf["backend"],
                                   threads=self.conf["threads"],
                                   onnx_path=path.with_suffix(".onnx"))
        self._weights_path = path
        self._weights_sha = file_sha256(path)

    def score(self, image: np.ndarray, points_px: np.ndarray) -> np.ndarray:
        """CNN scores ``(N,)`` in [0, 1] of the candidates ``(N, 2)`` of ``image``."""
        return self._scorer.score(extract_patches(image, points_px))

    def make_selector(self):
        def select(image: np.ndarray, cand: Candidates, clock: StageClock
                   ) -> tuple[np.ndarray, dict[str, float]]:
            patches = extract_patches(image, cand.points_px)
            clock.lap("patches")
            cand.scores = self._scorer.score(patches)
            clock.lap("score")
            tau = self._thr.tau
            keep = np.flatnonzero(cand.scores > tau)
            self._thr.update(len(keep))
            self._last_candidates = cand
            return keep, {"tau": tau}

        return select

    def process(self, frame: Frame) -> Measurement:
        prev_cand = self._last_candidates
        m = super().process(frame)
        if self.conf["keep_candidates"] and prev_cand is not None:
            # every candidate of the previous frame (the ones m's features were chosen from)
            m.extras.update({"candidates_px": prev_cand.points_px,
                             "candidate_scores": prev_cand.scores})
        return m

    def identity(self) -> dict[str, Any]:
        if not hasattr(self, "_scorer"):
            self._load_scorer(self.weights_for_trial(self.trial))
        from methods.ours.model import N_PARAMS, flops_per_patch

        if not hasattr(self, "_flops_per_patch"):
            self._flops_per_patch = flops_per_patch()
        # Size and cost for the lightweight-criteria table (thesis 3.6): one inference is
        # one patch; a frame costs n_features patches at most.
        return {"n_params": N_PARAMS, "flops_per_inference": self._flops_per_patch,
                "flops_per_frame": self._flops_per_patch * self.conf["n_features"],
                # which weights produced the result: file name, file hash, state hash
                # (the ONNX tag), and the training seed from the file's record
                "weights": self._weights_path.name, "weights_sha256": self._weights_sha,
                "weights_state_sha256": self._weights_state_sha,
                "weights_seed": (self._weights_meta.get("schedule") or {}).get("seed"),
                # backend, precision, threads used, agreement figures, choice reason
                **self._scorer.report, "backend": self._scorer.backend}
