"""ROS 1 bags and ROS 2 bags (sqlite3, MCAP) -> :class:`~bench.importers.common.Source`.

Read with the pure-Python ``rosbags`` library (no ROS install). Streams:

* camera: ``sensor_msgs/Image`` (mono8, mono16, 8UC1, 16UC1, bgr8, rgb8, bgra8, rgba8,
  bayer_{rggb,bggr,gbrg,grbg}{8,16}) or ``sensor_msgs/CompressedImage``;
* ``sensor_msgs/Imu`` (body = IMU frame), ``sensor_msgs/Range`` (optional; readings
  outside ``[min_range, max_range]`` dropped), ``sensor_msgs/CameraInfo`` (optional,
  calibration when no YAML is given);
* mocap: ``geometry_msgs/PoseStamped``, ``nav_msgs/Odometry`` (twist rotated from the
  child frame) or ``geometry_msgs/TransformStamped``.

Topics come from flags or a mapping YAML (``topics: {image, imu, range, mocap,
camera_info}``); a missing one is picked when exactly one topic of its type exists.
``stamps: header`` uses message header stamps, ``receive`` the bag's record times.
Images are decoded one message at a time in a second pass over the bag.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib, LogCalib, MocapSpec, RangeSpec
from bench.errors import LogError
from bench.frames import quat_wxyz_to_matrix
from bench.importers.calib_yaml import make_camera
from bench.importers.common import ImportReport, Source, Table, to_gray8

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
TYPES = {"image": IMAGE_TYPES, "imu": ("sensor_msgs/msg/Imu",),
         "range": ("sensor_msgs/msg/Range",),
         "mocap": ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry",
                   "geometry_msgs/msg/TransformStamped"),
         "camera_info": ("sensor_msgs/msg/CameraInfo",)}
REQUIRED = ("image", "imu", "mocap")
_CHANNELS = {"bgr8": ("bgr", 3), "rgb8": ("rgb", 3), "bgra8": ("bgr", 4), "rgba8": ("rgb", 4)}


def _open(path: Path):
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as Ros1Error
        from rosbags.rosbag2 import ReaderError as Ros2Error
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise LogError("ROS bag import needs the 'rosbags' package: "
                       "pip install 'ofbench[io]'") from exc

    if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        path = path.parent  # a ROS 2 storage file inside its bag folder
    if not path.exists():
        raise LogError(f"{path}: bag not found")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except (AnyReaderError, Ros1Error, Ros2Error, OSError, ValueError) as exc:
        raise LogError(f"{path}: cannot read as a ROS 1 or ROS 2 bag ({exc})") from exc
    return reader


def _stamp(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _pick_topics(path: Path, reader, topics: dict[str, str | None], rep: ImportReport,
                 required: tuple[str, ...]) -> dict[str, Any]:
    """``{"image": connections, ...}`` for every stream found, validated against its type."""
    by_topic: dict[str, list] = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    listing = ", ".join(f"{t} [{cs[0].msgtype.replace('/msg/', '/')}]"
                        for t, cs in sorted(by_topic.items()))
    out: dict[str, Any] = {}
    for stream, types in TYPES.items():
        name = topics.get(stream)
        if name:
            if name not in by_topic:
                raise LogError(f"{path}: no topic '{name}' for {stream} (has: {listing})")
            cons = by_topic[name]
            if cons[0].msgtype not in types:
                raise LogError(f"{path}: topic '{name}' is {cons[0].msgtype}, {stream} needs "
                               f"{' or '.join(types)}")
            out[stream] = cons
            continue
        cands = [t for t, cs in by_topic.items() if cs[0].msgtype in types]
        if len(cands) == 1:
            out[stream] = by_topic[cands[0]]
            rep.note(f"{stream} topic not given: using the only one, {cands[0]}")
        elif len(cands) > 1 and stream in required:
            raise LogError(f"{path}: several {stream} topics ({', '.join(sorted(cands))}); "
                           f"choose one with --{stream.replace('_', '-')}-topic")
        elif stream in required:
            raise LogError(f"{path}: no {stream} topic of type {' or '.join(types)} "
                           f"(has: {listing})")
    return out


def decode_image(msg: Any, msgtype: str, *, what: str, bits: int | None) -> np.ndarray:
    """One ``Image`` / ``CompressedImage`` message -> ``(H, W)`` uint8 gray."""
    buf = np.frombuffer(bytes(msg.data), np.uint8) if not isinstance(msg.data, np.ndarray) \
        else msg.data.view(np.uint8)
    if msgtype.endswith("CompressedImage"):
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise LogError(f"{what}: compressed image ({msg.format}) cannot be decoded")
        return to_gray8(img, what=what, bits=bits)
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h * step > buf.size or h <= 0 or w <= 0:
        raise LogError(f"{what}: {buf.size} data bytes do not hold {h} rows of {step} bytes")
    rows = buf[: h * step].reshape(h, step)
    wide = enc in ("mono16", "16uc1") or (enc.startswith("bayer_") and enc.endswith("16"))
    if wide:
        px = rows[:, : 2 * w].copy().view(">u2" if msg.is_bigendian else "<u2")
        img = px.astype(np.uint16)
        if enc.startswith("bayer_"):
            return to_gray8(to_gray8(img, what=what, bits=bits), what=what, bayer=enc[6:10])
        return to_gray8(img, what=what, bits=bits)
    if enc in ("mono8", "8uc1"):
        return np.ascontiguousarray(rows[:, :w])
    if enc.startswith("bayer_") and enc.endswith("8"):
        return to_gray8(np.ascontiguousarray(rows[:, :w]), what=what, bayer=enc[6:10])
    if enc in _CHANNELS:
        order, c = _CHANNELS[enc]
        return to_gray8(rows[:, : c * w].reshape(h, w, c), what=what, channels=order)
    raise LogError(f"{what}: unsupported image encoding {msg.encoding!r}")


def read_rosbag(src: str | Path, *, topics: dict[str, str | None] | None = None,
                stamps: str = "header", calib: CameraCalib | None = None,
                R_world_mocap: np.ndarray | None = None, bits: int | None = None,
                name: str | None = None, need_mocap: bool = True) -> Source:
    """Scan a bag (sensor tables, frame stamps) and return a streaming source.

    Args:
        topics: stream -> topic (``image``, ``imu``, ``range``, ``mocap``,
            ``camera_info``); missing ones are auto-picked by type.
        stamps: ``header`` or ``receive``.
        calib: camera calibration; None: from the ``camera_info`` topic.
        R_world_mocap: alignment of the mocap frame (default identity: ROS is z-up).
        bits: significant bits of 16-bit images.
        need_mocap: False when ground truth comes from elsewhere (a Motive CSV).
    """
    path = Path(src)
    if stamps not in ("header", "receive"):
        raise LogError(f"--stamps must be header or receive, got {stamps!r}")
    rep = ImportReport()
    reader = _open(path)
    try:
        required = REQUIRED if need_mocap else tuple(r for r in REQUIRED if r != "mocap")
        cons = _pick_topics(path, reader, dict(topics or {}), rep, required)
        imu, rng, gt, t_frames, info, rng_spec = _scan(path, reader, cons, stamps, rep)
    finally:
        reader.close()
    if len(t_frames) == 0:
        raise LogError(f"{path}: image topic {cons['image'][0].topic} has no messages")
    if calib is None:
        if info is None:
            raise LogError(f"{path}: no calibration: give --calib YAML or record a "
                           "sensor_msgs/CameraInfo topic")
        calib = _camera_info(path, info)
        rep.note(f"camera calibration from {cons['camera_info'][0].topic}; R_body_camera "
                 "is the thesis mounting (eq. 1)")
    R_wm = np.eye(3) if R_world_mocap is None else np.asarray(R_world_mocap, float)
    topic_names = {k: v[0].topic for k, v in cons.items()}
    log_calib = LogCalib(camera=calib, range=rng_spec,
                         mocap=MocapSpec(model=topic_names.get("mocap", "external"),
                                         R_world_mocap=R_wm))
    img_topic = topic_names["image"]

    def images() -> Iterator[np.ndarray]:
        r = _open(path)  # connections belong to their reader: look the topic up again
        try:
            img_cons = [c for c in r.connections if c.topic == img_topic]
            for i, (con, _, raw) in enumerate(r.messages(connections=img_cons)):
                what = f"{path}: {con.topic} message {i}"
                try:
                    msg = r.deserialize(raw, con.msgtype)
                except Exception as exc:  # any decoding failure is bad data
                    raise LogError(f"{what}: cannot deserialize ({exc})") from exc
                yield decode_image(msg, con.msgtype, what=what, bits=bits)
        finally:
            r.close()

    return Source(name=name or path.stem, calib=log_calib, frame_t_ns=t_frames, images=images,
                  imu=imu, range_=rng, groundtruth=gt, report=rep,
                  meta={"platform": "ros",
                        "provenance": {"importer": "bench.importers.rosbag",
                                       "source": str(path.resolve()), "topics": topic_names,
                                       "stamps": stamps}})


def _scan(path: Path, reader, cons: dict[str, Any], stamps: str, rep: ImportReport):
    """One pass: all small messages decoded, image stamps only."""
    role = {c.id: s for s, cs in cons.items() for c in cs}
    wanted = [c for cs in cons.values() for c in cs]
    cols: dict[str, list] = {s: [] for s in cons}
    times: dict[str, list[int]] = {s: [] for s in cons}
    info = None
    rng_limits = None
    for con, t_rx, raw in reader.messages(connections=wanted):
        stream = role[con.id]
        if stream == "image" and stamps == "receive":
            times[stream].append(t_rx)
            continue
        try:
            msg = reader.deserialize(raw, con.msgtype)
        except Exception as exc:  # truncated or foreign data
            raise LogError(f"{path}: {con.topic} message {len(times[stream])}: cannot "
                           f"deserialize ({exc})") from exc
        t = t_rx if stamps == "receive" else _stamp(msg)
        if stream == "camera_info":
            info = info or msg
            continue
        times[stream].append(t)
        if stream == "imu":
            a, g = msg.linear_acceleration, msg.angular_velocity
            cols[stream].append((g.x, g.y, g.z, a.x, a.y, a.z))
        elif stream == "range":
            rng_limits = rng_limits or (float(msg.min_range), float(msg.max_range))
            r = float(msg.range)
            ok = np.isfinite(r) and msg.min_range <= r <= msg.max_range
            cols[stream].append((r if ok else np.nan,))
        elif stream == "mocap":
            cols[stream].append(_pose(msg, con.msgtype))
    if stamps == "header":
        for s, ts in times.items():
            if ts and s != "camera_info" and not any(ts):
                raise LogError(f"{path}: {cons[s][0].topic} has zero header stamps; "
                               "use --stamps receive")
    t_frames = np.asarray(times["image"], np.int64)

    def table(s: str, n: int) -> Table:
        if s not in cons or not times[s]:
            return Table.empty(n)
        return Table(np.asarray(times[s], np.int64), np.asarray(cols[s], float).reshape(-1, n))

    rng = table("range", 1)
    bad = np.isnan(rng.values[:, 0])
    if bad.any():
        rep.fix(f"range: dropped {int(bad.sum())} readings outside [min_range, max_range] "
                "or not finite")
        rng = Table(rng.t_ns[~bad], rng.values[~bad])
    gt = table("mocap", 10)
    if not np.isfinite(gt.values[:, 7:]).all():
        gt = Table(gt.t_ns, gt.values[:, :7])
    rng_spec = RangeSpec(model=cons["range"][0].topic, min_m=rng_limits[0],
                         max_m=rng_limits[1]) if rng_limits else RangeSpec(model="none")
    if "range" not in cons:
        rep.note("no range topic: range.csv is empty")
    return table("imu", 6), rng, gt, t_frames, info, rng_spec


def _pose(msg: Any, msgtype: str) -> tuple[float, ...]:
    """Mocap message -> ``(p xyz, q wxyz, v xyz)`` (v NaN when not carried)."""
    if msgtype.endswith("TransformStamped"):
        p, q = msg.transform.translation, msg.transform.rotation
    elif msgtype.endswith("Odometry"):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
    else:
        p, q = msg.pose.position, msg.pose.orientation
    out = [p.x, p.y, p.z, q.w, q.x, q.y, q.z]
    if msgtype.endswith("Odometry"):
        v = msg.twist.twist.linear  # in child_frame_id (the body): rotate into the mocap frame
        n = np.linalg.norm(out[3:7]) or 1.0
        out += list(quat_wxyz_to_matrix(np.asarray(out[3:7]) / n) @ [v.x, v.y, v.z])
    else:
        out += [np.nan] * 3
    return tuple(out)


def _camera_info(path: Path, info: Any) -> CameraCalib:
    K = np.asarray(getattr(info, "k", None) if hasattr(info, "k") else info.K, float)
    D = np.asarray(getattr(info, "d", None) if hasattr(info, "d") else info.D, float)
    if K.size != 9 or not K.any():
        raise LogError(f"{path}: camera_info has no intrinsics (K is empty or zero)")
    model = str(info.distortion_model)
    if model not in ("plumb_bob", "rational_polynomial", ""):
        raise LogError(f"{path}: camera_info distortion model {model!r} unsupported")
    return make_camera(f"{path} camera_info", width=info.width, height=info.height,
                       K=K.reshape(3, 3), dist=D)
