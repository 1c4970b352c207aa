"""ROS bag importer on bags written here with rosbags' own writers (ROS 1, ROS 2 sqlite3, MCAP)."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import render_plane, tiny_texture

from bench.calib import CameraCalib
from bench.errors import LogError
from bench.frames import R_BODY_CAMERA_THESIS
from bench.importers.common import ConvertOptions, convert
from bench.importers.rosbag import read_rosbag
from bench.logio import open_log

W, H, F = 160, 100, 131.2
CALIB = CameraCalib(width=W, height=H, fx=F, fy=F, cx=79.5, cy=49.5)
T0 = 1_700_000_000_000_000_000
QUIET = ConvertOptions(progress=False)


@functools.cache
def frames(n: int) -> list[np.ndarray]:
    """``n`` uint8 frames of a level flight at 0.3 m/s over texture, 1 m up, 30 Hz."""
    tex = tiny_texture(2)
    return [render_plane(tex, 1.0 / F / 1.5, CALIB, R_BODY_CAMERA_THESIS,
                         np.array([0.3 * k / 30, 0.0, 1.0])) for k in range(n)]


def _encode(img: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    """Raw ``data`` bytes and ``step`` of an ``Image`` with ``encoding`` holding ``img``."""
    if encoding == "mono16":
        return (img.astype(np.uint16) << 8).view(np.uint8).ravel(), 2 * W
    if encoding == "bgr8":
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR).ravel(), 3 * W
    if encoding == "bayer_rggb8":
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        mosaic = np.empty((H, W), np.uint8)  # R G / G B sampling of the colour image
        mosaic[0::2, 0::2] = bgr[0::2, 0::2, 2]
        mosaic[0::2, 1::2] = bgr[0::2, 1::2, 1]
        mosaic[1::2, 0::2] = bgr[1::2, 0::2, 1]
        mosaic[1::2, 1::2] = bgr[1::2, 1::2, 0]
        return mosaic.ravel(), W
    padded = np.zeros((H, W + 8), np.uint8)  # row padding: step > width
    padded[:, :W] = img
    return padded.ravel(), W + 8


def write_bag(path: Path, kind: str, *, n: int = 10, encoding: str = "mono8",
              compressed: str | None = None, mocap: str = "pose", camera_info: bool = True,
              dup_frame: bool = False, range_bad: int = 0, zero_stamps: bool = False) -> Path:
    """A bag of ``kind`` ros1 / sqlite3 / mcap: camera 30 Hz, IMU 200 Hz, range 40 Hz, mocap
    100 Hz. Header stamps are the true times (or 0); record times lag them by 3 ms."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.LATEST)
    T = ts.types
    ros1 = kind == "ros1"

    def header(t: int, frame: str = "base"):
        t = 0 if zero_stamps else t
        stamp = T["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
        return (T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame) if ros1
                else T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame))

    vec = T["geometry_msgs/msg/Vector3"]
    quat = T["geometry_msgs/msg/Quaternion"]
    point = T["geometry_msgs/msg/Point"]
    if ros1:
        w = Writer1(path)
    else:
        w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if kind == "mcap"
                   else StoragePlugin.SQLITE3)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    msgs: list[tuple[int, str, object]] = []
    t_cam = T0 + np.round(np.arange(n) / 30 * 1e9).astype(np.int64)
    if dup_frame:
        t_cam[5] = t_cam[4]
    for k, (t, img) in enumerate(zip(t_cam, frames(n), strict=True)):
        if compressed:
            ok, buf = cv2.imencode(f".{compressed}", img)
            assert ok
            m = T["sensor_msgs/msg/CompressedImage"](header=header(int(t), "cam"),
                                                      format=f"mono8; {compressed} compressed",
                                                      data=buf.ravel())
        else:
            data, step = _encode(img, encoding)
            m = T["sensor_msgs/msg/Image"](header=header(int(t), "cam"), height=H, width=W,
                                            encoding=encoding, is_bigendian=0, step=step,
                                            data=data)
        msgs.append((int(t), "/cam/image", m))
        if camera_info and k == 0:
            ci = {"height": H, "width": W, "distortion_model": "plumb_bob",
                  ("D" if ros1 else "d"): np.array([0.01, 0.0, 0.0, 0.0, 0.0]),
                  ("K" if ros1 else "k"): np.array([F, 0, 79.5, 0, F, 49.5, 0, 0, 1.0]),
                  ("R" if ros1 else "r"): np.eye(3).ravel(),
                  ("P" if ros1 else "p"): np.zeros(12), "binning_x": 0, "binning_y": 0,
                  "roi": T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                               width=0, do_rectify=False)}
            msgs.append((int(t), "/cam/camera_info",
                         T["sensor_msgs/msg/CameraInfo"](header=header(int(t), "cam"), **ci)))
    span = (T0 - 100_000_000, int(t_cam[-1]) + 100_000_000)
    cov = np.zeros(9)
    for t in range(span[0], span[1], 5_000_000):
        msgs.append((t, "/imu", T["sensor_msgs/msg/Imu"](
            header=header(t), orientation=quat(x=0, y=0, z=0, w=1), orientation_covariance=cov,
            angular_velocity=vec(x=0.01, y=-0.02, z=0.03), angular_velocity_covariance=cov,
            linear_acceleration=vec(x=0.1, y=0.0, z=9.81), linear_acceleration_covariance=cov)))
    for i, t in enumerate(range(span[0], span[1], 25_000_000)):
        r = float("inf") if i < range_bad else 1.0
        extra = {} if ros1 else {"variance": 0.0}
        msgs.append((t, "/tof", T["sensor_msgs/msg/Range"](
            header=header(t), radiation_type=1, field_of_view=0.4, min_range=0.04,
            max_range=4.0, range=r, **extra)))
    for t in range(span[0], span[1], 10_000_000):
        x = 0.3 * (t - T0) * 1e-9
        pose = T["geometry_msgs/msg/Pose"](position=point(x=x, y=0.0, z=1.0),
                                           orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0))
        if mocap == "pose":
            m = T["geometry_msgs/msg/PoseStamped"](header=header(t, "world"), pose=pose)
        else:
            m = T["nav_msgs/msg/Odometry"](
                header=header(t, "world"), child_frame_id="base",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=vec(x=0.3, y=0, z=0),
                                                       angular=vec(x=0, y=0, z=0)),
                    covariance=np.zeros(36)))
        msgs.append((t, "/mocap", m))
    with w:
        cons = {}
        for _, topic, m in msgs:
            if topic not in cons:
                cons[topic] = w.add_connection(topic, m.__msgtype__, typestore=ts)
        for t, topic, m in sorted(msgs, key=lambda x: x[0]):
            w.write(cons[topic], t + 3_000_000, ser(m, m.__msgtype__))
    return path


def _bag(tmp_path: Path, kind: str, **kw) -> Path:
    return write_bag(tmp_path / ("flight.bag" if kind == "ros1" else f"flight_{kind}"), kind, **kw)


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_round_trip_each_bag_kind(tmp_path, kind):
    bag = _bag(tmp_path, kind)
    rep = convert(read_rosbag(bag), tmp_path / "out", QUIET)
    log = open_log(tmp_path / "out")
    assert len(log) == 10
    np.testing.assert_array_equal(log.frame_t_ns, T0 + np.round(np.arange(10) / 30 * 1e9))
    np.testing.assert_array_equal(log.read_image(3), frames(10)[3])  # mono8 exact, padding gone
    assert log.calib.camera.fx == pytest.approx(F)
    assert log.calib.camera.distortion[0] == pytest.approx(0.01)
    np.testing.assert_allclose(log.imu.values[0], [0.01, -0.02, 0.03, 0.1, 0.0, 9.81])
    np.testing.assert_allclose(log.range.values[:, 0], 1.0)
    np.testing.assert_allclose(log.calib.mocap.R_world_mocap, np.eye(3))
    np.testing.assert_allclose(log.groundtruth.v_world_mps[5:-5, 0], 0.3, atol=1e-6)
    assert any("camera calibration from /cam/camera_info" in m for m in rep.notes)
    assert log.meta["provenance"]["topics"]["image"] == "/cam/image"


def test_receive_stamps_are_selectable(tmp_path):
    bag = _bag(tmp_path, "sqlite3")
    convert(read_rosbag(bag, stamps="receive"), tmp_path / "out", QUIET)
    log = open_log(tmp_path / "out")
    assert log.frame_t_ns[0] == T0 + 3_000_000
    assert log.imu.t_ns[0] == T0 - 100_000_000 + 3_000_000


@pytest.mark.parametrize("encoding, tol", [("mono16", 0), ("bgr8", 1), ("bayer_rggb8", 12)])
def test_image_encodings_become_gray8(tmp_path, encoding, tol):
    bag = _bag(tmp_path, "mcap", encoding=encoding)
    convert(read_rosbag(bag), tmp_path / "out", QUIET)
    got = open_log(tmp_path / "out").read_image(2).astype(int)
    want = frames(10)[2].astype(int)
    inner = np.s_[2:-2, 2:-2]  # demosaicing borders
    assert np.abs(got[inner] - want[inner]).mean() <= max(tol, 0.5)


@pytest.mark.parametrize("fmt, tol", [("png", 0.0), ("jpg", 3.0)])
def test_compressed_images(tmp_path, fmt, tol):
    bag = _bag(tmp_path, "ros1", compressed=fmt)
    convert(read_rosbag(bag), tmp_path / "out", QUIET)
    got = open_log(tmp_path / "out").read_image(1).astype(int)
    assert np.abs(got - frames(10)[1].astype(int)).mean() <= tol


def test_odometry_mocap_keeps_twist(tmp_path):
    bag = _bag(tmp_path, "sqlite3", mocap="odom")
    convert(read_rosbag(bag), tmp_path / "out", QUIET)
    log = open_log(tmp_path / "out")
    assert (log.path / "groundtruth.csv").read_text().splitlines()[0].endswith("v_z_mps")
    np.testing.assert_allclose(log.groundtruth.v_world_mps[:, 0], 0.3)


def test_fixes_are_reported(tmp_path):
    bag = _bag(tmp_path, "mcap", dup_frame=True, range_bad=3)
    rep = convert(read_rosbag(bag), tmp_path / "out", QUIET)
    assert "camera: dropped 1 frames with duplicate stamps" in rep.fixes
    assert any(m.startswith("range: dropped 3 readings") for m in rep.fixes)
    assert len(open_log(tmp_path / "out")) == 9
    assert open_log(tmp_path / "out").meta["import"]["fixes"] == rep.fixes


def test_explicit_topics_and_yaml_calib(tmp_path):
    bag = _bag(tmp_path, "ros1", camera_info=False)
    with pytest.raises(LogError, match="no calibration"):
        read_rosbag(bag)
    calib = CameraCalib(width=W, height=H, fx=F, fy=F, cx=79.5, cy=49.5)
    src = read_rosbag(bag, calib=calib, topics={"image": "/cam/image", "imu": "/imu",
                                                "mocap": "/mocap", "range": "/tof"})
    convert(src, tmp_path / "out", QUIET)
    assert not src.report.notes[:1] or "topic not given" not in src.report.notes[0]


@pytest.mark.parametrize("kw, match", [
    ({"topics": {"image": "/nope"}}, r"flight.bag: no topic '/nope' for image \(has: /cam/"),
    ({"topics": {"imu": "/tof"}}, r"topic '/tof' is sensor_msgs/msg/Range, imu needs"),
    ({"stamps": "wall"}, r"--stamps must be header or receive"),
])
def test_bad_options_are_one_line(tmp_path, kw, match):
    bag = _bag(tmp_path, "ros1")
    with pytest.raises(LogError, match=match) as exc:
        read_rosbag(bag, **kw)
    assert "\n" not in str(exc.value)


def test_corrupt_bag_and_bad_image(tmp_path):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)
    with pytest.raises(LogError, match=r"junk.bag: cannot read as a ROS 1 or ROS 2 bag"):
        read_rosbag(junk)
    with pytest.raises(LogError, match="bag not found"):
        read_rosbag(tmp_path / "missing.bag")
    bag = _bag(tmp_path, "sqlite3", encoding="yuv422")
    with pytest.raises(LogError, match=r"/cam/image message 0: unsupported image encoding"):
        convert(read_rosbag(bag), tmp_path / "out", QUIET)
    assert not (tmp_path / "out").exists()


def test_zero_header_stamps_point_to_receive_times(tmp_path):
    bag = _bag(tmp_path, "mcap", zero_stamps=True)
    with pytest.raises(LogError, match=r"/cam/image has zero header stamps; use --stamps receive"):
        read_rosbag(bag)
    convert(read_rosbag(bag, stamps="receive"), tmp_path / "out", QUIET)
    assert len(open_log(tmp_path / "out")) == 10
