"""The camera-noise model's terms for what the robust spread cannot see: the pull of
features that move differently (a moving object), errors shared between features,
errors correlated from frame to frame, and slow errors (the bias states). Each test has a
filter that ignores the term fail the consistency check that the model passes."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_fusion_noise import PROP, _disp_log

from bench.backend import feature_corr_factor, run_backend, time_corr_factor
from bench.fusion.noise import mean_flow_cov_px2, mean_flow_pull_px
from bench.metrics import evaluate, nees_per_sample

#: The tests' filter: thesis derotation of the mean flow, no floor (PROP), none of the
#: terms unless a test turns it on.
BASE = {**PROP, "cam_outlier_pull": False, "cam_feature_corr": 0.0, "cam_time_corr": 0.0,
        "cam_median_gap": False}


def _features(rng: np.random.Generator, disp: np.ndarray, n: int = 200, sigma: float = 0.3,
              obj: tuple[float, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points with flows ``disp + N(0, sigma^2)``; ``obj = (fraction, offset)``: that
    fraction of them moves by ``offset`` more (features on a moving object)."""
    pts = rng.uniform([0, 0], [320, 240], (n, 2))
    flow = disp + rng.normal(0.0, sigma, (n, 2))
    if obj is not None:
        k = int(obj[0] * n)
        flow[:k] += obj[1]
    return pts, flow


def test_pull_is_the_outliers_share_of_the_mean():
    rng = np.random.default_rng(0)
    pts, flow = _features(rng, np.array([2.0, -1.0]), n=400, sigma=0.2,
                          obj=(0.2, np.array([4.0, 3.0])))
    pull = mean_flow_pull_px(pts, flow)
    np.testing.assert_allclose(pull, 0.2 * np.array([4.0, 3.0]), atol=0.05)
    # the robust spread does not see it: the covariance of the mean stays ~0.2^2 / N
    assert np.sqrt(mean_flow_cov_px2(pts, flow)[0, 0]) < 0.02
    clean = mean_flow_pull_px(*_features(rng, np.array([2.0, -1.0]), n=400, sigma=0.2))
    assert np.all(np.abs(clean) < 0.01)
    assert np.all(mean_flow_pull_px(pts[:5], flow[:5]) == 0.0)  # too few to tell


def test_correlation_factors():
    assert feature_corr_factor(100, 0.0) == 1.0
    assert feature_corr_factor(1, 0.3) == 1.0
    assert feature_corr_factor(101, 0.25) == 26.0  # var = S ((1 - c) / N + c)
    assert time_corr_factor(0.0) == 1.0 and time_corr_factor(0.5) == 3.0


def _with_features(log, ms, seed: int, obj_frames: range, obj_offset: np.ndarray):
    """The measurements of ``_disp_log`` as per-feature data: 200 features about each
    frame's displacement, 15 % of them on a moving object during ``obj_frames``; the
    measurement is their mean (eq. 15) with the shared tracker's covariance."""
    rng = np.random.default_rng(seed)
    out = [ms[0]]
    for k, m in enumerate(ms[1:], start=1):
        obj = (0.15, obj_offset) if k in obj_frames else None
        pts, flow = _features(rng, np.asarray(m.disp_px), sigma=1.0, obj=obj)
        out.append(dataclasses.replace(m, disp_px=flow.mean(axis=0), points_px=pts,
                                       flow_px=flow, n_tracked=len(flow),
                                       cov_disp_px2=mean_flow_cov_px2(pts, flow)))
    return out


def test_a_moving_object_is_covered_by_the_pull_term():
    """A moving object under 15 % of the features for 40 frames, 20 px faster than the
    floor, biases the mean flow by 3 px: without the pull term the filter follows it
    at the spread's confidence (0.07 px) and its NEES leaves the band; with it the
    filter stays in band. The mean-median gap alone (the pull off) covers it too: the
    object's features are far from the floor's, so the median stays with the floor."""
    nees = {"pull": [], "none": [], "gap": []}
    for seed in range(3):
        log, ms = _disp_log(seed, lambda k: 0.0, duration_s=5.0)
        feats = _with_features(log, ms, seed, range(40, 80), np.array([20.0, 0.0]))
        for name, on, gap in (("pull", True, False), ("none", False, False),
                              ("gap", False, True)):
            res = run_backend(log, feats, {**BASE, "cam_outlier_pull": on,
                                           "cam_median_gap": gap})
            nees[name].append(np.nanmean(nees_per_sample(res.estimate, log.groundtruth,
                                                         res.P)[10:]))
    pull, none, gap = (np.mean(nees[k]) for k in ("pull", "none", "gap"))
    assert 0.5 * 9 < pull < 2 * 9, nees
    assert 0.5 * 9 < gap < 2 * 9, nees
    assert none > 2 * 9, nees


def test_frame_to_frame_correlated_noise_needs_the_time_factor():
    """Pixel noise that is AR(1) with rho = 0.8 frame to frame: told its per-frame sigma
    only, the filter averages it as if white and its NEES leaves the band; with
    ``cam_time_corr = 0.8`` (the variance of a long average, ``(1 + rho) / (1 - rho)``)
    it stays in band."""
    rho, sigma = 0.8, 0.4
    nees = {"white": [], "ar1": []}
    for seed in range(3):
        log, ms = _disp_log(seed, lambda k: 0.0, duration_s=5.0)
        rng = np.random.default_rng(50 + seed)
        e = np.zeros(2)
        noisy = [ms[0]]
        for m in ms[1:]:
            e = rho * e + np.sqrt(1 - rho ** 2) * rng.normal(0.0, sigma, 2)
            noisy.append(dataclasses.replace(m, disp_px=np.asarray(m.disp_px) + e,
                                             cov_disp_px2=np.eye(2) * sigma ** 2))
        for name, r in (("white", 0.0), ("ar1", rho)):
            res = run_backend(log, noisy, {**BASE, "cam_time_corr": r})
            nees[name].append(np.nanmean(nees_per_sample(res.estimate, log.groundtruth,
                                                         res.P)[10:]))
    white, ar1 = np.mean(nees["white"]), np.mean(nees["ar1"])
    assert 0.5 * 9 < ar1 < 2 * 9, nees
    assert white > ar1 and white > 2 * 9, nees


def test_a_slow_camera_error_needs_the_bias_states():
    """Pixel noise whose share ``f = 0.6`` is first-order Gauss-Markov with a 2 s
    correlation time (the rest white), its total per-frame sigma reported: a filter that
    averages it as white leaves the band; the lag-1 factor at the noise's own lag-1
    correlation helps but stays further from 9 dof; with the bias states
    (``cam_bias_frac = 0.6``, ``cam_bias_tau_s = 2``) it is in band, and its velocity is
    no worse."""
    f, tau, sigma = 0.6, 2.0, 0.4
    nees = {"white": [], "lag1": [], "bias": []}
    rmse = {"white": [], "bias": []}
    for seed in range(3):
        log, ms = _disp_log(seed, lambda k: 0.0, duration_s=6.0)
        rng = np.random.default_rng(70 + seed)
        dt = float(np.median(np.diff(log.frame_t_ns))) * 1e-9
        a = np.exp(-dt / tau)
        b = rng.normal(0.0, 1.0, 2)
        noisy = [ms[0]]
        for m in ms[1:]:
            b = a * b + np.sqrt(1 - a ** 2) * rng.normal(0.0, 1.0, 2)
            e = sigma * (np.sqrt(f) * b + np.sqrt(1 - f) * rng.normal(0.0, 1.0, 2))
            noisy.append(dataclasses.replace(m, disp_px=np.asarray(m.disp_px) + e,
                                             cov_disp_px2=np.eye(2) * sigma ** 2))
        lag1 = f * a  # the noise's own lag-1 autocorrelation
        for name, conf in (("white", {}), ("lag1", {"cam_time_corr": lag1}),
                           ("bias", {"cam_bias_frac": f, "cam_bias_tau_s": tau})):
            res = run_backend(log, noisy, {**BASE, **conf})
            nees[name].append(np.nanmean(nees_per_sample(res.estimate, log.groundtruth,
                                                         res.P)[10:]))
            if name in rmse:
                rmse[name].append(evaluate(res, log.groundtruth)["vel_rmse_mps"])
    white, lag1, bias = (np.mean(nees[k]) for k in ("white", "lag1", "bias"))
    assert 0.5 * 9 < bias < 2 * 9, nees
    assert white > 2 * 9, nees
    assert abs(np.log(bias / 9)) < abs(np.log(lag1 / 9)), nees
    assert np.mean(rmse["bias"]) <= 1.05 * np.mean(rmse["white"]), rmse


def test_clutter_under_the_range_is_not_forced_in():
    """An object 0.3 m tall under the range sensor for 1.5 s: the readings are rejected
    and agree, but forcing them in (gating_recover_range) turns them into a 0.3 m
    height error at the range's 1 cm sigma; without range recovery p_z stays on the
    floor (the IMU holds it until the object has passed)."""
    from test_fusion import CONSISTENT, simulate

    log, ms = simulate(4, duration_s=4.0)
    r = log.range.values.copy()
    t = (log.range.t_ns - log.range.t_ns[0]) * 1e-9
    r[(t > 1.0) & (t < 2.5), 0] -= 0.3
    cluttered = dataclasses.replace(log, range=dataclasses.replace(log.range, values=r))
    conf = {**CONSISTENT, "gating": True}
    err = {}
    for on in (False, True):
        res = run_backend(cluttered, ms, {**conf, "gating_recover_range": on})
        gt = np.interp(res.t_ns, log.groundtruth.t_ns, log.groundtruth.p_world_m[:, 2])
        err[on] = (np.max(np.abs(res.estimate.p_world_m[:, 2] - gt)),
                   res.stats["n_range_forced"], res.stats["n_range_rejected"])
    assert err[False][1] == 0 and err[False][2] > 30 and err[False][0] < 0.05, err
    assert err[True][1] >= 1 and err[True][0] > 0.2, err


def test_the_derotations_gyro_bias_is_in_the_camera_jacobian():
    """The flow is derotated with the filter's own bias-corrected gyro, so its error
    contains ``J_w db_g``: with that column in H the filter is consistent under a
    gyro-bias uncertainty of 0.02 rad/s; without it (v0.3) it is far outside the band."""
    from test_fusion_noise import PROP

    nees = {True: [], False: []}
    for seed in range(3):
        log, ms = _disp_log(seed, lambda k: 0.1, duration_s=6.0)
        for on in (True, False):
            res = run_backend(log, ms, {**PROP, "cam_derotation_bias": on,
                                        "init_sigma_bg_radps": 0.02})
            nees[on].append(np.nanmean(nees_per_sample(res.estimate, log.groundtruth,
                                                       res.P)[10:]))
    assert 0.3 * 9 < np.mean(nees[True]) < 2 * 9, nees
    assert np.mean(nees[False]) > 5 * 9, nees
