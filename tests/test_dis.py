"""dis: the robust mean, per-pixel output for exact derotation, presets, photographs."""

from __future__ import annotations

import numpy as np
import pytest
from skimage import data

from bench.calib import CameraCalib
from bench.errors import ParameterError
from bench.geometry import measured_camera_velocity
from methods.dis import DisEstimator, robust_inliers
from tests.test_orb_lk import crop, run_pair, shifted


def test_robust_inliers_drop_outliers_that_bias_the_plain_mean() -> None:
    rng = np.random.default_rng(0)
    flow = rng.normal([1.5, -0.5], 0.05, (1000, 2))
    flow[:200] = rng.uniform(-20, 20, (200, 2))  # 20 % garbage
    keep = robust_inliers(flow, 3.0)
    assert np.hypot(*(flow.mean(axis=0) - [1.5, -0.5])) > 0.2
    assert np.hypot(*(flow[keep].mean(axis=0) - [1.5, -0.5])) < 0.02
    assert keep[200:].mean() > 0.98 and keep[:200].mean() < 0.05
    assert robust_inliers(flow, 0.0).all()  # k = 0: the plain mean


def test_per_pixel_output_covers_the_central_region_and_goes_to_exact_derotation() -> None:
    img = data.gravel()
    a = crop(img)
    m = run_pair(DisEstimator({"crop": 0.5, "stride": 8}), a, shifted(img, 1.25, -0.5))
    h, w = a.shape
    assert m.valid and m.points_px.shape == m.flow_px.shape == (m.n_tracked, 2)
    assert m.n_detected == len(range(h // 4, h // 4 + h // 2, 8)) * \
        len(range(w // 4, w // 4 + w // 2, 8))
    assert m.points_px[:, 0].min() >= w // 4 and m.points_px[:, 0].max() < w * 3 // 4
    np.testing.assert_allclose(m.disp_px, m.flow_px.mean(axis=0))
    cam = CameraCalib(width=w, height=h, fx=400.0, fy=400.0, cx=w / 2, cy=h / 2)
    _, how = measured_camera_velocity(calib=cam, dt_s=0.03, h_m=1.0,
                                      w_body_radps=np.zeros(3), R_b0_b1=np.eye(3),
                                      disp_px=m.disp_px, points_px=m.points_px,
                                      flow_px=m.flow_px, derotation="exact")
    assert how == "exact"


def test_a_subsampled_spread_scales_to_the_mean_of_all_samples() -> None:
    """Over COV_SAMPLES kept samples the spread comes from an even subset, scaled to N:
    within a few per cent of the spread over all of them."""
    from bench.fusion.noise import mean_flow_cov_px2
    from methods.dis.estimator import COV_SAMPLES

    img = data.gravel()
    a = crop(img, 32)
    rng = np.random.default_rng(4)
    b = np.clip(shifted(img, 0.8, 0.3, 32) + rng.normal(0, 20, a.shape), 0, 255)
    m = run_pair(DisEstimator({"stride": 1}), a, b.astype(np.uint8))
    assert m.n_tracked > 4 * COV_SAMPLES
    full = mean_flow_cov_px2(m.points_px, m.flow_px)
    np.testing.assert_allclose(np.diag(m.cov_disp_px2), np.diag(full), rtol=0.1)


def test_the_covariance_is_the_kept_samples_spread() -> None:
    """``cov_disp_px2`` is the shared spread-of-the-mean of the kept samples (as the
    trackers'), positive definite; a noisier image pair reports a larger one."""
    from bench.fusion.noise import mean_flow_cov_px2

    img = data.gravel()
    a = crop(img)
    m = run_pair(DisEstimator({"crop": 0.5, "stride": 8}), a, shifted(img, 1.25, -0.5))
    # (576 samples: all of them; more are subsampled to COV_SAMPLES and scaled to N)
    np.testing.assert_allclose(m.cov_disp_px2, mean_flow_cov_px2(m.points_px, m.flow_px))
    assert np.all(np.linalg.eigvalsh(m.cov_disp_px2) > 0)
    rng = np.random.default_rng(3)
    noisy = np.clip(shifted(img, 1.25, -0.5) + rng.normal(0, 40, a.shape), 0, 255)
    m2 = run_pair(DisEstimator({"crop": 0.5, "stride": 8}), a, noisy.astype(np.uint8))
    assert np.trace(m2.cov_disp_px2) > 2 * np.trace(m.cov_disp_px2)


@pytest.mark.parametrize("preset", ["ultrafast", "fast", "medium"])
def test_presets_measure_a_shift(preset: str) -> None:
    img = data.gravel()
    m = run_pair(DisEstimator({"preset": preset}), crop(img), shifted(img, -2.2, 0.7))
    assert m.valid and np.hypot(*(m.disp_px - [-2.2, 0.7])) < 0.1


#: Largest error allowed per photograph, px: about the maximum over 20 shifts that
#: scripts/accuracy_baselines.py reports (docs/baselines.md), with a margin.
TOL_PX = {"gravel": 0.15, "brick": 0.4, "grass": 0.12, "camera": 0.1}


@pytest.mark.parametrize("name", sorted(TOL_PX))
def test_subpixel_accuracy_on_photographs(name: str) -> None:
    img = getattr(data, name)()
    rng = np.random.default_rng(1)
    est = DisEstimator()
    for du, dv in rng.uniform(-3, 3, (3, 2)):
        m = run_pair(est, crop(img), shifted(img, du, dv))
        assert m.valid
        err = np.hypot(*(m.disp_px - [du, dv]))
        assert err < TOL_PX[name], f"{name}: shift ({du:.3f}, {dv:.3f}) measured {m.disp_px}"


def test_bad_parameters_are_refused() -> None:
    for bad in ({"preset": "slow"}, {"crop": 0.0}, {"stride": 0}, {"outlier_k": -1.0},
                {"min_inlier_frac": 1.5}, {"finest_scale": -2}, {"variational_iters": -2}):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            DisEstimator(bad)
