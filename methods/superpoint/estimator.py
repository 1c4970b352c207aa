"""SuperPoint keypoints + the shared pyramidal LK: the learned baseline (thesis 3.7).

Per frame: SuperPoint detects keypoints in the frame when it arrives; when the next frame
comes, those keypoints are tracked into it by the core's shared LK
(:mod:`bench.tracking`, the parameters by reference), and the mean displacement is the
measurement (eq. 15).
So the detector is the only difference from the ORB baseline. Option
``track="match"``: mutual-nearest-neighbour descriptor matching between the keypoints
of consecutive frames replaces LK (integer-pixel keypoints at the network resolution, so
the flow is quantised to one network pixel).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, Measurement, VelocityEstimator, check_image
from bench.tracking import (
    LK_KEYS,
    TRACKER_DEFAULTS,
    StageClock,
    check_tracker_conf,
    lk_params,
    track_lk,
    tracked_measurement,
)
from methods.superpoint.onnx_backend import BACKENDS as SP_BACKENDS


class SuperPointEstimator(VelocityEstimator):
    """SuperPoint corners tracked by pyramidal LK; mean pixel displacement (eq. 15).

    ``points_px`` ``(N, 2)`` are the tracked keypoints' ``(u, v)`` in the previous frame
    (full-resolution pixels), ``flow_px`` ``(N, 2)`` their displacements, ``scores``
    their heatmap values. ``identity()`` names the weight file (SHA-256), the dense
    back-end and why it was chosen, and the network input size.
    """

    name = "superpoint"
    description = "SuperPoint keypoints (self-trained weights) + pyramidal LK, mean displacement"
    trainer = "methods.superpoint.train:main"
    default_conf = {
        "weights": "",  # weight file of any known layout; "" = the shipped ofbench weights
        "input_width": 0,  # network input size, px (multiple of 8); 0 = input_scale x
        "input_height": 0,  # native, rounded down to a multiple of 8
        # network input / native size when input_width/height are 0. Keypoints only seed
        # the full-resolution LK, so the detector's resolution sets where, not how well,
        # features are tracked; the default is chosen on the train suite (docs/superpoint.md)
        "input_scale": 0.5,
        "nms_radius": 4,  # a keypoint is the maximum of its (2r+1)^2 window, network px
        "border_px": 4,  # no keypoint this close to the edge, network px
        "threshold": 0.015,  # minimum heatmap value
        # keypoints kept per frame: the shared tracker's candidate count
        "top_k": TRACKER_DEFAULTS["n_features"],
        # auto | torch | torch_bf16 | onnx | openvino | openvino_bf16 (auto: the fastest
        # whose top-k keypoints agree with eager f32's on >= 95 %)
        "backend": "auto",
        "threads": 0,  # inference threads; 0 = the run's pinned thread count
        "track": "lk",  # lk | match (descriptor mutual nearest neighbour)
        "match_max_dist": 0.9,  # match: largest descriptor distance (unit vectors, 0..2)
        "match_ratio": 0.8,  # match: best / second-best distance below this (Lowe); 1 = off
        # the shared pyramidal LK and aggregation, by reference
        **{k: TRACKER_DEFAULTS[k] for k in (*LK_KEYS, "min_tracked")},
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        checks = [
            (c["input_width"] >= 0 and c["input_width"] % 8 == 0,
             "input_width must be 0 or a multiple of 8"),
            (c["input_height"] >= 0 and c["input_height"] % 8 == 0,
             "input_height must be 0 or a multiple of 8"),
            (0.0 < c["input_scale"] <= 1.0, "input_scale must be in (0, 1]"),
            (c["nms_radius"] >= 0, "nms_radius must be >= 0"),
            (c["border_px"] >= 0, "border_px must be >= 0"),
            (0.0 <= c["threshold"] < 1.0, "threshold must be in [0, 1)"),
            (c["backend"] in SP_BACKENDS, "backend must be one of " + ", ".join(SP_BACKENDS)),
            (c["threads"] >= 0, "threads must be >= 0 (0 = the run's pinned count)"),
            (c["track"] in ("lk", "match"), "track must be lk or match"),
            (0.0 < c["match_max_dist"] <= 2.0, "match_max_dist must be in (0, 2]"),
            (0.0 < c["match_ratio"] <= 1.0, "match_ratio must be in (0, 1]"),
            (c["min_tracked"] >= 1, "min_tracked must be >= 1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(f"{self.name}.{msg}")
        from methods.superpoint.weights import load_weights

        self._net, self._weights = load_weights(c["weights"] or None)
        check_tracker_conf({**TRACKER_DEFAULTS, **c}, self.name)
        self._lk = lk_params(c)
        self._backend = None
        self._backend_report: dict[str, Any] = {}
        self._in_size: tuple[int, int] | None = None  # (w, h) the back-end was chosen for
        self._reset_state()

    def _reset_state(self) -> None:
        self._prev: np.ndarray | None = None
        self._prev_pts = np.zeros((0, 1, 2), np.float32)
        self._prev_scores = np.zeros(0, np.float32)
        self._prev_desc: np.ndarray | None = None

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._reset_state()

    # ------------------------------------------------------------------ stages
    def input_size(self, width: int, height: int) -> tuple[int, int]:
        """Network input ``(w, h)`` for a ``width x height`` image."""
        s = self.conf["input_scale"]
        w = self.conf["input_width"] or int(width * s) // 8 * 8
        h = self.conf["input_height"] or int(height * s) // 8 * 8
        if w < 16 or h < 16:
            raise BenchError(f"{self.name}: network input {w}x{h} is too small (>= 16x16)")
        return w, h

    def _keypoints(self, heat: np.ndarray):
        from methods.superpoint.model import extract_keypoints

        c = self.conf
        return extract_keypoints(heat, nms_radius=c["nms_radius"], border_px=c["border_px"],
                                 threshold=c["threshold"], top_k=c["top_k"])

    def detect(self, image: np.ndarray, clock: StageClock | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """SuperPoint keypoints of a ``(H, W)`` uint8 image.

        ``clock`` (optional) is charged ``network`` (resize, scaling, forward pass) and
        ``nms`` (NMS, threshold, top-k on the runtime's output buffer, descriptors).

        Returns:
            ``(N, 1, 2)`` float32 ``(u, v)`` in full-resolution px, ``(N,)`` scores and, with
            ``track="match"``, ``(N, 256)`` descriptors (else None).
        """
        h, w = image.shape
        w_in, h_in = self.input_size(w, h)
        small = image if (w_in, h_in) == (w, h) else cv2.resize(
            image, (w_in, h_in), interpolation=cv2.INTER_AREA)
        x = small.astype(np.float32)
        x *= np.float32(1.0 / 255.0)  # in place: one pass, one buffer
        if self._backend is None or self._in_size != (w_in, h_in):
            self._choose_backend(x)
            self._in_size = (w_in, h_in)
            if clock is not None:
                clock.lap("setup")  # the one-off backend choice is not the network's cost
        heat, desc = self._backend(x)
        if clock is not None:
            clock.lap("network")
        kp = self._keypoints(heat)
        d = None
        if self.conf["track"] == "match":
            import torch

            from methods.superpoint.model import sample_descriptors

            d = sample_descriptors(torch.from_numpy(desc), kp.points_px)
        # network pixel centres -> full-resolution pixel coordinates
        scale = np.array([w / w_in, h / h_in], np.float32)
        pts = (kp.points_px + 0.5) * scale - 0.5
        if clock is not None:
            clock.lap("nms")
        return pts.reshape(-1, 1, 2), kp.scores, d

    def _choose_backend(self, x: np.ndarray) -> None:
        from methods.superpoint.onnx_backend import choose_backend

        # LK needs only the heatmap: the descriptor head is left out of the graph
        choice = choose_backend(self._net, x, prefer=self.conf["backend"],
                                threads=self.conf["threads"],
                                keypoints_of=lambda heat: self._keypoints(heat).points_px,
                                descriptors=self.conf["track"] == "match",
                                cache_key=tuple(self.conf[k] for k in (
                                    "nms_radius", "border_px", "threshold", "top_k")))
        self._backend, self._backend_report = choice.backend, choice.report

    def _match(self, d0: np.ndarray, p_cur: np.ndarray, d1: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Mutual nearest neighbours: ``(p1 (N, 1, 2), ok (N,))`` for the previous points."""
        n0 = len(d0)
        p1 = np.zeros((n0, 1, 2), np.float32)
        if n0 == 0 or len(d1) == 0:
            return p1, np.zeros(n0, bool)
        dist = np.sqrt(np.clip(2.0 - 2.0 * d0 @ d1.T, 0.0, None))  # unit vectors
        nn01, nn10 = dist.argmin(axis=1), dist.argmin(axis=0)
        best = dist[np.arange(n0), nn01]
        ok = (nn10[nn01] == np.arange(n0)) & (best <= self.conf["match_max_dist"])
        if self.conf["match_ratio"] < 1.0 and dist.shape[1] > 1:
            second = np.partition(dist, 1, axis=1)[:, 1]
            ok &= best < self.conf["match_ratio"] * second
        p1[:, 0] = p_cur[nn01, 0]
        return p1, ok

    # ------------------------------------------------------------------ interface
    def process(self, frame: Frame) -> Measurement:
        """Track the previous frame's keypoints into ``frame``; detect keypoints for the next."""
        if self.calib is None:
            raise BenchError(f"{self.name}: call reset(calib) before process()")
        image = frame.image
        check_image(image, None if self._prev is None else self._prev.shape, owner=self.name,
                    index=frame.index)
        prev, p0, s0, d0 = self._prev, self._prev_pts, self._prev_scores, self._prev_desc
        clock = StageClock()
        self._prev = image
        self._prev_pts, self._prev_scores, self._prev_desc = self.detect(image, clock)
        if prev is None or len(p0) == 0:
            return Measurement.invalid(frame.t_ns, diagnostics=clock.diagnostics())
        if self.conf["track"] == "match":
            p1, ok = self._match(d0, self._prev_pts, self._prev_desc)
        else:
            p1, ok = track_lk(prev, image, p0[:, 0], self._lk, fb_check=self.conf["fb_check"],
                              fb_max_px=self.conf["fb_max_px"])
            p1 = p1[:, None]
        clock.lap("track")
        return tracked_measurement(frame.t_ns, p0[:, 0], p1[:, 0], ok,
                                   min_tracked=self.conf["min_tracked"], camera=self.calib,
                                   scores=s0,
                                   diagnostics=clock.diagnostics())

    def identity(self) -> dict[str, Any]:
        """Weights (file, SHA-256, layout), dense back-end and its choice, network input size."""
        out: dict[str, Any] = dict(self._weights.identity())
        out.update(self._backend_report)
        if self._in_size is not None:
            out["input_width"], out["input_height"] = self._in_size
            # Model size and cost for the lightweight-criteria table (thesis 3.6); one
            # counted forward pass, cached per input size.
            if getattr(self, "_stats_size", None) != self._in_size:
                from methods.superpoint.model import count_parameters, flops_per_frame

                w, h = self._in_size
                self._stats = {"n_params": count_parameters(self._net),
                               "flops_per_frame": flops_per_frame(self._net, h, w)}
                self._stats_size = self._in_size
            out.update(self._stats)
        return out
