"""Sensor fusion: the error-state EKF (:mod:`.eskf`) and its measurement models (:mod:`.models`)."""

from bench.fusion.eskf import ErrorStateEKF, ImuNoise, UpdateOutcome

__all__ = ["ErrorStateEKF", "ImuNoise", "UpdateOutcome"]
