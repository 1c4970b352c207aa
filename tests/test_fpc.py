"""fpc: against cv2.phaseCorrelate and scikit-image, sub-pixel accuracy, caching, a tiny log."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage import data
from skimage.registration import phase_cross_correlation

from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, ImuBatch, Measurement
from bench.logio import open_log
from methods.fpc import PhaseCorrelationEstimator, phase_correlate, phasecorr
from tests.conftest import make_tiny_log
from tests.test_orb_lk import calib_for, crop, frame, run_pair, shifted

#: The whole frame, no peak-energy threshold: the textbook configuration.
FULL = {"crop": 1.0, "min_peak": 0.0}


def test_surface_matches_a_float64_reference() -> None:
    # the normalised cross-power spectrum and its inverse, straight from the definition
    rng = np.random.default_rng(0)
    a = rng.random((64, 96))
    b = np.roll(a, (5, -7), axis=(0, 1)) + 0.1 * rng.random((64, 96))
    Fa, Fb = np.fft.fft2(a - a.mean()), np.fft.fft2(b - b.mean())
    C = Fb * np.conj(Fa)
    C[0, 0] = 0.0  # the mean carries no shift
    ref = np.fft.ifft2(C / np.maximum(np.abs(C), 1e-300)).real
    R = phasecorr.cross_power(phasecorr.spectrum(a, None), phasecorr.spectrum(b, None))
    r = phasecorr.correlation_surface(R, a.shape)
    np.testing.assert_allclose(r, ref, atol=2e-5)


@pytest.mark.parametrize("shift", [(3, -5), (-11, 0), (17, 23)])
def test_integer_circular_shifts_agree_with_cv2_and_skimage(shift) -> None:
    img = data.camera()[::2, ::2].astype(np.float64)
    dv, du = shift
    moved = np.roll(img, (dv, du), axis=(0, 1))
    ours = phase_correlate(img, moved, window=False).shift_px
    (cx, cy), _ = cv2.phaseCorrelate(img, moved)
    sk, _, _ = phase_cross_correlation(moved, img, normalization="phase")
    np.testing.assert_allclose(ours, [du, dv], atol=1e-6)
    np.testing.assert_allclose([cx, cy], [du, dv], atol=0.01)
    np.testing.assert_allclose(sk[::-1], [du, dv], atol=1e-9)  # skimage: (row, col)


@pytest.mark.parametrize("name", ["gravel", "camera"])
def test_fractional_shifts_against_cv2_and_skimage(name: str) -> None:
    # same windowed inputs for all three; skimage refines by a 1/100 px upsampled DFT,
    # cv2 by a 5x5 weighted centroid (coarse: it is biased towards the integer peak)
    img = getattr(data, name)()
    rng = np.random.default_rng(2)
    for du, dv in rng.uniform(-3, 3, (3, 2)):
        a, b = crop(img), shifted(img, du, dv)
        win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
        fa = (a - np.average(a, weights=win)) * win
        fb = (b - np.average(b, weights=win)) * win
        ours = phase_correlate(a, b).shift_px
        (cx, cy), _ = cv2.phaseCorrelate(fa, fb)
        sk = phase_cross_correlation(fb, fa, upsample_factor=100, normalization="phase")[0]
        truth = np.array([du, dv])
        err_ours = np.hypot(*(ours - truth))
        err_sk = np.hypot(*(sk[::-1] - truth))
        err_cv = np.hypot(cx - du, cy - dv)
        assert err_ours < 0.01 and err_sk < 0.02, (err_ours, err_sk)
        assert np.hypot(*(ours - sk[::-1])) < 0.02
        assert err_cv < 0.6 and err_ours < err_cv


@pytest.mark.parametrize(("name", "tol"), [("gravel", 0.01), ("brick", 0.03), ("grass", 0.01),
                                           ("camera", 0.01), ("moon", 0.06)])
def test_subpixel_accuracy_on_photographs(name: str, tol: float) -> None:
    img = getattr(data, name)()
    rng = np.random.default_rng(1)
    est = PhaseCorrelationEstimator()
    for du, dv in rng.uniform(-3, 3, (3, 2)):
        m = run_pair(est, crop(img), shifted(img, du, dv))
        assert m.valid and m.diagnostics["psr"] > 50
        assert np.hypot(*(m.disp_px - [du, dv])) < tol, (name, du, dv, m.disp_px)


def test_upsampled_dft_refinement_is_within_its_grid() -> None:
    img = data.grass()
    est = PhaseCorrelationEstimator({"subpixel": "upsample", "upsample_factor": 50})
    m = run_pair(est, crop(img), shifted(img, -2.37, 1.61))
    np.testing.assert_allclose(m.disp_px, [-2.37, 1.61], atol=0.5 / 50 + 0.005)
    m = run_pair(PhaseCorrelationEstimator({"subpixel": "integer"}), crop(img),
                 shifted(img, -2.37, 1.61))
    np.testing.assert_array_equal(m.disp_px, [-2, 2])


def test_unrelated_frames_are_invalid_and_related_ones_valid() -> None:
    rng = np.random.default_rng(3)
    a = rng.integers(0, 256, (240, 320), dtype=np.uint8)
    b = rng.integers(0, 256, (240, 320), dtype=np.uint8)
    assert not run_pair(PhaseCorrelationEstimator(), a, b).valid
    m = run_pair(PhaseCorrelationEstimator(FULL), a, b)
    assert not m.valid and m.diagnostics["psr"] < PhaseCorrelationEstimator.default_conf[
        "min_psr"]
    assert m.diagnostics["peak"] < 0.05
    img = data.brick()
    m = run_pair(PhaseCorrelationEstimator(), crop(img), shifted(img, 0.5, 0.5))
    assert m.valid and m.diagnostics["peak"] > 0.5


def test_spectrum_is_computed_once_per_frame(monkeypatch) -> None:
    img = data.gravel()
    seq = [crop(img), shifted(img, 0.7, -0.2), shifted(img, 1.9, 0.4)]
    calls = []
    real = phasecorr.spectrum
    monkeypatch.setattr(phasecorr, "spectrum", lambda *a: calls.append(1) or real(*a))
    est = PhaseCorrelationEstimator(FULL)
    est.reset(calib_for(seq[0]))
    ms = [est.process(frame(k, im)) for k, im in enumerate(seq)]
    assert len(calls) == 3  # one forward transform per frame: the previous one is reused
    monkeypatch.setattr(phasecorr, "spectrum", real)
    for k in (1, 2):
        np.testing.assert_allclose(ms[k].disp_px, phase_correlate(seq[k - 1], seq[k]).shift_px,
                                   atol=1e-9)
    np.testing.assert_allclose(ms[2].disp_px, [1.2, 0.6], atol=0.01)


def test_downscale_and_sigma() -> None:
    img = data.gravel()
    est = PhaseCorrelationEstimator({"downscale": 2, "sigma_k_px": 3.0})
    m = run_pair(est, crop(img), shifted(img, 2.6, -1.3))
    np.testing.assert_allclose(m.disp_px, [2.6, -1.3], atol=0.1)
    np.testing.assert_allclose(m.sigma_px, 3.0 / m.diagnostics["psr"])
    assert run_pair(PhaseCorrelationEstimator(), crop(img), crop(img)).sigma_px is None


def test_bad_configuration_and_input_raise_clear_errors() -> None:
    with pytest.raises(ParameterError, match="window must be one of"):
        PhaseCorrelationEstimator({"window": "hamming"})
    with pytest.raises(ParameterError, match="subpixel"):
        PhaseCorrelationEstimator({"subpixel": "gauss"})
    with pytest.raises(ParameterError, match="downscale"):
        PhaseCorrelationEstimator({"downscale": 0})
    est = PhaseCorrelationEstimator()
    img = crop(data.gravel())
    with pytest.raises(BenchError, match="reset"):
        est.process(frame(0, img))
    est.reset(calib_for(img))
    with pytest.raises(BenchError, match="uint8"):
        est.process(frame(0, np.zeros((10, 10, 3), np.uint8)))
    est.process(frame(0, img))
    with pytest.raises(BenchError, match="expected"):
        est.process(frame(1, img[:, :200]))
    est = PhaseCorrelationEstimator({"downscale": 64})
    est.reset(calib_for(img))
    with pytest.raises(BenchError, match="downscale"):
        est.process(frame(0, img))


def test_tiny_log_displacement_matches_the_flight(tmp_path) -> None:
    # see test_orb_lk: features (and the whole image) move (+0.3, +0.1) f / 30 px per frame
    log = open_log(make_tiny_log(tmp_path, n_frames=6, width=320, height=200))
    cam = log.calib.camera
    est = PhaseCorrelationEstimator()
    est.reset(cam)
    ms = [est.process(f) for f in log.iter_frames()]
    assert not ms[0].valid and all(m.valid for m in ms[1:])
    expected = np.array([0.3 * cam.fx, 0.1 * cam.fy]) / 30.0
    disp = np.array([m.disp_px for m in ms[1:]])
    np.testing.assert_allclose(disp, np.broadcast_to(expected, disp.shape), atol=0.05)


def test_central_crop_reduces_yaw_smear() -> None:
    # a 1 degree rotation about the image centre plus a shift: the flow grows with the
    # radius, so a central crop sees a purer translation (and a stronger peak)
    for name in ("gravel", "camera"):
        img = getattr(data, name)()
        h, w = img.shape
        M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 1.0, 1.0)
        M[:, 2] += [1.5, -0.8]
        a, b = crop(img), crop(cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR))
        full = run_pair(PhaseCorrelationEstimator(FULL), a, b)
        small = run_pair(PhaseCorrelationEstimator({"crop": 0.35}), a, b)
        err_full = np.hypot(*(full.disp_px - [1.5, -0.8]))
        err_small = np.hypot(*(small.disp_px - [1.5, -0.8]))
        assert err_small < 0.25 and err_small < err_full / 2, (name, err_small, err_full)
        assert small.diagnostics["peak"] > full.diagnostics["peak"]
    with pytest.raises(ParameterError, match="crop"):
        PhaseCorrelationEstimator({"crop": 0.0})
    m = run_pair(PhaseCorrelationEstimator({"min_peak": 2.0}), a, b)
    assert not m.valid and "peak" in m.diagnostics


def _turned_pair(theta_rad: float, conf: dict) -> Measurement:
    """fpc on a photograph and the same view turned by ``theta_rad`` about the optical
    axis (the principal point), with a gyro that reports that turn over the interval."""
    img = crop(data.gravel(), 96)
    cal = calib_for(img)
    rot = cv2.getRotationMatrix2D((cal.cx, cal.cy), np.degrees(theta_rad), 1.0)
    turned = cv2.warpAffine(img, rot, img.shape[::-1], flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)
    dt = 0.01
    w_b = np.asarray(cal.R_body_camera) @ np.array([0.0, 0.0, theta_rad / dt])
    imu = ImuBatch(t_ns=np.array([5_000_000, 10_000_000]), gyro_body_radps=np.tile(w_b, (2, 1)),
                   accel_body_mps2=np.tile([0.0, 0.0, 9.81], (2, 1)))
    est = PhaseCorrelationEstimator(conf)
    est.reset(cal)
    est.process(frame(0, img))
    return est.process(Frame(index=1, t_ns=10_000_000, image=turned, imu=imu, dt_s=dt))


YAW_ONLY = {"cov_k": 0.0, "cov_floor_px": 0.0, "cov_yaw_k": 1.0, "min_psr": 0.0,
            "min_peak": 0.0}


def test_yaw_smear_term_grows_with_the_turn_and_vanishes_without_it() -> None:
    small, big = _turned_pair(0.01, YAW_ONLY), _turned_pair(0.02, YAW_ONLY)
    np.testing.assert_allclose(small.diagnostics["yaw_rad"], 0.01, rtol=1e-9)
    assert np.trace(small.cov_disp_px2) > 0
    np.testing.assert_allclose(big.cov_disp_px2, 4 * small.cov_disp_px2, rtol=1e-9)
    still = _turned_pair(0.0, YAW_ONLY)
    np.testing.assert_allclose(still.cov_disp_px2, 0.0, atol=1e-15)
    # the rotational flow's second moments over the crop: without a window, those of
    # the pixel grid about the centre, ((n^2 - 1) / 12 per axis)
    flat = _turned_pair(0.02, {**YAW_ONLY, "window": "none", "crop": 1.0})
    h, w = crop(data.gravel(), 96).shape
    np.testing.assert_allclose(np.diag(flat.cov_disp_px2),
                               0.02 ** 2 * np.array([(h * h - 1) / 12, (w * w - 1) / 12]),
                               rtol=1e-9)
    # a turn of 0.05 rad moves the crop's rim by several px: the single shift then
    # misses by more than the peak term says, and within the smear's spread
    turn = _turned_pair(0.05, {**YAW_ONLY, "cov_k": 1.0})
    peak_only = _turned_pair(0.05, {**YAW_ONLY, "cov_k": 1.0, "cov_yaw_k": 0.0})
    e = turn.disp_px  # the true shift is 0
    assert e @ np.linalg.solve(peak_only.cov_disp_px2, e) > 9.0
    assert e @ np.linalg.solve(turn.cov_disp_px2, e) < 9.0


def test_covariance_terms_add_and_switch_off() -> None:
    from methods.fpc.estimator import disp_covariance

    m = _turned_pair(0.02, {"cov_k": 2.0, "cov_floor_px": 0.3, "cov_yaw_k": 0.5,
                            "min_psr": 0.0, "min_peak": 0.0})
    d = m.diagnostics
    want = (np.diag([(2 * d["peak_sd_u_px"]) ** 2 + 0.09, (2 * d["peak_sd_v_px"]) ** 2 + 0.09])
            + 0.25 * np.array([[d["cov_yaw_u_px2"], d["cov_yaw_uv_px2"]],
                               [d["cov_yaw_uv_px2"], d["cov_yaw_v_px2"]]]))
    np.testing.assert_allclose(m.cov_disp_px2, want, rtol=1e-12)
    np.testing.assert_allclose(disp_covariance(d, k=2.0, floor_px=0.3, yaw_k=0.5), want)
    assert disp_covariance(d, k=0.0, floor_px=0.0, yaw_k=0.0) is None
    # no IMU samples: no turn is known, the yaw term is left out (not guessed)
    plain = run_pair(PhaseCorrelationEstimator({"cov_k": 0.0, "cov_floor_px": 0.3}),
                     crop(data.gravel()), shifted(data.gravel(), 1.5, 0.5))
    assert np.isnan(plain.diagnostics["yaw_rad"])
    np.testing.assert_allclose(plain.cov_disp_px2, 0.09 * np.eye(2))
    with pytest.raises(ParameterError, match="cov_yaw_k"):
        PhaseCorrelationEstimator({"cov_yaw_k": -1.0})


def test_a_stored_pass_re_weighted_offline_equals_the_plug_in() -> None:
    """scripts/fusion_calibrate.py stores fpc with every covariance piece at unit weight
    and rebuilds the covariance for any weights: the same as the plug-in run with them."""
    from scripts.fusion_calibrate import FPC_STORED, _adjusted, fpc_weights

    stored = _turned_pair(0.03, {**FPC_STORED, "min_psr": 0.0, "min_peak": 0.0})
    rec = {"method": "fpc", "log": "x", "measurements": [stored]}
    for w in (fpc_weights(), fpc_weights(1.0, 0.3, 0.0), fpc_weights(0.0, 0.0, 1.0)):
        direct = _turned_pair(0.03, {**w, "min_psr": 0.0, "min_peak": 0.0})
        (rebuilt,) = _adjusted(rec, fpc=w, drop_cov=False)
        np.testing.assert_allclose(rebuilt.cov_disp_px2, direct.cov_disp_px2, rtol=1e-12)
    (bare,) = _adjusted(rec, fpc=fpc_weights(0.0, 0.0, 0.0), drop_cov=False)
    assert bare.cov_disp_px2 is None
