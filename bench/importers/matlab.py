"""MATLAB ``.mat`` logs (Quanser / Simulink on the QDrone2) -> a streaming Source.

Simulink writes signals in two layouts, both read here:

* **To File** (and ``Array`` with time): a matrix whose first row is time and whose
  other rows are the signals, ``(1 + n, N)``; a ``(N, 1 + n)`` matrix with time in the
  first column is accepted too (``layout: columns``).
* **To Workspace, Structure With Time**: a struct with ``time (N,)`` and
  ``signals.values (N, n)``; or any ``(N, n)`` / ``(n, N)`` array plus a ``time``
  variable named in the mapping.

v7 files are read with ``scipy.io.loadmat``, v7.3 (HDF5) with ``h5py`` (arrays are
transposed back to MATLAB's order). A mapping YAML names the variables (dotted paths
reach into structs); see ``docs/importers.md``. Images come from a folder (sorted file
names) or a video file (OpenCV), one per camera timestamp.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib, LogCalib, MocapSpec
from bench.errors import LogError
from bench.frames import R_FLU_FRD, euler_zyx_to_matrix, matrix_to_quat_wxyz, quat_wxyz_to_matrix
from bench.importers.common import ImportReport, Source, Table

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".pgm", ".bmp", ".tif", ".tiff")
_FRAMES = {"flu": np.eye(3), "frd": R_FLU_FRD}


class MatFile:
    """Variables of a v7 or v7.3 .mat file, fetched by dotted path (``data.imu.time``)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise LogError(f"{self.path}: .mat file not found")
        self._h5 = None
        if _is_hdf5(self.path):  # v7.3; only these need h5py
            try:
                import h5py
            except ImportError as exc:
                raise LogError(f"{self.path}: a MATLAB v7.3 (HDF5) file needs the 'h5py' "
                               "package: pip install 'ofbench[io]'") from exc
            try:
                self._h5 = h5py.File(self.path, "r")
            except OSError as exc:
                raise LogError(f"{self.path}: not a readable MATLAB v7.3 file ({exc})") from exc
            self.version = "7.3"
            return
        import scipy.io

        try:
            self._vars = scipy.io.loadmat(self.path, simplify_cells=True)
        except (ValueError, NotImplementedError, TypeError, OSError,
                scipy.io.matlab.MatReadError) as exc:  # MatReadError: text named .mat
            raise LogError(f"{self.path}: not a readable MATLAB file ({exc})") from exc
        self.version = "7"

    def names(self) -> list[str]:
        keys = self._h5.keys() if self._h5 is not None else self._vars.keys()
        return sorted(k for k in keys if not k.startswith("_") and k != "#refs#")

    def get(self, dotted: str) -> Any:
        """The variable at ``dotted``: a float ndarray (squeezed) or a dict of fields."""
        node: Any = self._h5 if self._h5 is not None else self._vars
        done = []
        for part in dotted.split("."):
            keys = list(node.keys()) if hasattr(node, "keys") else []
            if part not in keys:
                where = ".".join(done) or "the file"
                has = ", ".join(sorted(k for k in keys if not k.startswith(("_", "#")))) \
                    or "nothing"
                raise LogError(f"{self.path}: no variable '{dotted}' ({where} has: {has})")
            node = node[part]
            done.append(part)
        return self._value(node, dotted)

    def _value(self, node: Any, dotted: str) -> Any:
        if isinstance(node, dict):
            return node
        if self._h5 is not None:
            import h5py

            if isinstance(node, h5py.Group):
                return {k: self._value(node[k], f"{dotted}.{k}") for k in node}
            if isinstance(node, h5py.Dataset):
                node = np.asarray(node[()]).T  # HDF5 stores MATLAB's column-major transposed
        try:
            return np.squeeze(np.asarray(node, dtype=float))
        except (TypeError, ValueError) as exc:
            raise LogError(f"{self.path}: variable '{dotted}' is not numeric") from exc

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()


_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _is_hdf5(path: Path) -> bool:
    """v7.3 files are HDF5 with a 512-byte user block (the signature at 0 or 512)."""
    with open(path, "rb") as f:
        head = f.read(520)
    return head[:8] == _HDF5_MAGIC or head[512:520] == _HDF5_MAGIC


def read_signal(mat: MatFile, spec: dict, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(t (N,), values (N, n))`` of a mapping entry ``{var, [time], [layout]}``.

    Without ``var`` the entry lists one variable per quantity (``position: [m.X, m.Y,
    m.Z]``) and ``time`` names the time vector: the values are then ``(N, 0)`` and
    :func:`columns` fetches each listed variable.
    """
    if isinstance(spec, dict) and "var" not in spec and "time" in spec:
        t = np.atleast_1d(np.asarray(mat.get(spec["time"]), float))
        if t.ndim != 1 or t.size == 0:
            raise LogError(f"{mat.path}: {what}.time '{spec['time']}' must be a non-empty "
                           "vector")
        return t, np.zeros((len(t), 0))
    if not isinstance(spec, dict) or "var" not in spec:
        raise LogError(f"mapping: {what} needs 'var: <variable name>' (or 'time: <vector>' "
                       "and one variable per quantity, e.g. position: [mocap.X, mocap.Y, "
                       "mocap.Z])")
    name, value = spec["var"], mat.get(spec["var"])
    if isinstance(value, np.ndarray) and value.size == 0:
        raise LogError(f"{mat.path}: variable '{name}' ({what}) is empty")
    layout = spec.get("layout", "auto")
    if isinstance(value, dict):
        sig = value.get("signals")
        vals = sig.get("values") if isinstance(sig, dict) else value.get("values")
        if "time" not in value or vals is None:
            raise LogError(f"{mat.path}: struct '{name}' has no time and signals.values "
                           f"(fields: {', '.join(value)})")
        t, v = np.atleast_1d(np.asarray(value["time"], float)), np.asarray(vals, float)
    elif "time" in spec:
        t, v = np.atleast_1d(mat.get(spec["time"])), np.asarray(value)
    else:
        arr = np.asarray(value)
        if arr.ndim != 2:
            raise LogError(f"{mat.path}: '{name}' is {arr.shape}; a signal without a 'time' "
                           "entry must be a To File matrix (time in the first row)")
        if layout == "auto":
            layout = "rows" if _increasing(arr[0]) and not (
                arr.shape[0] > arr.shape[1] and _increasing(arr[:, 0])) else "columns"
        if layout not in ("rows", "columns"):
            raise LogError(f"mapping: {what}.layout must be auto, rows or columns")
        t, v = (arr[0], arr[1:].T) if layout == "rows" else (arr[:, 0], arr[:, 1:])
    v = v.reshape(len(v), -1) if v.ndim < 2 else v
    if v.shape[0] != len(t) and v.ndim == 2 and v.shape[1] == len(t):
        v = v.T
    if v.shape[0] != len(t):
        raise LogError(f"{mat.path}: '{name}' has {v.shape[0]} samples but its time has {len(t)}")
    return t, v


def _increasing(x: np.ndarray) -> bool:
    return len(x) > 1 and bool(np.all(np.diff(x) > 0))


def _cols(v: np.ndarray, spec: dict, key: str, n: int, what: str, mat: MatFile) -> np.ndarray:
    idx = spec.get(key)
    if isinstance(idx, list) and len(idx) == n and all(isinstance(i, str) for i in idx):
        return _var_cols(mat, idx, len(v), key, what) * _num(spec, f"{key}_scale", 1.0, what)
    if not isinstance(idx, list) or len(idx) != n or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in idx):
        raise LogError(f"mapping: {what}.{key} must list {n} signal indices (0-based) or {n} "
                       "variable names")
    if "var" not in spec:
        raise LogError(f"mapping: {what}.{key} lists indices but {what} has no 'var' (list "
                       "variable names instead)")
    if max(idx) >= v.shape[1] or min(idx) < 0:
        raise LogError(f"{mat.path}: {what}.{key} {idx} out of range: '{spec['var']}' has "
                       f"{v.shape[1]} signals")
    return v[:, idx] * _num(spec, f"{key}_scale", 1.0, what)


def _var_cols(mat: MatFile, names: list[str], n_samples: int, key: str,
              what: str) -> np.ndarray:
    """``(N, len(names))`` from one vector variable (or struct field) per column."""
    cols = []
    for name in names:
        x = np.atleast_1d(np.asarray(mat.get(name), float))
        if x.ndim != 1 or len(x) != n_samples:
            raise LogError(f"{mat.path}: {what}.{key}: '{name}' has shape {x.shape}; the "
                           f"{what} time has {n_samples} samples")
        cols.append(x)
    return np.stack(cols, axis=1)


def _num(spec: dict, key: str, default: float, what: str, kind: type = float) -> Any:
    """``spec[key]`` as a number of ``kind``, or a one-line error naming the entry."""
    value = spec.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or (
            kind is int and not float(value).is_integer()):
        name = key if what == "mapping" else f"{what}.{key}"
        need = "an integer" if kind is int else "a number"
        raise LogError(f"mapping: {name} must be {need}, got {value!r}")
    return kind(value)


def _to_ns(t: np.ndarray, mapping: dict) -> np.ndarray:
    scale = _num(mapping, "time_scale", 1.0, "mapping")
    return np.round(np.asarray(t, float) * scale * 1e9).astype(np.int64) + \
        np.int64(_num(mapping, "t0_ns", 0, "mapping", int))


def _rotation(value: Any, what: str) -> np.ndarray:
    if isinstance(value, str) and value in _FRAMES:
        return _FRAMES[value]
    R = np.asarray(value, float) if not isinstance(value, str) else np.zeros(0)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or \
            np.linalg.det(R) < 0:
        raise LogError(f"mapping: {what} must be flu, frd or a 3x3 rotation")
    return R


def read_matlab(src: str | Path, mapping: dict, *, calib: CameraCalib,
                R_world_mocap: np.ndarray, base_dir: Path, name: str | None = None,
                gt_override: Table | None = None) -> Source:
    """Read a .mat log as ``mapping`` describes (``camera``, ``imu``, ``range``, ``mocap``).

    Args:
        base_dir: folder relative image paths are resolved against (the mapping's).
        gt_override: ground truth from elsewhere (a Motive CSV); ``mocap`` may be absent.
    """
    rep = ImportReport()
    mat = MatFile(src)
    try:
        cam = mapping.get("camera")
        if not isinstance(cam, dict) or "images" not in cam or not (
                "time" in cam or "stamps" in cam):
            raise LogError("mapping: camera needs 'time' (variable) or 'stamps' (frame_id, "
                           "clock_fit, rate or a file), and 'images' (folder or video)")
        images, n_images = _image_stream(cam["images"], base_dir)
        gt = gt_override if gt_override is not None else _mocap(mat, mapping, rep)
        folder = Path(cam["images"]) if Path(cam["images"]).is_absolute() else \
            base_dir / cam["images"]
        names = [f.name for f in image_files(folder)] if folder.is_dir() else None
        frame_t = camera_stamps(mat, cam, mapping, n_images, gt, rep, base_dir, names)
        if folder.is_dir() and len(frame_t) != n_images:  # fail before streaming images
            raise LogError(f"{Path(src).name}: {len(frame_t)} camera stamps but {n_images} "
                           "images")

        imu = Table.empty(6)
        if "imu" in mapping:
            spec = mapping["imu"]
            t, v = read_signal(mat, spec, "imu")
            R_bi = _rotation(spec.get("frame", "flu"), "imu.frame")
            gyro = _cols(v, spec, "gyro", 3, "imu", mat) @ R_bi.T
            accel = _cols(v, spec, "accel", 3, "imu", mat) @ R_bi.T
            imu = Table(_to_ns(t, mapping), np.hstack([gyro, accel]))
        else:
            rep.note("no imu in the mapping (derive it with --derive gyro,accel from mocap)")

        rng = Table.empty(1)
        if "range" in mapping:
            spec = mapping["range"]
            t, v = read_signal(mat, spec, "range")
            i = _num(spec, "index", 0, "range", int)
            if not 0 <= i < v.shape[1]:
                raise LogError(f"{mat.path}: range.index {i} out of range: '{spec['var']}' has "
                               f"{v.shape[1]} signals")
            r = v[:, i] * _num(spec, "scale", 1.0, "range")
            lo, hi = _num(spec, "min_m", 0.0, "range"), _num(spec, "max_m", np.inf, "range")
            ok = np.isfinite(r) & (r >= lo) & (r <= hi) & (r > 0)
            if not ok.all():
                rep.fix(f"range: dropped {int((~ok).sum())} readings outside [{lo}, {hi}] m")
            rng = Table(_to_ns(t, mapping)[ok], r[ok, None])
        else:
            rep.note("no range in the mapping: range.csv is empty")

    finally:
        mat.close()

    return Source(name=name or Path(src).stem,
                  calib=LogCalib(camera=calib, mocap=MocapSpec(R_world_mocap=R_world_mocap)),
                  frame_t_ns=frame_t, images=images, imu=imu, range_=rng, groundtruth=gt,
                  report=rep, meta={"platform": mapping.get("platform", "qdrone2"),
                                    "provenance": {"importer": "bench.importers.matlab",
                                                   "source": str(Path(src).resolve()),
                                                   "mat_version": mat.version}})


#: What ``mocap.dropouts`` may name: rows a mocap logger writes when it lost the body.
DROPOUTS = ("zero", "repeat")


def _dropouts(spec: dict, raw: np.ndarray, rep: ImportReport | None) -> np.ndarray:
    """Keep-mask over mocap rows for ``mocap.dropouts`` (default none).

    ``zero``: every listed pose value exactly 0 (no body: the logger's fill value);
    ``repeat``: every value equal to the previous row's (a logger sampling faster than
    the mocap holds the last pose: the sample carries no new time, and interpolating
    between real updates beats a staircase when gyro and accel are derived).
    """
    kinds = spec.get("dropouts", [])
    kinds = [kinds] if isinstance(kinds, str) else kinds
    if not isinstance(kinds, list) or any(k not in DROPOUTS for k in kinds):
        raise LogError(f"mapping: mocap.dropouts must list any of {', '.join(DROPOUTS)}, "
                       f"got {spec.get('dropouts')!r}")
    keep = np.ones(len(raw), bool)
    if "zero" in kinds:
        zero = (raw == 0).all(axis=1)
        keep &= ~zero
        if rep is not None and zero.any():
            rep.fix(f"mocap: dropped {int(zero.sum())} all-zero rows (dropouts)")
    if "repeat" in kinds and len(raw) > 1:
        same = np.concatenate([[False], (np.diff(raw, axis=0) == 0).all(axis=1)])
        keep &= ~same
        if rep is not None and same.any():
            rep.fix(f"mocap: dropped {int(same.sum())} rows repeating the previous pose "
                    "(held values, no new measurement)")
    return keep


def _mocap(mat: MatFile, mapping: dict, rep: ImportReport | None = None) -> Table:
    spec = mapping.get("mocap")
    if spec is None:
        raise LogError("mapping: no 'mocap' entry (or give --mocap-csv)")
    t, v = read_signal(mat, spec, "mocap")
    p = _cols(v, spec, "position", 3, "mocap", mat)
    if "quaternion" in spec:
        raw = _cols(v, spec, "quaternion", _n_listed(spec, "quaternion", (4, 3)), "mocap", mat)
    elif "euler" in spec:
        raw = _cols(v, spec, "euler", 3, "mocap", mat)  # roll, pitch, yaw (thesis eq. 3)
    else:
        raise LogError("mapping: mocap needs 'quaternion' (w, x, y, z indices or variables; "
                       "or x, y, z with the scalar implied) or 'euler'")
    keep = _dropouts(spec, np.hstack([p, raw]), rep)
    t, p, raw = t[keep], p[keep], raw[keep]
    if "quaternion" in spec:
        q = quaternion(raw, spec)
    else:
        e = np.deg2rad(raw) if spec.get("degrees", False) else raw
        q = matrix_to_quat_wxyz(np.stack([euler_zyx_to_matrix(*row) for row in e])) \
            if len(e) else np.zeros((0, 4))
    if "attitude_frame" in spec:  # the attitude's reference frame is not the positions'
        R_att = _rotation(spec["attitude_frame"], "mocap.attitude_frame")
        q = matrix_to_quat_wxyz(R_att[None] @ quat_wxyz_to_matrix(q)) if len(q) else q
    cols = [p, q]
    if "velocity" in spec:
        cols.append(_cols(v, spec, "velocity", 3, "mocap", mat)[keep])
    return Table(_to_ns(t, mapping), np.hstack(cols))


def _n_listed(spec: dict, key: str, allowed: tuple[int, ...]) -> int:
    n = len(spec[key]) if isinstance(spec.get(key), list) else -1
    if n not in allowed:
        raise LogError(f"mapping: mocap.{key} must list 4 (w, x, y, z) or 3 (x, y, z, unit "
                       "norm implied) indices or variable names")
    return n


#: Quaternion orders a mapping may declare, per number of listed components.
QUAT_ORDERS = {4: ("wxyz", "xyzw"), 3: ("xyz",)}


def quaternion(q: np.ndarray, spec: dict) -> np.ndarray:
    """``(N, 4)`` unit ``wxyz`` (Hamilton, mocap <- body) from the listed components.

    Mapping keys: ``quaternion_order`` (``wxyz`` default for 4, ``xyzw``; ``xyz`` for 3),
    ``quaternion_w_sign`` (3 components: the sign of the implied scalar, ``positive``
    default or ``negative``), ``quaternion_convention`` (``hamilton`` default; ``jpl``,
    or any quaternion that rotates mocap -> body, is conjugated).
    """
    n = q.shape[1]
    order = spec.get("quaternion_order", QUAT_ORDERS[n][0])
    if order not in QUAT_ORDERS[n]:
        raise LogError(f"mapping: mocap.quaternion_order must be {' or '.join(QUAT_ORDERS[n])} "
                       f"for {n} components, got {order!r}")
    if n == 4:
        q = q if order == "wxyz" else q[:, [3, 0, 1, 2]]
    else:
        sign = spec.get("quaternion_w_sign", "positive")
        if sign not in ("positive", "negative"):
            raise LogError("mapping: mocap.quaternion_w_sign must be positive or negative, "
                           f"got {sign!r}")
        vn2 = np.sum(q * q, axis=1)
        over = np.flatnonzero(vn2 > 1.0 + 1e-6)
        if len(over):
            raise LogError(f"mapping: mocap.quaternion: x, y, z of sample {int(over[0])} have "
                           f"norm {np.sqrt(vn2[over[0]]):.4f} > 1: not the vector part of a "
                           "unit quaternion (scale or columns wrong?)")
        w = np.sqrt(np.clip(1.0 - vn2, 0.0, None)) * (1.0 if sign == "positive" else -1.0)
        q = np.column_stack([w, q])
    conv = spec.get("quaternion_convention", "hamilton")
    if conv not in ("hamilton", "jpl"):
        raise LogError(f"mapping: mocap.quaternion_convention must be hamilton or jpl, got "
                       f"{conv!r}")
    if conv == "jpl":
        q = q * np.array([1.0, -1.0, -1.0, -1.0])
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    return q / np.where(norm > 0, norm, np.nan)


def camera_stamps(mat: MatFile, cam: dict, mapping: dict, n_images: int, gt: Table,
                  rep: ImportReport, base_dir: Path,
                  image_names: list[str] | None = None) -> np.ndarray:
    """``(F,)`` camera stamps (ns) as the mapping's ``camera`` entry says.

    ``time: <variable>`` (default), or ``stamps:`` one of ``frame_id`` (the mocap time at
    which each frame id first appears; ``frame_id:`` is an index into the mocap signals
    or a variable name), ``clock_fit`` (a line fitted to those ids, see
    :mod:`bench.importers.stamps`), ``rate`` (``rate_hz:``, frame 0 at ``t0:`` in the
    mapping's time unit, default the first mocap sample), or a stamp file name.
    ``first_id: names`` takes each frame's id from the number in its image file name
    (``test1800.png`` is id 1800; a gap in the numbering is a dropped frame);
    ``stalls: true`` makes ``clock_fit`` allow a capture loop that stalls
    (:func:`bench.importers.stamps.fit_clock`).
    """
    from bench.importers import stamps as st

    how = cam.get("stamps", "time")
    if how == "time":
        t_cam = np.asarray(mat.get(cam["time"]), float)
        if t_cam.ndim == 2:  # a To File matrix: time is its first row
            t_cam = t_cam[0]
        return _to_ns(np.atleast_1d(t_cam), mapping)
    if how == "rate":
        rate = _num(cam, "rate_hz", float("nan"), "camera")
        if "t0" in cam:
            t0 = int(_to_ns(np.array([_num(cam, "t0", 0.0, "camera")]), mapping)[0])
        else:
            t0 = int(gt.t_ns[0])
            rep.note("camera: frame 0 put at the first mocap sample (set camera.t0, or "
                     "refine with --estimate-offset mocap)")
        rep.note(f"camera: stamps from the nominal rate {rate:g} Hz")
        return st.from_rate(n_images, rate, t0)
    if how in ("frame_id", "clock_fit"):
        ids, t_ids = _frame_ids(mat, cam, mapping)
        first, image_ids = cam.get("first_id"), None
        if first == "names":
            if image_names is None:
                raise LogError("mapping: camera.first_id: names needs an image folder")
            first, image_ids = None, st.ids_from_names(image_names)
            rep.note(f"camera: frame ids from the image file names ({image_ids[0]}-"
                     f"{image_ids[-1]}, {int((np.diff(image_ids) - 1).sum())} missing)")
        elif first is not None:
            first = _num(cam, "first_id", 0, "camera", int)
        stalls = cam.get("stalls", False)
        if not isinstance(stalls, bool):
            raise LogError(f"mapping: camera.stalls must be true or false, got {stalls!r}")
        if how == "frame_id":
            return st.from_frame_ids(ids, t_ids, n_images, rep, first_id=first,
                                     image_ids=image_ids)
        t, _ = st.fit_clock(ids, t_ids, n_images, rep, first_id=first, image_ids=image_ids,
                            stalls=stalls)
        return t
    if isinstance(how, str) and how:
        path = Path(how) if Path(how).is_absolute() else base_dir / how
        t = st.read_stamp_file(path, n_images, time_scale=mapping.get("time_scale"))
        return t + np.int64(_num(mapping, "t0_ns", 0, "mapping", int))
    raise LogError(f"mapping: camera.stamps must be time, frame_id, clock_fit, rate or a "
                   f"file name, got {how!r}")


def _frame_ids(mat: MatFile, cam: dict, mapping: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(ids (N,), t_ns (N,))``: the frame-id column of the mocap stream and its times."""
    spec = mapping.get("mocap")
    col = cam.get("frame_id")
    if not isinstance(spec, dict):
        raise LogError("mapping: camera.stamps frame_id/clock_fit reads the mocap stream: "
                       "the mapping needs a 'mocap' entry")
    t, v = read_signal(mat, spec, "mocap")
    if isinstance(col, str):
        ids = _var_cols(mat, [col], len(t), "frame_id", "camera")[:, 0]
    elif isinstance(col, int) and not isinstance(col, bool):
        if not 0 <= col < v.shape[1]:
            raise LogError(f"{mat.path}: camera.frame_id {col} out of range: the mocap signal "
                           f"has {v.shape[1]} columns")
        ids = v[:, col]
    else:
        raise LogError("mapping: camera.frame_id must be an index into the mocap signals or "
                       "a variable name")
    return ids, _to_ns(t, mapping)


def _image_stream(images: str, base_dir: Path):
    """``(a function returning a fresh image iterator, number of images)``."""
    path = Path(images)
    path = path if path.is_absolute() else base_dir / path
    if path.is_dir():
        files = image_files(path)

        def from_folder() -> Iterator[np.ndarray]:
            for f in files:
                img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
                if img is None:
                    raise LogError(f"{f}: corrupt or unreadable image")
                yield img

        return from_folder, len(files)
    if not path.is_file():
        raise LogError(f"{path}: image folder or video not found")
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    cap.release()

    def from_video() -> Iterator[np.ndarray]:
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise LogError(f"{path}: OpenCV cannot open the video")
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    return
                yield img
        finally:
            cap.release()

    return from_video, n


def image_files(folder: Path) -> list[Path]:
    """The image files of ``folder`` in sorted-name order (natural order for numbers)."""
    import re

    files = [f for f in folder.iterdir() if f.suffix.lower() in IMAGE_EXTS]
    if not files:
        raise LogError(f"{folder}: no image files ({', '.join(IMAGE_EXTS)})")

    def key(f: Path) -> list:
        return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", f.name)]

    return sorted(files, key=key)
