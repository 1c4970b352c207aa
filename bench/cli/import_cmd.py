"""``bench import FORMAT SRC DST``: convert a recording into a v1 log (docs/importers.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

FORMATS = ("euroc", "rosbag", "ros1", "ros2", "matlab", "folder", "log")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "import", help="convert EuRoC, ROS bag, MATLAB or image-folder recordings into a log",
        description="Streams a recording into the suite's log format, validating it and "
        "reporting every fix (dropped frames, duplicate stamps, clock offsets).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("format", choices=FORMATS, help="source format (ros1/ros2 = rosbag)")
    p.add_argument("src", help="EuRoC folder, bag file/folder, .mat file, image folder, or an "
                   "ofbench log (re-import: --undistort, --derive, --set)")
    p.add_argument("dst", help="log folder to write")
    p.add_argument("--mapping", help="YAML naming topics (rosbag) or variables (matlab)")
    p.add_argument("--calib", help="camera calibration YAML (Kalibr camchain or OpenCV), or a "
                   "calib.json-like JSON/YAML (sections camera, imu, range, mocap) whose "
                   "fields replace the source's")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="set one calib.json field, e.g. imu.gyro_noise_density=3e-3 "
                   "(repeatable; wins over the mapping's calib_fields and --calib)")
    p.add_argument("--camera", default="cam0", help="camera in a camchain / EuRoC folder")
    p.add_argument("--name", help="log name (default: the source's)")
    g = p.add_argument_group("ROS bags")
    for stream in ("image", "imu", "range", "mocap", "camera-info"):
        g.add_argument(f"--{stream}-topic", help=f"{stream} topic (default: the only one)")
    g.add_argument("--stamps", help="ROS: message time source, header (default) or receive; "
                   "folder: a camera stamp file (one stamp per image, s or ns)")
    g.add_argument("--bits", type=int, help="significant bits of 16-bit images (default 16)")
    g = p.add_argument_group("image folders (bench import folder IMAGES DST --mocap FILE "
                             "--rate HZ | --stamps FILE)")
    g.add_argument("--mocap", help="trajectory file: TUM, EuRoC-style CSV, Motive CSV or .mat "
                   "(with --mapping)")
    g.add_argument("--mocap-format", default="auto", choices=("auto", "tum", "csv", "mat",
                                                              "motive"))
    g.add_argument("--rate", type=float, metavar="HZ", help="nominal camera rate")
    g.add_argument("--t0-s", metavar="S", help="--rate: time of frame 0 on the mocap clock, "
                   "seconds (read exactly; default the first mocap sample)")
    g = p.add_argument_group("missing sensors (derived streams are marked in meta.json and "
                             "in every table built on them)")
    g.add_argument("--derive", nargs="+", action="append", metavar="WHAT",
                   help="derive streams from mocap: 'gyro,accel from mocap', 'range from "
                   "mocap' (or both: 'gyro,accel,range from mocap')")
    from bench.importers.derive import DeriveOptions

    d = DeriveOptions()
    g.add_argument("--derive-gyro-noise", type=float, default=d.gyro_noise_density,
                   metavar="RAD_S_SQRTHZ", help="gyro white noise density added and stated")
    g.add_argument("--derive-accel-noise", type=float, default=d.accel_noise_density,
                   metavar="M_S2_SQRTHZ", help="accel white noise density added and stated")
    g.add_argument("--derive-imu-rate", type=float, metavar="HZ",
                   help="derived IMU rate (default: the mocap's)")
    g.add_argument("--derive-range-sigma", type=float, default=d.range_sigma_m, metavar="M",
                   help="range noise std added and stated")
    g.add_argument("--derive-range-rate", type=float, default=d.range_rate_hz, metavar="HZ")
    g.add_argument("--derive-floor-z", type=float, default=d.floor_z_m, metavar="M",
                   help="floor height in the world frame for the derived range")
    g.add_argument("--derive-seed", type=int, default=d.seed, help="noise seed")
    p.add_argument("--undistort", action="store_true",
                   help="remap frames to the ideal pinhole image (same K) and store zero "
                   "distortion, for methods that ignore the distortion model")
    g = p.add_argument_group("ground truth")
    g.add_argument("--gt", default="auto", help="EuRoC: state_groundtruth_estimate0, vicon0, "
                   "leica0 or auto")
    g.add_argument("--mocap-csv", help="OptiTrack Motive CSV export to use as ground truth")
    g.add_argument("--mocap-body", help="rigid body in the Motive CSV (default: the only one)")
    g.add_argument("--mocap-t0-ns", type=int, help="log time of the take's Time 0 (default: "
                   "the first camera frame)")
    g.add_argument("--euler-extrinsic", action="store_true",
                   help="Motive Euler angles are extrinsic (default intrinsic)")
    g.add_argument("--mocap-alignment", help="R_world_mocap: yup, identity or 9 numbers "
                   "row-major (default: yup for Motive/MATLAB, identity for EuRoC/ROS)")
    g = p.add_argument_group("clocks and limits")
    g.add_argument("--imu-offset-s", type=float, default=0.0,
                   help="known IMU lag behind the camera clock (s)")
    g.add_argument("--mocap-offset-s", type=float, default=0.0,
                   help="known mocap lag behind the camera clock (s)")
    g.add_argument("--estimate-offset", action="append", choices=("imu", "mocap"), default=[],
                   help="estimate and apply this stream's offset from rotation rates "
                   "(repeatable)")
    g.add_argument("--max-offset-s", type=float, default=0.2, help="offset search half-width")
    g.add_argument("--max-frames", type=int, help="keep only the first N frames")
    g.add_argument("--force", action="store_true", help="replace an existing log at DST")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _load_mapping(path: str | None) -> tuple[dict[str, Any], Path]:
    import yaml

    from bench.config import load_yaml
    from bench.errors import LogError

    if path is None:
        return {}, Path.cwd()
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: mapping file not found")
    try:
        data = load_yaml(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise LogError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    if not isinstance(data, dict):
        raise LogError(f"{p}: mapping must be a YAML mapping")
    return data, p.resolve().parent


def parse_alignment(value: Any, default: str) -> Any:
    """``yup`` / ``identity`` / 9 numbers (string or list) -> ``(3, 3)`` rotation."""
    import numpy as np

    from bench.errors import LogError
    from bench.frames import R_WORLD_MOCAP_YUP

    value = default if value is None else value
    if isinstance(value, str):
        if value.lower() in ("yup", "y-up", "optitrack"):
            return R_WORLD_MOCAP_YUP.copy()
        if value.lower() in ("identity", "zup", "z-up", "world"):
            return np.eye(3)
        value = value.replace(",", " ").split()
    try:
        R = np.asarray(value, float).reshape(3, 3)
    except ValueError as exc:
        raise LogError(f"--mocap-alignment: expected yup, identity or 9 numbers ({exc})") \
            from exc
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise LogError("--mocap-alignment: not a proper rotation matrix")
    return R


def run(args) -> int:
    from bench.errors import LogError
    from bench.importers.common import ConvertOptions, convert

    mapping, base = _load_mapping(args.mapping)
    calib_path = args.calib or (str(base / mapping["calib"]) if "calib" in mapping else None)
    calib, calib_doc = _read_calib(calib_path, args.camera)
    align = args.mocap_alignment or mapping.get("mocap_alignment")
    mocap_csv = args.mocap_csv or (str(base / mapping["mocap_csv"]) if "mocap_csv" in mapping
                                   else None)
    fmt = "rosbag" if args.format in ("ros1", "ros2") else args.format
    if fmt != "folder" and (args.mocap or args.rate is not None):
        raise LogError("--mocap and --rate belong to 'bench import folder'")
    if fmt == "euroc":
        from bench.importers.euroc import read_euroc

        src = read_euroc(args.src, gt=args.gt, camera=args.camera, name=args.name)
        if calib is not None:
            from dataclasses import replace

            src.calib = replace(src.calib, camera=calib)
    elif fmt == "rosbag":
        from bench.importers.rosbag import read_rosbag

        topics = mapping.get("topics") or {}
        if not isinstance(topics, dict):
            raise LogError(f"{args.mapping}: 'topics' must map image/imu/range/mocap/"
                           "camera_info to topic names")
        topics = dict(topics)
        for stream in ("image", "imu", "range", "mocap", "camera_info"):
            flag = getattr(args, f"{stream}_topic")
            if flag:
                topics[stream] = flag
        bits = args.bits or mapping.get("bits")
        if bits is not None and (not isinstance(bits, int) or not 8 <= bits <= 16):
            raise LogError(f"bits must be an integer in 8..16, got {bits!r}")
        stamps = args.stamps or mapping.get("stamps", "header")
        if stamps not in ("header", "receive"):
            raise LogError(f"--stamps for a bag must be header or receive, got {stamps!r}")
        src = read_rosbag(args.src, topics=topics, stamps=stamps, calib=calib,
                          R_world_mocap=parse_alignment(align, "identity"),
                          bits=bits, name=args.name, need_mocap=mocap_csv is None)
    elif fmt == "log":
        from bench.importers.logfolder import read_log_folder

        src = read_log_folder(args.src, name=args.name)
        if calib is not None:
            from dataclasses import replace

            src.calib = replace(src.calib, camera=calib)
    elif fmt == "folder":
        from bench.importers.folder import read_folder

        if calib is None:
            raise LogError("folder import needs a camera calibration: --calib or 'calib:' in "
                           "the mapping")
        if not args.mocap:
            raise LogError("folder import needs --mocap FILE (TUM, CSV, Motive CSV or .mat)")
        motive = args.mocap_format == "motive" or (
            args.mocap_format == "auto" and _first_line(args.mocap).startswith("Format Vers"))
        src = read_folder(args.src, mocap=args.mocap, calib=calib,
                          R_world_mocap=parse_alignment(align, "yup" if motive else "identity"),
                          mocap_format=args.mocap_format, rate_hz=args.rate,
                          stamps_file=args.stamps,
                          t0_ns=None if args.t0_s is None else _seconds_ns(args.t0_s),
                          mapping=mapping, base_dir=base, mocap_body=args.mocap_body,
                          name=args.name)
    else:
        from bench.importers.matlab import read_matlab

        if calib is None:
            raise LogError("matlab import needs a camera calibration: --calib or 'calib:' in "
                           "the mapping")
        if not mapping:
            raise LogError("matlab import needs --mapping (which variables hold what)")
        src = read_matlab(args.src, mapping, calib=calib, base_dir=base, name=args.name,
                          R_world_mocap=parse_alignment(align, "yup"),
                          gt_override=_empty_gt() if mocap_csv else None)
    if mocap_csv:
        _attach_motive(src, mocap_csv, args, mapping, align)
    given = _apply_calib_fields(src, mapping, calib_doc, calib_path, args.set)
    derive = _derive_options(args)
    opts = ConvertOptions(imu_offset_s=args.imu_offset_s, mocap_offset_s=args.mocap_offset_s,
                          estimate_offset=tuple(dict.fromkeys(args.estimate_offset)),
                          max_offset_s=args.max_offset_s, max_frames=args.max_frames,
                          progress=not args.no_progress, overwrite=args.force, derive=derive,
                          undistort=args.undistort)
    rep = convert(src, args.dst, opts)
    from bench.logio import open_log

    log = open_log(args.dst)
    print(f"wrote {args.dst}: {len(log)} frames, {len(log.imu.t_ns)} IMU, "
          f"{len(log.range.t_ns)} range, {len(log.groundtruth)} ground-truth samples")
    for line in rep.lines():
        print(f"  {line}")
    for k, est in rep.offset_estimates.items():
        print(f"  estimated {k} offset {est['offset_s'] * 1e3:+.2f} ms "
              f"(correlation {est['peak_corr']:.2f} over {int(est['n_intervals'])} intervals)")
    from bench.calib import defaulted_fields

    shown = [d for d in defaulted_fields(log.calib, given)
             if not (d.startswith("range.") and log.calib.range.model == "none")]
    if shown:
        print("  calib.json fields left at their defaults (set them with the mapping's "
              "calib_fields, --calib or --set):")
        for line in shown:
            print(f"    {line}")
    return 0


def _seconds_ns(text: str) -> int:
    from bench.errors import LogError
    from bench.trajio import _seconds_to_ns

    try:
        return _seconds_to_ns(text.strip(), "--t0-s")
    except Exception as exc:
        raise LogError(str(exc)) from exc


def _first_line(path: str) -> str:
    try:
        with open(path, errors="replace") as f:
            return f.readline()
    except OSError:
        return ""


def _read_calib(path: str | None, camera: str):
    """``(camera calib or None, calib.json-like document or None)`` of ``--calib``."""
    import json

    import yaml

    from bench.calib import CameraCalib
    from bench.config import load_yaml
    from bench.errors import LogError
    from bench.importers.calib_yaml import read_camera_yaml

    if path is None:
        return None, None
    p = Path(path)
    doc = None
    if p.is_file():
        text = p.read_text(errors="replace")
        try:
            doc = json.loads(text) if p.suffix.lower() == ".json" else load_yaml(text)
        except (ValueError, yaml.YAMLError):
            doc = None  # an OpenCV FileStorage YAML: the camera reader parses it
    sections = ("camera", "imu", "range", "mocap")
    if isinstance(doc, dict) and doc and all(k in sections for k in doc) and all(
            isinstance(v, dict) for v in doc.values()):
        cam = doc.get("camera") or {}
        calib = CameraCalib.from_dict(cam) if "fx" in cam else None
        if p.suffix.lower() == ".json" and calib is None:
            raise LogError(f"{p}: a calib.json needs a full camera section (width, height, fx, "
                           "fy, cx, cy)")
        return calib, doc
    return read_camera_yaml(path, camera=camera), None


def _apply_calib_fields(src, mapping: dict, doc: dict | None, doc_path: str | None,
                        items: list[str]) -> set[str]:
    """Apply a calib.json-like ``--calib``, the mapping's ``calib_fields`` and ``--set``
    (in that order, later wins); return the dotted names they set."""
    from bench.calib import apply_fields, given_fields, parse_set
    from bench.errors import LogError

    given: set[str] = set()
    if doc:
        src.calib = apply_fields(src.calib, doc, str(doc_path))
        given |= given_fields(doc)
    fields = mapping.get("calib_fields")
    if fields is not None:
        if not isinstance(fields, dict):
            raise LogError("mapping: calib_fields must map calib.json sections to fields")
        src.calib = apply_fields(src.calib, fields, "mapping calib_fields")
        given |= given_fields(fields)
    sets = parse_set(items)
    if sets:
        src.calib = apply_fields(src.calib, sets, "--set")
        given |= given_fields(sets)
    if given:
        src.report.note("calib.json fields set by the user: " + ", ".join(sorted(given)))
        src.meta.setdefault("provenance", {})["calib_fields_set"] = sorted(given)
    return given


def _derive_options(args):
    from bench.importers.derive import DeriveOptions, parse_derive

    streams = parse_derive(args.derive)
    if not streams:
        return None
    return DeriveOptions(streams=streams, imu_rate_hz=args.derive_imu_rate,
                         gyro_noise_density=args.derive_gyro_noise,
                         accel_noise_density=args.derive_accel_noise,
                         range_rate_hz=args.derive_range_rate,
                         range_sigma_m=args.derive_range_sigma,
                         floor_z_m=args.derive_floor_z, seed=args.derive_seed)


def _empty_gt():
    from bench.importers.common import Table

    return Table.empty(7)


def _attach_motive(src, csv: str, args, mapping: dict, align: Any) -> None:
    """Replace the source's ground truth by a Motive take; clock from --mocap-t0-ns."""
    from dataclasses import replace

    from bench.importers.optitrack import read_motive_csv

    t0 = args.mocap_t0_ns if args.mocap_t0_ns is not None else mapping.get("mocap_t0_ns")
    if t0 is None:
        t0 = int(src.frame_t_ns[0])
        src.report.note("Motive take Time 0 aligned with the first camera frame "
                        "(set --mocap-t0-ns, or refine with --estimate-offset mocap)")
    take = read_motive_csv(csv, body=args.mocap_body or mapping.get("mocap_body"),
                           t0_ns=int(t0), R_world_mocap=parse_alignment(align, "yup"),
                           euler_intrinsic=not args.euler_extrinsic, report=src.report)
    src.groundtruth = take.table
    src.calib = replace(src.calib, mocap=replace(src.calib.mocap, model=f"Motive:{take.body}",
                                                 rate_hz=take.rate_hz,
                                                 R_world_mocap=take.R_world_mocap))
    src.meta.setdefault("provenance", {})["mocap_csv"] = str(Path(csv).resolve())
