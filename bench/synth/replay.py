"""Replay a recorded trajectory (TUM text or EuRoC ground-truth CSV) under a virtual camera.

The recorded positions are fitted with a cubic smoothing spline per axis (C2, smoothing
chosen by generalised cross-validation), so velocity and acceleration exist and the IMU
integrates back to the poses. A smoothing spline is "natural": its acceleration is forced
to zero at the ends of the fit, so near them the fitted attitude (thrust along ``a - g``)
swings back to level within a few samples, which showed as a 23 rad/s gyro spike in the
last samples of a window. The fit therefore extends up to :data:`FIT_CONTEXT_S` beyond
the flown window into the recording, and the flown window keeps at least
:data:`FIT_PAD_S` away from the recording's ends (a window that reaches them is
shortened), so the flown part never sees the spline's ends. (Extrapolating the recording
instead was tried: any guess of the future leaves an acceleration step at the join.)
Attitude follows the dynamics as for the commanded flights
(thrust along ``a - g``); the yaw is taken from the recording's heading (or held), so a
downward camera can be put on any mocap path whatever the recorded body frame was.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import make_smoothing_spline
from scipy.spatial.transform import Rotation

from bench.errors import DatasetError
from bench.synth.motion import attitude_from_accel, body_rates

#: Least recording kept on each side of the flown window in the spline fit (s).
FIT_PAD_S = 0.5
#: Most recording fitted on each side of the window (s): GCV picks the smoothing more
#: reliably with more samples (a 6 s fit of 0.3 mm mocap noise was under-smoothed).
FIT_CONTEXT_S = 10.0


@dataclass(frozen=True)
class ReplayParams:
    """A recorded trajectory to fly.

    Attributes:
        replay: path of a TUM (``t x y z qx qy qz qw``, seconds) or EuRoC CSV
            (``t_ns, p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...``) file.
        format: ``"tum"``, ``"euroc"`` or ``"auto"`` (comma-separated -> EuRoC).
        start_s: seconds skipped at the start of the recording (at least
            :data:`FIT_PAD_S`: the flight starts there when start_s is smaller).
        duration_s: seconds flown (None: to the end); the flight ends at least
            :data:`FIT_PAD_S` before the recording does.
        altitude_m: shift z so the median height above the floor is this (None: keep
            the file's z, the floor being z = 0).
        recentre: move the mean horizontal position to the origin.
        yaw: ``"file"`` (heading of the recorded attitude) or ``"hold"`` (yaw 0).
    """

    replay: str
    format: str = "auto"
    start_s: float = 0.0
    duration_s: float | None = None
    altitude_m: float | None = 1.0
    recentre: bool = True
    yaw: str = "file"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["file_sha256"] = _sha256(Path(self.replay))  # the cache key follows the content
        d["fit"] = f"padded {FIT_PAD_S} s"  # replays before the end-effect fix had none
        return d


def _sha256(path: Path) -> str:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read replay file ({exc.strerror})") from exc


def read_trajectory(path: str | Path, fmt: str = "auto") -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """``(t_s (N,), p_m (N, 3), q_xyzw (N, 4))`` from a TUM or EuRoC file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: replay file not found")
    text = path.read_text(errors="replace")
    if fmt == "auto":
        first = next((ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")),
                     "")
        fmt = "euroc" if "," in first else "tum"
    if fmt not in ("tum", "euroc"):
        raise DatasetError(f"replay format must be tum, euroc or auto, got '{fmt}'")
    try:
        data = np.loadtxt(path, comments="#", delimiter="," if fmt == "euroc" else None,
                          ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise DatasetError(f"{path}: not a {fmt.upper()} trajectory ({exc})") from exc
    if data.shape[1] < 8 or len(data) < 10:
        raise DatasetError(f"{path}: need >= 10 rows of >= 8 columns ({fmt.upper()} layout)")
    if fmt == "tum":
        t, p, q = data[:, 0], data[:, 1:4], data[:, 4:8]
    else:
        t, p, q = data[:, 0] * 1e-9, data[:, 1:4], data[:, [5, 6, 7, 4]]
    if np.any(np.diff(t) <= 0):
        raise DatasetError(f"{path}: timestamps are not strictly increasing")
    if not np.all(np.isfinite(data[:, :8])):
        raise DatasetError(f"{path}: NaN or infinite values")
    return t - t[0], p, q


class ReplayMotion:
    """Same interface as :class:`bench.synth.motion.Motion`, driven by a recording."""

    kind = "replay"

    def __init__(self, params: ReplayParams) -> None:
        if params.yaw not in ("file", "hold"):
            raise DatasetError(f"replay yaw must be 'file' or 'hold', got '{params.yaw}'")
        t, p, q = read_trajectory(params.replay, params.format)
        # Flown window [w0, w1], at least FIT_PAD_S inside the recording at both ends.
        w1 = t[-1] if params.duration_s is None else params.start_s + params.duration_s
        w0, w1 = max(params.start_s, t[0] + FIT_PAD_S), min(w1, t[-1] - FIT_PAD_S)
        inside = (t >= w0) & (t <= w1)
        if inside.sum() < 10:
            raise DatasetError(f"{params.replay}: fewer than 10 samples in the chosen span "
                               f"(the fit keeps {FIT_PAD_S} s of the file's ends out of it)")
        w1 = float(t[inside][-1])
        self.params = params
        self.duration_s = float(w1 - w0)
        R = Rotation.from_quat(q).as_matrix()
        # Heading: body x when it stays mostly horizontal (FLU / FRD bodies); otherwise
        # the more horizontal of y and z (EuRoC's IMU frame has x up).
        tilt = [float(np.abs(R[inside, 2, i]).mean()) for i in range(3)]
        axis = 0 if tilt[0] < 0.5 else 1 + int(np.argmin(tilt[1:]))
        yaw = np.unwrap(np.arctan2(R[:, 1, axis], R[:, 0, axis]))
        # Fit on the window plus up to FIT_CONTEXT_S of recording around it.
        fit = (t >= w0 - FIT_CONTEXT_S) & (t <= w1 + FIT_CONTEXT_S)
        t, yp = t[fit] - w0, np.c_[p[fit], yaw[fit]]
        inside = (t >= 0) & (t <= w1 - w0)
        p = yp[:, :3].copy()
        if params.recentre:
            p[:, :2] -= p[inside, :2].mean(0)
        if params.altitude_m is not None:
            p[:, 2] += params.altitude_m - np.median(p[inside, 2])
        self._pos = [make_smoothing_spline(t, p[:, i]) for i in range(3)]
        self._vel = [s.derivative(1) for s in self._pos]
        self._acc = [s.derivative(2) for s in self._pos]
        self._yaw = make_smoothing_spline(t, yp[:, 3]) if params.yaw == "file" else None
        _, v, _ = self.kinematics(t[inside])
        self.speed_mps = float(np.round(np.mean(np.linalg.norm(v[:, :2], axis=1)), 3))

    def kinematics(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(p, v, a)`` (N, 3) in the world frame (the file's axes, z up)."""
        t = np.asarray(t_s, dtype=float)
        return tuple(np.stack([s(t) for s in group], 1)
                     for group in (self._pos, self._vel, self._acc))

    def yaw(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return self._yaw(t) if self._yaw is not None else np.zeros_like(t)

    def rotation(self, t_s: np.ndarray) -> Rotation:
        t = np.asarray(t_s, dtype=float)
        return attitude_from_accel(self.kinematics(t)[2], self.yaw(t))

    def body_rates(self, t_s: np.ndarray) -> np.ndarray:
        return body_rates(self.rotation, t_s)
