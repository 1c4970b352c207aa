"""The thesis's method: ORB candidates pruned by a lightweight CNN with an adaptive
threshold, tracked with pyramidal Lucas-Kanade (thesis 2.5-2.8, Appendix 1)."""

from methods.ours.estimator import CnnPrunedOrbEstimator

__all__ = ["CnnPrunedOrbEstimator"]
