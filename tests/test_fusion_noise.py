"""Camera-update noise from the front-end, gating with recovery, consistency statistics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_fusion import CONSISTENT, simulate

from bench import geometry
from bench.backend import run_backend
from bench.calib import CameraCalib
from bench.estimator import Measurement
from bench.frames import R_BODY_CAMERA_THESIS
from bench.fusion.noise import camera_velocity_cov, mean_flow_cov_px2
from bench.metrics import evaluate, gate_metrics, nees_per_sample
from bench.tracking import tracked_measurement

CAM = CameraCalib(width=320, height=240, fx=262.0, fy=250.0, cx=159.5, cy=119.5)


def _affine_flow(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points and the flow of a yaw + divergence + shift (several px of spread)."""
    pts = rng.uniform([0, 0], [320, 240], (n, 2))
    c = pts - [160, 120]
    yaw, div = 0.02, 0.01
    flow = np.array([1.5, -0.7]) + yaw * np.column_stack([-c[:, 1], c[:, 0]]) + div * c
    return pts, flow


def test_mean_flow_cov_is_the_noise_of_the_mean_not_the_flow_field():
    rng = np.random.default_rng(0)
    sigma, n, trials = 0.3, 400, 200
    means, covs = [], []
    pts, flow = _affine_flow(rng, n)
    for _ in range(trials):
        noisy = flow + rng.normal(0.0, sigma, flow.shape)
        means.append(noisy.mean(axis=0))
        covs.append(mean_flow_cov_px2(pts, noisy))
    emp = np.cov(np.array(means).T)  # the actual scatter of the mean over trials
    pred = np.mean(covs, axis=0)
    np.testing.assert_allclose(np.diag(pred), sigma ** 2 / n, rtol=0.1)
    np.testing.assert_allclose(np.diag(emp), np.diag(pred), rtol=0.3)
    assert abs(pred[0, 1]) < 0.1 * pred[0, 0]
    # the raw spread (yaw, divergence) would claim far more: that is motion, not noise
    assert np.diag(np.cov(noisy.T)).min() / n > 20 * pred[0, 0]


def test_mean_flow_cov_ignores_a_few_gross_outliers_and_small_sets():
    rng = np.random.default_rng(1)
    pts, flow = _affine_flow(rng, 500)
    noisy = flow + rng.normal(0.0, 0.2, flow.shape)
    clean = mean_flow_cov_px2(pts, noisy)
    noisy[:20] += rng.uniform(-30, 30, (20, 2))  # 4 % mismatches
    robust = mean_flow_cov_px2(pts, noisy)
    np.testing.assert_allclose(np.diag(robust), np.diag(clean), rtol=0.25)
    small = mean_flow_cov_px2(pts[:4], noisy[:4])  # fewer points than the affine fit needs
    assert small.shape == (2, 2) and np.all(np.isfinite(small))
    assert np.isnan(mean_flow_cov_px2(np.zeros((0, 2)), np.zeros((0, 2)))).all()


def _reference_mean_flow_cov(pts: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """The covariance as first written (b3831ed: per-axis medians, two ``lstsq``): the
    vectorised version must give its values."""
    def mad(x):
        return 1.4826 * np.median(np.abs(x - np.median(x)))

    def robust(r):
        su, sv = mad(r[:, 0]), mad(r[:, 1])
        c = 0.25 * (mad(r[:, 0] + r[:, 1]) ** 2 - mad(r[:, 0] - r[:, 1]) ** 2)
        lim = 0.99 * su * sv
        c = min(max(c, -lim), lim)
        return np.array([[su * su, c], [c, sv * sv]])

    n = len(flow)
    if n > 6:
        X = np.column_stack([np.ones(n), pts - pts.mean(axis=0)])
        beta = np.linalg.lstsq(X, flow, rcond=None)[0]
        resid = flow - X @ beta
        s = np.array([mad(resid[:, 0]), mad(resid[:, 1])])
        inl = np.all(np.abs(resid) <= 3.5 * np.maximum(s, 1e-9), axis=1)
        if inl.sum() > 6 and not inl.all():
            beta = np.linalg.lstsq(X[inl], flow[inl], rcond=None)[0]
            resid = flow - X @ beta
        dof = n - 3
    else:
        resid = flow - np.median(flow, axis=0)
        dof = max(n - 1, 1)
    return robust(resid) * (n / dof) / n


def test_vectorised_mean_flow_cov_equals_the_reference():
    rng = np.random.default_rng(5)
    for trial in range(400):
        n = int(rng.integers(1, 400))
        pts = rng.uniform([0, 0], [640, 400], (n, 2))
        flow = rng.normal(rng.normal(0, 5, 2), rng.uniform(0.01, 2.0), (n, 2))
        k = int(rng.integers(0, max(n // 5, 1)))
        flow[:k] += rng.normal(0, 30, (k, 2))  # mismatches: the refit path
        if trial % 40 == 0:  # all on one line: the degenerate fit
            pts[:, 1] = 0.5 * pts[:, 0] + 3.0
        if trial % 7 == 0:  # ties in the medians
            flow = np.round(flow, 1)
        ref = _reference_mean_flow_cov(pts, flow)
        new = mean_flow_cov_px2(pts, flow)
        np.testing.assert_allclose(new, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max(),
                                   err_msg=f"trial {trial}, n = {n}")


def test_tracked_measurement_carries_the_covariance():
    rng = np.random.default_rng(2)
    p0, flow = _affine_flow(rng, 100)
    p1 = p0 + flow + rng.normal(0, 0.1, flow.shape)
    ok = np.ones(100, bool)
    ok[:10] = False
    m = tracked_measurement(5, p0, p1, ok, min_tracked=8)
    assert m.cov_disp_px2.shape == (2, 2)
    assert np.all(np.linalg.eigvalsh(m.cov_disp_px2) > 0)
    np.testing.assert_allclose(m.cov_disp_px2, mean_flow_cov_px2(m.points_px, m.flow_px))


def _velocity(x: np.ndarray, dt: float) -> np.ndarray:
    """Eq. 16-18 (thesis form) of ``x = (du, dv, h, w_x, w_y, w_z)``."""
    z, _ = geometry.measured_camera_velocity(calib=CAM, dt_s=dt, h_m=x[2], w_body_radps=x[3:],
                                             R_b0_b1=np.eye(3), disp_px=x[:2])
    return z


def test_camera_velocity_cov_is_the_jacobians_of_eq16_18():
    dt, gnd, sig_h, floor = 1 / 30, 1.7e-4, 0.01, 0.05
    x = np.array([3.1, -1.7, 1.3, 0.2, -0.4, 0.3])
    J = np.stack([(_velocity(x + e, dt) - _velocity(x - e, dt)) / 2e-6
                  for e in np.eye(6) * 1e-6], axis=1)  # numerical (2, 6)
    cov_d = np.array([[0.04, 0.01], [0.01, 0.09]])
    Sigma = np.zeros((6, 6))
    Sigma[:2, :2] = cov_d + floor ** 2 * np.eye(2)
    Sigma[2, 2] = sig_h ** 2
    Sigma[3:, 3:] = np.eye(3) * gnd ** 2 / dt
    want = J @ Sigma @ J.T
    got = camera_velocity_cov(_velocity(x, dt), h_m=x[2], dt_s=dt, fx=CAM.fx, fy=CAM.fy,
                              cov_disp_px2=cov_d, sigma_h_m=sig_h, gyro_noise_density=gnd,
                              R_camera_body=np.asarray(CAM.R_body_camera).T, floor_px=floor)
    np.testing.assert_allclose(got, want, rtol=1e-5)


# ------------------------------------------------------------------ back-end behaviour
def _disp_log(seed: int, sigma_px_of_k, *, reported_px_of_k=None, duration_s: float = 6.0):
    """simulate()'s flight with eq. 16-18 inverted into ``disp_px`` (the interval's mean
    velocity, range-scaled, true mean rate), plus N(0, sigma_px_of_k(k)^2) pixel noise;
    the measurement reports ``reported_px_of_k(k)`` (default: the truth) as its
    covariance."""
    log, ms = simulate(seed, duration_s=duration_s, sigma_cam=0.0)
    rng = np.random.default_rng(100 + seed)
    cam = log.calib.camera
    gt = log.groundtruth
    rt, rv = log.range.t_ns, log.range.values[:, 0]
    out = [ms[0]]
    reported_px_of_k = reported_px_of_k or sigma_px_of_k
    for k in range(1, len(ms)):
        t1, t0 = log.frame_t_ns[k], log.frame_t_ns[k - 1]
        dt = (t1 - t0) * 1e-9
        i0, i1 = np.searchsorted(gt.t_ns, [t0, t1])
        R = Rotation.from_quat(gt.q_world_body[i0:i1 + 1][:, [1, 2, 3, 0]])
        w_body = (R[:-1].inv() * R[1:]).as_rotvec().sum(axis=0) / dt  # true mean rate
        j = np.searchsorted(rt, t1, side="right") - 1
        R1 = Rotation.from_quat(gt.q_world_body[i1][[1, 2, 3, 0]]).as_matrix()
        h = rv[j] * R1[2] @ [0.0, 0.0, -1.0] * -1.0  # range_cos_tilt altitude from the reading
        # the flow sees the interval's mean velocity (fusion.cam_time = interval)
        v_mean = (gt.p_world_m[i1] - gt.p_world_m[i0]) / dt
        z = (R_BODY_CAMERA_THESIS.T @ R1.T @ v_mean)[:2]
        w_c = R_BODY_CAMERA_THESIS.T @ w_body
        d = np.array([cam.fx, cam.fy]) * dt * (np.array([-w_c[1], w_c[0]]) - z / h)
        s = sigma_px_of_k(k)
        out.append(Measurement(t_ns=ms[k].t_ns, valid=True, disp_px=d + rng.normal(0, s, 2),
                               cov_disp_px2=np.eye(2) * reported_px_of_k(k) ** 2))
    return log, out


#: The simulated pixel noise is white and per frame: the model's terms for shared,
#: frame-to-frame correlated, slow and outlier errors are off (tests/test_fusion_model.py).
PROP = {**CONSISTENT, "altitude": "range_cos_tilt", "derotation": "thesis",
        "cam_floor_px": 0.0, "gating": False, "cam_feature_corr": 0.0, "cam_time_corr": 0.0,
        "cam_outlier_pull": False, "cam_bias_frac": 0.0}


def test_nees_stays_in_band_when_the_noise_changes_mid_log():
    """The front-end's noise jumps 5x half-way; a filter fed the per-frame covariance
    stays consistent in both halves, one told the first half's value does not (without
    the adaptive scale, which catches most of it: tests/test_fusion_adapt.py)."""
    def step(k: int) -> float:
        return 0.3 if k < 75 else 1.5

    means = {"tracks": [], "stale": []}
    for seed in range(3):
        for name, rep in (("tracks", None), ("stale", lambda k: 0.3)):
            log, ms = _disp_log(seed, step, reported_px_of_k=rep)
            res = run_backend(log, ms, {**PROP, "cam_adapt": rep is None})
            n = nees_per_sample(res.estimate, log.groundtruth, res.P)
            means[name].append([np.nanmean(n[10:75]), np.nanmean(n[95:])])
    good, stale = np.mean(means["tracks"], axis=0), np.mean(means["stale"], axis=0)
    assert np.all((good > 0.5 * 9) & (good < 2 * 9)), good
    assert stale[1] > 2 * 9 > good[1], (stale, good)


def test_gate_rejects_a_jump_counts_it_and_recovers():
    log, ms = simulate(3, duration_s=4.0)
    bad = [m if k < 50 else Measurement(t_ns=m.t_ns, valid=True,
                                        v_camera_mps=np.asarray(m.v_camera_mps) + [1.0, 0.0])
           for k, m in enumerate(ms)]
    # the gate's recovery alone (the covariance as reported)
    on = run_backend(log, bad, {**CONSISTENT, "gating": True, "gating_recover_n": 5,
                                "cam_adapt": False})
    st = on.stats
    assert st["n_cam_rejected"] >= 5 and st["n_cam_forced"] >= 1
    assert st["n_cam_updates"] + st["n_cam_rejected"] == len(ms) - 1
    # recovered: the estimate follows the (shifted) measurements by the end
    assert abs(on.estimate.v_world_mps[-1] - on.v_world_meas_mps[-1])[:2].max() < 0.3
    # with the adaptive scale too: recovered, but the IMU keeps contradicting the shifted
    # camera, which the scale reads as camera noise (up to a few times the variance), so
    # the filter follows it more loosely: within 0.3 m/s over the last second
    ad = run_backend(log, bad, {**CONSISTENT, "gating": True, "gating_recover_n": 5})
    assert ad.stats["n_cam_forced"] >= 1 and ad.stats["n_cam_rejected"] >= 5
    gap = (ad.estimate.v_world_mps - ad.v_world_meas_mps)[-25:, :2]
    assert np.abs(np.nanmean(gap, axis=0)).max() < 0.3, gap
    assert np.nanmax(ad.cam_scale) < 10
    g = gate_metrics(st)
    assert g["n_cam_rejected"] == st["n_cam_rejected"]
    assert g["cam_reject_frac"] == pytest.approx(st["n_cam_rejected"] / (len(ms) - 1))
    # garbage that scatters (a failing front-end) is not forced in: with the reported
    # covariance (cam_adapt off) the filter coasts; with the adaptive scale the scatter
    # raises R and the garbage is down-weighted, not dropped, and does no harm
    junk = [m if k < 50 else Measurement(t_ns=m.t_ns, valid=True, v_camera_mps=np.asarray(
        m.v_camera_mps) + (-1.0) ** k * np.array([1.0, -1.0])) for k, m in enumerate(ms)]
    gated = {**CONSISTENT, "gating": True, "gating_recover_n": 5}
    coast = run_backend(log, junk, {**gated, "cam_adapt": False})
    assert coast.stats["n_cam_forced"] == 0 and coast.stats["n_cam_rejected"] > 40
    coast_rmse = evaluate(coast, log.groundtruth)["vel_rmse_mps"]
    assert coast_rmse < 0.2  # IMU dead reckoning, 2 s
    weighted = run_backend(log, junk, gated)
    assert weighted.stats["n_cam_forced"] == 0
    assert weighted.stats["n_cam_rejected"] < coast.stats["n_cam_rejected"] / 2
    assert np.nanmax(weighted.cam_scale) > 10
    assert evaluate(weighted, log.groundtruth)["vel_rmse_mps"] <= coast_rmse
    off = run_backend(log, bad, {**CONSISTENT, "gating": False})
    assert off.stats["n_cam_rejected"] == 0 and off.stats["n_cam_forced"] == 0
    # a consistent filter's innovations: about 5 % outside their two-sided 95 % band
    clean = evaluate(run_backend(log, ms, {**CONSISTENT, "gating": True}), log.groundtruth)
    assert clean["n_cam_rejected"] == 0
    assert clean["cam_nis_out95_frac"] < 0.15 and 0.5 * 2 < clean["nis_cam_mean"] < 2 * 2


def test_fixed_noise_restores_the_constant_sigma():
    log, ms = _disp_log(0, lambda k: 0.3, duration_s=2.0)
    fixed = run_backend(log, ms, {**PROP, "cam_noise": "fixed", "sigma_cam_mps": 0.05})
    assert np.allclose(fixed.stats["sigma_cam_mean_mps"], 0.05)
    front = run_backend(log, ms, PROP)
    assert front.stats["n_cam_cov"] == len(ms) - 1
    ok = np.isfinite(front.cov_camera_mps2[:, 0, 0])
    assert ok.sum() == len(ms) - 1
    # 0.3 px at ~1.2 m, f = 262 px, 25 Hz: about 0.035 m/s (plus range and gyro terms)
    s = np.sqrt(front.cov_camera_mps2[ok, 0, 0])
    assert 0.025 < np.median(s) < 0.05
    # a method that reports nothing gets cam_default_px
    bare = [ms[0]] + [Measurement(t_ns=m.t_ns, valid=True, disp_px=m.disp_px) for m in ms[1:]]
    d = run_backend(log, bare, {**PROP, "cam_default_px": 0.3})
    assert d.stats["n_cam_default"] == len(ms) - 1
    np.testing.assert_allclose(d.cov_camera_mps2[ok], front.cov_camera_mps2[ok], rtol=1e-6)


def test_fpc_covariance_from_peak_width_and_psr():
    from skimage import data
    from test_orb_lk import crop, run_pair, shifted

    from methods.fpc import PhaseCorrelationEstimator

    img = data.gravel()
    rng = np.random.default_rng(4)
    a, b = crop(img), shifted(img, 2.6, -1.3)

    def noisy(x: np.ndarray, s: float) -> np.ndarray:
        return np.clip(x + rng.normal(0, s, x.shape), 0, 255).astype(np.uint8)

    peak = {"cov_floor_px": 0.0, "cov_yaw_k": 0.0}  # the peak term alone
    clean = run_pair(PhaseCorrelationEstimator({**peak, "cov_k": 1.0}), a, b)
    grainy = run_pair(PhaseCorrelationEstimator({**peak, "cov_k": 1.0}), noisy(a, 40),
                      noisy(b, 40))
    for m in (clean, grainy):
        d = m.diagnostics
        want = np.diag([(d["width2_u_px2"] / d["psr"]) ** 2, (d["width2_v_px2"] / d["psr"]) ** 2])
        np.testing.assert_allclose(m.cov_disp_px2, want, rtol=1e-9)
    assert np.trace(grainy.cov_disp_px2) > 2 * np.trace(clean.cov_disp_px2)  # lower PSR
    k3 = run_pair(PhaseCorrelationEstimator({**peak, "cov_k": 3.0}), a, b)
    np.testing.assert_allclose(k3.cov_disp_px2, 9 * clean.cov_disp_px2, rtol=1e-9)
    assert run_pair(PhaseCorrelationEstimator({**peak, "cov_k": 0.0}), a,
                    b).cov_disp_px2 is None


def test_interval_mean_offset_is_half_the_velocity_change_at_constant_accel():
    from bench.frames import GRAVITY_WORLD_MPS2
    from bench.fusion.eskf import ErrorStateEKF, ImuNoise

    ekf = ErrorStateEKF(p=np.zeros(3), v=np.array([0.2, 0.0, 0.0]), q=np.array([1.0, 0, 0, 0]),
                        P0=np.eye(15) * 1e-6, noise=ImuNoise(1e-4, 1e-3, 1e-5, 1e-4))
    a = np.array([0.6, -0.3, 0.0])
    n, dt = 40, 1e-3
    ekf.propagate_batch(np.zeros((n, 3)), np.tile(a - GRAVITY_WORLD_MPS2, (n, 1)), np.full(n, dt))
    ekf.propagate_batch(np.zeros((n, 3)), np.tile(a - GRAVITY_WORLD_MPS2, (n, 1)), np.full(n, dt))
    T = 2 * n * dt
    np.testing.assert_allclose(ekf.interval_mean_offset(), a * T / 2, atol=1e-12)
    ekf.reset_interval()
    assert np.all(ekf.interval_mean_offset() == 0.0)


def test_median_gap_sees_a_coherent_group_below_the_outlier_threshold():
    """A third of the features (box tops, a highlight) displaced by 2 sigma from the
    floor's flow: too close to be outliers, so the pull is zero, but the mean is off by
    a third of the step; the mean-median gap reports the part of it the median does not
    follow (about a quarter here: the median moves by half a sigma). Symmetric noise: a
    gap of the order of the mean's own sigma only."""
    from bench.backend import median_gap_px
    from bench.fusion.noise import mean_flow_pull_px

    rng = np.random.default_rng(7)
    n, sigma, step = 300, 0.1, 0.2
    pts = rng.uniform([0, 0], [640, 400], (n, 2))
    field = np.array([3.0, -1.0]) + (pts - [320, 200]) @ np.array([[0.002, 0.01],
                                                                   [-0.01, 0.002]])
    noise = rng.normal(0, sigma, (n, 2))
    group = np.arange(n) < n // 3
    flow = field + noise + np.where(group[:, None], [step, 0.0], 0.0)
    np.testing.assert_allclose(mean_flow_pull_px(pts, flow), 0.0, atol=0.01)
    gap = median_gap_px(pts, flow)
    assert 0.15 * step / 3 < gap[0] < step / 3 and abs(gap[1]) < 3 * sigma / np.sqrt(n)
    bigger = median_gap_px(pts, field + noise + np.where(group[:, None], [2 * step, 0.0], 0.0))
    assert bigger[0] > 2 * gap[0]  # a larger step: the median stays behind, the gap grows
    clean = median_gap_px(pts, field + noise)
    assert np.all(np.abs(clean) < 3 * sigma / np.sqrt(n))
    assert np.all(median_gap_px(pts[:6], flow[:6]) == 0.0)  # too few for the field
