"""Conformance checks every method must pass: ``bench check-method NAME``.

Like benchopt's solver tests: each check runs a registered (or dotted-path) method on
small synthetic frames and says, in one line, what it expected and what it got.

* ``interface``: the class follows :class:`~bench.estimator.VelocityEstimator`, its
  ``default_conf`` is plain data, unknown parameters are refused.
* ``shapes_units``: on a pure image shift of (+3, +1) px every measurement has the
  documented shapes, the first frame after ``reset`` has no pair, and the mean
  displacement is that shift in pixels (or a finite planar velocity in m/s); a
  ``cov_disp_px2``, where given, is a finite symmetric positive semi-definite 2x2.
* ``determinism``: two fresh instances give identical measurements on the same frames.
* ``reset``: a second pass over a log after ``reset`` equals the first.
* ``no_leak``: after a log of another size and texture, ``reset`` leaves no trace: the
  next log gives what a fresh instance gives.
* ``bad_images``: a colour, a float and a wrongly sized frame raise
  :class:`~bench.errors.BenchError` (one clear line), never another exception.
* ``exact_flow`` (reference methods with ``uses_exact_flow`` only): without the exact
  flow they fail with a BenchError; the other checks give them a fake exact flow.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError, PluginError
from bench.estimator import (
    Frame,
    ImuBatch,
    Measurement,
    VelocityEstimator,
    measurement_problem,
)
from bench.registry import MethodInfo, check_estimator_class, resolve

#: The per-frame image shift of the synthetic logs (content moves by this many px).
SHIFT_PX = np.array([3.0, 1.0])
#: Allowed error of the mean displacement on a pure shift (sub-pixel methods do far better).
SHIFT_TOL_PX = 0.5
#: Frame period of the synthetic logs (30 Hz).
PERIOD_NS = 33_333_333


@dataclass(frozen=True)
class CheckResult:
    """One conformance check: its name, whether it passed, and what was found."""

    name: str
    ok: bool
    detail: str = ""


class ShiftExactFlow:
    """A stand-in for :class:`bench.exactflow.ExactFlow` on the synthetic logs here:
    frame ``j`` shows frame ``i``'s pixel ``p`` at ``p + (j - i) * shift_px``."""

    def __init__(self, shift_px: np.ndarray = SHIFT_PX) -> None:
        self.shift_px = np.asarray(shift_px, float)

    def map(self, i: int, j: int, points_px: np.ndarray) -> np.ndarray:
        return np.asarray(points_px, float) + (j - i) * self.shift_px


def _texture(seed: int, shape: tuple[int, int]) -> np.ndarray:
    """Band-limited random texture (blurred noise at three scales), uint8."""
    import cv2

    rng = np.random.default_rng(seed)
    acc = np.zeros(shape, np.float32)
    for sigma in (1.0, 2.5, 6.0):
        acc += cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0),
                                sigma) * sigma
    acc = (acc - acc.mean()) / acc.std()
    return np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class SyntheticLog:
    """Frames of a pure image shift, with the camera calibration they belong to."""

    calib: CameraCalib
    frames: tuple[Frame, ...]


def synthetic_log(*, width: int = 320, height: int = 240, n_frames: int = 3, seed: int = 0,
                  range_m: float = 1.0) -> SyntheticLog:
    """A level camera over a textured floor moving so the content shifts by
    :data:`SHIFT_PX` per frame; exact IMU (no rotation) and range."""
    margin = int(np.ceil(np.abs(SHIFT_PX).max() * n_frames)) + 2
    big = _texture(seed, (height + 2 * margin, width + 2 * margin))
    f = 0.8 * width
    calib = CameraCalib(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2,
                        cy=(height - 1) / 2)
    frames = []
    for k in range(n_frames):
        du, dv = (k * SHIFT_PX).astype(int)
        # content moving +du in u: the window over the big texture moves -du
        img = np.ascontiguousarray(big[margin - dv:margin - dv + height,
                                       margin - du:margin - du + width])
        t_ns = 1_000_000_000 + k * PERIOD_NS
        n_imu = 0 if k == 0 else 33
        t_imu = t_ns - PERIOD_NS + (np.arange(n_imu) + 1) * (PERIOD_NS // n_imu if n_imu else 1)
        imu = ImuBatch(t_imu.astype(np.int64), np.zeros((n_imu, 3)),
                       np.tile([0.0, 0.0, 9.81], (n_imu, 1)))
        frames.append(Frame(index=k, t_ns=t_ns, image=img, imu=imu, range_m=range_m,
                            range_t_ns=t_ns, dt_s=None if k == 0 else PERIOD_NS * 1e-9))
    return SyntheticLog(calib, tuple(frames))


#: Parameters the checks run with (``bench check-method NAME --set key=value``).
_CONF: dict[str, Any] = {}


def _new(cls: type[VelocityEstimator], exact: bool = True) -> VelocityEstimator:
    est = cls(_CONF or None)
    if cls.uses_exact_flow:
        est.set_exact_flow(ShiftExactFlow() if exact else None)
    return est


def _run(est: VelocityEstimator, log: SyntheticLog) -> list[Measurement]:
    est.reset(log.calib)
    return [est.process(fr) for fr in log.frames]


def _same(a: Sequence[Measurement], b: Sequence[Measurement]) -> str:
    """'' when two measurement sequences agree, else where they first differ."""
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} measurements"
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        if x.valid != y.valid or x.t_ns != y.t_ns:
            return f"frame {k}: valid/t_ns {x.valid}/{x.t_ns} vs {y.valid}/{y.t_ns}"
        for attr in ("disp_px", "v_camera_mps"):
            u, v = getattr(x, attr), getattr(y, attr)
            if (u is None) != (v is None) or (
                    u is not None and not np.allclose(u, v, rtol=0, atol=1e-9, equal_nan=True)):
                return f"frame {k}: {attr} {u} vs {v}"
        for attr in ("n_detected", "n_selected", "n_tracked"):
            if getattr(x, attr) != getattr(y, attr):
                return f"frame {k}: {attr} {getattr(x, attr)} vs {getattr(y, attr)}"
    return ""


def _plain(value: Any) -> bool:
    if value is None or isinstance(value, bool | int | float | str):
        return True
    if isinstance(value, list | tuple):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return False


def check_interface(cls: type[VelocityEstimator], target: str) -> str:
    check_estimator_class(cls, target)
    bad = [k for k, v in cls.default_conf.items() if not (isinstance(k, str) and _plain(v))]
    if bad:
        return f"default_conf entries are not plain data (str/int/float/bool/None/list): {bad}"
    est = cls(None)
    if dict(est.conf) != dict(cls.default_conf):
        return "an instance's conf differs from default_conf"
    try:
        cls({"__no_such_parameter__": 1})
    except ParameterError:
        pass
    else:
        return "an unknown parameter was accepted (build conf with super().__init__(conf))"
    if not isinstance(est.identity(), dict):
        return "identity() must return a dict"
    est.close()
    return ""


class _Context:
    """Instances and reference measurements shared by the checks of one method (an
    instance may be costly to build: weights, inference sessions)."""

    def __init__(self, cls: type[VelocityEstimator]) -> None:
        self.cls = cls
        self.log = synthetic_log()
        self._a: VelocityEstimator | None = None
        self._b: VelocityEstimator | None = None
        self._first: list[Measurement] | None = None

    @property
    def a(self) -> VelocityEstimator:
        if self._a is None:
            self._a = _new(self.cls)
        return self._a

    @property
    def b(self) -> VelocityEstimator:
        """A second instance, built independently of ``a``."""
        if self._b is None:
            self._b = _new(self.cls)
        return self._b

    def first(self) -> list[Measurement]:
        """Instance ``a``'s first pass over the log (the reference)."""
        if self._first is None:
            self._first = _run(self.a, self.log)
        return self._first

    def close(self) -> None:
        for est in (self._a, self._b):
            if est is not None:
                est.close()


#: Relative tolerance of the symmetry and positive semi-definiteness of ``cov_disp_px2``.
COV_TOL = 1e-9


def covariance_problem(cov: Any) -> str:
    """'' when ``cov`` is a finite symmetric positive semi-definite ``(2, 2)`` (the
    ``disp_px`` covariance the back-end carries to the camera update), else what is wrong."""
    a = np.asarray(cov)
    if a.shape != (2, 2):
        return f"shape {a.shape}, not (2, 2)"
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        return f"not finite: {a.tolist()}"
    a = a.astype(np.float64)
    scale = max(float(np.abs(a).max()), np.finfo(float).tiny)
    if abs(a[0, 1] - a[1, 0]) > COV_TOL * scale:
        return f"not symmetric: {a.tolist()}"
    low = float(np.linalg.eigvalsh(0.5 * (a + a.T))[0])
    if low < -COV_TOL * scale:
        return f"not positive semi-definite (eigenvalue {low:.3g}): {a.tolist()}"
    return ""


def check_shapes_units(ctx: _Context) -> str:
    log = ctx.log
    ms = ctx.first()
    for k, (m, fr) in enumerate(zip(ms, log.frames, strict=True)):
        if not isinstance(m, Measurement):
            return f"frame {k}: process() returned {type(m).__name__}, not a Measurement"
        if m.t_ns != fr.t_ns:
            return f"frame {k}: t_ns {m.t_ns} != the frame's {fr.t_ns}"
        for attr in ("n_detected", "n_selected", "n_tracked"):
            n = getattr(m, attr)
            if not isinstance(n, int | np.integer) or n < 0:
                return f"frame {k}: {attr} must be an int >= 0, got {n!r}"
        bad = measurement_problem(m)  # the same contract `bench run` checks per frame
        if bad is not None:
            return f"frame {k}: {bad}"
        pts = m.points_px
        if m.scores is not None and pts is not None and len(m.scores) != len(pts):
            return f"frame {k}: {len(m.scores)} scores for {len(pts)} points"
        if m.cov_disp_px2 is not None:
            bad = covariance_problem(m.cov_disp_px2)
            if bad:
                return (f"frame {k}: cov_disp_px2 must be a finite symmetric positive "
                        f"semi-definite 2x2 (px^2): {bad}")
    if ms[0].valid:
        return "the first frame after reset() is valid, but it has no previous frame"
    for k, m in enumerate(ms[1:], start=1):
        if not m.valid:
            return f"frame {k}: invalid on a textured pure shift of {SHIFT_PX.tolist()} px"
        if m.disp_px is None and m.v_camera_mps is None:
            return f"frame {k}: valid but neither disp_px nor v_camera_mps is set"
        if m.disp_px is not None:
            err = np.abs(np.asarray(m.disp_px, float) - SHIFT_PX)
            if not np.all(err <= SHIFT_TOL_PX):
                return (f"frame {k}: disp_px {np.round(m.disp_px, 3).tolist()} for a shift of "
                        f"{SHIFT_PX.tolist()} px (mean displacement in pixels, previous -> "
                        "this frame)")
        elif not np.all(np.isfinite(m.v_camera_mps)):
            return f"frame {k}: v_camera_mps is not finite"
    return ""


def check_determinism(ctx: _Context) -> str:
    diff = _same(ctx.first(), _run(ctx.b, ctx.log))
    return f"two fresh instances differ: {diff}" if diff else ""


def check_reset(ctx: _Context) -> str:
    diff = _same(ctx.first(), _run(ctx.a, ctx.log))
    return f"a second pass after reset() differs from the first: {diff}" if diff else ""


def check_no_leak(ctx: _Context) -> str:
    other = synthetic_log(width=256, height=192, seed=7, range_m=2.0)
    _run(ctx.b, other)
    diff = _same(ctx.first(), _run(ctx.b, ctx.log))
    return (f"after another log (other size and texture), reset() left a trace: {diff}"
            if diff else "")


def check_bad_images(ctx: _Context) -> str:
    log = ctx.log
    good = log.frames[0]
    h, w = good.image.shape
    cases = {
        "a colour (H, W, 3) frame": (None, np.dstack([good.image] * 3)),
        "a float32 frame": (None, good.image.astype(np.float32)),
        f"a {w - 32}x{h - 24} frame after a {w}x{h} one": (good, good.image[:h - 24, :w - 32]),
    }
    est = ctx.a
    for what, (before, image) in cases.items():
        est.reset(log.calib)
        if before is not None:
            est.process(before)
        bad = Frame(index=1, t_ns=good.t_ns + PERIOD_NS, image=np.ascontiguousarray(image),
                    imu=log.frames[1].imu, range_m=1.0, range_t_ns=good.t_ns + PERIOD_NS,
                    dt_s=PERIOD_NS * 1e-9)
        try:
            est.process(bad)
        except BenchError as exc:
            if "\n" in str(exc) or not str(exc):
                return f"{what}: the BenchError must be one non-empty line, got {str(exc)!r}"
            continue
        except Exception as exc:
            return (f"{what}: raised {type(exc).__name__} ({exc}); raise BenchError "
                    "(bench.estimator.check_image does it)")
        return f"{what}: accepted; raise BenchError (bench.estimator.check_image does it)"
    return ""


def check_exact_flow(ctx: _Context) -> str:
    est = _new(ctx.cls, exact=False)
    try:
        _run(est, ctx.log)
    except BenchError:
        return ""
    except Exception as exc:
        return f"without the exact flow: {type(exc).__name__} ({exc}), not a BenchError"
    finally:
        est.close()
    return "uses_exact_flow, but ran without the exact flow instead of failing clearly"


CHECKS: dict[str, Callable[[_Context], str]] = {
    "shapes_units": check_shapes_units,
    "determinism": check_determinism,
    "reset": check_reset,
    "no_leak": check_no_leak,
    "bad_images": check_bad_images,
}


def _attempt(name: str, fn: Callable[[], str]) -> CheckResult:
    try:
        detail = fn()
    except Exception as exc:
        tb = traceback.extract_tb(exc.__traceback__)
        loc = f" at {tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno}" if tb else ""
        return CheckResult(name, False, f"{type(exc).__name__}: {exc}{loc}")
    return CheckResult(name, not detail, detail)


def method_info(spec: str) -> MethodInfo:
    """One method from a registry name or a ``package.module:Class`` path."""
    infos = resolve([spec])
    if len(infos) != 1:
        raise PluginError(f"'{spec}' names {len(infos)} methods; check one at a time")
    return infos[0]


def check_method(spec: str | MethodInfo, conf: Mapping[str, Any] | None = None,
                 ) -> list[CheckResult]:
    """Run every conformance check on a method; a method that does not load fails
    ``interface`` and skips the rest.

    Args:
        spec: registry name, ``package.module:Class`` or a registry entry.
        conf: parameter overrides for the behavioural checks (``interface`` always uses
            the defaults), e.g. a fixed inference backend instead of a timed choice.
    """
    global _CONF
    info = method_info(spec) if isinstance(spec, str) else spec
    if not info.available:
        return [CheckResult("interface", False, f"unavailable: {info.error}")]
    cls = info.cls
    out = [_attempt("interface", lambda: check_interface(cls, info.target))]
    if not out[0].ok:
        return out
    _CONF = dict(conf or {})
    ctx = _Context(cls)
    try:
        out += [_attempt(name, lambda fn=fn: fn(ctx)) for name, fn in CHECKS.items()]
        if cls.uses_exact_flow:
            out.append(_attempt("exact_flow", lambda: check_exact_flow(ctx)))
    finally:
        _CONF = {}
        with contextlib.suppress(Exception):  # a failing close() must not hide the results
            ctx.close()
    return out
