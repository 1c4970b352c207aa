"""MATLAB importer on .mat files written here with scipy.io.savemat (v7) and h5py (v7.3)."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import scipy.io
import yaml
from conftest import render_plane, tiny_texture

from bench.calib import CameraCalib
from bench.errors import LogError
from bench.frames import R_BODY_CAMERA_THESIS, R_WORLD_MOCAP_YUP
from bench.importers.common import ConvertOptions, convert
from bench.importers.matlab import read_matlab
from bench.logio import open_log

W, H, F = 160, 100, 131.2
CALIB = CameraCalib(width=W, height=H, fx=F, fy=F, cx=79.5, cy=49.5)
QUIET = ConvertOptions(progress=False)
N_FRAMES = 10


@functools.cache
def frames() -> list[np.ndarray]:
    tex = tiny_texture(4)
    return [render_plane(tex, 1.0 / F / 1.5, CALIB, R_BODY_CAMERA_THESIS,
                         np.array([0.0, 0.3 * k / 30, 1.0])) for k in range(N_FRAMES)]


def signals() -> dict[str, np.ndarray]:
    """QDrone2-like To File matrices: row 0 time (s), then the signals."""
    t_cam = 5.0 + np.arange(N_FRAMES) / 30
    t_imu = np.arange(4.9, 5.5, 0.002)
    imu = np.vstack([t_imu, np.tile([[0.01], [0.02], [-0.03], [0.1], [0.2], [-9.81]],
                                    len(t_imu))])
    t_tof = np.arange(4.9, 5.5, 0.025)
    tof = np.vstack([t_tof, np.full(len(t_tof), 1000.0)])  # millimetres
    tof[1, :2] = 0.0  # two dropouts
    t_mc = np.arange(4.9, 5.5, 0.01)
    y_m = 0.3 * (t_mc - 5.0)
    # Mocap in Motive's y-up frame: world y = -z_mocap; identity world attitude.
    q = np.tile([[0.7071067811865476], [-0.7071067811865476], [0.0], [0.0]], len(t_mc))
    mocap = np.vstack([t_mc, np.zeros_like(t_mc), np.full_like(t_mc, 1.0), -y_m, q])
    return {"cam_time": t_cam, "imu": imu, "tof": tof, "optitrack": mocap}


MAPPING = {
    "camera": {"time": "cam_time", "images": "frames"},
    "imu": {"var": "imu", "gyro": [0, 1, 2], "accel": [3, 4, 5], "frame": "flu"},
    "range": {"var": "tof", "index": 0, "scale": 0.001, "min_m": 0.04, "max_m": 4.0},
    "mocap": {"var": "optitrack", "position": [0, 1, 2], "quaternion": [3, 4, 5, 6]},
    "t0_ns": 1_600_000_000_000_000_000,
}


def write_frames(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, img in enumerate(frames()):
        cv2.imwrite(str(folder / f"frame_{k:04d}.png"), img)
    return folder


def write_v73(path: Path, variables: dict) -> Path:
    """A MATLAB v7.3 file: HDF5 with a 512-byte user block, arrays stored transposed."""
    with h5py.File(path, "w", userblock_size=512) as f:
        def put(group, name, value):
            if isinstance(value, dict):
                g = group.create_group(name)
                for k, v in value.items():
                    put(g, k, v)
            else:
                group.create_dataset(name, data=np.atleast_2d(np.asarray(value, float)).T)
        for k, v in variables.items():
            put(f, k, v)
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 "
                b"HDF5 schema 1.00 .".ljust(116) + b"\x00" * 8 + b"\x00\x02IM")
    return path


def _run(tmp_path: Path, mat: Path, mapping: dict, **kw) -> tuple:
    src = read_matlab(mat, mapping, calib=CALIB, R_world_mocap=R_WORLD_MOCAP_YUP,
                      base_dir=tmp_path, **kw)
    rep = convert(src, tmp_path / "out", QUIET)
    return open_log(tmp_path / "out"), rep


def _check_log(log) -> None:
    assert len(log) == N_FRAMES
    assert log.frame_t_ns[0] == 1_600_000_005_000_000_000
    np.testing.assert_array_equal(log.read_image(4), frames()[4])
    np.testing.assert_allclose(log.imu.values[3], [0.01, 0.02, -0.03, 0.1, 0.2, -9.81])
    np.testing.assert_allclose(log.range.values[:, 0], 1.0)
    gt = log.groundtruth  # mocap y-up -> world z-up through R_WORLD_MOCAP_YUP
    np.testing.assert_allclose(gt.p_world_m[:, 2], 1.0, atol=1e-9)
    np.testing.assert_allclose(gt.v_world_mps[5:-5], [[0.0, 0.3, 0.0]] * (len(gt) - 10),
                               atol=1e-6)
    np.testing.assert_allclose(np.abs(gt.q_world_body[:, 0]), 1.0, atol=1e-9)


def test_v7_to_file_matrices(tmp_path):
    write_frames(tmp_path / "frames")
    scipy.io.savemat(tmp_path / "flight.mat", signals())
    log, rep = _run(tmp_path, tmp_path / "flight.mat", MAPPING)
    _check_log(log)
    assert "range: dropped 2 readings outside [0.04, 4.0] m" in rep.fixes
    assert log.meta["provenance"]["mat_version"] == "7"


def test_v73_via_h5py(tmp_path):
    write_frames(tmp_path / "frames")
    write_v73(tmp_path / "flight.mat", signals())
    log, _ = _run(tmp_path, tmp_path / "flight.mat", MAPPING)
    _check_log(log)
    assert log.meta["provenance"]["mat_version"] == "7.3"


@pytest.mark.parametrize("writer", ["v7", "v7.3"])
def test_to_workspace_structure_with_time_and_nested_paths(tmp_path, writer):
    s = signals()
    imu = s.pop("imu")
    s["log"] = {"imu": {"time": imu[0][:, None], "signals": {"values": imu[1:].T,
                                                             "dimensions": 6.0}}}
    write_frames(tmp_path / "frames")
    mat = tmp_path / "ws.mat"
    if writer == "v7":
        scipy.io.savemat(mat, s)
    else:
        write_v73(mat, s)
    mapping = {**MAPPING, "imu": {**MAPPING["imu"], "var": "log.imu"}}
    log, _ = _run(tmp_path, mat, mapping)
    _check_log(log)


def test_frd_imu_euler_mocap_and_video(tmp_path):
    s = signals()
    s["imu"][[2, 3, 5, 6]] *= -1  # the same motion as an FRD IMU reports it
    t_mc = s["optitrack"][0]
    s["optitrack"] = np.vstack([t_mc, s["optitrack"][1:4], np.zeros((3, len(t_mc)))])
    scipy.io.savemat(tmp_path / "f.mat", s)
    video = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H), isColor=True)
    for img in frames():
        vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    vw.release()
    mapping = {**MAPPING, "camera": {"time": "cam_time", "images": "cam.avi"},
               "imu": {**MAPPING["imu"], "frame": "frd"},
               "mocap": {"var": "optitrack", "position": [0, 1, 2], "euler": [3, 4, 5]}}
    src = read_matlab(tmp_path / "f.mat", mapping, calib=CALIB, R_world_mocap=np.eye(3),
                      base_dir=tmp_path)
    convert(src, tmp_path / "out", QUIET)
    log = open_log(tmp_path / "out")
    np.testing.assert_allclose(log.imu.values[0], [0.01, 0.02, -0.03, 0.1, 0.2, -9.81])
    assert np.abs(log.read_image(2).astype(int) - frames()[2]).mean() < 4  # MJPG is lossy
    np.testing.assert_allclose(log.groundtruth.q_world_body, [[1, 0, 0, 0]] * len(
        log.groundtruth), atol=1e-12)


def _drop(d: dict, *keys) -> dict:
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    node = d
    for k in keys[:-1]:
        node = node[k]
    node.pop(keys[-1])
    return d


@pytest.mark.parametrize("mapping, match", [
    ({**MAPPING, "imu": {**MAPPING["imu"], "var": "imu_data"}},
     r"flight.mat: no variable 'imu_data' \(the file has: cam_time, imu, optitrack, tof\)"),
    ({**MAPPING, "imu": {**MAPPING["imu"], "gyro": [0, 1, 9]}},
     r"imu.gyro \[0, 1, 9\] out of range: 'imu' has 6 signals"),
    ({**MAPPING, "imu": {**MAPPING["imu"], "accel": [3, 4]}},
     r"mapping: imu.accel must list 3 signal indices"),
    (_drop(MAPPING, "camera", "images"), r"mapping: camera needs 'time'"),
    (_drop(MAPPING, "mocap", "quaternion"), r"mocap needs 'quaternion'"),
    ({**MAPPING, "camera": {"time": "cam_time", "images": "nowhere"}},
     r"nowhere: image folder or video not found"),
    ({**MAPPING, "imu": {**MAPPING["imu"], "var": "imu.x"}}, r"no variable 'imu.x'"),
    ({**MAPPING, "imu": {**MAPPING["imu"], "gyro_scale": "deg"}},
     r"mapping: imu.gyro_scale must be a number, got 'deg'"),
    ({**MAPPING, "range": {**MAPPING["range"], "index": 3}}, r"range.index 3 out of range"),
    ({**MAPPING, "t0_ns": 1.5}, r"mapping: t0_ns must be an integer, got 1.5"),
])
def test_mapping_mistakes_are_one_line(tmp_path, mapping, match):
    write_frames(tmp_path / "frames")
    scipy.io.savemat(tmp_path / "flight.mat", signals())
    with pytest.raises(LogError, match=match) as exc:
        _run(tmp_path, tmp_path / "flight.mat", mapping)
    assert "\n" not in str(exc.value)


def test_file_problems_are_one_line(tmp_path):
    write_frames(tmp_path / "frames")
    (tmp_path / "junk.mat").write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(LogError, match="junk.mat: not a readable MATLAB file"):
        _run(tmp_path, tmp_path / "junk.mat", MAPPING)
    s = signals()
    s["cam_time"] = np.append(s["cam_time"], 5.4)  # one stamp more than images
    scipy.io.savemat(tmp_path / "more.mat", s)
    with pytest.raises(LogError, match=r"11 camera stamps but 10 images"):
        _run(tmp_path, tmp_path / "more.mat", MAPPING)
    s = signals()
    s["imu"] = s["imu"][:, :0]
    scipy.io.savemat(tmp_path / "noimu.mat", s)
    with pytest.raises(LogError, match=r"noimu.mat: variable 'imu' \(imu\) is empty"):
        _run(tmp_path, tmp_path / "noimu.mat", MAPPING)


def test_mapping_yaml_round_trips(tmp_path):
    # The documented mapping is plain YAML: what a user writes is what the reader gets.
    text = yaml.safe_dump(MAPPING)
    assert yaml.safe_load(text) == MAPPING
