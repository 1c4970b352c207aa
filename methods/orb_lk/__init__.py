"""ORB detection + pyramidal Lucas-Kanade: the classical baseline (thesis 3.7)."""

from methods.orb_lk.estimator import OrbLkEstimator

__all__ = ["OrbLkEstimator"]
