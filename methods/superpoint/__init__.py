"""SuperPoint keypoints + pyramidal LK: the learned baseline (thesis 3.7).

Torch and onnxruntime are imported here, inside the method package, never by the core.
"""

from methods.superpoint.estimator import SuperPointEstimator

__all__ = ["SuperPointEstimator"]
