"""Adaptive CNN threshold (thesis 2.7, eq. 9 and Appendix 1, Algorithm 1)."""

from __future__ import annotations

from dataclasses import dataclass

from bench.errors import ParameterError

TAU_MIN = 0.50
TAU_MAX = 0.80


def update_threshold(tau_k: float, n_k: int, *, n_target: int, alpha: float,
                     tau_min: float = TAU_MIN, tau_max: float = TAU_MAX) -> float:
    """Algorithm 1: ``min(tau_max, max(tau_min, tau_k + alpha * (n_k - n_target)))``.

    Args:
        tau_k: threshold used at step k.
        n_k: number of features retained at step k (scores above ``tau_k``).
        n_target: desired number of retained features.
        alpha: gain per feature (threshold units per feature of excess).
    """
    return min(tau_max, max(tau_min, tau_k + alpha * (n_k - n_target)))


@dataclass
class AdaptiveThreshold:
    """Stateful wrapper: holds ``tau`` (the threshold for the next frame)."""

    tau0: float
    n_target: int
    alpha: float
    tau_min: float = TAU_MIN
    tau_max: float = TAU_MAX

    def __post_init__(self) -> None:
        if not 0.0 <= self.tau_min <= self.tau_max <= 1.0:
            raise ParameterError(f"threshold bounds must satisfy 0 <= tau_min <= tau_max <= 1, "
                                 f"got [{self.tau_min}, {self.tau_max}]")
        if not self.tau_min <= self.tau0 <= self.tau_max:
            raise ParameterError(f"tau0={self.tau0} lies outside [{self.tau_min}, {self.tau_max}]")
        if self.alpha < 0 or self.n_target < 0:
            raise ParameterError("alpha and n_target must be non-negative")
        self.tau = float(self.tau0)

    def reset(self) -> None:
        """Back to ``tau0`` (a new log)."""
        self.tau = float(self.tau0)

    def update(self, n_k: int) -> float:
        """Feed the count retained with the current ``tau``; returns the next ``tau``."""
        self.tau = update_threshold(self.tau, n_k, n_target=self.n_target, alpha=self.alpha,
                                    tau_min=self.tau_min, tau_max=self.tau_max)
        return self.tau
