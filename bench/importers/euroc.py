"""EuRoC / ASL dataset folders (``mav0/``) -> :class:`~bench.importers.common.Source`.

Layout read::

    mav0/cam0/data.csv        #timestamp [ns],filename
    mav0/cam0/data/*.png      8-bit gray, 752x480
    mav0/cam0/sensor.yaml     resolution, intrinsics [fu, fv, cu, cv], radial-tangential
                              distortion_coefficients, T_BS (camera pose in the body)
    mav0/imu0/data.csv        t, w_RS_S xyz [rad/s], a_RS_S xyz [m/s^2]
    mav0/imu0/sensor.yaml     T_BS, noise densities, rate_hz
    mav0/state_groundtruth_estimate0/data.csv   t, p_RS_R, q_RS (wxyz), v_RS_R, biases
    mav0/vicon0/data.csv      t, p, q of the Vicon body (vicon0/sensor.yaml T_BS)
    mav0/leica0/data.csv      t, p of the Leica prism (position only)

EuRoC's body frame is its IMU frame (x up on the MAV, not FLU), ``R_body_camera`` is
``T_BS`` of the camera, and its reference frame R is gravity-aligned z-up, so the
mocap alignment is the identity. There is no range sensor: ``range.csv`` stays empty.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml

from bench.calib import ImuSpec, LogCalib, MocapSpec, RangeSpec
from bench.config import load_yaml
from bench.errors import LogError
from bench.frames import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from bench.importers.calib_yaml import make_camera
from bench.importers.common import ImportReport, Source, Table
from bench.names import safe_component

GT_SOURCES = ("state_groundtruth_estimate0", "vicon0", "leica0")


def read_csv(path: Path, n_values: int, *, min_values: int | None = None) -> Table:
    """A ``#timestamp [ns], ...`` table: int64 stamps and ``(N, n_values)`` floats.

    Extra columns beyond ``n_values`` are ignored; fewer than ``min_values`` is an error.
    """
    if not path.is_file():
        raise LogError(f"{path}: missing file")
    try:
        df = pd.read_csv(path, header=0, skipinitialspace=True, dtype=str)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise LogError(f"{path}: unreadable CSV ({str(exc).splitlines()[0]})") from exc
    need = (min_values or n_values) + 1
    if df.shape[1] < need:
        raise LogError(f"{path}: {df.shape[1]} columns, expected at least {need}")
    if len(df) == 0:
        raise LogError(f"{path}: no data rows")
    try:
        t = df.iloc[:, 0].str.strip().astype(np.int64).to_numpy()
    except (ValueError, AttributeError) as exc:
        raise LogError(f"{path}: timestamp column is not integer nanoseconds ({exc})") from exc
    try:  # empty cells become NaN (clean_table drops those rows); text is an error
        vals = df.iloc[:, 1:n_values + 1].apply(pd.to_numeric).to_numpy(float)
    except ValueError as exc:
        raise LogError(f"{path}: non-numeric value ({exc})") from exc
    return Table(t, vals)


def _yaml(path: Path) -> dict:
    if not path.is_file():
        raise LogError(f"{path}: missing file")
    text = path.read_text()
    if text.startswith("%YAML"):
        text = text.split("\n", 1)[1]
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        raise LogError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    if not isinstance(data, dict):
        raise LogError(f"{path}: expected a YAML mapping")
    return data


def _T_BS(path: Path, data: dict) -> np.ndarray:
    try:
        T = np.asarray(data["T_BS"]["data"], dtype=float).reshape(4, 4)
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"{path}: T_BS missing or not a 4x4 matrix ({exc})") from exc
    return T


def _root(src: Path) -> Path:
    for cand in (src / "mav0", src):
        if (cand / "cam0").is_dir() or (cand / "imu0").is_dir():
            return cand
    raise LogError(f"{src}: not an EuRoC folder (no mav0/cam0 or cam0 inside)")


def read_euroc(src: str | Path, *, gt: str = "auto", camera: str = "cam0",
               name: str | None = None) -> Source:
    """Read an EuRoC folder (the one holding ``mav0`` or ``mav0`` itself).

    Args:
        gt: ``auto`` (first of :data:`GT_SOURCES` present) or one of them.
        camera: ``cam0`` or ``cam1``.
    """
    root = _root(Path(src))
    rep = ImportReport()
    cam_dir = root / camera
    cy = _yaml(cam_dir / "sensor.yaml")
    try:
        fu, fv, cu, cv = (float(x) for x in cy["intrinsics"])
        w, h = (int(x) for x in cy["resolution"])
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"{cam_dir / 'sensor.yaml'}: intrinsics / resolution missing or "
                       f"malformed ({exc})") from exc
    if cy.get("distortion_model", "radial-tangential") != "radial-tangential":
        raise LogError(f"{cam_dir / 'sensor.yaml'}: distortion_model "
                       f"{cy.get('distortion_model')!r} unsupported (radial-tangential only)")
    T_bc = _T_BS(cam_dir / "sensor.yaml", cy)
    cam = make_camera(cam_dir / "sensor.yaml", width=w, height=h,
                      K=np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]]),
                      dist=cy.get("distortion_coefficients", []),
                      R_body_camera=T_bc[:3, :3], t_body_camera_m=T_bc[:3, 3])

    frames_csv = cam_dir / "data.csv"
    try:
        fdf = pd.read_csv(frames_csv, header=0, skipinitialspace=True, dtype=str)
        t_frames = fdf.iloc[:, 0].str.strip().astype(np.int64).to_numpy()
        files = [cam_dir / "data" / safe_component(  # one file in data/, never a path out
            f.strip(), f"{frames_csv}: image file name", LogError) for f in fdf.iloc[:, 1]]
    except FileNotFoundError as exc:
        raise LogError(f"{frames_csv}: missing file") from exc
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError, IndexError,
            AttributeError) as exc:
        raise LogError(f"{frames_csv}: malformed ({str(exc).splitlines()[0]})") from exc
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise LogError(f"{missing[0]}: missing image ({len(missing)} of {len(files)} missing)")

    imu_dir = root / "imu0"
    iy = _yaml(imu_dir / "sensor.yaml")
    R_bs = _T_BS(imu_dir / "sensor.yaml", iy)[:3, :3]
    imu = read_csv(imu_dir / "data.csv", 6)
    imu = Table(imu.t_ns, np.hstack([imu.values[:, :3] @ R_bs.T, imu.values[:, 3:] @ R_bs.T]))
    spec = {k: float(iy[k]) for k in ("gyroscope_noise_density", "accelerometer_noise_density",
                                      "gyroscope_random_walk", "accelerometer_random_walk")
            if k in iy}
    imu_spec = ImuSpec(model="ADIS16448", rate_hz=float(iy.get("rate_hz", 200.0)),
                       **{_IMU_KEYS[k]: v for k, v in spec.items()})

    gt_name = _pick_gt(root, gt)
    groundtruth = _read_gt(root, gt_name, rep)
    gt_rate = 1e9 / float(np.median(np.diff(groundtruth.t_ns))) if len(groundtruth) > 1 else 0.0
    calib = LogCalib(camera=cam, imu=imu_spec, range=RangeSpec(model="none"),
                     mocap=MocapSpec(model=gt_name, rate_hz=round(gt_rate, 3),
                                     R_world_mocap=np.eye(3)))
    rep.note("EuRoC has no range sensor: range.csv is empty")
    rep.note("body frame = EuRoC IMU frame (not FLU); R_body_camera from cam T_BS")

    def images() -> Iterator[np.ndarray]:
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise LogError(f"{f}: corrupt or unreadable image")
            yield img

    default_name = (root.parent if root.name == "mav0" else root).resolve().name
    return Source(name=name or default_name, calib=calib, frame_t_ns=t_frames,
                  images=images, imu=imu, range_=Table.empty(1), groundtruth=groundtruth,
                  meta={"platform": "euroc-mav",
                        "provenance": {"importer": "bench.importers.euroc",
                                       "source": str(Path(src).resolve()),
                                       "camera": camera, "groundtruth": gt_name}},
                  report=rep)


_IMU_KEYS = {"gyroscope_noise_density": "gyro_noise_density",
             "accelerometer_noise_density": "accel_noise_density",
             "gyroscope_random_walk": "gyro_random_walk",
             "accelerometer_random_walk": "accel_random_walk"}


def _pick_gt(root: Path, gt: str) -> str:
    if gt != "auto":
        if gt not in GT_SOURCES:
            raise LogError(f"--gt must be auto or one of {', '.join(GT_SOURCES)}, got {gt!r}")
        if not (root / gt / "data.csv").is_file():
            raise LogError(f"{root / gt / 'data.csv'}: missing file")
        return gt
    for cand in GT_SOURCES:
        if (root / cand / "data.csv").is_file():
            return cand
    raise LogError(f"{root}: no ground truth ({', '.join(GT_SOURCES)})")


def _read_gt(root: Path, gt_name: str, rep: ImportReport) -> Table:
    path = root / gt_name / "data.csv"
    if gt_name == "state_groundtruth_estimate0":
        tab = read_csv(path, 10)
        q = tab.values[:, 3:7] / np.linalg.norm(tab.values[:, 3:7], axis=1, keepdims=True)
        return Table(tab.t_ns, np.hstack([tab.values[:, :3], q, tab.values[:, 7:10]]))
    if gt_name == "vicon0":
        tab = read_csv(path, 7)
        T_bv = _T_BS(root / gt_name / "sensor.yaml", _yaml(root / gt_name / "sensor.yaml"))
        R_rv = quat_wxyz_to_matrix(tab.values[:, 3:7])
        R_rb = R_rv @ T_bv[:3, :3].T  # T_R_B = T_R_V inv(T_B_V)
        p_rb = tab.values[:, :3] - R_rb @ T_bv[:3, 3]
        return Table(tab.t_ns, np.hstack([p_rb, matrix_to_quat_wxyz(R_rb)]))
    tab = read_csv(path, 3)
    rep.note("leica0 ground truth is position only (prism, lever arm not removed): "
             "attitude set to identity, velocity from positions; do not evaluate attitude")
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(tab), 1))
    return Table(tab.t_ns, np.hstack([tab.values, q]))
