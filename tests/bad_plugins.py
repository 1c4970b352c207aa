"""Plug-ins that break the measurement contract, for the bad-input corpus (never registered)."""

from __future__ import annotations

import numpy as np

from bench.estimator import Frame, Measurement, VelocityEstimator


class NanDisp(VelocityEstimator):
    """Returns a NaN displacement on every frame after the first."""

    name = "nan_disp"
    description = "test: NaN disp_px"

    def process(self, frame: Frame) -> Measurement:
        if frame.index == 0:
            return Measurement.invalid(frame.t_ns)
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=np.array([np.nan, 0.0]))


class BadFlow(VelocityEstimator):
    """Returns per-feature flows of the wrong shape."""

    name = "bad_flow"
    description = "test: flow_px of shape (3, 3)"

    def process(self, frame: Frame) -> Measurement:
        if frame.index == 0:
            return Measurement.invalid(frame.t_ns)
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=np.array([1.0, 0.0]),
                           points_px=np.zeros((3, 2)), flow_px=np.zeros((3, 3)))
