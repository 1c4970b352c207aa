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

With a recorded IMU (``imu: FILE``, EuRoC ``imu0.csv`` layout on the trajectory's clock)
the flight keeps the recording's own attitude instead (a C2 rotation spline through the
recorded quaternions: the IMU measured that body's rotation), and the log's IMU is the
recorded samples taken into the log's body frame by ``R_body_imu``: ``"level"`` (default)
is the rotation that levels the recording's mean attitude over the flown window (its
mean up direction becomes body z, the heading kept from the IMU's most horizontal axis),
so the thesis's downward camera and the range sensor (body -z) look down whatever the
IMU's axes; or a 3x3 list. The recorded body is the IMU's frame (EuRoC: T_BS = I).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import make_smoothing_spline
from scipy.spatial.transform import Rotation, RotationSpline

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
        imu: a recorded IMU (EuRoC ``imu0.csv``) on the trajectory's clock, or None.
        R_body_imu: recorded body (IMU) frame -> the log's body: ``"level"`` (level the
            mean attitude; the default with ``imu``) or a 3x3 list; None with
            ``attitude: file`` and no ``imu`` keeps the recorded body.
        imu_rest_s: the pre-flight gyro bias calibration (thesis 3.2: biases from stationary
            data before the flight): the mean gyro over the IMU file's first
            ``imu_rest_s`` seconds, where the ground truth must be still, is subtracted
            from the recorded gyro. None: the recorded gyro as it is.
        attitude: ``"thrust"`` (body z along ``a - g``, yaw as above) or ``"file"`` (the
            recorded attitude, body = the recorded body; implied by ``imu``).
    """

    replay: str
    format: str = "auto"
    start_s: float = 0.0
    duration_s: float | None = None
    altitude_m: float | None = 1.0
    recentre: bool = True
    yaw: str = "file"
    imu: str | None = None
    R_body_imu: str | list | None = None
    attitude: str = "thrust"
    imu_rest_s: float | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("imu", "R_body_imu", "imu_rest_s"):  # absent unless used: older
            # replays keep their keys
            if d[key] is None:
                d.pop(key)
        if d["attitude"] == "thrust":
            d.pop("attitude")
        d["file_sha256"] = _sha256(Path(self.replay))  # the cache key follows the content
        if self.imu is not None:
            d["imu_sha256"] = _sha256(Path(self.imu))
        d["fit"] = f"padded {FIT_PAD_S} s"  # replays before the end-effect fix had none
        return d


def _proper_rotation(value) -> np.ndarray:
    R = np.asarray(value, dtype=float)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(R) < 0:
        raise DatasetError("replay R_body_imu must be 'level' or a 3x3 proper rotation")
    return R


def _sha256(path: Path) -> str:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read replay file ({exc.strerror})") from exc


def read_trajectory(path: str | Path, fmt: str = "auto") -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """``(t_s (N,), p_m (N, 3), q_xyzw (N, 4))`` from a TUM or EuRoC file (t from 0)."""
    t, p, q = _read_trajectory_abs(path, fmt)
    return t - t[0], p, q


def read_imu(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s (N,), values (N, 6))`` gyro (rad/s) then accel (m/s^2) from an EuRoC
    ``imu0.csv`` (``t_ns, w_x, w_y, w_z, a_x, a_y, a_z``), times on the file's clock."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: recorded IMU file not found")
    try:
        data = np.loadtxt(path, comments="#", delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise DatasetError(f"{path}: not an EuRoC IMU CSV ({exc})") from exc
    if data.shape[1] < 7 or len(data) < 10:
        raise DatasetError(f"{path}: need >= 10 rows of t_ns, w_xyz, a_xyz (EuRoC imu0.csv)")
    if not np.all(np.isfinite(data[:, :7])) or np.any(np.diff(data[:, 0]) <= 0):
        raise DatasetError(f"{path}: NaN values or timestamps not strictly increasing")
    return data[:, 0] * 1e-9, data[:, 1:7]


def level_R_body_imu(R_world_imu: np.ndarray) -> np.ndarray:
    """``R_body_imu`` that levels the mean attitude: body z = the mean up direction in the
    IMU frame, body x = the IMU axis most horizontal on average, projected."""
    up = R_world_imu[:, 2, :].mean(0)  # world z in IMU axes, averaged
    z = up / np.linalg.norm(up)
    axis = int(np.argmin(np.abs(z)))
    x = np.eye(3)[axis] - z * z[axis]
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])  # rows: body axes in IMU coordinates


def _read_trajectory_abs(path: str | Path, fmt: str) -> tuple[np.ndarray, np.ndarray,
                                                              np.ndarray]:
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
    return t, p, q


class ReplayMotion:
    """Same interface as :class:`bench.synth.motion.Motion`, driven by a recording."""

    kind = "replay"

    def __init__(self, params: ReplayParams) -> None:
        if params.attitude not in ("thrust", "file"):
            raise DatasetError(f"replay attitude must be 'thrust' or 'file', got "
                               f"'{params.attitude}'")
        if params.yaw not in ("file", "hold"):
            raise DatasetError(f"replay yaw must be 'file' or 'hold', got '{params.yaw}'")
        t, p, q = _read_trajectory_abs(params.replay, params.format)
        t_file0 = float(t[0])
        t = t - t_file0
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
        self._att = None
        self.R_body_imu = None
        self._imu = None
        if params.imu is None and params.attitude == "file":
            q_fit = Rotation.from_quat(q[fit])
            # The recorded body is the log's body unless asked to level it.
            self.R_body_imu = (level_R_body_imu(q_fit[inside].as_matrix())
                               if params.R_body_imu == "level" else np.eye(3)
                               if params.R_body_imu is None
                               else _proper_rotation(params.R_body_imu))
            self._att = RotationSpline(t, q_fit)
            self._R_imu_body = Rotation.from_matrix(self.R_body_imu.T)
        if params.imu is not None:
            q_fit = Rotation.from_quat(q[fit])
            self.R_body_imu = (level_R_body_imu(q_fit[inside].as_matrix())
                               if params.R_body_imu in (None, "level")
                               else _proper_rotation(params.R_body_imu))
            self._att = RotationSpline(t, q_fit)
            self._R_imu_body = Rotation.from_matrix(self.R_body_imu.T)
            t_imu, vals = read_imu(params.imu)
            self.gyro_rest_bias = None
            if params.imu_rest_s is not None:
                vals = vals.copy()
                self.gyro_rest_bias = self._rest_bias(params, t_imu, vals, t_file0)
                vals[:, :3] -= self.gyro_rest_bias
            t_imu = t_imu - t_file0 - w0  # the flight's clock (0 = window start)
            keep = (t_imu >= 0) & (t_imu < self.duration_s)
            if keep.sum() < 10:
                raise DatasetError(f"{params.imu}: fewer than 10 IMU samples in the flown "
                                   "window (not on the trajectory's clock?)")
            R = self.R_body_imu
            self._imu = (t_imu[keep], np.hstack([vals[keep, :3] @ R.T, vals[keep, 3:] @ R.T]))
        _, v, _ = self.kinematics(t[inside])
        self.speed_mps = float(np.round(np.mean(np.linalg.norm(v[:, :2], axis=1)), 3))

    @staticmethod
    def _rest_bias(params: ReplayParams, t_imu: np.ndarray, vals: np.ndarray,
                   t_file0: float) -> np.ndarray:
        """Mean gyro over the recording's first ``imu_rest_s`` s (the body must be still)."""
        t_r, p_r, _ = _read_trajectory_abs(params.replay, params.format)
        rest = t_imu < t_imu[0] + params.imu_rest_s
        still = t_r <= t_imu[0] + params.imu_rest_s
        moved = float(np.ptp(p_r[still], axis=0).max()) if still.sum() > 1 else np.inf
        if params.imu_rest_s <= 0 or rest.sum() < 10 or moved > 0.02:
            raise DatasetError(f"{params.imu}: imu_rest_s {params.imu_rest_s}: the first "
                               "seconds are not a still pre-flight segment (the ground truth "
                               f"moves {moved:.3f} m, or too few samples)")
        return vals[rest, :3].mean(0)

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
        if self._att is not None:  # the recorded body's attitude, into the log's body frame
            return self._att(t) * self._R_imu_body
        return attitude_from_accel(self.kinematics(t)[2], self.yaw(t))

    def recorded_imu(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(t_s (N,), values (N, 6))`` the recorded IMU in the log's body frame (gyro,
        accel), on the flight's clock; None without ``imu``."""
        return self._imu

    def body_rates(self, t_s: np.ndarray) -> np.ndarray:
        return body_rates(self.rotation, t_s)
