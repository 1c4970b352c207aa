"""``bench import`` end to end: import -> open_log -> methods -> ``bench run``; CLI errors;
the time offset estimated and applied on a full import."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import scipy.io
from conftest import render_plane, tiny_texture
from test_import_optitrack import REAL
from test_import_rosbag import T0, F, write_bag
from test_import_timeoffset import _attitude

from bench.calib import CameraCalib
from bench.cli import main
from bench.frames import R_BODY_CAMERA_THESIS, R_WORLD_MOCAP_YUP
from bench.logio import open_log
from methods.orb_lk import OrbLkEstimator


def test_rosbag_import_then_orb_lk_then_bench_run(tmp_path, capsys):
    bag = write_bag(tmp_path / "flight.bag", "ros1", n=12)
    dst = tmp_path / "log"
    assert main(["import", "ros1", str(bag), str(dst), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert f"wrote {dst}: 12 frames" in out and "camera calibration from /cam/camera_info" in out
    log = open_log(dst)
    est = OrbLkEstimator()
    est.reset(log.calib.camera)
    disp = [m.disp_px for m in map(est.process, log.iter_frames()) if m.valid]
    assert len(disp) == 11
    # 0.3 m/s at 30 Hz from 1 m with f = 131.2 px: 1.31 px per frame along the image x axis.
    np.testing.assert_allclose(np.abs(np.mean(disp, axis=0)), [0.3 / 30 * F, 0.0], atol=0.05)
    rc = main(["run", "--methods", "orb_lk", "--suite", str(dst), "--out", str(tmp_path / "run"),
               "--no-progress", "--no-report"])
    assert rc == 0
    assert (tmp_path / "run" / "results.csv").is_file()


def test_mapping_file_and_motive_csv_through_the_cli(tmp_path, capsys):
    bag = write_bag(tmp_path / "b.bag", "ros1", n=8, camera_info=False)
    mapping = tmp_path / "topics.yaml"
    mapping.write_text("topics:\n  image: /cam/image\n  imu: /imu\n  range: /tof\n"
                       "stamps: header\ncalib: cam.yaml\n")
    fs = cv2.FileStorage(str(tmp_path / "cam.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 160)
    fs.write("image_height", 100)
    fs.write("camera_matrix", np.array([[F, 0, 79.5], [0, F, 49.5], [0, 0, 1]]))
    fs.release()
    dst = tmp_path / "log"
    rc = main(["import", "rosbag", str(bag), str(dst), "--mapping", str(mapping),
               "--mocap-csv", str(REAL), "--mocap-t0-ns", str(T0 - 500_000_000),
               "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    log = open_log(dst)
    np.testing.assert_allclose(log.calib.mocap.R_world_mocap, R_WORLD_MOCAP_YUP)
    # Motive row 0 (t = 0) is at T0 - 0.5 s; positions are y-up metres, rotated to z-up.
    assert log.groundtruth.t_ns[0] == T0 - 500_000_000
    np.testing.assert_allclose(log.groundtruth.p_world_m[0],
                               R_WORLD_MOCAP_YUP @ [0.060002, 0.019150, 0.076611], atol=1e-9)
    assert log.meta["provenance"]["mocap_csv"].endswith("sample_optitrack_take.csv")


@pytest.mark.parametrize("argv, match", [
    (["import", "matlab", "{tmp}/x.mat", "{tmp}/out"], "needs a camera calibration"),
    (["import", "ros1", "{tmp}/none.bag", "{tmp}/out"], "none.bag: bag not found"),
    (["import", "euroc", "{tmp}", "{tmp}/out"], "not an EuRoC folder"),
    (["import", "ros1", "{tmp}/b.bag", "{tmp}/out", "--mapping", "{tmp}/nope.yaml"],
     "nope.yaml: mapping file not found"),
    (["import", "ros1", "{tmp}/b.bag", "{tmp}/out", "--mocap-alignment", "1,2,3"],
     "--mocap-alignment: expected yup, identity or 9 numbers"),
    (["import", "ros1", "{tmp}/b.bag", "{tmp}/out", "--bits", "20"],
     "bits must be an integer in 8..16"),
])
def test_cli_errors_are_one_line(tmp_path, capsys, argv, match):
    write_bag(tmp_path / "b.bag", "ros1", n=4)
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert rc == 1
    assert err.startswith("bench: error: ") and err.count("\n") == 1 and match in err
    assert not (tmp_path / "out").exists()


def test_estimated_imu_offset_is_applied(tmp_path, capsys):
    """A wobbling hover whose gyro is stamped 27 ms late: the import finds and removes it."""
    calib = CameraCalib(width=160, height=120, fx=130.0, fy=130.0, cx=79.5, cy=59.5)
    tex = tiny_texture(5)
    t_cam = np.arange(120) / 30.0
    (tmp_path / "frames").mkdir()
    for k, t in enumerate(t_cam):
        R = _attitude(np.array([t])).as_matrix()[0] @ R_BODY_CAMERA_THESIS
        img = render_plane(tex, 1.0 / 130 / 1.5, calib, R, np.array([0.05 * t, 0.0, 1.0]))
        cv2.imwrite(str(tmp_path / "frames" / f"{k:05d}.png"), img)
    t_imu = np.arange(-1.0, 5.0, 0.002)
    Rs = _attitude(t_imu)
    w = (Rs[:-1].inv() * Rs[1:]).as_rotvec() / 0.002
    t_mid = t_imu[:-1] + 0.001
    imu = np.vstack([t_mid + 0.027, w.T, np.tile([[0.0], [0.0], [9.81]], len(t_mid))])
    t_mc = np.arange(-1.0, 5.0, 0.01)
    q = _attitude(t_mc).as_quat()[:, [3, 0, 1, 2]]
    mocap = np.vstack([t_mc, np.zeros((2, len(t_mc))), np.ones(len(t_mc)), q.T])
    scipy.io.savemat(tmp_path / "f.mat", {"cam_t": t_cam, "imu": imu, "mc": mocap})
    fs = cv2.FileStorage(str(tmp_path / "cam.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 160)
    fs.write("image_height", 120)
    fs.write("camera_matrix", calib.K)
    fs.release()
    (tmp_path / "map.yaml").write_text(json.dumps({
        "camera": {"time": "cam_t", "images": "frames"}, "calib": "cam.yaml",
        "imu": {"var": "imu", "gyro": [0, 1, 2], "accel": [3, 4, 5]},
        "mocap": {"var": "mc", "position": [0, 1, 2], "quaternion": [3, 4, 5, 6]},
        "mocap_alignment": "identity", "t0_ns": 10_000_000_000}))
    dst = tmp_path / "log"
    rc = main(["import", "matlab", str(tmp_path / "f.mat"), str(dst), "--mapping",
               str(tmp_path / "map.yaml"), "--estimate-offset", "imu", "--estimate-offset",
               "mocap", "--max-offset-s", "0.1", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "estimated imu offset +27." in out
    meta = open_log(dst).meta["import"]
    assert abs(meta["offsets_ns"]["imu"] - 27_000_000) < 1_000_000
    assert abs(meta["offsets_ns"]["mocap"]) < 1_000_000
    assert meta["offset_estimates"]["imu"]["peak_corr"] > 0.8
    # Applied: the first IMU sample (true time -0.999 s) is back on the camera clock.
    assert abs(open_log(dst).imu.t_ns[0] - (10_000_000_000 - 999_000_000)) < 1_000_000


def test_existing_destination_is_protected(tmp_path, capsys):
    bag = write_bag(tmp_path / "b.bag", "ros1", n=4)
    dst = tmp_path / "log"
    args = ["import", "ros1", str(bag), str(dst), "--no-progress"]
    assert main(args) == 0
    assert main(args) == 1
    assert "log exists (use --force to replace it)" in capsys.readouterr().err
    assert main([*args, "--force"]) == 0
    other = tmp_path / "papers"
    other.mkdir()
    (other / "thesis.pdf").write_bytes(b"%PDF")
    assert main(["import", "ros1", str(bag), str(other), "--force", "--no-progress"]) == 1
    assert "exists and is not a log; refusing" in capsys.readouterr().err
    assert (other / "thesis.pdf").is_file()
