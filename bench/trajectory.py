"""Timestamped trajectory type: the unit ground truth and estimates share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.errors import BenchError


@dataclass(frozen=True)
class Trajectory:
    """Poses (and optionally velocities) of the body in one frame, here the world W.

    Attributes:
        t_ns: ``(N,)`` int64 strictly increasing timestamps.
        p_world_m: ``(N, 3)`` positions.
        q_world_body: ``(N, 4)`` attitudes, ``wxyz``.
        v_world_mps: ``(N, 3)`` velocities or None.
    """

    t_ns: np.ndarray
    p_world_m: np.ndarray
    q_world_body: np.ndarray
    v_world_mps: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.t_ns.shape[0]
        if self.p_world_m.shape != (n, 3) or self.q_world_body.shape != (n, 4):
            raise BenchError(
                f"trajectory shapes disagree: t {self.t_ns.shape}, p {self.p_world_m.shape}, "
                f"q {self.q_world_body.shape}"
            )
        if self.v_world_mps is not None and self.v_world_mps.shape != (n, 3):
            raise BenchError(f"trajectory velocity shape {self.v_world_mps.shape} != ({n}, 3)")

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        """Seconds since the first sample."""
        return (self.t_ns - self.t_ns[0]) * 1e-9
