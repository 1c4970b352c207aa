"""Camera calibration from the common YAML files -> :class:`bench.calib.CameraCalib`.

* Kalibr camchain (``camchain-imucam.yaml``): ``camN.intrinsics [fu, fv, pu, pv]``,
  ``distortion_model: radtan`` with ``distortion_coeffs [k1, k2, p1, p2]``,
  ``resolution [w, h]`` and ``T_cam_imu`` (4x4, IMU -> camera). The body frame is the
  IMU frame, so ``R_body_camera = R_cam_imu^T``.
* OpenCV FileStorage (``%YAML:1.0`` or ``%YAML 1.2`` with ``!!opencv-matrix``), read with
  ``cv2.FileStorage``:
  ``camera_matrix`` (or ``K``/``cameraMatrix``), ``distortion_coefficients`` (or
  ``dist_coeffs``/``distCoeffs``/``D``), ``image_width``/``image_height``; optional
  ``R_body_camera`` (3x3) and ``t_body_camera_m`` (3x1).
* ROS ``camera_calibration`` output (plain YAML, ``camera_matrix: {rows, cols, data}``).

Without a mounting in the file, ``R_body_camera`` is the thesis's (eq. 1) unless given.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from bench.calib import CameraCalib
from bench.config import load_yaml
from bench.errors import LogError
from bench.frames import R_BODY_CAMERA_THESIS

_K_KEYS = ("camera_matrix", "K", "cameraMatrix", "M1", "intrinsic_matrix")
_D_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "D1",
           "distortion")
_RADTAN = ("radtan", "radial-tangential", "plumb_bob", "rational_polynomial", "pinhole", "")


def make_camera(path: Path | str, *, width: Any, height: Any, K: np.ndarray,
                dist: Any, R_body_camera: np.ndarray | None = None,
                t_body_camera_m: np.ndarray | None = None) -> CameraCalib:
    """A validated :class:`CameraCalib`; every problem names ``path``.

    Args:
        K: ``(3, 3)`` intrinsics; ``dist``: 0, 4, 5 or 8 OpenCV coefficients (k1, k2, p1,
            p2[, k3[, k4, k5, k6]]); rational terms must be zero (the calib holds 5).
    """
    d = [float(x) for x in np.asarray(dist, dtype=float).ravel()]
    if len(d) not in (0, 4, 5, 8) or (len(d) == 8 and any(d[5:])):
        raise LogError(f"{path}: distortion must have 4 or 5 radial-tangential coefficients, "
                       f"got {len(d)}")
    d = (d + [0.0] * 5)[:5]
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise LogError(f"{path}: camera matrix must be 3x3, got shape {K.shape}")
    R = R_BODY_CAMERA_THESIS if R_body_camera is None else np.asarray(R_body_camera, float)
    t = np.zeros(3) if t_body_camera_m is None else np.asarray(t_body_camera_m, float).ravel()
    try:
        cam = {"width": int(width), "height": int(height), "fx": K[0, 0], "fy": K[1, 1],
               "cx": K[0, 2], "cy": K[1, 2], "distortion": d,
               "R_body_camera": R.tolist(), "t_body_camera_m": t.tolist()}
        return CameraCalib.from_dict(cam)
    except (TypeError, ValueError) as exc:
        raise LogError(f"{path}: malformed camera calibration ({exc})") from exc
    except LogError as exc:
        raise LogError(f"{path}: {str(exc).removeprefix('calib.json: ')}") from exc


def read_camera_yaml(path: str | Path, *, camera: str = "cam0",
                     R_body_camera: np.ndarray | None = None) -> CameraCalib:
    """Read a Kalibr camchain, OpenCV FileStorage or ROS camera_info YAML file.

    Args:
        camera: which camera of a Kalibr camchain (``cam0``, ``cam1``...).
        R_body_camera: mounting to use when the file has none (default thesis eq. 1);
            a Kalibr ``T_cam_imu`` wins over it.
    """
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: calibration file not found")
    text = p.read_text(errors="replace")
    if text.lstrip().startswith("%YAML:") or "!!opencv-matrix" in text:
        return _read_opencv(p, R_body_camera)
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        raise LogError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    if not isinstance(data, dict):
        raise LogError(f"{p}: expected a YAML mapping")
    if any(isinstance(v, dict) and "intrinsics" in v for v in data.values()):
        return _read_kalibr(p, data, camera)
    if "camera_matrix" in data:
        return _read_ros(p, data, R_body_camera)
    raise LogError(f"{p}: neither a Kalibr camchain (camN.intrinsics), an OpenCV "
                   "FileStorage (%YAML:1.0) nor a ROS camera_info file")


def _read_kalibr(p: Path, data: dict, camera: str) -> CameraCalib:
    if camera not in data:
        cams = ", ".join(k for k, v in data.items() if isinstance(v, dict))
        raise LogError(f"{p}: no camera '{camera}' (has: {cams})")
    c = data[camera]
    model = str(c.get("camera_model", "pinhole"))
    dmodel = str(c.get("distortion_model", "radtan"))
    if model != "pinhole" or dmodel not in _RADTAN:
        raise LogError(f"{p}: {camera} is {model}/{dmodel}; only pinhole/radtan is supported")
    try:
        fu, fv, pu, pv = (float(x) for x in c["intrinsics"])
        w, h = (int(x) for x in c["resolution"])
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"{p}: {camera}.intrinsics / resolution missing or malformed "
                       f"({exc})") from exc
    K = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]])
    R = t = None
    if "T_cam_imu" in c:
        T = np.asarray(c["T_cam_imu"], dtype=float)
        if T.shape != (4, 4):
            raise LogError(f"{p}: {camera}.T_cam_imu must be 4x4, got {T.shape}")
        R = T[:3, :3].T  # body = IMU: R_body_camera = R_cam_imu^T
        t = -R @ T[:3, 3]
    return make_camera(p, width=w, height=h, K=K, dist=c.get("distortion_coeffs", []),
                       R_body_camera=R, t_body_camera_m=t)


def _read_ros(p: Path, data: dict, R: np.ndarray | None) -> CameraCalib:
    def mat(key: str) -> np.ndarray:
        node = data.get(key)
        if not isinstance(node, dict) or "data" not in node:
            raise LogError(f"{p}: '{key}' must be a mapping with rows, cols, data")
        return np.asarray(node["data"], dtype=float).reshape(node.get("rows", -1),
                                                             node.get("cols", -1))

    try:
        K = mat("camera_matrix")
        D = mat("distortion_coefficients") if "distortion_coefficients" in data else []
        return make_camera(p, width=data["image_width"], height=data["image_height"], K=K,
                           dist=D, R_body_camera=R)
    except (KeyError, ValueError) as exc:
        raise LogError(f"{p}: camera_info field missing or malformed ({exc})") from exc


def _read_opencv(p: Path, R_default: np.ndarray | None) -> CameraCalib:
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise LogError(f"{p}: OpenCV cannot parse it ({str(exc).strip().splitlines()[-1]})") \
            from exc
    if not fs.isOpened():
        raise LogError(f"{p}: OpenCV cannot open it as FileStorage")
    try:
        def node(keys: tuple[str, ...]) -> Any:
            for k in keys:
                n = fs.getNode(k)
                if not n.empty():
                    return n
            return None

        kn = node(_K_KEYS)
        if kn is None:
            raise LogError(f"{p}: no camera matrix (looked for {', '.join(_K_KEYS)})")
        K = kn.mat()
        dn = node(_D_KEYS)
        D = dn.mat() if dn is not None else []
        wn, hn = node(("image_width", "width")), node(("image_height", "height"))
        if wn is not None and hn is not None:
            w, h = int(wn.real()), int(hn.real())
        else:
            sn = node(("image_size", "imageSize", "resolution"))
            if sn is None:
                raise LogError(f"{p}: no image size (image_width/image_height or image_size)")
            size = sn.mat() if sn.isMap() else [sn.at(i).real() for i in range(sn.size())]
            w, h = (int(x) for x in np.asarray(size).ravel()[:2])
        rn, tn = node(("R_body_camera",)), node(("t_body_camera_m",))
        R = rn.mat() if rn is not None else R_default
        t = tn.mat() if tn is not None else None
    finally:
        fs.release()
    if K is None:
        raise LogError(f"{p}: camera matrix is not an !!opencv-matrix")
    return make_camera(p, width=w, height=h, K=K, dist=D if D is not None else [],
                       R_body_camera=R, t_body_camera_m=t)
