"""Trajectory files: TUM text and EuRoC ground-truth CSV (read and write).

* **TUM** (``.txt``, ``.tum``): one pose per line, ``timestamp tx ty tz qx qy qz qw``,
  space separated, timestamp in seconds, ``#`` comments. Quaternion scalar **last**.
* **EuRoC** (``.csv``): ``#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z[,v_x,v_y,v_z,...]``,
  comma separated, timestamp in integer nanoseconds, quaternion scalar **first**; the
  columns after velocity (EuRoC's biases) are ignored.
* An ofbench log folder reads as the log's ground truth, in the world frame (the
  mocap alignment of its ``calib.json`` applied) or, with ``frame="mocap"``, as stored.
  A file is always read as stored, wherever it lies: a log's ``groundtruth.csv`` given
  as a file is in the mocap frame.

Timestamps are parsed from their text into int64 nanoseconds without going through a
float, so epoch times keep full resolution.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from bench.errors import BenchError
from bench.trajectory import Trajectory

FORMATS = ("auto", "tum", "euroc")
GT_FRAMES = ("world", "mocap")
EUROC_HEADER = ("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],"
                "q_RS_y [],q_RS_z []")
EUROC_VEL_HEADER = ",v_RS_R_x [m s^-1],v_RS_R_y [m s^-1],v_RS_R_z [m s^-1]"
_NUM = re.compile(r"^[+-]?\d+(\.\d*)?([eE][+-]?\d+)?$")


def _seconds_to_ns(text: str, where: str) -> int:
    """``"1403636579.763555584"`` -> ``1403636579763555584`` exactly."""
    if not _NUM.match(text):
        raise BenchError(f"{where}: timestamp {text!r} is not a number")
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    whole, _, frac = text.partition(".")
    sign = -1 if whole.startswith("-") else 1
    frac = (frac + "000000000")[:9]
    return sign * (abs(int(whole or "0")) * 1_000_000_000 + int(frac))


def _finish(path: Path, t_ns: list[int], vals: np.ndarray, q_cols: slice, scalar_first: bool,
            v_cols: slice | None) -> Trajectory:
    t = np.asarray(t_ns, dtype=np.int64)
    if len(t) == 0:
        raise BenchError(f"{path}: no poses")
    if not np.all(np.isfinite(vals)):
        row = int(np.argwhere(~np.isfinite(vals))[0, 0])
        raise BenchError(f"{path}: NaN or infinite value in pose {row + 1}")
    d = np.diff(t)
    if (d <= 0).any():
        i = int(np.argmax(d <= 0))
        raise BenchError(f"{path}: timestamps not strictly increasing at pose {i + 2}")
    q = vals[:, q_cols]
    q = q if scalar_first else q[:, [3, 0, 1, 2]]
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1.0) > 1e-2):
        i = int(np.argmax(np.abs(norm - 1.0)))
        raise BenchError(f"{path}: quaternion of pose {i + 1} has norm {norm[i]:.4f}, not 1 "
                         "(is the column order right?)")
    v = vals[:, v_cols] if v_cols is not None else None
    return Trajectory(t, vals[:, 0:3].copy(), q / norm[:, None], v)


def read_tum(path: str | os.PathLike) -> Trajectory:
    """A TUM trajectory file (see module doc)."""
    path = Path(path)
    t_ns, rows = [], []
    for lineno, line in enumerate(_lines(path), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise BenchError(f"{path}:{lineno}: expected 8 fields 'timestamp tx ty tz qx qy "
                             f"qz qw', got {len(parts)}")
        t_ns.append(_seconds_to_ns(parts[0], f"{path}:{lineno}"))
        try:
            rows.append([float(x) for x in parts[1:]])
        except ValueError as exc:
            raise BenchError(f"{path}:{lineno}: non-numeric field ({exc})") from exc
    vals = np.asarray(rows, dtype=float).reshape(-1, 7)
    return _finish(path, t_ns, vals, slice(3, 7), False, None)


def read_euroc(path: str | os.PathLike) -> Trajectory:
    """A EuRoC-style CSV trajectory (see module doc)."""
    path = Path(path)
    t_ns, rows, width = [], [], None
    for lineno, line in enumerate(_lines(path), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [x.strip() for x in s.split(",")]
        if not _NUM.match(parts[0]):
            if not t_ns:  # a header without '#'
                continue
            raise BenchError(f"{path}:{lineno}: timestamp {parts[0]!r} is not a number")
        if len(parts) < 8:
            raise BenchError(f"{path}:{lineno}: expected at least 8 comma-separated fields "
                             f"'timestamp,px,py,pz,qw,qx,qy,qz', got {len(parts)}")
        width = len(parts) if width is None else width
        if len(parts) != width:
            raise BenchError(f"{path}:{lineno}: {len(parts)} fields, earlier rows have {width}")
        ts = parts[0]
        t_ns.append(_seconds_to_ns(ts, f"{path}:{lineno}") if "." in ts else int(ts))
        try:
            rows.append([float(x) for x in parts[1:11]])
        except ValueError as exc:
            raise BenchError(f"{path}:{lineno}: non-numeric field ({exc})") from exc
    vals = np.asarray(rows, dtype=float)
    vals = vals.reshape(len(rows), -1) if rows else np.zeros((0, 7))
    v_cols = slice(7, 10) if vals.shape[1] >= 10 else None
    return _finish(path, t_ns, vals, slice(3, 7), True, v_cols)


def _lines(path: Path) -> list[str]:
    if not path.is_file():
        raise BenchError(f"{path}: no such trajectory file")
    try:
        return path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BenchError(f"{path}: unreadable ({exc})") from exc


def _ofbench_log(path: Path) -> Path | None:
    if path.is_dir() and (path / "meta.json").is_file():
        return path
    return None


def is_log_groundtruth_file(path: str | os.PathLike) -> bool:
    """True for the ``groundtruth.csv`` of a log folder (stored in the mocap frame)."""
    p = Path(path)
    return p.is_file() and p.name == "groundtruth.csv" and (p.parent / "meta.json").is_file()


def detect_format(path: str | os.PathLike) -> str:
    """``"log"``, ``"euroc"`` or ``"tum"`` from the path and the first data line."""
    p = Path(path)
    if _ofbench_log(p) is not None:
        return "log"
    if p.is_dir():
        raise BenchError(f"{p}: a folder, but not an ofbench log (no meta.json)")
    for line in _lines(p):
        s = line.strip()
        if s and not s.startswith("#"):
            return "euroc" if "," in s else "tum"
    raise BenchError(f"{p}: no poses")


def read_trajectory(path: str | os.PathLike, fmt: str = "auto", *,
                    frame: str = "world") -> Trajectory:
    """Read TUM, EuRoC or an ofbench log's ground truth (``fmt``: auto, tum, euroc).

    ``frame`` matters for a log folder only: ``world`` applies its mocap alignment,
    ``mocap`` gives ``groundtruth.csv`` as stored. Files are read as stored.
    """
    if fmt not in FORMATS:
        raise BenchError(f"unknown trajectory format {fmt!r} ({', '.join(FORMATS)})")
    if frame not in GT_FRAMES:
        raise BenchError(f"unknown frame {frame!r} ({', '.join(GT_FRAMES)})")
    p = Path(path)
    kind = detect_format(p) if fmt == "auto" else fmt
    if kind == "log":
        from bench.logio import open_log

        log = open_log(p)
        return log.groundtruth if frame == "world" else read_euroc(p / "groundtruth.csv")
    return read_euroc(p) if kind == "euroc" else read_tum(p)


def describe_source(path: str | os.PathLike, frame: str) -> str:
    """One line saying in which frame a trajectory source is taken, and how."""
    p = Path(path)
    if _ofbench_log(p) is not None:
        if frame == "mocap":
            return f"{p}: ofbench log, groundtruth.csv as stored (mocap frame)"
        import json

        try:
            mc = json.loads((p / "calib.json").read_text()).get("mocap", {})
        except (OSError, ValueError):
            mc = {}
        R = np.asarray(mc.get("R_world_mocap", np.eye(3)), float)
        t = np.asarray(mc.get("t_world_mocap_m", np.zeros(3)), float)
        angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        return (f"{p}: ofbench log in the world frame (calib.json's mocap alignment applied: "
                f"R_world_mocap rotates {angle:.1f} deg, t_world_mocap_m "
                f"[{t[0]:.3g}, {t[1]:.3g}, {t[2]:.3g}])")
    text = f"{p}: as stored, taken to be in the {frame} frame"
    if is_log_groundtruth_file(p) and frame == "world":
        text += (" (note: a log's groundtruth.csv is stored in the mocap frame; give the log "
                 "folder to map it to world)")
    return text


def _ns_text(t: int) -> str:
    sign = "-" if t < 0 else ""
    t = abs(int(t))
    return f"{sign}{t // 1_000_000_000}.{t % 1_000_000_000:09d}"


def write_tum(path: str | os.PathLike, traj: Trajectory) -> Path:
    """Write ``traj`` as TUM text (seconds with 9 decimals, quaternion xyzw)."""
    path = Path(path)
    q = traj.q_world_body[:, [1, 2, 3, 0]]
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [f"{_ns_text(t)} " + " ".join(f"{x:.9g}" for x in (*p, *qq))
              for t, p, qq in zip(traj.t_ns.tolist(), traj.p_world_m, q, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_euroc(path: str | os.PathLike, traj: Trajectory) -> Path:
    """Write ``traj`` as EuRoC CSV (ns timestamps, quaternion wxyz, velocity if present)."""
    path = Path(path)
    cols = [traj.p_world_m, traj.q_world_body]
    header = EUROC_HEADER
    if traj.v_world_mps is not None:
        cols.append(traj.v_world_mps)
        header += EUROC_VEL_HEADER
    vals = np.hstack(cols)
    lines = [header] + [f"{t}," + ",".join(f"{x:.9g}" for x in row)
                        for t, row in zip(traj.t_ns.tolist(), vals, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path
