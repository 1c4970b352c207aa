"""The on-disk log format (version 1): writer, streaming reader and validation.

One flight is one folder::

    meta.json         format, version, platform, rates, trajectory, speed, lighting, ...
    calib.json        camera calibration, IMU / range / mocap specs (bench.calib.LogCalib)
    frames.csv        t_ns,file                       one row per camera frame
    frames/*.png      8-bit grayscale PNG, width x height of calib.json
    imu.csv           t_ns,gyro_x_radps,gyro_y_radps,gyro_z_radps,
                      accel_x_mps2,accel_y_mps2,accel_z_mps2          body frame
    range.csv         t_ns,range_m                    valid readings only (dropouts omitted)
    groundtruth.csv   t_ns,p_x_m,p_y_m,p_z_m,q_w,q_x,q_y,q_z[,v_x_mps,v_y_mps,v_z_mps]
                      pose of the body in the mocap frame M; calib.json's mocap entry
                      maps M to the world W
    truth.npz         optional, generated logs only: noise-free geometry for exact
                      flow labels (camera poses at the frame times, camera model, scene
                      boxes); read by :mod:`bench.exactflow`, never validated here

All timestamps are int64 ns on one clock, strictly increasing per file. Opening a log
validates everything except pixel data (PNG headers are checked: size and 8-bit gray);
frames are decoded one at a time while streaming.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.signal import savgol_filter

from bench.calib import LogCalib
from bench.errors import LogError
from bench.estimator import Frame, ImuBatch
from bench.frames import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from bench.names import UnsafeNameError, safe_component
from bench.trajectory import Trajectory

FORMAT_NAME = "ofbench-log"
FORMAT_VERSION = 1

IMU_COLUMNS = ("t_ns", "gyro_x_radps", "gyro_y_radps", "gyro_z_radps",
               "accel_x_mps2", "accel_y_mps2", "accel_z_mps2")
RANGE_COLUMNS = ("t_ns", "range_m")
GT_COLUMNS = ("t_ns", "p_x_m", "p_y_m", "p_z_m", "q_w", "q_x", "q_y", "q_z")
GT_VEL_COLUMNS = ("v_x_mps", "v_y_mps", "v_z_mps")
FRAME_COLUMNS = ("t_ns", "file")
#: Optional noise-free truth of a generated log (see :func:`write_truth`).
TRUTH_FILE = "truth.npz"

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: PNG colour types (IHDR byte 25), for messages that say what a frame is.
_PNG_COLOUR = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale+alpha", 6: "RGBA"}
#: A velocity needs a pair of frames.
MIN_FRAMES = 2
#: Beyond any IMU's range (consumer and tactical parts read up to ~70 rad/s and ~2000
#: m/s^2): a value past these is a unit or parsing error, not motion.
MAX_GYRO_RADPS = 1.0e3
MAX_ACCEL_MPS2 = 1.0e4
#: The IMU must reach this close to the first and last frame (the larger of the two):
#: an IMU that stops early leaves the filter to coast on nothing, silently.
IMU_COVER_S = 0.1
IMU_COVER_FRAMES = 2
_INT64 = np.iinfo(np.int64)
_INT_TEXT = re.compile(r"-?\d+")


def _int64(text: str, what: str) -> int:
    """An int64 timestamp from its text, or a LogError (epoch ns fit; 1e20 does not)."""
    if not _INT_TEXT.fullmatch(text.strip()):  # int() would take "1_000" too
        raise LogError(f"{what}: timestamp {text!r} is not an integer (ns)")
    t = int(text)
    if not _INT64.min <= t <= _INT64.max:
        raise LogError(f"{what}: timestamp {text} does not fit in int64 ns")
    return t


# --------------------------------------------------------------------------- writing
class LogWriter:
    """Writes one log folder. Frames are streamed; the rest is written by :meth:`close`.

    Use as a context manager; files appear under a temporary name and are moved into
    place at the end, so an interrupted write never leaves a log that looks complete.
    """

    def __init__(self, path: str | os.PathLike, *, calib: LogCalib,
                 meta: Mapping[str, Any]) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".partial")
        if self.tmp.exists():
            _rmtree(self.tmp)
        (self.tmp / "frames").mkdir(parents=True)
        self.calib = calib
        self.meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **dict(meta)}
        self._frames: list[tuple[int, str]] = []

    def add_frame(self, t_ns: int, image: np.ndarray) -> None:
        """Append one ``(H, W)`` uint8 frame."""
        cam = self.calib.camera
        if image.dtype != np.uint8 or image.shape != (cam.height, cam.width):
            raise LogError(f"frame at t_ns={t_ns}: expected uint8 {(cam.height, cam.width)}, "
                           f"got {image.dtype} {image.shape}")
        name = f"{len(self._frames):06d}.png"
        if not cv2.imwrite(str(self.tmp / "frames" / name), image,
                           [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise LogError(f"could not write {self.tmp / 'frames' / name}")
        self._frames.append((int(t_ns), name))

    def close(self, *, imu: tuple[np.ndarray, np.ndarray], range_: tuple[np.ndarray, np.ndarray],
              groundtruth: tuple[np.ndarray, np.ndarray],
              truth: Mapping[str, np.ndarray] | None = None) -> Path:
        """Write the sensor tables and move the log into place.

        Each table is ``(t_ns int64 (N,), values (N, C))``, timestamps kept as integers
        (epoch nanoseconds do not survive a float64 round trip).

        Args:
            imu: values ``(N, 6)``: gyro rad/s then accel m/s^2, body frame.
            range_: values ``(M, 1)`` or ``(M,)``: range in metres.
            groundtruth: values ``(K, 7)`` (p, q_wxyz) or ``(K, 10)`` (+ v), mocap frame.
            truth: optional arrays written to ``truth.npz`` (:func:`write_truth`).
        """
        _write_table(self.tmp / "frames.csv", FRAME_COLUMNS,
                     [f"{t},{f}" for t, f in self._frames])
        _write_numeric(self.tmp / "imu.csv", IMU_COLUMNS, *imu, "%.9g")
        _write_numeric(self.tmp / "range.csv", RANGE_COLUMNS, *range_, "%.6f")
        gt_cols = GT_COLUMNS + (GT_VEL_COLUMNS if np.shape(groundtruth[1])[1] == 10 else ())
        _write_numeric(self.tmp / "groundtruth.csv", gt_cols, *groundtruth, "%.9g")
        _write_json(self.tmp / "calib.json", self.calib.to_dict())
        _write_json(self.tmp / "meta.json", self.meta)
        if truth is not None:
            write_truth(self.tmp / TRUTH_FILE, truth)
        if self.path.exists() or self.path.is_symlink():
            _remove_old_log(self.path)
        os.replace(self.tmp, self.path)
        return self.path

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self.tmp.exists():
            _rmtree(self.tmp)


def write_truth(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` as an ``.npz`` that ``np.load`` reads, byte-identical per content.

    ``np.savez`` stamps the current time into the zip entries; here every entry gets a
    fixed date, so the same log generated twice gives the same bytes.
    """
    import io
    import zipfile

    tmp = Path(str(path) + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue(), compresslevel=1)
    os.replace(tmp, path)


def read_truth(folder: str | os.PathLike) -> dict[str, np.ndarray] | None:
    """The arrays of a log folder's optional ``truth.npz``, or None when it has none."""
    p = Path(folder) / TRUTH_FILE
    if not p.is_file():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise LogError(f"{p}: unreadable truth file ({exc})") from exc


def _rmtree(path: Path) -> None:
    import shutil

    shutil.rmtree(path)


def _remove_old_log(path: Path) -> None:
    """Delete the log folder that a new one replaces, and nothing else: a file, a link or
    a folder that is not an ofbench log (no ``meta.json`` of this format) is refused, so a
    mistyped destination or a hostile log name never wipes a user's folder. An empty
    folder (made beforehand for the destination) is simply replaced."""
    if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
        path.rmdir()
        return
    try:
        meta = json.loads((path / "meta.json").read_text())
        ours = (not path.is_symlink() and path.is_dir() and isinstance(meta, dict)
                and meta.get("format") == FORMAT_NAME)
    except (OSError, ValueError):
        ours = False
    if not ours:
        raise LogError(f"{path}: exists and is not an ofbench log folder; not replaced "
                       "(remove it yourself or choose another destination)")
    _rmtree(path)


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def _write_table(path: Path, columns: tuple[str, ...], rows: list[str]) -> None:
    with open(path, "w", newline="\n") as f:
        f.write(",".join(columns) + "\n")
        f.writelines(r + "\n" for r in rows)


def _write_numeric(path: Path, columns: tuple[str, ...], t_ns: np.ndarray, values: np.ndarray,
                   fmt: str) -> None:
    t_ns = np.asarray(t_ns, dtype=np.int64)
    values = np.asarray(values, dtype=float).reshape(len(t_ns), len(columns) - 1)
    row_fmt = ",".join(["%d"] + [fmt] * values.shape[1])
    rows = [row_fmt % (t, *v) for t, v in zip(t_ns.tolist(), values.tolist(), strict=True)]
    _write_table(path, columns, rows)


# --------------------------------------------------------------------------- reading
def _read_numeric(path: Path, columns: tuple[str, ...], *, optional: tuple[str, ...] = (),
                  allow_empty: bool = False) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(t_ns int64 (N,), values float (N, C), column names)`` with validation."""
    if not path.is_file():
        raise LogError(f"{path}: missing file")
    try:
        with open(path) as f:
            header = f.readline().strip().split(",")
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{path}: unreadable ({exc})") from exc
    if tuple(header[: len(columns)]) != columns or (
        len(header) > len(columns) and tuple(header[len(columns):]) != optional
    ):
        raise LogError(f"{path}: header {','.join(header)!r} != {','.join(columns)!r}")
    import pandas as pd

    # Timestamps first, as text: a bad one is named as such, not as a "non-numeric value".
    try:
        t_col = pd.read_csv(path, usecols=[0], dtype=str).iloc[:, 0].str.strip()
    except pd.errors.EmptyDataError:
        t_col = pd.Series([], dtype=str)
    except (ValueError, pd.errors.ParserError) as exc:  # e.g. a stray field separator
        raise LogError(f"{path}: malformed row ({str(exc).splitlines()[0]})") from exc
    if t_col.isna().any() or not t_col.str.fullmatch(r"-?\d+").all():
        row = int(np.argmax(~t_col.fillna("x").str.fullmatch(r"-?\d+")))
        raise LogError(f"{path}: timestamp {t_col.iloc[row]!r} in data row {row + 1} is not an "
                       "integer (ns)")
    t_ns = np.array([_int64(t, f"{path}: data row {i + 1}") for i, t in enumerate(t_col)]
                    if t_col.str.len().max() >= 19 else t_col.astype(np.int64).to_numpy(),
                    dtype=np.int64)
    try:
        df = pd.read_csv(path, dtype=float, skipinitialspace=True)
    except pd.errors.EmptyDataError:
        df = pd.DataFrame(columns=header)
    except (ValueError, pd.errors.ParserError) as exc:
        raise LogError(f"{path}: malformed row or non-numeric value "
                       f"({str(exc).splitlines()[0]})") from exc
    if len(df) == 0:
        if allow_empty:
            return np.zeros(0, np.int64), np.zeros((0, len(header) - 1)), header
        raise LogError(f"{path}: no data rows")
    if df.shape[1] != len(header):
        raise LogError(f"{path}: rows have {df.shape[1]} fields, header has {len(header)}")
    values = df.to_numpy()[:, 1:]
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.argwhere(bad)[0, 0])
        # pandas reads a missing trailing field as NaN: say which it is
        with open(path) as f:
            line = next(itertools.islice(f, row + 1, None), "")
        n = len(line.strip().split(","))
        if n != len(header):
            raise LogError(f"{path}: malformed row: data row {row + 1} has {n} fields, the "
                           f"header has {len(header)}")
        raise LogError(f"{path}: NaN or infinite value in data row {row + 1}")
    _check_monotonic(path, t_ns)
    return t_ns, values, header


def _check_monotonic(path: Path, t_ns: np.ndarray) -> None:
    d = np.diff(t_ns)
    if (d <= 0).any():
        i = int(np.argmax(d <= 0))
        kind = "duplicate" if d[i] == 0 else "non-monotonic"
        raise LogError(f"{path}: {kind} timestamp {t_ns[i + 1]} at data row {i + 2}")


def _png_header(path: Path) -> tuple[int, int, int, int]:
    """``(width, height, bit_depth, colour_type)`` from a PNG's IHDR chunk."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError as exc:
        raise LogError(f"{path}: unreadable frame ({exc})") from exc
    if len(head) < 26 or head[:8] != _PNG_MAGIC or head[12:16] != b"IHDR":
        raise LogError(f"{path}: not a PNG file")
    w, h = struct.unpack(">II", head[16:24])
    return w, h, head[24], head[25]


@dataclass(frozen=True)
class SensorSeries:
    """A timestamped sensor table: ``t_ns (N,)`` and ``values (N, C)``."""

    t_ns: np.ndarray
    values: np.ndarray


class FlightLog:
    """A validated log folder. Frames are decoded lazily, one at a time.

    Attributes:
        path: the folder.
        meta: ``meta.json`` contents.
        calib: ``calib.json`` as :class:`~bench.calib.LogCalib`.
        frame_t_ns: ``(F,)`` camera timestamps.
        imu: gyro ``values[:, 0:3]`` rad/s and accel ``values[:, 3:6]`` m/s^2, body frame.
        range: ``values[:, 0]`` range in metres.
        groundtruth: ground truth in the world frame (mocap alignment applied).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if self.path.is_file():
            raise LogError(f"{self.path}: is a file, not a log folder")
        if not self.path.is_dir():
            raise LogError(f"{self.path}: no such log folder")
        self.meta = self._read_json("meta.json")
        meta_p = self.path / "meta.json"
        if self.meta.get("format") != FORMAT_NAME:
            raise LogError(f"{meta_p}: not an {FORMAT_NAME} log")
        version = self.meta.get("format_version")
        if version is None:  # never guessed: a log of another version would read wrongly
            raise LogError(f"{meta_p}: no format_version (this reader reads "
                           f"format_version {FORMAT_VERSION})")
        if isinstance(version, int) and not isinstance(version, bool) and \
                version > FORMAT_VERSION:
            raise LogError(f"{meta_p}: format_version {version} is newer than "
                           f"{FORMAT_VERSION}")
        if type(version) is not int or version != FORMAT_VERSION:
            raise LogError(f"{meta_p}: format_version must be the integer {FORMAT_VERSION}, "
                           f"got {version!r}")
        if "name" in self.meta:  # names become file names (reports, exports)
            try:
                safe_component(self.meta["name"], f"{meta_p}: name")
            except UnsafeNameError as exc:
                raise LogError(str(exc)) from None
        calib_p = self.path / "calib.json"
        try:
            self.calib = LogCalib.from_dict(self._read_json("calib.json"))
        except LogError as exc:  # calib.py says "calib.json: field ...": name the file
            msg = str(exc)
            raise LogError(f"{calib_p}:{msg.removeprefix('calib.json:')}" if
                           msg.startswith("calib.json:") else msg) from None
        self._read_frames()
        t, v, _ = _read_numeric(self.path / "imu.csv", IMU_COLUMNS)
        self.imu = SensorSeries(t, v)
        self._check_imu()
        t, v, _ = _read_numeric(self.path / "range.csv", RANGE_COLUMNS, allow_empty=True)
        self._check_range(t, v)
        self.range = SensorSeries(t, v)
        self.groundtruth = self._read_groundtruth()

    @property
    def name(self) -> str:
        return str(self.meta.get("name", self.path.name))

    def _check_imu(self) -> None:
        p = self.path / "imu.csv"
        t, v = self.imu.t_ns, self.imu.values
        for col, limit, unit in ((slice(0, 3), MAX_GYRO_RADPS, "rad/s"),
                                 (slice(3, 6), MAX_ACCEL_MPS2, "m/s^2")):
            over = np.abs(v[:, col]) > limit
            if over.any():
                row, c = (int(x) for x in np.argwhere(over)[0])
                name = IMU_COLUMNS[1 + col.start + c]
                raise LogError(f"{p}: {name} = {v[row, col.start + c]:g} in data row {row + 1} "
                               f"is beyond any IMU's range (|value| <= {limit:g} {unit}); "
                               "a unit or parsing error?")
        ft = self.frame_t_ns
        tol = max(IMU_COVER_S * 1e9, IMU_COVER_FRAMES * float(np.median(np.diff(ft))))
        if t[0] > ft[0] + tol or t[-1] < ft[-1] - tol:
            raise LogError(f"{p}: IMU samples end at {t[-1]} ns / start at {t[0]} ns but "
                           f"frames span [{ft[0]}, {ft[-1]}] ns: the IMU must cover the "
                           "camera's span (gyro derotation, the filter's prediction)")

    def _check_range(self, t: np.ndarray, v: np.ndarray) -> None:
        p = self.path / "range.csv"
        model = self.calib.range.model
        if len(t) == 0 and model != "none":
            # Without readings every camera update is dropped (no scale): IMU-only dead
            # reckoning that would look like a result.
            raise LogError(f"{p}: no range readings, but calib.json declares a range sensor "
                           f"({model}); a log without one sets range.model to \"none\"")
        if len(t) and model == "none":
            raise LogError(f"{p}: {len(t)} readings, but calib.json's range.model is "
                           "\"none\" (name the sensor, or leave range.csv empty)")
        if len(t) == 0:
            return
        r = v[:, 0]
        if (r < 0).any():
            row = int(np.argmax(r < 0))
            raise LogError(f"{p}: range_m is negative in data row {row + 1} ({r[row]:g} m); "
                           "a range is a distance (dropouts are absent rows)")
        if (r == 0).all():
            raise LogError(f"{p}: every reading is 0 m (a sensor that reports nothing; "
                           "dropouts are absent rows)")

    def __len__(self) -> int:
        return int(self.frame_t_ns.shape[0])

    def _read_json(self, name: str) -> dict[str, Any]:
        p = self.path / name
        if not p.is_file():
            raise LogError(f"{p}: missing file")
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise LogError(f"{p}: invalid JSON ({exc})") from exc
        if not isinstance(d, dict):
            kind = {list: "a list", str: "a string", type(None): "null"}.get(type(d), "a number")
            raise LogError(f"{p}: must be a JSON object, got {kind}")
        return d

    def _read_frames(self) -> None:
        p = self.path / "frames.csv"
        if not p.is_file():
            raise LogError(f"{p}: missing file")
        try:
            lines = p.read_text().splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise LogError(f"{p}: unreadable ({exc})") from exc
        if not lines or lines[0].strip() != ",".join(FRAME_COLUMNS):
            raise LogError(f"{p}: header must be {','.join(FRAME_COLUMNS)!r}")
        t, files = [], []
        for i, line in enumerate(lines[1:], start=2):
            parts = line.strip().split(",")
            if len(parts) != 2 or not parts[0].strip():
                raise LogError(f"{p}: malformed line {i}: {line!r}")
            t.append(_int64(parts[0], f"{p}: line {i}"))
            try:  # one file inside frames/, never a path out of the log
                files.append(safe_component(parts[1], f"{p}: line {i}"))
            except UnsafeNameError as exc:
                raise LogError(str(exc)) from None
        if len(t) < MIN_FRAMES:
            raise LogError(f"{p}: the log has {len(t)} frame(s); a velocity needs at least "
                           f"{MIN_FRAMES}")
        self.frame_t_ns = np.asarray(t, dtype=np.int64)
        _check_monotonic(p, self.frame_t_ns)
        cam = self.calib.camera
        self.frame_files = [self.path / "frames" / f for f in files]
        for f in self.frame_files:
            if not f.is_file():
                raise LogError(f"{f}: missing frame")
            w, h, depth, colour = _png_header(f)
            if (w, h) != (cam.width, cam.height):
                raise LogError(f"{f}: frame is {w}x{h}, calib.json says "
                               f"{cam.width}x{cam.height}")
            if depth != 8 or colour != 0:
                found = _PNG_COLOUR.get(colour, f"colour type {colour}")
                raise LogError(f"{f}: frame is a {depth}-bit {found} PNG; the log format "
                               "needs 8-bit grayscale (convert it, e.g. cv2.cvtColor to gray)")

    def _read_groundtruth(self) -> Trajectory:
        p = self.path / "groundtruth.csv"
        t, v, header = _read_numeric(p, GT_COLUMNS, optional=GT_VEL_COLUMNS)
        if t[0] > self.frame_t_ns[0] or t[-1] < self.frame_t_ns[-1]:
            raise LogError(
                f"{p}: ground truth spans [{t[0]}, {t[-1]}] ns but frames span "
                f"[{self.frame_t_ns[0]}, {self.frame_t_ns[-1]}] ns"
            )
        q = v[:, 3:7]
        norm = np.linalg.norm(q, axis=1)
        off = np.abs(norm - 1.0) > 1e-3
        if off.any():
            row = int(np.argmax(off))
            raise LogError(f"{p}: quaternion not unit norm in data row {row + 1} (|q| = "
                           f"{norm[row]:.4g})")
        mc = self.calib.mocap
        R_wm = np.asarray(mc.R_world_mocap)
        p_world = v[:, :3] @ R_wm.T + np.asarray(mc.t_world_mocap_m)
        R_world_body = R_wm[None] @ quat_wxyz_to_matrix(q / norm[:, None])
        if len(header) == len(GT_COLUMNS) + 3:
            v_world = v[:, 7:10] @ R_wm.T
        else:
            v_world = derive_velocity(t, p_world)
        return Trajectory(t, p_world, matrix_to_quat_wxyz(R_world_body), v_world)

    # ------------------------------------------------------------------ streaming
    def read_image(self, index: int) -> np.ndarray:
        """Decode frame ``index`` as ``(H, W)`` uint8, with a clear error if corrupt."""
        f = self.frame_files[index]
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cam = self.calib.camera
        if img is None:
            raise LogError(f"{f}: frame {index} is corrupt or unreadable (truncated PNG?)")
        if img.dtype != np.uint8 or img.shape != (cam.height, cam.width):
            raise LogError(f"{f}: decoded as {img.dtype} {img.shape}, expected uint8 "
                           f"{(cam.height, cam.width)}")
        return img

    def iter_frames(self, *, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        """Stream frames with their IMU batch (since the previous frame) and latest range."""
        stop = len(self) if stop is None else min(stop, len(self))
        it = self.imu.t_ns
        rt = self.range.t_ns
        for i in range(start, stop):
            t = int(self.frame_t_ns[i])
            t_prev = int(self.frame_t_ns[i - 1]) if i > 0 else None
            lo = int(np.searchsorted(it, t_prev, side="right")) if t_prev is not None else 0
            hi = int(np.searchsorted(it, t, side="right"))
            if t_prev is None:
                lo = hi  # first frame: no interval, no samples
            imu = ImuBatch(it[lo:hi], self.imu.values[lo:hi, 0:3], self.imu.values[lo:hi, 3:6])
            j = int(np.searchsorted(rt, t, side="right")) - 1
            yield Frame(
                index=i,
                t_ns=t,
                image=self.read_image(i),
                imu=imu,
                range_m=float(self.range.values[j, 0]) if j >= 0 else None,
                range_t_ns=int(rt[j]) if j >= 0 else None,
                dt_s=(t - t_prev) * 1e-9 if t_prev is not None else None,
            )


def stated_floor_z_m(meta: Mapping[str, Any]) -> float:
    """The floor height (m, world frame) a log's meta.json states: that of its range derived
    from mocap (``provenance.derived.range.floor_z_m``, which ``bench calibrate`` estimates;
    the readings are distances to that floor), else 0 (a synthetic log's floor)."""
    derived = (meta.get("provenance") or {}).get("derived") or {}
    rng = derived.get("range") if isinstance(derived, dict) else None
    z = rng.get("floor_z_m") if isinstance(rng, dict) else None
    return float(z) if isinstance(z, int | float) and not isinstance(z, bool) else 0.0


def derive_velocity(t_ns: np.ndarray, p_m: np.ndarray, *, window_s: float = 0.1) -> np.ndarray:
    """Velocity from noisy positions: zero-phase Savitzky-Golay derivative (cubic).

    Positions must be roughly uniformly sampled (mocap is). ``window_s`` sets the
    smoothing length; shorter logs fall back to a plain central difference.
    """
    n = len(t_ns)
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    win = int(round(window_s / dt)) | 1
    if n < 5 or win < 5:
        return np.gradient(p_m, t_ns * 1e-9, axis=0)
    win = min(win, n - 1 if n % 2 == 0 else n)
    return savgol_filter(p_m, win, 3, deriv=1, delta=dt, axis=0, mode="interp")


def open_log(path: str | os.PathLike) -> FlightLog:
    """Open and validate a log folder (see :class:`FlightLog`)."""
    return FlightLog(path)
