"""A folder of images plus a trajectory file -> a streaming Source.

The commonest layout of public flight data: ``IMAGES/`` (sorted names, natural order)
and the motion capture as

* ``tum``: TUM text (``t tx ty tz qx qy qz qw``, seconds);
* ``csv``: EuRoC-style CSV (``t_ns, p, q_wxyz[, v]``; an ofbench ``groundtruth.csv``
  too), or an OptiTrack Motive export (detected from its ``Format Version`` header);
* ``mat``: a MATLAB file read through a mapping's ``mocap`` entry (:mod:`.matlab`).

Camera stamps, on the mocap clock: ``stamps_file`` (one per image) or ``rate_hz`` with
frame 0 at ``t0_ns`` (default: the first mocap sample); with a ``mat`` mocap, the
mapping's ``camera.stamps`` (``frame_id``, ``clock_fit``, ...) works too. No IMU and no
range are read: derive them (``--derive``) or the log has no range sensor.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.calib import CameraCalib, LogCalib, MocapSpec
from bench.errors import BenchError, LogError
from bench.importers import stamps as st
from bench.importers.common import ImportReport, Source, Table
from bench.importers.matlab import image_files

MOCAP_FORMATS = ("auto", "tum", "csv", "mat", "motive")


def detect_mocap_format(path: Path) -> str:
    """``tum``, ``csv``, ``motive`` or ``mat`` from the suffix and the first line."""
    if path.suffix.lower() == ".mat":
        return "mat"
    try:
        with open(path, errors="replace") as f:
            first = f.readline()
    except OSError as exc:
        raise LogError(f"{path}: unreadable mocap file ({exc})") from exc
    if first.startswith("Format Version"):
        return "motive"
    return "csv" if path.suffix.lower() == ".csv" or "," in first else "tum"


def read_mocap(path: str | Path, fmt: str, *, mapping: dict | None, base_dir: Path,
               R_world_mocap: np.ndarray, report: ImportReport,
               body: str | None = None) -> tuple[Table, np.ndarray, dict]:
    """``(ground truth table (K, 7|10), R_world_mocap, extra)`` of a trajectory file.

    ``extra`` carries what a ``mat`` source also offers (``camera`` stamps entry and
    the open file's path) for the caller.
    """
    from bench.trajio import read_euroc, read_tum

    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: mocap file not found")
    kind = detect_mocap_format(p) if fmt == "auto" else fmt
    if kind not in MOCAP_FORMATS:
        raise LogError(f"--mocap-format must be one of {', '.join(MOCAP_FORMATS)}, got {fmt!r}")
    if kind == "motive":
        from bench.importers.optitrack import read_motive_csv

        take = read_motive_csv(p, body=body, t0_ns=0, R_world_mocap=R_world_mocap,
                               report=report)
        return take.table, take.R_world_mocap, {}
    if kind == "mat":
        from bench.importers.matlab import MatFile, _mocap

        if not mapping or "mocap" not in mapping:
            raise LogError(f"{p}: a .mat mocap file needs --mapping with a 'mocap' entry")
        mat = MatFile(p)
        try:
            return _mocap(mat, mapping, report), R_world_mocap, {"mat": str(p)}
        finally:
            mat.close()
    try:
        traj = read_tum(p) if kind == "tum" else read_euroc(p)
    except BenchError as exc:
        raise LogError(str(exc)) from exc
    cols = [traj.p_world_m, traj.q_world_body]
    if traj.v_world_mps is not None:
        cols.append(traj.v_world_mps)
    return Table(traj.t_ns, np.hstack(cols)), R_world_mocap, {}


def read_folder(images: str | Path, *, mocap: str | Path, calib: CameraCalib,
                R_world_mocap: np.ndarray, mocap_format: str = "auto",
                rate_hz: float | None = None, stamps_file: str | Path | None = None,
                t0_ns: int | None = None, mapping: dict | None = None,
                base_dir: Path | None = None, mocap_body: str | None = None,
                name: str | None = None) -> Source:
    """An image folder and a trajectory file as a Source (see the module doc).

    Raises:
        LogError: no images, no or two stamp sources, a stamp count that disagrees with
            the images, an unreadable or non-monotonic stamp or mocap file.
    """
    folder = Path(images)
    if not folder.is_dir():
        raise LogError(f"{folder}: image folder not found")
    files = image_files(folder)
    rep = ImportReport()
    base = base_dir or Path.cwd()
    gt, R_wm, extra = read_mocap(mocap, mocap_format, mapping=mapping, base_dir=base,
                                 R_world_mocap=R_world_mocap, report=rep, body=mocap_body)
    if len(gt) < 2:
        raise LogError(f"{mocap}: fewer than 2 mocap poses")
    cam_spec = (mapping or {}).get("camera") if extra.get("mat") else None
    n_sources = sum(x is not None for x in (rate_hz, stamps_file)) + (cam_spec is not None)
    if n_sources != 1:
        raise LogError("folder import needs exactly one camera stamp source: --rate HZ, "
                       "--stamps FILE (or, for a .mat mocap, the mapping's camera.stamps)")
    if stamps_file is not None:
        frame_t = st.read_stamp_file(stamps_file, len(files))
    elif rate_hz is not None:
        if t0_ns is None:
            t0_ns = int(gt.t_ns[0])
            rep.note("camera: frame 0 put at the first mocap sample (set --t0-s, or refine "
                     "with --estimate-offset mocap)")
        frame_t = st.from_rate(len(files), rate_hz, t0_ns)
        rep.note(f"camera: stamps from the nominal rate {rate_hz:g} Hz")
    else:
        from bench.importers.matlab import MatFile, camera_stamps

        mat = MatFile(extra["mat"])
        try:
            frame_t = camera_stamps(mat, cam_spec, mapping, len(files), gt, rep, base,
                                    [f.name for f in files])
        finally:
            mat.close()
        if len(frame_t) != len(files):
            raise LogError(f"{folder}: {len(frame_t)} camera stamps but {len(files)} images")

    def stream():
        import cv2

        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise LogError(f"{f}: corrupt or unreadable image")
            yield img

    rep.note("no IMU and no range sensor in an image folder (derive them with --derive "
             "gyro,accel,range from mocap)")
    rate = 1e9 / float(np.median(np.diff(gt.t_ns)))
    return Source(name=name or folder.resolve().name,
                  calib=LogCalib(camera=calib, mocap=MocapSpec(
                      model="unknown", rate_hz=round(rate, 3), R_world_mocap=R_wm)),
                  frame_t_ns=frame_t, images=stream, imu=Table.empty(6),
                  range_=Table.empty(1), groundtruth=gt, report=rep,
                  meta={"platform": (mapping or {}).get("platform", "unknown"),
                        "provenance": {"importer": "bench.importers.folder",
                                       "images": str(folder.resolve()),
                                       "mocap": str(Path(mocap).resolve())}})
