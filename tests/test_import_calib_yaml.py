"""Calibration YAML readers: Kalibr camchain, OpenCV FileStorage (written by cv2), ROS."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from bench.errors import LogError
from bench.frames import R_BODY_CAMERA_THESIS
from bench.importers.calib_yaml import read_camera_yaml

# Kalibr's camchain-imucam.yaml for EuRoC cam0 (as published with the dataset tools).
KALIBR = """\
cam0:
  T_cam_imu:
  - [0.0148655429818, 0.999557249008, -0.0257744366974, 0.0652229095355]
  - [-0.999880929698, 0.0149672133247, 0.00375618835797, -0.0207063854198]
  - [0.00414029679422, 0.025715529948, 0.999660727178, -0.00805460064025]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  distortion_model: radtan
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
"""


def test_kalibr_camchain(tmp_path):
    p = tmp_path / "camchain-imucam.yaml"
    p.write_text(KALIBR)
    cam = read_camera_yaml(p)
    assert (cam.width, cam.height) == (752, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (458.654, 457.296, 367.215, 248.375)
    assert cam.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0)
    T = np.array([[0.0148655429818, 0.999557249008, -0.0257744366974, 0.0652229095355],
                  [-0.999880929698, 0.0149672133247, 0.00375618835797, -0.0207063854198],
                  [0.00414029679422, 0.025715529948, 0.999660727178, -0.00805460064025]])
    np.testing.assert_allclose(cam.R_body_camera, T[:, :3].T)
    # The camera centre in the body (IMU) frame is EuRoC's cam0 T_BS translation.
    np.testing.assert_allclose(cam.t_body_camera_m, [-0.0216401454975, -0.064676986768,
                                                     0.00981073058949], atol=1e-6)
    with pytest.raises(LogError, match=r"no camera 'cam1' \(has: cam0\)"):
        read_camera_yaml(p, camera="cam1")


def test_opencv_filestorage_written_by_cv2(tmp_path):
    p = tmp_path / "camera.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array([[500.0, 0, 320], [0, 501.0, 240], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1, -0.05, 0.001, 0.002, 0.01]]))
    fs.release()
    assert "!!opencv-matrix" in p.read_text()
    cam = read_camera_yaml(p)
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (640, 480, 500, 501, 320, 240)
    assert cam.distortion == pytest.approx((0.1, -0.05, 0.001, 0.002, 0.01))
    np.testing.assert_allclose(cam.R_body_camera, R_BODY_CAMERA_THESIS)


def test_opencv_filestorage_with_mounting_and_image_size(tmp_path):
    p = tmp_path / "camera.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_size", np.array([[320.0, 240.0]]))
    fs.write("K", np.array([[250.0, 0, 160], [0, 250.0, 120], [0, 0, 1]]))
    fs.write("D", np.zeros((1, 4)))
    R = np.array([[0.0, -1, 0], [-1, 0, 0], [0, 0, -1]])
    fs.write("R_body_camera", R)
    fs.release()
    cam = read_camera_yaml(p)
    assert (cam.width, cam.height) == (320, 240)
    np.testing.assert_allclose(cam.R_body_camera, R)


def test_ros_camera_info_yaml(tmp_path):
    p = tmp_path / "ost.yaml"
    p.write_text("image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo\n"
                 "camera_matrix:\n  rows: 3\n  cols: 3\n"
                 "  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n"
                 "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
                 "  data: [0.1, 0, 0, 0, 0]\n")
    cam = read_camera_yaml(p)
    assert (cam.width, cam.fx, cam.distortion[0]) == (640, 500.0, 0.1)


@pytest.mark.parametrize("text, match", [
    ("cam0:\n  camera_model: omni\n  intrinsics: [1, 1, 1, 1, 1]\n  resolution: [1, 1]\n",
     r"cam0 is omni/radtan; only pinhole/radtan"),
    ("cam0:\n  distortion_model: equidistant\n  intrinsics: [1, 1, 1, 1]\n  resolution: [1, 1]\n",
     r"only pinhole/radtan is supported"),
    ("cam0:\n  intrinsics: [1, 1]\n  resolution: [1, 1]\n", r"cam0.intrinsics / resolution"),
    ("cam0:\n  intrinsics: [0, 1, 1, 1]\n  resolution: [10, 10]\n",
     r"camera.fx must be a positive finite number, got 0.0"),
    ("cam0:\n  intrinsics: [1, 1, 1, 1]\n  resolution: [10, 10]\n  distortion_coeffs: [1, 2]\n",
     r"distortion must have 4 or 5"),
    ("cam0: [unclosed\n", r"not valid YAML"),
    ("foo: 1\n", r"neither a Kalibr camchain"),
    ("%YAML:1.0\n---\nimage_width: 10\n", r"no camera matrix"),
])
def test_malformed_calibration_is_one_line(tmp_path, text, match):
    p = tmp_path / "calib.yaml"
    p.write_text(text)
    with pytest.raises(LogError, match=match) as exc:
        read_camera_yaml(p)
    assert "\n" not in str(exc.value) and "calib.yaml" in str(exc.value)


def test_missing_file(tmp_path):
    with pytest.raises(LogError, match="calibration file not found"):
        read_camera_yaml(tmp_path / "none.yaml")
