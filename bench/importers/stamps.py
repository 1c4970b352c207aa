"""Camera timestamps for recordings that have none: a stamp file, a nominal rate, the
frame ids logged with the motion capture, or a linear clock fitted to those ids.

A frame-id column records, for every mocap sample, which camera frame was current.
Stamping frame ``k`` with the time its id first appears inherits the mocap's sampling
jitter and the logger's delays (on a real 60 fps / 500 Hz flight the steps ranged
2-66 ms and 10 ids never appeared); :func:`fit_clock` instead fits ``t = t0 + k / rate``
to all (id, time) pairs, which a free-running camera clock obeys, and is the default
recommendation (docs/importers.md).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.errors import LogError
from bench.importers.common import ImportReport

_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def from_rate(n_frames: int, rate_hz: float, t0_ns: int) -> np.ndarray:
    """``(n_frames,)`` stamps ``t0 + k / rate_hz``."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise LogError(f"camera rate must be a positive number of Hz, got {rate_hz}")
    return np.int64(t0_ns) + np.round(np.arange(n_frames) * (1e9 / rate_hz)).astype(np.int64)


def _first_times(ids: np.ndarray, t_ns: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(unique ids, time each first appears)`` of a frame-id column."""
    ids = np.asarray(ids, float)
    t_ns = np.asarray(t_ns, np.int64)
    ok = np.isfinite(ids)
    ids, t_ns = ids[ok], t_ns[ok]
    if len(ids) == 0:
        raise LogError(f"{what}: the frame-id column has no finite value")
    if not np.allclose(ids, np.round(ids)):
        raise LogError(f"{what}: frame ids are not integers")
    ids = np.round(ids).astype(np.int64)
    if (np.diff(ids) < 0).any():
        i = int(np.argmax(np.diff(ids) < 0)) + 1
        raise LogError(f"{what}: frame id goes back at mocap sample {i} ({ids[i - 1]} -> "
                       f"{ids[i]}); a frame-id column must not decrease")
    u, first = np.unique(ids, return_index=True)
    return u, t_ns[first]


def _wanted(u: np.ndarray, n_frames: int, first_id: int | None,
            image_ids: np.ndarray | None) -> tuple[int, np.ndarray]:
    """``(id of frame 0, (n_frames,) id of each frame)``: consecutive from ``first_id``,
    or the ids read from the image file names (gaps in the numbering kept)."""
    if image_ids is not None:
        want = np.asarray(image_ids, np.int64)
        if len(want) != n_frames:
            raise LogError(f"camera: {len(want)} image ids for {n_frames} images")
        if (np.diff(want) <= 0).any():
            raise LogError("camera: the ids in the image file names must increase")
        return int(want[0]), want
    k0 = int(u[0]) if first_id is None else int(first_id)
    return k0, k0 + np.arange(n_frames)


def ids_from_names(names: list[str]) -> np.ndarray:
    """The frame id in each image file name: its last run of digits (``test1800.png``)."""
    out = []
    for n in names:
        digits = re.findall(r"\d+", Path(n).stem)
        if not digits:
            raise LogError(f"camera.first_id: names: image '{n}' has no number in its name")
        out.append(int(digits[-1]))
    return np.asarray(out, np.int64)


def from_frame_ids(ids: np.ndarray, t_ns: np.ndarray, n_frames: int, report: ImportReport, *,
                   first_id: int | None = None, what: str = "camera.frame_id",
                   image_ids: np.ndarray | None = None) -> np.ndarray:
    """Frame ``k`` (id ``first_id + k``, or ``image_ids[k]``) at the mocap time its id
    first appears.

    Ids that never appear are interpolated linearly between their neighbours (and
    extrapolated at the ends), counted in the report.
    """
    u, t_first = _first_times(ids, t_ns, what)
    if len(u) < 2:
        raise LogError(f"{what}: fewer than 2 distinct frame ids")
    _, want = _wanted(u, n_frames, first_id, image_ids)
    missing = int((~np.isin(want, u)).sum())
    if missing:
        report.note(f"camera: {missing} of {n_frames} frame ids never appear in the mocap "
                    "stream; their stamps are interpolated (a linear clock fit, "
                    "camera.stamps: clock_fit, avoids the mocap's jitter altogether)")
    steps = np.diff(t_first) / np.maximum(np.diff(u), 1)
    report.note(f"camera: stamps from frame ids; the mocap time per frame step ranges "
                f"{steps.min() / 1e6:.1f}-{steps.max() / 1e6:.1f} ms")
    t = np.interp(want.astype(float), u.astype(float), (t_first - t_first[0]).astype(float))
    lo, hi = want < u[0], want > u[-1]
    if lo.any() or hi.any():  # np.interp clamps; extrapolate with the end slopes instead
        s0 = (t_first[1] - t_first[0]) / (u[1] - u[0])
        s1 = (t_first[-1] - t_first[-2]) / (u[-1] - u[-2])
        t[lo] = (want[lo] - u[0]) * s0
        t[hi] = (t_first[-1] - t_first[0]) + (want[hi] - u[-1]) * s1
    return t_first[0] + np.round(t).astype(np.int64)


@dataclass(frozen=True)
class ClockFit:
    """``t_ns = offset_ns + (id - first_id) * 1e9 / rate_hz`` fitted to a frame-id column."""

    rate_hz: float
    offset_ns: int
    first_id: int
    rms_residual_ms: float
    n_pairs: int


def fit_clock(ids: np.ndarray, t_ns: np.ndarray, n_frames: int, report: ImportReport, *,
              first_id: int | None = None, what: str = "camera.frame_id",
              image_ids: np.ndarray | None = None,
              stalls: bool = False) -> tuple[np.ndarray, ClockFit]:
    """Stamps from a least-squares line through (id, first mocap time of that id).

    One pass of outlier rejection (residuals over 5 median absolute deviations, e.g. a
    logger stall) precedes the final fit. ``stalls``: see :func:`_stall_offsets`.
    """
    u, t_first = _first_times(ids, t_ns, what)
    if len(u) < 3:
        raise LogError(f"{what}: a clock fit needs at least 3 distinct frame ids, got {len(u)}")
    k0, want = _wanted(u, n_frames, first_id, image_ids)
    if stalls:
        return _stall_fit(u, t_first, k0, want, report)
    x = (u - k0).astype(float)
    y = (t_first - t_first[0]).astype(float)
    keep = np.ones(len(x), bool)
    for _ in range(2):
        A = np.column_stack([x[keep], np.ones(keep.sum())])
        (slope, icpt), *_ = np.linalg.lstsq(A, y[keep], rcond=None)
        res = y - (slope * x + icpt)
        mad = float(np.median(np.abs(res[keep] - np.median(res[keep])))) or 1.0
        keep = np.abs(res) <= 5 * 1.4826 * mad + 1e3
    if slope <= 0:
        raise LogError(f"{what}: frame ids do not advance with time")
    rms = float(np.sqrt(np.mean(res[keep] ** 2))) / 1e6
    fit = ClockFit(rate_hz=1e9 / slope, offset_ns=int(t_first[0] + round(icpt)), first_id=k0,
                   rms_residual_ms=rms, n_pairs=int(keep.sum()))
    report.note(f"camera: linear clock fit of {fit.n_pairs} frame ids: {fit.rate_hz:.4f} Hz, "
                f"frame {k0} at {fit.offset_ns} ns, rms residual {rms:.2f} ms "
                f"({len(x) - fit.n_pairs} outliers left out)")
    t = fit.offset_ns + np.round((want - k0) * slope).astype(np.int64)
    return t, fit


def _stall_fit(u: np.ndarray, t_first: np.ndarray, k0: int, want: np.ndarray,
               report: ImportReport) -> tuple[np.ndarray, ClockFit]:
    """A fixed-rate camera whose capture loop stalls now and then (frames skipped).

    ``t = t0 + (id - k0) / rate + c(id)``. The rate: the line fits over windows of 150
    ids (half-overlapping), the median of those in the lower half (a stall only
    lengthens the windows it falls in; a window far below the median is a logger
    start-up artifact and left out). ``c`` is the non-decreasing offset that skipped
    frames add: the isotonic regression of the residuals after a 21-id running median
    (which keeps a stall's step and drops the logger's one-id latency spikes); residuals
    beyond 5 median absolute deviations are left out of it. Without stalls ``c`` is a
    constant and this is a line.
    """
    from scipy.ndimage import median_filter
    from scipy.optimize import isotonic_regression

    x = (u - k0).astype(float)
    y = (t_first - t_first[0]).astype(float)
    w = min(150, len(u) // 4)
    if w < 10:
        raise LogError("camera.stalls: a stall-aware clock fit needs at least 40 frame ids")
    starts = range(0, len(x) - w + 1, max(w // 2, 1))
    slopes = np.array([np.polyfit(x[a:a + w], y[a:a + w], 1)[0] for a in starts])
    med = float(np.median(slopes))
    if med <= 0:
        raise LogError("camera.frame_id: frame ids do not advance with time")
    slope = float(np.median(slopes[(slopes <= med) & (slopes > 0.5 * med)]))
    r = y - slope * x
    keep = np.ones(len(x), bool)
    for _ in range(2):
        c = np.interp(x, x[keep], isotonic_regression(
            median_filter(r[keep], size=min(21, int(keep.sum())), mode="nearest")).x)
        res = r - c
        mad = float(np.median(np.abs(res[keep] - np.median(res[keep])))) or 1.0
        keep = np.abs(res - np.median(res[keep])) <= 5 * 1.4826 * mad + 1e3
    rms = float(np.sqrt(np.mean(res[keep] ** 2))) / 1e6
    n_stalls = int((np.diff(c) > 0.5 * slope).sum())
    fit = ClockFit(rate_hz=1e9 / slope, offset_ns=int(t_first[0] + round(c[0])), first_id=k0,
                   rms_residual_ms=rms, n_pairs=int(keep.sum()))
    report.note(f"camera: stall-aware clock fit of {fit.n_pairs} frame ids: {fit.rate_hz:.4f} "
                f"Hz, frame {k0} at {fit.offset_ns} ns, {(c[-1] - c[0]) / 1e6:.0f} ms of "
                f"stalls ({n_stalls} steps over half a frame), rms residual {rms:.2f} ms "
                f"({len(x) - fit.n_pairs} outliers left out)")
    t = t_first[0] + slope * (want - k0) + np.interp(want - k0, x, c)
    return np.round(t).astype(np.int64), fit


def read_stamp_file(path: str | Path, n_frames: int | None = None,
                    time_scale: float | None = None) -> np.ndarray:
    """Camera stamps from a text file: one per line, or ``t,file`` rows (header allowed).

    A stamp with a decimal point is seconds, an integer is nanoseconds (``time_scale``
    overrides: seconds per unit). Stamps must increase; with ``n_frames`` their count
    must match the images.
    """
    from bench.trajio import _seconds_to_ns

    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: stamp file not found")
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{p}: unreadable ({exc})") from exc
    t, where = [], []
    for lineno, line in enumerate(lines, start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        first = s.replace(",", " ").split()[0]
        if not _NUMBER.match(first):
            if not t:  # a header line
                continue
            raise LogError(f"{p}:{lineno}: stamp {first!r} is not a number")
        try:
            if time_scale is not None:
                t.append(int(round(float(first) * time_scale * 1e9)))
            elif "." in first or "e" in first.lower():
                t.append(_seconds_to_ns(first, f"{p}:{lineno}"))
            else:
                t.append(int(first))
        except Exception as exc:  # BenchError from the parser, or a float overflow
            raise LogError(f"{p}:{lineno}: stamp {first!r} is not a number ({exc})") from exc
        where.append(lineno)
    if not t:
        raise LogError(f"{p}: no stamps")
    arr = np.asarray(t, np.int64)
    d = np.diff(arr)
    if (d <= 0).any():
        i = int(np.argmax(d <= 0)) + 1
        kind = "repeats" if d[i - 1] == 0 else "goes back from"
        raise LogError(f"{p}:{where[i]}: stamp {kind} the previous one (line {where[i - 1]}); "
                       "camera stamps must increase")
    if n_frames is not None and len(arr) != n_frames:
        raise LogError(f"{p}: {len(arr)} stamps but {n_frames} images")
    return arr
