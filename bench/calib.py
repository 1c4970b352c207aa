"""Calibration and sensor noise specifications of one log (``calib.json``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bench.errors import LogError
from bench.frames import R_BODY_CAMERA_THESIS, R_WORLD_MOCAP_YUP


def _mat(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise LogError(f"calib.json: {what} must be a finite array of shape {shape}")
    return arr


@dataclass(frozen=True)
class CameraCalib:
    """Pinhole camera with radial-tangential distortion (OpenCV's model).

    Attributes:
        width, height: image size in pixels.
        fx, fy, cx, cy: intrinsics in pixels.
        distortion: ``(k1, k2, p1, p2, k3)`` on normalised coordinates.
        R_body_camera: ``(3, 3)`` mounting rotation, camera -> body (thesis eq. 1).
        t_body_camera_m: ``(3,)`` camera centre in the body frame.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    R_body_camera: np.ndarray = field(default_factory=lambda: R_BODY_CAMERA_THESIS.copy())
    t_body_camera_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        d["R_body_camera"] = np.asarray(self.R_body_camera).tolist()
        d["t_body_camera_m"] = np.asarray(self.t_body_camera_m).tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraCalib:
        try:
            cam = cls(
                width=int(d["width"]),
                height=int(d["height"]),
                fx=float(d["fx"]),
                fy=float(d["fy"]),
                cx=float(d["cx"]),
                cy=float(d["cy"]),
                distortion=tuple(float(x) for x in d.get("distortion", [0.0] * 5)),
                R_body_camera=_mat(d.get("R_body_camera", R_BODY_CAMERA_THESIS), (3, 3),
                                   "camera.R_body_camera"),
                t_body_camera_m=_mat(d.get("t_body_camera_m", [0, 0, 0]), (3,),
                                     "camera.t_body_camera_m"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise LogError(f"calib.json: camera entry is incomplete or malformed ({exc})") from exc
        if cam.width <= 0 or cam.height <= 0 or cam.fx <= 0 or cam.fy <= 0:
            raise LogError("calib.json: camera width, height, fx, fy must be positive")
        R = cam.R_body_camera
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise LogError("calib.json: camera.R_body_camera is not a proper rotation")
        return cam


@dataclass(frozen=True)
class ImuSpec:
    """Continuous-time IMU noise densities (Kalibr ``imu.yaml`` convention), body frame."""

    model: str = "ADIS16448"
    rate_hz: float = 1000.0
    gyro_noise_density: float = 1.6968e-4  # rad/s/sqrt(Hz)
    accel_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyro_random_walk: float = 1.9393e-5  # rad/s^2/sqrt(Hz)
    accel_random_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)


@dataclass(frozen=True)
class RangeSpec:
    """Downward time-of-flight range sensor along ``axis_body``."""

    model: str = "VL53L1X"
    rate_hz: float = 40.0
    sigma_m: float = 0.01
    min_m: float = 0.04
    max_m: float = 4.0
    axis_body: tuple[float, float, float] = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class MocapSpec:
    """Motion capture: fixed alignment mocap -> world (thesis 2.4.3) and its noise."""

    model: str = "OptiTrack Flex 13"
    rate_hz: float = 120.0
    R_world_mocap: np.ndarray = field(default_factory=lambda: R_WORLD_MOCAP_YUP.copy())
    t_world_mocap_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sigma_pos_m: float = 3e-4
    sigma_rot_rad: float = 1e-3


@dataclass(frozen=True)
class LogCalib:
    """Everything in ``calib.json``."""

    camera: CameraCalib
    imu: ImuSpec = field(default_factory=ImuSpec)
    range: RangeSpec = field(default_factory=RangeSpec)
    mocap: MocapSpec = field(default_factory=MocapSpec)

    def to_dict(self) -> dict[str, Any]:
        mocap = asdict(self.mocap)
        mocap["R_world_mocap"] = np.asarray(self.mocap.R_world_mocap).tolist()
        mocap["t_world_mocap_m"] = np.asarray(self.mocap.t_world_mocap_m).tolist()
        rng = asdict(self.range)
        rng["axis_body"] = list(self.range.axis_body)
        return {"camera": self.camera.to_dict(), "imu": asdict(self.imu), "range": rng,
                "mocap": mocap}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LogCalib:
        if "camera" not in d:
            raise LogError("calib.json: missing 'camera' entry")
        try:
            imu = ImuSpec(**d.get("imu", {}))
            rng = dict(d.get("range", {}))
            if "axis_body" in rng:
                rng["axis_body"] = tuple(float(x) for x in rng["axis_body"])
            rangespec = RangeSpec(**rng)
            mc = dict(d.get("mocap", {}))
            if "R_world_mocap" in mc:
                mc["R_world_mocap"] = _mat(mc["R_world_mocap"], (3, 3), "mocap.R_world_mocap")
            if "t_world_mocap_m" in mc:
                mc["t_world_mocap_m"] = _mat(mc["t_world_mocap_m"], (3,), "mocap.t_world_mocap_m")
            mocap = MocapSpec(**mc)
        except TypeError as exc:
            raise LogError(f"calib.json: unknown or malformed field ({exc})") from exc
        return cls(camera=CameraCalib.from_dict(d["camera"]), imu=imu, range=rangespec,
                   mocap=mocap)
