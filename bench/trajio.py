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
* **KITTI** (odometry poses): 12 numbers a line, ``[R | t]`` row-major, no stamps (a
  times file or a rate gives them).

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

FORMATS = ("auto", "tum", "euroc", "kitti")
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
        t_s = float(text)
        if not np.isfinite(t_s) or abs(t_s) > 9.2e9:  # int64 ns hold +-292 years
            raise BenchError(f"{where}: timestamp {text} is not finite or does not fit in "
                             "int64 ns")
        return int(round(t_s * 1e9))
    whole, _, frac = text.partition(".")
    sign = -1 if whole.startswith("-") else 1
    frac = (frac + "000000000")[:9]
    return sign * (abs(int(whole or "0")) * 1_000_000_000 + int(frac))


def _finish(path: Path, t_ns: list[int], vals: np.ndarray, q_cols: slice, scalar_first: bool,
            v_cols: slice | None, *, linenos: list[int] | None = None, dedup: str | None = None,
            notes: list[str] | None = None) -> Trajectory:
    t = np.asarray(t_ns, dtype=np.int64)
    if len(t) == 0:
        raise BenchError(f"{path}: no poses")
    if not np.all(np.isfinite(vals)):
        row = int(np.argwhere(~np.isfinite(vals))[0, 0])
        raise BenchError(f"{path}{_at(linenos, row)}: NaN or infinite value in pose {row + 1}")
    q = vals[:, q_cols]
    q = q if scalar_first else q[:, [3, 0, 1, 2]]
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1.0) > 1e-2):
        i = int(np.argmax(np.abs(norm - 1.0)))
        raise BenchError(f"{path}{_at(linenos, i)}: quaternion of pose {i + 1} has norm "
                         f"{norm[i]:.4f}, not 1 (is the column order right?)")
    p = vals[:, 0:3].copy()
    q = q / norm[:, None]
    v = vals[:, v_cols].copy() if v_cols is not None else None
    d = np.diff(t)
    if (d <= 0).any():
        if dedup is None:
            i = int(np.argmax(d <= 0))
            kind = "repeats" if d[i] == 0 else "goes back from"
            raise BenchError(f"{path}{_at(linenos, i + 1)}: timestamps not strictly increasing "
                             f"at pose {i + 2} (its stamp {kind} the previous one; "
                             "--dedup first|last|mean merges equal stamps)")
        t, p, q, v = _dedup(t, p, q, v, dedup, str(path), notes)
    return Trajectory(t, p, q, v)


def _at(linenos: list[int] | None, row: int) -> str:
    return f":{linenos[row]}" if linenos is not None and row < len(linenos) else ""


DEDUP = ("first", "last", "mean")


def _dedup(t: np.ndarray, p: np.ndarray, q: np.ndarray, v: np.ndarray | None, how: str,
           what: str, notes: list[str] | None):
    """Sort by time (stable) and merge poses with equal stamps: keep the first, the last
    or their mean (positions averaged; quaternions sign-aligned, averaged, normalised)."""
    if how not in DEDUP:
        raise BenchError(f"--dedup must be one of {', '.join(DEDUP)}, got {how!r}")
    n_back = int((np.diff(t) < 0).sum())
    order = np.argsort(t, kind="stable")
    t, p, q = t[order], p[order], q[order]
    v = None if v is None else v[order]
    start = np.concatenate([[True], np.diff(t) != 0])
    group = np.cumsum(start) - 1
    n_groups = int(group[-1]) + 1
    if how in ("first", "last"):
        idx = np.flatnonzero(start) if how == "first" else np.append(
            np.flatnonzero(start)[1:] - 1, len(t) - 1)
        t2, p2, q2 = t[idx], p[idx], q[idx]
        v2 = None if v is None else v[idx]
    else:
        t2 = t[start]
        cnt = np.bincount(group, minlength=n_groups)[:, None].astype(float)

        def mean(x: np.ndarray) -> np.ndarray:
            return np.stack([np.bincount(group, x[:, k], n_groups) for k in
                             range(x.shape[1])], axis=1) / cnt

        ref = q[start][group]
        qs = np.where((np.sum(q * ref, axis=1) < 0)[:, None], -q, q)
        q2 = mean(qs)
        q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
        p2 = mean(p)
        v2 = None if v is None else mean(v)
    msg = (f"{what}: --dedup {how}: merged {len(t) - n_groups} poses with a repeated stamp"
           + (f", sorted {n_back} stamps that went back" if n_back else "")
           + f" ({n_groups} of {len(t)} poses kept)")
    if notes is not None:
        notes.append(msg)
    return t2, p2, q2, v2


def read_tum(path: str | os.PathLike, *, dedup: str | None = None,
             notes: list[str] | None = None) -> Trajectory:
    """A TUM trajectory file (see module doc).

    Args:
        dedup: None (default): a repeated or decreasing stamp is an error naming its line;
            ``first``, ``last`` or ``mean``: sort and merge poses with equal stamps.
        notes: receives one line saying what ``dedup`` merged.
    """
    path = Path(path)
    t_ns, rows, linenos = [], [], []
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
        linenos.append(lineno)
    vals = np.asarray(rows, dtype=float).reshape(-1, 7)
    return _finish(path, t_ns, vals, slice(3, 7), False, None, linenos=linenos, dedup=dedup,
                   notes=notes)


def read_euroc(path: str | os.PathLike, *, dedup: str | None = None,
               notes: list[str] | None = None) -> Trajectory:
    """A EuRoC-style CSV trajectory (see module doc; ``dedup``, ``notes``: :func:`read_tum`)."""
    path = Path(path)
    t_ns, rows, width, linenos = [], [], None, []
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
        linenos.append(lineno)
    vals = np.asarray(rows, dtype=float)
    vals = vals.reshape(len(rows), -1) if rows else np.zeros((0, 7))
    v_cols = slice(7, 10) if vals.shape[1] >= 10 else None
    return _finish(path, t_ns, vals, slice(3, 7), True, v_cols, linenos=linenos, dedup=dedup,
                   notes=notes)


def read_kitti(path: str | os.PathLike, *, times: str | os.PathLike | None = None,
               rate_hz: float | None = None) -> Trajectory:
    """A KITTI odometry pose file: 12 numbers a line, the 3x4 ``[R | t]`` row-major.

    KITTI files carry no stamps: ``times`` names a file of one time in seconds per line
    (KITTI's ``times.txt``), or ``rate_hz`` gives pose ``k`` the time ``k / rate_hz``.
    """
    from bench.frames import matrix_to_quat_wxyz

    path = Path(path)
    rows, linenos = [], []
    for lineno, line in enumerate(_lines(path), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 12:
            raise BenchError(f"{path}:{lineno}: expected 12 numbers (a 3x4 [R|t] row-major), "
                             f"got {len(parts)}")
        try:
            rows.append([float(x) for x in parts])
        except ValueError as exc:
            raise BenchError(f"{path}:{lineno}: non-numeric field ({exc})") from exc
        linenos.append(lineno)
    if not rows:
        raise BenchError(f"{path}: no poses")
    T = np.asarray(rows, float).reshape(-1, 3, 4)
    if not np.all(np.isfinite(T)):
        row = int(np.argwhere(~np.isfinite(T.reshape(len(T), -1)))[0, 0])
        raise BenchError(f"{path}:{linenos[row]}: NaN or infinite value")
    R = T[:, :, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    if (err > 1e-3).any() or (np.linalg.det(R) < 0).any():
        i = int(np.argmax((err > 1e-3) | (np.linalg.det(R) < 0)))
        raise BenchError(f"{path}:{linenos[i]}: the 3x3 part is not a rotation")
    if (times is None) == (rate_hz is None):
        raise BenchError(f"{path}: a KITTI pose file has no stamps: give a times file "
                         "(--est-times/--gt-times) or --rate HZ, one of the two")
    if times is not None:
        tp = Path(times)
        stamps = [(_seconds_to_ns(x.strip(), f"{tp}:{i}"), i) for i, x in
                  enumerate(_lines(tp), start=1) if x.strip() and not x.startswith("#")]
        if len(stamps) != len(T):
            raise BenchError(f"{tp}: {len(stamps)} times for {len(T)} poses in {path}")
        t = np.asarray([s for s, _ in stamps], np.int64)
        d = np.diff(t)
        if (d <= 0).any():
            i = int(np.argmax(d <= 0)) + 1
            raise BenchError(f"{tp}:{stamps[i][1]}: times not strictly increasing")
    else:
        if not (rate_hz > 0 and np.isfinite(rate_hz)):
            raise BenchError(f"--rate must be a positive number of Hz, got {rate_hz}")
        t = np.round(np.arange(len(T)) * (1e9 / rate_hz)).astype(np.int64)
    return Trajectory(t, T[:, :, 3].copy(), matrix_to_quat_wxyz(R))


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
    """``"log"``, ``"euroc"``, ``"kitti"`` or ``"tum"`` from the path and the first data line."""
    p = Path(path)
    if _ofbench_log(p) is not None:
        return "log"
    if p.is_dir():
        raise BenchError(f"{p}: a folder, but not an ofbench log (no meta.json)")
    for line in _lines(p):
        s = line.strip()
        if s and not s.startswith("#"):
            if "," in s:
                return "euroc"
            return "kitti" if len(s.split()) == 12 else "tum"
    raise BenchError(f"{p}: no poses")


def read_trajectory(path: str | os.PathLike, fmt: str = "auto", *,
                    frame: str = "world", dedup: str | None = None,
                    notes: list[str] | None = None, times: str | os.PathLike | None = None,
                    rate_hz: float | None = None) -> Trajectory:
    """Read TUM, EuRoC, KITTI or an ofbench log's ground truth (``fmt``: :data:`FORMATS`).

    ``frame`` matters for a log folder only: ``world`` applies its mocap alignment,
    ``mocap`` gives ``groundtruth.csv`` as stored. Files are read as stored.
    ``dedup``/``notes``: :func:`read_tum`; ``times``/``rate_hz``: :func:`read_kitti`.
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
    if kind == "kitti":
        return read_kitti(p, times=times, rate_hz=rate_hz)
    read = read_euroc if kind == "euroc" else read_tum
    return read(p, dedup=dedup, notes=notes)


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
