"""The one velocity-estimator interface every method implements.

A method is one class deriving from :class:`VelocityEstimator`:

* ``name``, ``description`` and ``default_conf`` (its parameters, all in one dict);
* ``reset(calib)``: called once per log with the camera calibration;
* ``process(frame) -> Measurement``: called for every frame in time order. This is the
  only timed part (image in memory -> measurement out).

A front-end that tracks pixels returns ``disp_px`` (mean displacement, thesis eq. 15)
and optionally per-feature ``points_px`` / ``flow_px``; the shared back-end turns it
into metric velocity (eq. 16), removes rotation (eq. 17-18) and chains frames
(eq. 1-5). A method that estimates velocity another way fills ``v_camera_mps`` and the
back-end uses it as is (no eq. 16), still applying the frame chain.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError


@dataclass(frozen=True)
class ImuBatch:
    """IMU samples in the body frame.

    Attributes:
        t_ns: ``(N,)`` int64 timestamps.
        gyro_body_radps: ``(N, 3)`` angular rate, rad/s.
        accel_body_mps2: ``(N, 3)`` specific force, m/s^2 (reads +9.81 up at rest).
    """

    t_ns: np.ndarray
    gyro_body_radps: np.ndarray
    accel_body_mps2: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @classmethod
    def empty(cls) -> ImuBatch:
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))


@dataclass(frozen=True)
class Frame:
    """One camera frame with the sensor context a method may use.

    Attributes:
        index: frame number in the log, from 0.
        t_ns: exposure mid-point timestamp.
        image: ``(H, W)`` uint8 grayscale image.
        imu: IMU samples with ``t_prev_ns < t_ns <= t_ns`` (empty for the first frame).
        range_m: latest range reading at or before ``t_ns`` (None if there is none).
        range_t_ns: timestamp of that reading (None if there is none).
        dt_s: time since the previous frame (None for the first frame).
    """

    index: int
    t_ns: int
    image: np.ndarray
    imu: ImuBatch
    range_m: float | None = None
    range_t_ns: int | None = None
    dt_s: float | None = None


@dataclass(frozen=True)
class Measurement:
    """What a method returns for one frame (previous frame -> this frame).

    Attributes:
        t_ns: timestamp of the frame it belongs to.
        valid: False when the method has no estimate (first frame, too few features, ...).
        disp_px: ``(2,)`` mean feature displacement ``(du, dv)`` in pixels from the
            previous frame to this one (thesis eq. 15), or None.
        v_camera_mps: ``(2,)`` planar camera-frame velocity ``(vx, vy)`` if the method
            estimates velocity itself (bypasses eq. 16-18), else None.
        n_detected: candidate features found in the previous frame.
        n_selected: candidates kept for tracking (== n_detected without pruning).
        n_tracked: features tracked successfully into this frame.
        points_px: ``(N, 2)`` positions in the previous frame of the tracked features.
        flow_px: ``(N, 2)`` their displacements into this frame (enables exact derotation).
        scores: ``(N,)`` per-feature scores (e.g. a CNN's), if any.
        sigma_px: 1-sigma uncertainty of ``disp_px`` per axis, if the method knows it.
        cov_disp_px2: ``(2, 2)`` covariance of ``disp_px`` (px^2), if the method knows
            it (takes precedence over ``sigma_px``); the back-end carries it through
            eq. 16-18 to the camera-velocity update (docs/backend.md).
        diagnostics: scalar diagnostics (e.g. ``tau`` of an adaptive threshold).
        extras: larger optional per-frame data for figures (e.g. all candidate points).
    """

    t_ns: int
    valid: bool
    disp_px: np.ndarray | None = None
    v_camera_mps: np.ndarray | None = None
    n_detected: int = 0
    n_selected: int = 0
    n_tracked: int = 0
    points_px: np.ndarray | None = None
    flow_px: np.ndarray | None = None
    scores: np.ndarray | None = None
    sigma_px: np.ndarray | None = None
    cov_disp_px2: np.ndarray | None = None
    diagnostics: Mapping[str, float] = field(default_factory=dict)
    extras: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def invalid(cls, t_ns: int, **counts: Any) -> Measurement:
        """A measurement that carries no estimate (counts and diagnostics may be given)."""
        return cls(t_ns=t_ns, valid=False, **counts)


def _show(v: Any) -> str:
    a = np.asarray(v, dtype=float).ravel()
    return str([round(float(x), 4) for x in a[:4]]) if a.size <= 4 else f"{a.size} values"


def measurement_problem(m: Measurement) -> str | None:
    """What breaks the :class:`Measurement` contract in ``m`` (a field and why), or None.

    Shapes always; finiteness of ``disp_px`` / ``v_camera_mps`` when ``valid`` (a NaN the
    back-end would drop in silence, leaving IMU-only dead reckoning that looks like a result).
    """
    for attr in ("disp_px", "v_camera_mps", "sigma_px"):
        v = getattr(m, attr)
        if v is not None and np.shape(v) != (2,):
            return f"{attr} must have shape (2,), got {np.shape(v)}"
    pts, flow = m.points_px, m.flow_px
    for attr, v in (("points_px", pts), ("flow_px", flow)):
        if v is not None and (np.ndim(v) != 2 or np.shape(v)[1] != 2):
            return f"{attr} must have shape (N, 2), got {np.shape(v)}"
    if pts is not None and flow is not None and len(pts) != len(flow):
        return f"{len(pts)} points_px but {len(flow)} flow_px"
    if m.valid:
        for attr in ("disp_px", "v_camera_mps"):
            v = getattr(m, attr)
            if v is not None and not np.all(np.isfinite(np.asarray(v, dtype=float))):
                return f"{attr} = {_show(v)} in a valid measurement (must be finite)"
    return None


def check_image(image: np.ndarray, shape: tuple[int, int] | None, *, owner: str,
                index: int) -> None:
    """Raise :class:`BenchError` unless ``image`` is ``(H, W)`` uint8 (and of ``shape``)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
        desc = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image)
        raise BenchError(f"{owner}: frame {index} must be a (H, W) uint8 image, got {desc}")
    if shape is not None and image.shape != shape:
        raise BenchError(f"{owner}: frame {index} is {image.shape[1]}x{image.shape[0]}, "
                         f"expected {shape[1]}x{shape[0]}")


def merge_conf(defaults: Mapping[str, Any], overrides: Mapping[str, Any] | None,
               *, owner: str) -> Mapping[str, Any]:
    """Defaults overlaid with ``overrides``, type-checked against the defaults.

    Raises:
        ParameterError: an override names an unknown key or has an incompatible type.
    """
    conf = dict(defaults)
    for key, value in (overrides or {}).items():
        if key not in defaults:
            known = ", ".join(sorted(defaults)) or "none"
            raise ParameterError(f"{owner} has no parameter '{key}' (known: {known})")
        default = defaults[key]
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            value = float(value) if ok else value
            if ok and math.isfinite(default) and not math.isfinite(value):
                # a NaN from a YAML .nan or a JSON NaN would pass as a float
                raise ParameterError(f"{owner}.{key} must be a finite number, got {value!r}")
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif default is None:
            ok = True
        else:
            ok = isinstance(value, type(default))
            if isinstance(default, tuple | list) and isinstance(value, tuple | list):
                ok, value = True, type(default)(value)
        if not ok:
            raise ParameterError(
                f"{owner}.{key} must be {type(default).__name__}, got {value!r}"
            )
        conf[key] = value
    return MappingProxyType(conf)


class VelocityEstimator:
    """Base class of every method plug-in.

    Subclasses set the class attributes and implement :meth:`reset` and :meth:`process`.
    ``self.conf`` holds the effective parameters (read-only), ``self.calib`` the camera.
    """

    #: Short registry name, e.g. ``"orb_lk"``.
    name: ClassVar[str] = ""
    #: One line for ``bench list``.
    description: ClassVar[str] = ""
    #: Every parameter with its default value. Overrides must match the default's type.
    default_conf: ClassVar[Mapping[str, Any]] = {}
    #: ``"module:function"`` run by ``bench train NAME [ARGS]``; called with the list of
    #: remaining arguments, returns an exit code. None: the method has nothing to train.
    trainer: ClassVar[str | None] = None
    #: True for a reference method that needs the log's exact flow (an oracle on
    #: synthetic flights): the runner then calls :meth:`set_exact_flow` before ``reset``.
    uses_exact_flow: ClassVar[bool] = False
    #: For a control of another method's selection: the ``conf`` key naming the method
    #: whose per-frame kept count this one matches (its value "" = a fixed budget). The
    #: runner then calls :meth:`set_count_schedule` with that method's counts on the log.
    count_source_key: ClassVar[str | None] = None

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        self.conf = merge_conf(self.default_conf, conf, owner=self.name or type(self).__name__)
        self.calib: CameraCalib | None = None
        #: Trial index of the run (set by the runner): stochastic methods seed with it.
        self.trial = 0

    def reset(self, calib: CameraCalib) -> None:
        """Start a new log: forget previous frames, store the calibration."""
        self.calib = calib

    def process(self, frame: Frame) -> Measurement:
        """Estimate motion from the previous frame to ``frame``. The timed call."""
        raise NotImplementedError

    def set_exact_flow(self, exact_flow: Any) -> None:
        """The log's :class:`~bench.exactflow.ExactFlow`, or None where it is unknown.

        Called only for ``uses_exact_flow`` methods; they must fail clearly without it.
        """
        self.exact_flow = exact_flow

    def set_count_schedule(self, kept_by_t_ns: Mapping[int, int] | None) -> None:
        """Per-frame kept counts of the matched method (``count_source_key``).

        ``kept_by_t_ns[t]`` is how many candidates that method kept in the frame stamped
        ``t`` (the ones it tracked into the next frame). Called only for methods whose
        ``conf[count_source_key]`` names a method, before ``reset``.
        """
        self.count_schedule = kept_by_t_ns

    def identity(self) -> dict[str, Any]:
        """What besides ``conf`` determines results (e.g. weights hash, backend)."""
        return {}

    def close(self) -> None:
        """Release resources (sessions, threads). Optional."""
