"""The shared back-end: every method's measurements -> metric velocity -> fused state.

:func:`run_backend` is the one entry point the runner calls. Per camera frame it takes the
method's :class:`~bench.estimator.Measurement`, turns it into a planar camera-frame
velocity (eq. 15-18, :mod:`bench.geometry`), chains it to the world (eq. 1-5), and fuses
it with the IMU and range sensor in the error-state EKF (eq. 19-28, :mod:`bench.fusion`).
Parameters are the ``fusion`` section of the configuration (``--set fusion.key=value``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.stats import chi2

from bench import geometry
from bench.errors import BenchError, ParameterError
from bench.estimator import Measurement, merge_conf
from bench.fusion import models
from bench.fusion.eskf import ErrorStateEKF, ImuNoise, quat_to_R, quat_to_R_batch
from bench.fusion.noise import camera_velocity_cov, mean_flow_pull_px
from bench.logio import FlightLog, stated_floor_z_m
from bench.metrics import resample
from bench.trajectory import Trajectory

log_ = logging.getLogger(__name__)

DEFAULT_BACKEND_CONF: dict[str, Any] = {
    # "exact" (infinite homography per feature) | "thesis" (eq. 17-18 on the mean flow).
    # Exact by default: eq. 17-18 cancel yaw flow only for features centred on the
    # principal point, so they penalise any method whose features are not (a subset
    # selector above all); methods without per-feature data fall back to eq. 17-18.
    "derotation": "exact",
    "altitude": "range",  # "range" (thesis: h = r) | "range_cos_tilt" (h = r cos(tilt))
    # where the reading that scales the flow comes from: "range" (the log's range sensor),
    # "mocap" (ground truth's distance to the floor along the range ray: NOT a deployable
    # estimate, flagged in the results) or "state" (the filter's own prediction of that
    # reading, its variance from P): for logs without a range sensor (EuRoC)
    "height_source": "range",
    "range_model": "height",  # "height" (r = p_z / cos(tilt)) | "vz" (thesis eq. 23) | "off"
    # camera noise: "frontend" = the method's disp_px covariance (or sigma_px) carried
    # through eq. 16-18 with range and gyro noise (bench.fusion.noise); "fixed" = the
    # constant sigma_cam_mps for every frame (the v0.2 behaviour)
    "cam_noise": "frontend",
    # what a flow measurement is compared with: "interval" = the mean velocity over the
    # frame interval (the state minus the IMU's v(t) - mean v), "instant" = the velocity
    # at the frame time (v0.2; a lag of dt/2)
    "cam_time": "interval",
    # 1-sigma floor (px) added to a reported disp_px covariance: errors that neither the
    # spread, the pull nor the feature correlation below carry. The train-suite fit
    # against the truth chose none (scripts/fusion_calibrate.py calibrate, docs/backend.md)
    "cam_floor_px": 0.0,
    # disp_px 1-sigma (px) for a method that reports neither covariance nor sigma_px:
    # fitted on the train suite against the truth, on fpc with its own covariance off
    "cam_default_px": 0.3,
    # add the pull of the features that disagree with the rest (a moving object, clutter,
    # a shadow) on the mean flow, p p^T, to a method's disp_px covariance, from its
    # per-feature data (bench.fusion.noise.mean_flow_pull_px): the robust spread leaves
    # those features out, the mean (eq. 15) does not
    "cam_outlier_pull": True,
    # add the mean-median gap g g^T (bench.backend.median_gap_px): the pull of a
    # coherent group too small a step from the rest for the outlier threshold (box tops,
    # highlights, a shadow edge) on the mean; the median of the residuals does not move
    "cam_median_gap": True,
    # correlation c between two tracked features' flow errors (a shared LK bias, blur,
    # the flat-floor model): the mean of N flows then has variance
    # S ((1 - c) / N + c), not S / N; applied to a cov_disp_px2 of n_tracked features
    # (calibrated on the train suite against the truth, docs/backend.md)
    "cam_feature_corr": 0.2,
    # lag-1 autocorrelation rho of the flow error from frame to frame: a filter that
    # averages K frames sees the variance (1 + rho) / (1 - rho) / K, not 1 / K, so the
    # displacement covariance is inflated by that factor (the train suite's median
    # lag-1 autocorrelation of the normalised flow error)
    "cam_time_corr": 0.5,
    # the camera update's Jacobian includes the derotation's dependence on the gyro
    # bias (the measurement is derotated with the filter's own b_g estimate)
    "cam_derotation_bias": True,
    # the slowly varying part of the camera velocity's error (features on one
    # structure, an LK bias on one texture: correlated over many frames, which the
    # lag-1 factor above does not describe) as two more filter states: the fraction
    # cam_bias_frac of each frame's covariance R is b = sqrt(f) L beta (L L^T = R),
    # beta first-order Gauss-Markov of unit variance and correlation time
    # cam_bias_tau_s; the rest, (1 - f) R, white (0: off, the thesis's 16 states;
    # docs/backend.md, "Slow camera error")
    "cam_bias_frac": 0.3,
    "cam_bias_tau_s": 0.3,
    "sigma_cam_mps": 0.05,  # camera velocity 1-sigma: v_camera_mps methods, cam_noise=fixed
    "sigma_range_m": None,  # None: the log's RangeSpec.sigma_m
    "gyro_noise_density": None,  # None: the log's ImuSpec values (rad/s/sqrt(Hz), ...)
    "accel_noise_density": None,
    "gyro_random_walk": None,
    "accel_random_walk": None,
    "range_max_age_s": 0.1,  # an older range reading is not used to scale the flow
    # height of the flat floor in W; None: the log's (a range derived from mocap states
    # the floor it was derived against, meta provenance.derived.range.floor_z_m), else 0
    "ground_z_m": None,
    "init_sigma_p_m": 0.001,  # initial 1-sigma; the initial state is ground truth
    "init_sigma_v_mps": 0.01,
    "init_sigma_att_rad": 0.005,
    "init_sigma_bg_radps": 0.005,
    "init_sigma_ba_mps2": 0.05,
    # chi-square innovation gate on camera and range updates (NIS above the quantile
    # gating_prob of its dof: rejected); after gating_recover_n consecutive rejections of
    # one sensor its next update is fused ungated (recovery, as PX4 EKF2 resets to flow)
    "gating": True,
    "gating_prob": 0.9999,
    "gating_recover_n": 10,
    # recovery for the range too: off, since consistent range rejections on the train
    # suite were clutter under the sensor (the flat-floor model wrong, the sensor right
    # about something else), which a forced update turned into a height error of tens
    # of cm at a 1 cm sigma; without it P_z grows on the IMU until the gate re-opens
    "gating_recover_range": False,
    # innovation-based scale of the camera's covariance (docs/backend.md, "Adaptive
    # camera noise"): R_cam -> lambda R_cam, lambda >= 1 the scale under which the median
    # NIS of the camera innovations of the last cam_adapt_window_s seconds (this one
    # included) is the chi-square median; at most cam_adapt_max (a front-end further off
    # than that is gated as before); false: the front-end's covariance as reported
    "cam_adapt": True,
    "cam_adapt_window_s": 1.0,
    "cam_adapt_min_n": 5,
    "cam_adapt_max": 100.0,
    # the NIS quantile matched to the chi-square's (0.5: the median); center: fit the
    # innovations' scatter about the window's median instead of the innovations (misses
    # the slow part of the error that R includes: off)
    "cam_adapt_quantile": 0.5,
    "cam_adapt_center": False,
    # Student-t weighting of accepted camera updates (dof nu; 0: off): R / w with
    # w = min(1, (nu + m) / (nu + NIS)), so a large innovation inside the gate is
    # down-weighted instead of taken at full weight or dropped
    "cam_robust_dof": 0.0,
}
_CHOICES = {"derotation": ("thesis", "exact"), "altitude": ("range", "range_cos_tilt"),
            "height_source": ("range", "mocap", "state"),
            "range_model": ("height", "vz", "off"), "cam_noise": ("frontend", "fixed"),
            "cam_time": ("interval", "instant")}
_FROM_LOG = ("sigma_range_m", "gyro_noise_density", "accel_noise_density",
             "gyro_random_walk", "accel_random_walk")


@dataclass(frozen=True)
class BackendResult:
    """Back-end output for one log (``F`` camera frames).

    Attributes:
        t_ns: ``(F,)`` camera times.
        v_camera_mps: ``(F, 2)`` planar camera-frame velocity after eq. 16-18, NaN if invalid.
        v_world_meas_mps: ``(F, 3)`` that measurement chained to W (eq. 1-5), NaN if invalid;
            its optical-axis component comes from the EKF prediction.
        estimate: EKF state at every camera time (p, q, v in W), after that frame's update.
        P: ``(F, 15, 15)`` error-state covariance (dp, dv, dtheta, db_g, db_a).
        conf: effective parameters, noise values resolved from the log.
        ekf_time_s: wall time of the fusion alone (geometry excluded).
        stats: counts (updates, rejections, fallbacks) and timings.
        cov_camera_mps2: ``(F, 2, 2)`` covariance of ``v_camera_mps`` used in the update,
            NaN where no measurement was fused.
        h_m: ``(F,)`` the altitude that scaled each frame's flow (eq. 16), NaN where none.
        cam_scale: ``(F,)`` the adaptive scale ``lambda`` of each frame's camera
            covariance (already in ``cov_camera_mps2``; 1: as reported), NaN where none.
    """

    t_ns: np.ndarray
    v_camera_mps: np.ndarray
    v_world_meas_mps: np.ndarray
    estimate: Trajectory
    P: np.ndarray
    conf: dict
    ekf_time_s: float
    stats: dict = field(default_factory=dict)
    cov_camera_mps2: np.ndarray | None = None
    h_m: np.ndarray | None = None
    cam_scale: np.ndarray | None = None


def resolve_conf(log: FlightLog, conf: Mapping | None) -> dict[str, Any]:
    """Defaults < ``conf``, type-checked, with ``None`` noise values taken from the log."""
    c = dict(merge_conf(DEFAULT_BACKEND_CONF, conf, owner="fusion"))
    for key, choices in _CHOICES.items():
        if c[key] not in choices:
            raise ParameterError(f"fusion.{key} must be one of {', '.join(choices)}, "
                                 f"got {c[key]!r}")
    imu, rng = log.calib.imu, log.calib.range
    logv = {"sigma_range_m": rng.sigma_m, "gyro_noise_density": imu.gyro_noise_density,
            "accel_noise_density": imu.accel_noise_density,
            "gyro_random_walk": imu.gyro_random_walk,
            "accel_random_walk": imu.accel_random_walk}
    for key in _FROM_LOG:
        if c[key] is None:
            c[key] = float(logv[key])
        elif isinstance(c[key], bool) or not isinstance(c[key], int | float):
            raise ParameterError(f"fusion.{key} must be a number or null, got {c[key]!r}")
        c[key] = float(c[key])
    for key, value in c.items():
        if (key.startswith(("sigma_", "init_sigma_")) or key in _FROM_LOG) and value <= 0:
            raise ParameterError(f"fusion.{key} must be positive, got {value}")
    if not 0.0 < c["gating_prob"] < 1.0:
        raise ParameterError("fusion.gating_prob must lie in (0, 1)")
    if c["gating_recover_n"] < 1:
        raise ParameterError("fusion.gating_recover_n must be >= 1")
    if c["cam_bias_tau_s"] <= 0:
        raise ParameterError(f"fusion.cam_bias_tau_s must be > 0, got {c['cam_bias_tau_s']}")
    if not 0.0 <= c["cam_bias_frac"] < 1.0:
        raise ParameterError(f"fusion.cam_bias_frac must lie in [0, 1), got {c['cam_bias_frac']}")
    if c["cam_adapt_window_s"] <= 0 or c["cam_adapt_min_n"] < 1 or c["cam_adapt_max"] < 1:
        raise ParameterError("fusion.cam_adapt_window_s must be > 0, cam_adapt_min_n >= 1 "
                             "and cam_adapt_max >= 1")
    if not 0.0 < c["cam_adapt_quantile"] < 1.0:
        raise ParameterError("fusion.cam_adapt_quantile must lie in (0, 1)")
    if c["cam_robust_dof"] < 0:
        raise ParameterError(f"fusion.cam_robust_dof must be >= 0, got {c['cam_robust_dof']}")
    for key in ("cam_floor_px", "cam_default_px"):
        if c[key] < 0:
            raise ParameterError(f"fusion.{key} must be >= 0, got {c[key]}")
    for key in ("cam_feature_corr", "cam_time_corr"):
        if not 0.0 <= c[key] < 1.0:
            raise ParameterError(f"fusion.{key} must lie in [0, 1), got {c[key]}")
    c["noise_source"] = {k: ("conf" if (conf or {}).get(k) is not None else "log")
                         for k in _FROM_LOG}
    if c["ground_z_m"] is None:
        c["ground_z_m"] = log_floor_z_m(log)
    elif isinstance(c["ground_z_m"], bool) or not isinstance(c["ground_z_m"], int | float):
        raise ParameterError(f"fusion.ground_z_m must be a number or null, got "
                             f"{c['ground_z_m']!r}")
    c["ground_z_m"] = float(c["ground_z_m"])
    return c


def log_floor_z_m(log: FlightLog) -> float:
    """The floor height (m, W) a log states: that of its range derived from mocap
    (``meta.provenance.derived.range.floor_z_m``: the readings are distances to that
    floor), else 0."""
    return stated_floor_z_m(getattr(log, "meta", None) or {})


def _initial_filter(log: FlightLog, c: Mapping[str, Any]) -> ErrorStateEKF:
    gt0, ok = resample(log.groundtruth, log.frame_t_ns[:1], max_gap_s=None)
    if not ok[0] or gt0.v_world_mps is None:
        raise BenchError(f"{log.path}: no ground truth at the first frame for the initial state")
    sig = np.repeat([c["init_sigma_p_m"], c["init_sigma_v_mps"], c["init_sigma_att_rad"],
                     c["init_sigma_bg_radps"], c["init_sigma_ba_mps2"]], 3)
    noise = ImuNoise(c["gyro_noise_density"], c["accel_noise_density"],
                     c["gyro_random_walk"], c["accel_random_walk"])
    bias = c["cam_bias_frac"] > 0
    return ErrorStateEKF(p=gt0.p_world_m[0], v=gt0.v_world_mps[0], q=gt0.q_world_body[0],
                         P0=np.diag(sig ** 2), noise=noise,
                         gate_prob=c["gating_prob"] if c["gating"] else None,
                         gm_tau_s=np.full(2, c["cam_bias_tau_s"]) if bias else None,
                         gm_sigma=np.ones(2) if bias else None)


def _check_measurements(log: FlightLog, measurements: Sequence[Measurement]) -> None:
    n = len(measurements)
    if not 1 <= n <= len(log):
        raise BenchError(f"{log.name}: {n} measurements for {len(log)} frames")
    t = np.fromiter((m.t_ns for m in measurements), np.int64, n)
    bad = np.nonzero(t != log.frame_t_ns[:n])[0]
    if len(bad):
        raise BenchError(f"{log.name}: measurement {bad[0]} has t_ns={t[bad[0]]}, frame has "
                         f"{log.frame_t_ns[bad[0]]}")


def run_backend(log: FlightLog, measurements: Sequence[Measurement],
                conf: Mapping | None = None) -> BackendResult:
    """Fuse one log's measurements (one per frame, in frame order) with its IMU and range.

    ``measurements`` cover the log's first ``F`` frames (all of them, or a prefix, e.g.
    for ``--max-frames``); the result has ``F`` rows.

    The filter starts at the first frame from ground truth (the thesis's "initial pose
    known"), zero biases; it propagates with every IMU sample and updates with each range
    reading and each valid camera measurement, in time order.

    Raises:
        BenchError: measurements do not match the frames, or ground truth is missing.
        ParameterError: a bad ``fusion`` parameter.
    """
    c = resolve_conf(log, conf)
    _check_measurements(log, measurements)
    if len(log.range.t_ns) == 0 and c["height_source"] == "range":
        log_.warning("%s: no range readings: with fusion.height_source=range no camera "
                     "update is fused (IMU only); height_source=state uses the filter's "
                     "altitude, mocap the ground truth's (not deployable)", log.name)
    cam = log.calib.camera
    R_bc = np.asarray(cam.R_body_camera, dtype=float)
    t_bc = np.asarray(cam.t_body_camera_m, dtype=float)
    axis = np.asarray(log.calib.range.axis_body, dtype=float)
    axis = axis / np.linalg.norm(axis)
    ekf = _initial_filter(log, c)

    F = len(measurements)
    tf = log.frame_t_ns[:F]
    t0 = int(tf[0])
    imu_t, imu_v = log.imu.t_ns, log.imu.values
    rng_t, rng_v = log.range.t_ns, log.range.values[:, 0]
    # IMU: the sample in force at t0 (zero-order hold), then every later one up to the end
    j0 = max(int(np.searchsorted(imu_t, t0, side="right")) - 1, 0)
    j1 = int(np.searchsorted(imu_t, tf[-1], side="right"))
    imu_s = (imu_t[j0:j1] - t0) * 1e-9
    imu_rows = imu_v[j0:j1]
    # update events: (time, kind, index); range before camera at equal times
    r0, r1 = np.searchsorted(rng_t, [t0, tf[-1]], side="right")
    events = [((int(rng_t[k]) - t0) * 1e-9, 0, k) for k in range(r0, r1)] \
        if c["range_model"] != "off" else []
    events += [((int(tf[k]) - t0) * 1e-9, 1, k) for k in range(1, F)]
    events.sort()

    v_cam_out = np.full((F, 2), np.nan)
    cov_out = np.full((F, 2, 2), np.nan)
    h_out = np.full(F, np.nan)
    v_world_out = np.full((F, 3), np.nan)
    p_out, v_out, q_out = np.zeros((F, 3)), np.zeros((F, 3)), np.zeros((F, 4))
    P_out = np.zeros((F, 15, 15))
    p_out[0], v_out[0], q_out[0], P_out[0] = ekf.p, ekf.v, ekf.q, ekf.P[:15, :15]
    st = {"n_cam_updates": 0, "n_cam_rejected": 0, "n_cam_forced": 0, "n_cam_invalid": 0,
          "n_no_range": 0, "n_range_updates": 0, "n_range_rejected": 0, "n_range_forced": 0,
          "n_exact": 0, "n_thesis": 0, "n_direct": 0, "n_cam_cov": 0, "n_cam_default": 0,
          "nis_cam_sum": 0.0, "nis_range_sum": 0.0, "n_cam_nis_out95": 0,
          "n_range_nis_out95": 0, "sigma_cam_sum": 0.0,
          "height_from_groundtruth": int(c["height_source"] == "mocap")}
    gates = _Gates(c, st)
    scale = _CamScale(c)
    gates.on_forced = scale.forget
    scale_out = np.full(F, np.nan)
    height = _HeightSource(log, c, tf, axis)
    prev_alt: tuple[float, float] | None = None  # (t_s, altitude) for the v_z model
    sigma_r = c["sigma_range_m"]
    geo_time = 0.0
    if len(imu_s) == 0:
        raise BenchError(f"{log.name}: no IMU samples within the frames' time span")
    t_cur = 0.0
    u = imu_rows[0]  # held backwards if the IMU starts after the first frame
    jn = 1 if imu_s[0] <= 0.0 else 0
    start, cpu_start = time.perf_counter(), time.process_time()
    for t_ev, kind, k in events:
        # zero-order hold: the sample in force, then each sample up to t_ev, for its span
        je = int(np.searchsorted(imu_s, t_ev, side="right"))
        rows = np.concatenate([u[None], imu_rows[jn:je]])
        knots = np.concatenate([[t_cur], imu_s[jn:je], [t_ev]])
        ekf.propagate_batch(rows[:, :3], rows[:, 3:], np.diff(knots))
        u, jn, t_cur = rows[-1], je, t_ev
        if kind == 0:
            r = float(rng_v[k])
            if not models.range_valid_geometry(ekf, axis):
                continue
            if c["range_model"] == "height":
                hx, H = models.range_height(ekf, axis, c["ground_z_m"])
                gates.fuse(ekf, "range", np.array([r]) - hx, H, np.array([[sigma_r ** 2]]))
            else:
                alt = r * float(geometry.range_cos_tilt(ekf.R, axis))
                prev, prev_alt = prev_alt, (t_ev, alt)
                if prev is None or t_ev - prev[0] > c["range_max_age_s"]:
                    continue
                dt = t_ev - prev[0]
                hx, H = models.range_vertical_velocity(ekf)
                z = (alt - prev[1]) / dt
                gates.fuse(ekf, "range", np.array([z]) - hx, H,
                           np.array([[2 * (sigma_r / dt) ** 2]]))
            continue
        # camera frame k: previous frame k-1 -> k
        g0 = time.perf_counter()
        m = measurements[k]
        dt = (int(tf[k]) - int(tf[k - 1])) * 1e-9
        w_body = ekf.acc_w_dt / ekf.acc_t if ekf.acc_t > 0 else np.zeros(3)
        R_b0_b1 = quat_to_R(ekf.acc_q)
        v_off = ekf.interval_mean_offset()
        ekf.reset_interval()
        z, cov = _camera_measurement(m, ekf, c, cam, dt, w_body, R_b0_b1,
                                     lambda k=k: height.reading(k, ekf), axis, st,
                                     h_out, k)
        geo_time += time.perf_counter() - g0
        if z is not None:
            # a flow measures the interval's mean velocity; v_camera_mps: the frame time
            mean = c["cam_time"] == "interval" and m.v_camera_mps is None
            hx, H, v_cam_pred = models.camera_velocity(ekf, R_bc, w_body, t_bc,
                                                       v_off if mean else None)
            if c["cam_derotation_bias"] and m.v_camera_mps is None and np.isfinite(h_out[k]):
                # z was derotated with the filter's bias-corrected gyro (eq. 17-18):
                # z_meas = z_ideal + J_w db_g, J_w = h E R_camera_body (the same J_w as
                # in the noise), so the gyro-bias error is in the innovation too
                H = H.copy()
                H[:, 9:12] += h_out[k] * (_E @ R_bc.T)
            # z = h(x) + sqrt(f) L beta + n, L L^T = R, cov(n) = (1 - f) R (bias states);
            # R = lam R_cam with the innovation-based scale lam (cam_adapt)
            f = c["cam_bias_frac"] if ekf.n > 15 else 0.0
            L0 = np.sqrt(f) * np.linalg.cholesky(cov) if f > 0 else None
            lam = scale.scale(t_ev, ekf, z - hx, H, cov, L0, f)
            cov = lam * cov
            cov_white = cov
            if L0 is not None:
                L = np.sqrt(lam) * L0
                hx = hx + L @ ekf.gm
                H = np.concatenate([H, L], axis=1)
                cov_white = (1.0 - f) * cov
            scale_out[k] = lam
            v_cam_out[k] = z
            v_world_out[k] = geometry.camera_to_world(
                np.array([z[0], z[1], v_cam_pred[2]]), R_bc, ekf.R,
                w_body_radps=w_body, t_body_camera_m=t_bc)
            cov_out[k] = cov
            st["sigma_cam_sum"] += float(np.sqrt(np.diag(cov)).mean())
            gates.fuse(ekf, "cam", z - hx, H, cov_white)
        p_out[k], v_out[k], q_out[k], P_out[k] = ekf.p, ekf.v, ekf.q, ekf.P[:15, :15]
    total = time.perf_counter() - start
    st["loop_cpu_s"] = time.process_time() - cpu_start  # incl. geometry; robust to load
    n_cam = st["n_cam_updates"] + st["n_cam_rejected"]
    n_rng = st["n_range_updates"] + st["n_range_rejected"]
    st["nis_cam_mean"] = st.pop("nis_cam_sum") / max(n_cam, 1)
    st["nis_range_mean"] = st.pop("nis_range_sum") / max(n_rng, 1)
    st["sigma_cam_mean_mps"] = st.pop("sigma_cam_sum") / max(n_cam, 1)
    st["geometry_time_s"] = geo_time
    fin = scale_out[np.isfinite(scale_out)]
    st["cam_scale_median"] = float(np.median(fin)) if len(fin) else float("nan")
    st["cam_scale_max"] = float(fin.max()) if len(fin) else float("nan")
    st["n_cam_scaled"] = int(np.sum(fin > 1.0))
    st["n_imu_samples"] = len(imu_s)
    est = Trajectory(tf.copy(), p_out, q_out, v_out)
    return BackendResult(t_ns=tf.copy(), v_camera_mps=v_cam_out, v_world_meas_mps=v_world_out,
                         estimate=est, P=P_out, conf=c, ekf_time_s=total - geo_time, stats=st,
                         cov_camera_mps2=cov_out, h_m=h_out, cam_scale=scale_out)


#: Error-state block a sensor's recovery re-opens: camera -> velocity, range -> height p_z
#: (the range does not see x, y: inflating them, unobservable, let them run off to km).
#: eq. 17-18's ``E``: ``v_corr = v_opt + h E w_c``.
_E = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
_RECOVER_BLOCK = {"cam": slice(3, 6), "range": slice(2, 3)}


class _Gates:
    """Chi-square gating with recovery, and the per-sensor counts in ``stats``.

    Every update is tested (its NIS counted, and whether it lies outside the two-sided
    95 % band of its dof); with ``gating`` on, one over the ``gating_prob`` quantile is
    rejected. **Recovery:** once a sensor's last ``gating_recover_n`` updates were all
    rejected *and agree with each other* (their innovations' scatter about their mean,
    ``sum (y_i - y_mean)^T S_i^-1 (y_i - y_mean)``, within the ``gating_prob`` quantile
    of ``(n - 1) dof``), it is the filter that is off, not the sensor: the covariance
    of the states the sensor measures (velocity for the camera, ``p_z`` for the range,
    whose recovery is off by default: ``gating_recover_range``)
    is inflated by ``alpha = NIS / gate`` (``P = D P D``, ``D = sqrt(alpha)`` on that
    block, 1 elsewhere: P stays positive definite) and the update is fused
    (``n_<sensor>_forced``), as PX4 resets its velocity to the flow. A run of
    rejections that scatter (a front-end producing garbage) stays rejected: forcing
    those in, or re-opening attitude and biases too, drove the filter into divergence
    on the train suite's aggressive flight (docs/backend.md).
    """

    def __init__(self, c: Mapping[str, Any], st: dict) -> None:
        self.recover_n = int(c["gating_recover_n"])
        self.recover = {"cam": True, "range": bool(c["gating_recover_range"])}
        self.prob = float(c["gating_prob"])
        self.robust_dof = float(c["cam_robust_dof"])
        #: called after a forced camera update (the adaptive scale forgets its window)
        self.on_forced: Callable[[], None] | None = None
        self.st = st
        self.rejected: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"cam": [],
                                                                          "range": []}
        self._band: dict[int, tuple[float, float]] = {}

    def _agree(self, runs: list[tuple[np.ndarray, np.ndarray]]) -> bool:
        ys = np.array([y for y, _ in runs])
        d = ys - ys.mean(axis=0)
        q = sum(float(di @ np.linalg.solve(S, di)) for di, (_, S) in zip(d, runs, strict=True))
        return q <= float(chi2.ppf(self.prob, (len(runs) - 1) * ys.shape[1]))

    def fuse(self, ekf: ErrorStateEKF, sensor: str, y: np.ndarray, H: np.ndarray,
             Rm: np.ndarray) -> None:
        runs = self.rejected[sensor]
        force = (self.recover[sensor] and len(runs) >= self.recover_n
                 and self._agree(runs[-self.recover_n:]))
        if force:
            alpha = ekf.nis(y, H, Rm) / ekf.gate_threshold(len(y))
            if alpha > 1.0:
                d = np.ones(ekf.n)
                d[_RECOVER_BLOCK[sensor]] = np.sqrt(alpha)
                ekf.P = d[:, None] * ekf.P * d[None, :]
        nu = self.robust_dof if sensor == "cam" else 0.0
        nis = None
        if nu > 0 and not force:  # Student-t weight inside the gate: R / w
            nis = ekf.nis(y, H, Rm)
            if nis <= ekf.gate_threshold(len(y)):
                Rm = Rm / min(1.0, (nu + len(y)) / (nu + nis))
        out = ekf.update(y, H, Rm, gate=not force)
        if nis is not None:  # the test statistics are the unweighted update's
            out = dataclasses.replace(out, nis=nis)
        st = self.st
        st[f"nis_{sensor}_sum"] += out.nis
        dof = len(y)
        if dof not in self._band:
            self._band[dof] = tuple(float(x) for x in chi2.ppf([0.025, 0.975], dof))
        lo, hi = self._band[dof]
        st[f"n_{sensor}_nis_out95"] += int(not lo <= out.nis <= hi)
        if out.accepted:
            st[f"n_{sensor}_updates"] += 1
            st[f"n_{sensor}_forced"] += int(force)
            runs.clear()
            if force and sensor == "cam" and self.on_forced is not None:
                self.on_forced()
        else:
            st[f"n_{sensor}_rejected"] += 1
            runs.append((out.y, out.S))
            del runs[:-self.recover_n]


class _CamScale:
    """The innovation-based scale ``lambda >= 1`` of the camera's covariance.

    A front-end's reported covariance ``R`` may be right in shape and wrong in size
    (calibrated on other images). The innovations say by how much: over the camera
    updates of the last ``cam_adapt_window_s`` seconds (accepted or not; this one
    included), each with its innovation ``y_i`` and the state's share ``A_i = H P H^T``
    at its time, ``lambda`` is the scale under which the **median** (the
    ``cam_adapt_quantile``) of ``y_i^T (A_i + lambda R_i)^-1 y_i`` is the chi-square's
    (a windowed innovation-covariance estimate, as Mohamed & Schwarz 1999 adapt ``R``,
    with the median so that a minority of gross outliers does not set it; they stay for
    the gate). With the bias states ``R_i`` enters twice, as the white part
    ``(1 - f) R`` and through ``L = sqrt(f lambda) L_0`` in ``H``:
    ``S = A + sqrt(lambda) (B + B^T) + lambda D``, ``B = H_x P_xb L_0^T``,
    ``D = L_0 P_bb L_0^T + (1 - f) R``, ``y = y_0 - sqrt(lambda) L_0 beta``.
    ``cam_adapt_center``: the scatter of the ``y_i`` about their median instead (blind
    to the slow part of the error, which ``R`` includes; off).

    One-sided, ``1 <= lambda <= cam_adapt_max``: the reported covariance carries the
    frame-to-frame correlation factor and the bias states' share, so a well-calibrated
    front-end's per-frame NIS is below the chi-square median by design (docs/backend.md);
    shrinking ``R`` to it would undo what protects the NEES. Fewer than
    ``cam_adapt_min_n`` updates in the window: 1. A forced update (the gate's recovery:
    the filter was off, not the sensor) empties the window.
    """

    def __init__(self, c: Mapping[str, Any]) -> None:
        self.on = bool(c["cam_adapt"])
        self.window_s = float(c["cam_adapt_window_s"])
        self.min_n = int(c["cam_adapt_min_n"])
        self.log_max = float(np.log(c["cam_adapt_max"]))
        self.hist: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray]] = []
        self._median: dict[int, float] = {}
        self.q = float(c["cam_adapt_quantile"])
        self.center = bool(c["cam_adapt_center"])

    def forget(self) -> None:
        """After a forced update (gating recovery): the run of rejections measured the
        filter's error, not the sensor's noise, so the window starts again."""
        self.hist.clear()

    def scale(self, t_s: float, ekf: ErrorStateEKF, y0: np.ndarray, H: np.ndarray,
              R: np.ndarray, L0: np.ndarray | None, f: float) -> float:
        """``lambda`` for the update at ``t_s`` with innovation ``y0`` (without the bias
        states' term), ``H (m, 15)``, the reported ``R``, ``L0 = sqrt(f) chol(R)``."""
        if not self.on:
            return 1.0
        P = ekf.P
        A = H @ P[:15, :15] @ H.T
        if L0 is None:
            B, D, g = np.zeros_like(A), R, np.zeros_like(y0)
        else:
            B = H @ P[:15, 15:] @ L0.T
            B = B + B.T
            D = L0 @ P[15:, 15:] @ L0.T + (1.0 - f) * R
            g = L0 @ ekf.gm
        self.hist.append((t_s, y0, g, A, B, D))
        while self.hist and self.hist[0][0] < t_s - self.window_s:
            self.hist.pop(0)
        if len(self.hist) < self.min_n:
            return 1.0
        m = len(y0)
        if m not in self._median:
            self._median[m] = float(chi2.ppf(self.q, m))
        target = self._median[m]
        _, y0s, gs, As, Bs, Ds = (np.array(x) for x in zip(*self.hist, strict=True))
        n = len(y0s)

        def med_nis(log_lam: float) -> float:
            r = np.exp(0.5 * log_lam)
            y = y0s - r * gs
            if self.center:
                y = y - np.median(y, axis=0)  # the scatter, not a run of offsets (gate's)
            S = As + r * Bs + r * r * Ds
            nis = np.einsum("ni,ni->n", y, np.linalg.solve(S, y[:, :, None])[:, :, 0])
            dof_fix = n / (n - 1) if self.center else 1.0  # one centre fitted
            return float(np.quantile(nis, self.q)) * dof_fix

        if med_nis(0.0) <= target:
            return 1.0
        lo, hi = 0.0, self.log_max
        if med_nis(hi) > target:
            return float(np.exp(hi))
        for _ in range(30):  # bisection in log lambda: the median NIS falls as lambda grows
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if med_nis(mid) > target else (lo, mid)
        return float(np.exp(hi))


#: The flag a result carries when its flow was scaled by ground truth (height_source=mocap).
HEIGHT_MOCAP_FLAG = ("height_mocap: the flow was scaled by the ground-truth height "
                     "(fusion.height_source=mocap): not a deployable estimate")


def backend_flags(stats: Mapping[str, Any]) -> list[str]:
    """Warnings from the fusion a result should carry into the tables."""
    return [HEIGHT_MOCAP_FLAG] if stats.get("height_from_groundtruth") else []


class _HeightSource:
    """The reading ``r`` (m, along the range ray) and its 1-sigma that scale frame ``k``'s
    flow, by ``fusion.height_source``:

    * ``range``: the latest range reading at or before the frame (none older than
      ``range_max_age_s``), ``sigma_range_m``;
    * ``mocap``: the ground truth's distance to the floor ``z = ground_z_m`` along the
      ray, ``(g_z - p_z) / (e_z . R a)`` at the frame time, 1-sigma the mocap's
      ``sigma_pos_m``: what a perfect range sensor would read (an oracle);
    * ``state``: the filter's prediction of that reading (the range model,
      :func:`bench.fusion.models.range_height`), variance ``H P H^T``. Its correlation
      with the state the update corrects is ignored (first order); without a range
      update the height is IMU dead reckoning plus what the flow's scale feeds back.

    ``None`` where there is no reading (no range, no ground truth, ray not on the floor).
    """

    def __init__(self, log: FlightLog, c: Mapping[str, Any], tf: np.ndarray,
                 axis: np.ndarray) -> None:
        self.src, self.c, self.tf, self.axis = c["height_source"], c, tf, axis
        self.rng_t, self.rng_v = log.range.t_ns, log.range.values[:, 0]
        if self.src == "mocap":
            gt, ok = resample(log.groundtruth, tf)
            cos = np.full(len(tf), np.nan)
            pz = np.full(len(tf), np.nan)
            cos[ok] = quat_to_R_batch(gt.q_world_body)[:, 2, :] @ axis
            pz[ok] = gt.p_world_m[:, 2]
            with np.errstate(invalid="ignore", divide="ignore"):
                r = (c["ground_z_m"] - pz) / cos
            self.mocap_r = np.where(cos < -0.2, r, np.nan)  # as range_valid_geometry
            self.mocap_sigma = float(log.calib.mocap.sigma_pos_m)

    def reading(self, k: int, ekf: ErrorStateEKF) -> tuple[float, float] | None:
        if self.src == "range":
            t_ns = int(self.tf[k])
            j = int(np.searchsorted(self.rng_t, t_ns, side="right")) - 1
            if j < 0 or (t_ns - int(self.rng_t[j])) * 1e-9 > self.c["range_max_age_s"]:
                return None
            return float(self.rng_v[j]), float(self.c["sigma_range_m"])
        if self.src == "mocap":
            r = float(self.mocap_r[k])
            return None if not np.isfinite(r) else (r, self.mocap_sigma)
        if not models.range_valid_geometry(ekf, self.axis):
            return None
        hx, H = models.range_height(ekf, self.axis, self.c["ground_z_m"])
        return float(hx[0]), float(np.sqrt(max((H @ ekf.P[:15, :15] @ H.T)[0, 0], 0.0)))


def _camera_measurement(m: Measurement, ekf: ErrorStateEKF, c: Mapping[str, Any], cam,
                        dt: float, w_body: np.ndarray, R_b0_b1: np.ndarray,
                        reading: Callable[[], tuple[float, float] | None], axis: np.ndarray,
                        st: dict, h_out: np.ndarray, k: int
                        ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``((2,) v_cam_mps, (2, 2) covariance m^2/s^2)`` of one frame, or ``(None, None)``.

    The covariance (``cam_noise = frontend``, docs/backend.md "Camera noise"): the
    method's ``cov_disp_px2`` times :func:`feature_corr_factor` of its ``n_tracked``
    (else ``diag(sigma_px^2)``) plus the outliers' pull ``p p^T`` where the method gives
    per-feature data (``cam_outlier_pull``), plus the floor ``cam_floor_px^2 I``, or
    ``cam_default_px^2 I`` for a method that reports neither, all times
    :func:`time_corr_factor`,
    carried through eq. 16-18 with the height's (``reading``: ``(r, sigma_r)`` or None,
    :class:`_HeightSource`) and gyro noise; ``sigma_cam_mps^2 I`` for a
    method that gives ``v_camera_mps`` or with ``cam_noise = fixed``.
    """
    if not m.valid:
        st["n_cam_invalid"] += 1
        return None, None
    cov = np.eye(2) * c["sigma_cam_mps"] ** 2
    if m.v_camera_mps is not None:
        z = np.asarray(m.v_camera_mps, dtype=float).reshape(2)
        st["n_direct"] += 1
    else:
        got = reading()
        if got is None:
            st["n_no_range"] += 1
            return None, None
        r, sigma_r = got
        h = geometry.altitude(r, mode=c["altitude"], R_world_body=ekf.R, axis_body=axis)
        h_out[k] = h
        # the altitude scales with the reading: its sigma with it
        sigma_h = sigma_r * (h / r if r else 1.0)
        z, how = geometry.measured_camera_velocity(
            calib=cam, dt_s=dt, h_m=h, w_body_radps=w_body, R_b0_b1=R_b0_b1,
            disp_px=m.disp_px, points_px=m.points_px, flow_px=m.flow_px,
            derotation=c["derotation"])
        st["n_" + how] += 1
        cov_d = _disp_cov(m)
        if c["cam_noise"] == "frontend":
            if cov_d is None:
                st["n_cam_default"] += 1
                cov_d, floor = np.zeros((2, 2)), c["cam_default_px"]
            else:
                st["n_cam_cov"] += 1
                floor = c["cam_floor_px"]
                if m.cov_disp_px2 is not None and m.n_tracked > 1:
                    cov_d = cov_d * feature_corr_factor(m.n_tracked, c["cam_feature_corr"])
                if c["cam_outlier_pull"] and m.points_px is not None and m.flow_px is not None:
                    p = mean_flow_pull_px(m.points_px, m.flow_px)
                    cov_d = cov_d + np.outer(p, p)
                if c["cam_median_gap"] and m.points_px is not None and m.flow_px is not None:
                    gap = median_gap_px(m.points_px, m.flow_px)
                    cov_d = cov_d + np.outer(gap, gap)
            g = time_corr_factor(c["cam_time_corr"])
            if np.all(np.isfinite(z)):
                cov = camera_velocity_cov(
                    z, h_m=float(h), dt_s=dt, fx=cam.fx, fy=cam.fy, cov_disp_px2=g * cov_d,
                    sigma_h_m=sigma_h, gyro_noise_density=c["gyro_noise_density"],
                    R_camera_body=np.asarray(cam.R_body_camera, dtype=float).T,
                    floor_px=np.sqrt(g) * floor)
        elif m.sigma_px is not None:  # fixed: a reported sigma_px is used, as in v0.2
            sp = np.broadcast_to(np.asarray(m.sigma_px, dtype=float).reshape(-1), (2,))
            if np.all(np.isfinite(sp)) and np.all(sp > 0):
                cov = np.diag((np.abs(h) * sp / (np.array([cam.fx, cam.fy]) * dt)) ** 2)
    if not np.all(np.isfinite(z)) or not np.all(np.isfinite(cov)):
        st["n_cam_invalid"] += 1
        return None, None
    return z, cov


def median_gap_px(points_px: np.ndarray, flow_px: np.ndarray) -> np.ndarray:
    """``(2,)`` px: the mean flow (eq. 15) minus the robust centre of the flows, the
    median of their residuals about the least-squares affine field (whose mean is the
    mean flow's own). A coherent group of ``eps N`` features displaced by ``Delta`` from
    the rest pulls the mean by ``eps Delta`` and the median by less (the median follows
    the group only until it leaves the bulk's spread), whether or not the group clears
    the outlier threshold of :func:`mean_flow_pull_px`: the gap is the part of the pull
    the median does not follow, a lower bound on it. For symmetric noise it is of the
    order of the mean's own sigma. Zero for ``N <= 6``."""
    from bench.fusion.noise import AFFINE_DOF, _affine_residuals

    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    flow = np.asarray(flow_px, dtype=np.float64).reshape(-1, 2)
    if len(flow) <= 2 * AFFINE_DOF:
        return np.zeros(2)
    return -np.median(_affine_residuals(pts, flow)[:2], axis=1)


def feature_corr_factor(n: int, corr: float) -> float:
    """``Var(mean of n) / (S / n) = 1 - c + c n`` for ``n`` errors of covariance ``S``
    with pairwise correlation ``c`` (``c = 0``: independent, 1; ``c = 1``: one error)."""
    return 1.0 - corr + corr * n


def time_corr_factor(rho: float) -> float:
    """``(1 + rho) / (1 - rho)``: the variance of a long average of an AR(1) error of
    lag-1 autocorrelation ``rho`` against that of white noise of the same variance."""
    return (1.0 + rho) / (1.0 - rho)


def _disp_cov(m: Measurement) -> np.ndarray | None:
    """``(2, 2)`` covariance of ``disp_px`` the method reports (px^2), or None."""
    if m.cov_disp_px2 is not None:
        cov = np.asarray(m.cov_disp_px2, dtype=float)
        if cov.shape == (2, 2) and np.all(np.isfinite(cov)) and np.all(np.diag(cov) >= 0):
            return 0.5 * (cov + cov.T)
    if m.sigma_px is not None:
        sp = np.broadcast_to(np.asarray(m.sigma_px, dtype=float).reshape(-1), (2,))
        if np.all(np.isfinite(sp)) and np.all(sp > 0):
            return np.diag(sp ** 2)
    return None


def groundtruth_measurements(log: FlightLog, *, sigma_mps: float = 0.05,
                             seed: int = 0) -> list[Measurement]:
    """An oracle front-end: ground-truth planar camera velocity plus N(0, sigma_mps).

    ``v_camera_mps = (R_camera_body R_world_body^T v_world)[:2]`` at every frame but the
    first, from the log's ground truth (lever arm ignored). Feeding it to
    :func:`run_backend` with ``sigma_cam_mps = sigma_mps`` checks the fusion alone.
    """
    gt, ok = resample(log.groundtruth, log.frame_t_ns, max_gap_s=None)
    if not ok.all() or gt.v_world_mps is None:
        raise BenchError(f"{log.name}: ground truth does not cover every frame")
    R_cb = np.asarray(log.calib.camera.R_body_camera).T
    R_wb = quat_to_R_batch(gt.q_world_body)
    v_cam = np.einsum("ij,nkj,nk->ni", R_cb, R_wb, gt.v_world_mps)[:, :2]
    v_cam = v_cam + np.random.default_rng(seed).normal(0.0, sigma_mps, v_cam.shape)
    return [Measurement.invalid(int(log.frame_t_ns[0]))] + [
        Measurement(t_ns=int(t), valid=True, v_camera_mps=v)
        for t, v in zip(log.frame_t_ns[1:], v_cam[1:], strict=True)]
