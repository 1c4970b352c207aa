"""Calibration and sensor noise specifications of one log (``calib.json``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from bench.errors import LogError
from bench.frames import R_BODY_CAMERA_THESIS, R_WORLD_MOCAP_YUP


def _mat(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise LogError(f"calib.json: {what} must be a finite array of shape {shape}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise LogError(f"calib.json: {what} must be a finite array of shape {shape}")
    return arr


#: Distortion vector lengths OpenCV accepts (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]).
DISTORTION_SIZES = (4, 5, 8, 12, 14)


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "text", bool: "a boolean",
            type(None): "null"}.get(type(value), "a number")


def _number(value: Any, what: str, *, positive: bool = False, integer: bool = False) -> float:
    """A finite number from calib.json (bool and text refused), or a LogError naming it."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    x = float(value) if ok else float("nan")
    if integer and ok and x != int(x):
        ok = False
    if not ok or not np.isfinite(x) or (positive and x <= 0):
        need = ("a positive integer" if integer else
                "a positive finite number" if positive else "a finite number")
        shown = value.item() if isinstance(value, np.generic) else value
        raise LogError(f"calib.json: {what} must be {need}, got {shown!r}")
    return int(x) if integer else x


def _section(cls: type, d: Any, section: str) -> dict[str, Any]:
    """``d`` checked as calib.json's ``section``: an object of known fields, numbers finite
    (rates and noise figures positive), so a bad value fails here, not mid-run."""
    if not isinstance(d, dict):
        raise LogError(f"calib.json: {section} must be an object, got {_kind(d)}")
    known = {f.name: f for f in fields(cls)}
    bad = sorted(set(d) - set(known))
    if bad:
        raise LogError(f"calib.json: unknown field {section}.{bad[0]} ({section} has: "
                       f"{', '.join(known)})")
    out = dict(d)
    for name, value in d.items():
        if isinstance(known[name].default, float) and not isinstance(known[name].default, bool):
            positive = name.endswith(("_density", "_walk", "rate_hz")) or (
                section, name) == ("range", "sigma_m")
            out[name] = _number(value, f"{section}.{name}", positive=positive)
            if name.startswith("sigma") and out[name] < 0:
                raise LogError(f"calib.json: {section}.{name} must be >= 0, got {value!r}")
        elif isinstance(known[name].default, str) and not isinstance(value, str):
            raise LogError(f"calib.json: {section}.{name} must be text, got {value!r}")
    return out


def _rotation(value: Any, what: str) -> np.ndarray:
    """A ``(3, 3)`` proper rotation from calib.json, or a LogError naming the field."""
    R = _mat(value, (3, 3), what)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise LogError(f"calib.json: {what} is not a proper rotation")
    return R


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

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return bool(np.any(np.asarray(self.distortion, float) != 0.0))

    def undistort_points_px(self, pts_px: np.ndarray) -> np.ndarray:
        """``(N, 2)`` distorted pixel coordinates -> ideal pinhole pixels (same ``K``)."""
        import cv2

        pts = np.asarray(pts_px, np.float64).reshape(-1, 1, 2)
        if not self.has_distortion or len(pts) == 0:
            return pts.reshape(-1, 2).copy()
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        dist = np.asarray(self.distortion, np.float64)
        return cv2.undistortPoints(pts, self.K, dist, None, None, self.K, crit).reshape(-1, 2)

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``cv2.remap`` maps (fixed point) from this camera's image to the ideal pinhole
        image with the same ``K`` and size: compute once, remap every frame cheaply."""
        import cv2

        return cv2.initUndistortRectifyMap(self.K, np.asarray(self.distortion, np.float64),
                                           None, self.K, (self.width, self.height),
                                           cv2.CV_16SC2)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraCalib:
        if not isinstance(d, dict):
            raise LogError(f"calib.json: camera must be an object, got {_kind(d)}")
        for key in ("width", "height", "fx", "fy", "cx", "cy"):
            if key not in d:
                raise LogError(f"calib.json: camera.{key} is missing")
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise LogError(f"calib.json: unknown field camera.{bad[0]} (camera has: "
                           f"{', '.join(sorted(known))})")
        dist = d.get("distortion", [0.0] * 5)
        if not isinstance(dist, (list, tuple)) or len(dist) not in DISTORTION_SIZES:
            n = len(dist) if isinstance(dist, (list, tuple)) else _kind(dist)
            raise LogError(f"calib.json: camera.distortion must hold 5 numbers (k1 k2 p1 p2 "
                           f"k3; OpenCV also takes 4, 8, 12 or 14), got {n}")
        return cls(
            width=_number(d["width"], "camera.width", positive=True, integer=True),
            height=_number(d["height"], "camera.height", positive=True, integer=True),
            fx=_number(d["fx"], "camera.fx", positive=True),
            fy=_number(d["fy"], "camera.fy", positive=True),
            cx=_number(d["cx"], "camera.cx"),
            cy=_number(d["cy"], "camera.cy"),
            distortion=tuple(_number(x, f"camera.distortion[{i}]") for i, x in enumerate(dist)),
            R_body_camera=_rotation(d.get("R_body_camera", R_BODY_CAMERA_THESIS),
                                    "camera.R_body_camera"),
            t_body_camera_m=_mat(d.get("t_body_camera_m", [0, 0, 0]), (3,),
                                 "camera.t_body_camera_m"),
        )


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
        if not isinstance(d, dict):
            raise LogError(f"calib.json: must be a JSON object, got {_kind(d)}")
        if "camera" not in d:
            raise LogError("calib.json: missing 'camera' entry")
        bad = sorted(set(d) - {"camera", "imu", "range", "mocap"})
        if bad:
            raise LogError(f"calib.json: unknown section '{bad[0]}' (known: camera, imu, "
                           "range, mocap)")
        try:
            imu = ImuSpec(**_section(ImuSpec, d.get("imu", {}), "imu"))
            rng = _section(RangeSpec, d.get("range", {}), "range")
            if "axis_body" in rng:
                rng["axis_body"] = tuple(_mat(rng["axis_body"], (3,), "range.axis_body"))
            rangespec = RangeSpec(**rng)
            mc = _section(MocapSpec, d.get("mocap", {}), "mocap")
            if "R_world_mocap" in mc:
                mc["R_world_mocap"] = _rotation(mc["R_world_mocap"], "mocap.R_world_mocap")
            if "t_world_mocap_m" in mc:
                mc["t_world_mocap_m"] = _mat(mc["t_world_mocap_m"], (3,), "mocap.t_world_mocap_m")
            mocap = MocapSpec(**mc)
        except (TypeError, ValueError) as exc:  # a wrong field, or a value of a wrong kind
            raise LogError(f"calib.json: unknown or malformed field ({exc})") from exc
        return cls(camera=CameraCalib.from_dict(d["camera"]), imu=imu, range=rangespec,
                   mocap=mocap)


# --------------------------------------------------------------------------- overrides
#: calib.json sections and the dataclass behind each.
SECTIONS = {"camera": CameraCalib, "imu": ImuSpec, "range": RangeSpec, "mocap": MocapSpec}


def _fields(section: str) -> list[str]:
    from dataclasses import fields

    return [f.name for f in fields(SECTIONS[section])]


def apply_fields(calib: LogCalib, updates: dict[str, Any], what: str) -> LogCalib:
    """``calib`` with the calib.json fields of ``updates`` replaced, validated again.

    Args:
        updates: ``{"imu": {"gyro_noise_density": 3e-3}, "camera": {"R_body_camera":
            [[...]]}}``, or dotted keys ``{"imu.gyro_noise_density": 3e-3}``.
        what: names the source in errors (``mapping calib_fields``, ``--set``, a file).

    Raises:
        LogError: an unknown section or field, or a value calib.json would refuse.
    """
    nested: dict[str, dict[str, Any]] = {}
    for key, value in (updates or {}).items():
        if not isinstance(key, str):
            raise LogError(f"{what}: field names must be text, got {key!r}")
        if "." in key:
            sec, _, name = key.partition(".")
            nested.setdefault(sec, {})[name] = value
        elif isinstance(value, dict):
            nested.setdefault(key, {}).update(value)
        else:
            raise LogError(f"{what}: '{key}' is not a calib.json field (write section.field, "
                           f"sections: {', '.join(SECTIONS)})")
    d = calib.to_dict()
    for sec, vals in nested.items():
        if sec not in SECTIONS:
            raise LogError(f"{what}: unknown calib.json section '{sec}' "
                           f"({', '.join(SECTIONS)})")
        for name, value in vals.items():
            if name not in _fields(sec):
                raise LogError(f"{what}: unknown field '{sec}.{name}' ({sec} has: "
                               f"{', '.join(_fields(sec))})")
            old = d[sec].get(name)
            if isinstance(old, int | float) and not isinstance(old, bool) and (
                    isinstance(value, bool) or not isinstance(value, int | float)
                    or not np.isfinite(value)):
                raise LogError(f"{what}: {sec}.{name} must be a finite number, got {value!r}")
            if isinstance(old, str) and not isinstance(value, str):
                raise LogError(f"{what}: {sec}.{name} must be text, got {value!r}")
            d[sec][name] = value
    try:
        return LogCalib.from_dict(d)
    except (LogError, TypeError, ValueError) as exc:
        raise LogError(f"{what}: {str(exc).removeprefix('calib.json: ')}") from exc


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """``["imu.gyro_noise_density=3e-3", "camera.R_body_camera=[[0,-1,0],...]"]`` -> dict
    (values parsed as YAML, so numbers, lists and text all work)."""
    import yaml

    from bench.config import load_yaml

    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or "." not in key:
            raise LogError(f"--set {item!r}: expected section.field=value, e.g. "
                           "imu.gyro_noise_density=3e-3")
        try:
            out[key.strip()] = load_yaml(text)
        except yaml.YAMLError as exc:
            raise LogError(f"--set {item!r}: unreadable value "
                           f"({str(exc).splitlines()[0]})") from exc
    return out


def defaulted_fields(calib: LogCalib, given: set[str]) -> list[str]:
    """``section.field = value`` for each field still at its dataclass default and not in
    ``given`` (dotted names set by the mapping, ``--calib`` or ``--set``)."""
    defaults = {"imu": ImuSpec().__dict__, "range": RangeSpec().__dict__,
                "mocap": MocapSpec().__dict__,
                "camera": {"distortion": (0.0,) * 5, "R_body_camera": R_BODY_CAMERA_THESIS,
                           "t_body_camera_m": np.zeros(3)}}
    current = {"camera": calib.camera.__dict__, "imu": calib.imu.__dict__,
               "range": calib.range.__dict__, "mocap": calib.mocap.__dict__}
    out = []
    for sec, dflt in defaults.items():
        for name, value in dflt.items():
            key = f"{sec}.{name}"
            cur = current[sec][name]
            same = (np.shape(cur) == np.shape(value) and np.allclose(
                np.asarray(cur, float), np.asarray(value, float))) if not isinstance(
                value, str) else cur == value
            if same and key not in given:
                shown = np.asarray(value).round(6).tolist() if not isinstance(
                    value, str | float | int) else value
                out.append(f"{key} = {shown}")
    return out


def given_fields(updates: dict[str, Any]) -> set[str]:
    """The dotted field names an ``updates`` dict of :func:`apply_fields` sets."""
    out = set()
    for key, value in (updates or {}).items():
        if "." in key:
            out.add(key)
        elif isinstance(value, dict):
            out |= {f"{key}.{k}" for k in value}
    return out
