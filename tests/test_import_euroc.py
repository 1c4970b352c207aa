"""EuRoC importer: a tiny mav0 folder written here, imported, re-opened and run."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import render_plane, tiny_texture

from bench.calib import CameraCalib
from bench.errors import LogError
from bench.importers.common import ConvertOptions, convert
from bench.importers.euroc import read_euroc
from bench.logio import open_log

# EuRoC's real cam0 extrinsics (MH_01_easy cam0/sensor.yaml), camera -> body (IMU).
T_BS_CAM0 = [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
             0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
             -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
             0.0, 0.0, 0.0, 1.0]


def write_euroc(root: Path, *, n: int = 12, gt: str = "state_groundtruth_estimate0",
                t0: int = 1403636579763555584) -> Path:
    """A mav0 folder laid out like EuRoC's, with real-looking headers and values."""
    mav = root / "mav0"
    (mav / "cam0" / "data").mkdir(parents=True)
    w, h, f = 160, 100, 131.2
    calib = CameraCalib(width=w, height=h, fx=f, fy=f, cx=79.5, cy=49.5)
    tex = tiny_texture(1)
    t_cam = t0 + np.arange(n, dtype=np.int64) * 50_000_000  # 20 Hz
    lines = ["#timestamp [ns],filename"]
    for k, t in enumerate(t_cam):
        c = np.array([0.02 * k, 0.0, 1.0])
        img = render_plane(tex, 1.0 / f / 1.5, calib, np.diag([1.0, -1.0, -1.0]), c)
        cv2.imwrite(str(mav / "cam0" / "data" / f"{t}.png"), img)
        lines.append(f"{t},{t}.png")
    (mav / "cam0" / "data.csv").write_text("\n".join(lines) + "\n")
    (mav / "cam0" / "sensor.yaml").write_text(
        "# General sensor definitions.\nsensor_type: camera\ncomment: VI-Sensor cam0\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: {T_BS_CAM0}\n"
        f"rate_hz: 20\nresolution: [{w}, {h}]\ncamera_model: pinhole\n"
        f"intrinsics: [{f}, {f}, 79.5, 49.5] #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\n"
        "distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n")
    (mav / "imu0").mkdir()
    t_imu = np.arange(t0 - 100_000_000, t_cam[-1] + 100_000_000, 5_000_000, dtype=np.int64)
    rows = ["#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"]
    rows += [f"{t},-0.0991,0.1347,0.0258,8.1339,-0.0817,-3.7244" for t in t_imu]
    (mav / "imu0" / "data.csv").write_text("\n".join(rows) + "\n")
    (mav / "imu0" / "sensor.yaml").write_text(
        "sensor_type: imu\ncomment: VI-Sensor IMU (ADIS16448)\nT_BS:\n  cols: 4\n  rows: 4\n"
        "  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n"
        "rate_hz: 200\ngyroscope_noise_density: 1.6968e-04\ngyroscope_random_walk: 1.9393e-05\n"
        "accelerometer_noise_density: 2.0000e-3\naccelerometer_random_walk: 3.0000e-3\n")
    d = mav / gt
    d.mkdir()
    t_gt = t_imu[::2]
    x = 0.4 * (t_gt - t0) * 1e-9
    if gt == "state_groundtruth_estimate0":
        head = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
                "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
                "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")
        body = [f"{t},{xi:.6f},0.5,1.0,1,0,0,0,0.4,0,0,-0.0022,0.0208,0.0758,-0.0123,0.1030,0.0939"
                for t, xi in zip(t_gt, x, strict=True)]
    elif gt == "vicon0":
        head = ("#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                "q_RS_y [], q_RS_z []")
        body = [f"{t},{xi:.6f},0.5,1.0,1,0,0,0" for t, xi in zip(t_gt, x, strict=True)]
        (d / "sensor.yaml").write_text(
            "sensor_type: visualization\nT_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, "
            "0.07, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.02, 0.0, 0.0, 0.0, 1.0]\n")
    else:
        head = "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m]"
        body = [f"{t},{xi:.6f},0.5,1.0" for t, xi in zip(t_gt, x, strict=True)]
    (d / "data.csv").write_text(head + "\n" + "\n".join(body) + "\n")
    return root


QUIET = ConvertOptions(progress=False)


def test_euroc_round_trip_state_groundtruth(tmp_path):
    src = write_euroc(tmp_path / "MH_tiny")
    rep = convert(read_euroc(src), tmp_path / "out", QUIET)
    log = open_log(tmp_path / "out")
    assert len(log) == 12
    np.testing.assert_allclose(log.calib.camera.R_body_camera,
                               np.reshape(T_BS_CAM0, (4, 4))[:3, :3], atol=1e-9)
    assert log.calib.camera.fx == pytest.approx(131.2)
    assert log.calib.camera.distortion[0] == pytest.approx(-0.28340811)
    np.testing.assert_allclose(log.imu.values[0], [-0.0991, 0.1347, 0.0258, 8.1339, -0.0817,
                                                   -3.7244])
    # R is gravity-aligned z-up: no alignment, velocity taken from the file.
    np.testing.assert_allclose(log.calib.mocap.R_world_mocap, np.eye(3))
    np.testing.assert_allclose(log.groundtruth.v_world_mps[:, 0], 0.4)
    assert len(log.range.t_ns) == 0
    assert any("no range sensor" in n for n in rep.notes)
    assert log.meta["import"]["notes"] == rep.notes
    assert log.name == "MH_tiny"


def test_euroc_vicon_applies_marker_offset(tmp_path):
    src = write_euroc(tmp_path / "V_tiny", gt="vicon0")
    convert(read_euroc(src), tmp_path / "out", QUIET)
    log = open_log(tmp_path / "out")
    # Vicon body sits at (0.07, 0, 0.02) in the IMU frame, attitude identity.
    assert log.groundtruth.p_world_m[0, 2] == pytest.approx(1.0 - 0.02)
    assert log.meta["provenance"]["groundtruth"] == "vicon0"


def test_euroc_leica_is_position_only_and_says_so(tmp_path):
    src = write_euroc(tmp_path / "L_tiny", gt="leica0")
    rep = convert(read_euroc(src), tmp_path / "out", QUIET)
    assert any("position only" in n for n in rep.notes)
    np.testing.assert_allclose(open_log(tmp_path / "out").groundtruth.q_world_body[:, 0], 1.0)


def test_euroc_trims_frames_outside_groundtruth(tmp_path):
    src = write_euroc(tmp_path / "E", n=12)
    gt_csv = src / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = gt_csv.read_text().splitlines()
    gt_csv.write_text("\n".join(lines[:40]) + "\n")  # ground truth stops early
    rep = convert(read_euroc(src), tmp_path / "out", QUIET)
    n = len(open_log(tmp_path / "out"))
    assert 0 < n < 12
    assert any(f"dropped {12 - n} frames outside the ground-truth span" in m for m in rep.fixes)


def test_euroc_duplicate_frame_stamp_is_fixed(tmp_path):
    src = write_euroc(tmp_path / "E")
    csv = src / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    t3 = lines[3].split(",")[0]
    lines[4] = f"{t3},{lines[4].split(',')[1]}"
    csv.write_text("\n".join(lines) + "\n")
    rep = convert(read_euroc(src), tmp_path / "out", QUIET)
    assert len(open_log(tmp_path / "out")) == 11
    assert "camera: dropped 1 frames with duplicate stamps" in rep.fixes


@pytest.mark.parametrize("breakage, match", [
    (lambda m: (m / "cam0" / "sensor.yaml").write_text("intrinsics: [1, 2]\n"),
     r"cam0/sensor.yaml: intrinsics / resolution"),
    (lambda m: (m / "imu0" / "data.csv").write_text("#t,a,b,c,d,e,f\n1,2,x,4,5,6,7\n"),
     r"imu0/data.csv: non-numeric value"),
    (lambda m: next((m / "cam0" / "data").iterdir()).unlink(), r"missing image"),
    (lambda m: next((m / "cam0" / "data").iterdir()).write_bytes(b"junk"),
     r"corrupt or unreadable image"),
    (lambda m: (m / "cam0" / "data.csv").write_text("#timestamp [ns],filename\nabc,x.png\n"),
     r"cam0/data.csv: malformed"),
    (lambda m: (m / "state_groundtruth_estimate0" / "data.csv").write_text("#t,p\n1,2\n"),
     r"state_groundtruth_estimate0/data.csv: 2 columns"),
])
def test_euroc_malformed_input_is_one_clear_line(tmp_path, breakage, match):
    src = write_euroc(tmp_path / "E")
    breakage(src / "mav0")
    with pytest.raises(LogError, match=match) as exc:
        convert(read_euroc(src), tmp_path / "out", QUIET)
    assert "\n" not in str(exc.value)
    assert not (tmp_path / "out").exists()


def test_not_an_euroc_folder(tmp_path):
    with pytest.raises(LogError, match="not an EuRoC folder"):
        read_euroc(tmp_path)
