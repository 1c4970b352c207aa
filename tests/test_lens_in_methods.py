"""Lens distortion inside the methods: eq. 15 in ideal pinhole pixels.

A photograph translated by a known amount in the ideal (pinhole) image and rendered
through a barrel lens (k1 = -0.3): every front-end must measure the ideal translation
when given the distorted calibration, and measures it wrongly when told the lens is a
pinhole (what they did before they read the distortion). Without distortion nothing is
undistorted, so pinhole results are bit-identical.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.ndimage import fourier_shift
from skimage import data

from bench.calib import CameraCalib
from bench.estimator import Frame, ImuBatch
from bench.tracking import ideal_flow, tracked_measurement
from methods.dis import DisEstimator
from methods.fpc import PhaseCorrelationEstimator
from methods.orb_lk import OrbLkEstimator
from methods.px4flow import Px4FlowEstimator
from methods.rlof import RlofEstimator
from methods.rlof.estimator import has_rlof
from methods.shitomasi_lk import ShiTomasiLkEstimator

SIDE = 256  # camera image side, px; the photograph (512 px) is the ideal canvas around it
BARREL = CameraCalib(width=SIDE, height=SIDE, fx=256.0, fy=256.0, cx=127.5, cy=127.5,
                     distortion=(-0.3, 0.0, 0.0, 0.0, 0.0))
PINHOLE = dataclasses.replace(BARREL, distortion=(0.0,) * 5)
SHIFT = (2.6, -1.7)  # ideal-image translation of the content, px

METHODS = {
    "orb_lk": lambda: OrbLkEstimator(),
    "shitomasi_lk": lambda: ShiTomasiLkEstimator(),
    "rlof": lambda: RlofEstimator(),
    "fpc": lambda: PhaseCorrelationEstimator({"crop": 0.8}),
    "dis": lambda: DisEstimator(),
    # a lattice over the whole frame (full resolution), median aggregate: no per-block data
    "px4flow": lambda: Px4FlowEstimator({"downscale": 1, "spacing_px": 40, "block_px": 16}),
}


def _through_lens(canvas: np.ndarray, calib: CameraCalib) -> np.ndarray:
    """The camera's distorted image of an ideal ``canvas`` centred on the optical axis."""
    vv, uu = np.mgrid[0:calib.height, 0:calib.width].astype(np.float64)
    ideal = calib.undistort_points_px(np.stack([uu.ravel(), vv.ravel()], axis=1))
    off = np.array([(canvas.shape[1] - calib.width) / 2, (canvas.shape[0] - calib.height) / 2])
    m = (ideal + off).astype(np.float32).reshape(calib.height, calib.width, 2)
    return cv2.remap(canvas, m[..., 0], m[..., 1], cv2.INTER_CUBIC)


def _pair(calib: CameraCalib) -> tuple[np.ndarray, np.ndarray]:
    img = data.gravel().astype(float)
    moved = np.fft.ifft2(fourier_shift(np.fft.fft2(img), SHIFT[::-1])).real
    return tuple(_through_lens(np.clip(np.rint(x), 0, 255).astype(np.uint8), calib)
                 for x in (img.astype(np.uint8), moved))


def _measure(est, calib: CameraCalib, a: np.ndarray, b: np.ndarray):
    est.reset(calib)
    frames = [Frame(index=k, t_ns=k * 10_000_000, image=im, imu=ImuBatch.empty(),
                    dt_s=None if k == 0 else 0.01) for k, im in enumerate((a, b))]
    assert not est.process(frames[0]).valid
    m = est.process(frames[1])
    assert m.valid
    return m


@pytest.fixture(scope="module")
def barrel_pair():
    return _pair(BARREL)


@pytest.mark.parametrize("name", list(METHODS))
def test_distorted_lens_gives_the_ideal_translation(name, barrel_pair) -> None:
    if name == "rlof" and not has_rlof():
        pytest.skip("no contrib RLOF in this OpenCV build")
    a, b = barrel_pair
    with_lens = _measure(METHODS[name](), BARREL, a, b)
    ignored = _measure(METHODS[name](), PINHOLE, a, b)  # the lens taken as a pinhole
    err = np.hypot(*(with_lens.disp_px - SHIFT))
    err_ignored = np.hypot(*(ignored.disp_px - SHIFT))
    assert err < 0.15, f"{name}: {with_lens.disp_px} for {SHIFT}"
    assert err < 0.5 * err_ignored, f"{name}: {err:.3f} px vs {err_ignored:.3f} ignoring it"
    if with_lens.flow_px is not None:  # per-feature data stay as observed
        np.testing.assert_allclose(with_lens.disp_px, ideal_flow(
            with_lens.points_px, with_lens.flow_px, BARREL)[1].mean(axis=0), atol=1e-9)
        assert ideal_flow(with_lens.points_px, with_lens.flow_px, BARREL)[2].all()


@pytest.mark.parametrize("name", list(METHODS))
def test_pinhole_measurement_is_the_plain_one(name) -> None:
    """k = 0: nothing undistorted, the same numbers as the observed-pixel computation."""
    if name == "rlof" and not has_rlof():
        pytest.skip("no contrib RLOF in this OpenCV build")
    img = data.gravel()
    a = np.ascontiguousarray(img[100:356, 100:356])
    b = np.ascontiguousarray(img[102:358, 97:353])
    m = _measure(METHODS[name](), PINHOLE, a, b)
    m_none = _measure(METHODS[name](), PINHOLE, a, b)
    assert np.array_equal(m.disp_px, m_none.disp_px)
    if m.flow_px is not None:
        assert np.array_equal(m.disp_px, m.flow_px.mean(axis=0))


def test_ideal_flow_is_the_identity_without_distortion() -> None:
    rng = np.random.default_rng(0)
    p, f = rng.uniform(0, 256, (50, 2)), rng.normal(0, 2, (50, 2))
    for cam in (None, PINHOLE):
        p2, f2, valid = ideal_flow(p, f, cam)
        assert p2 is p and f2 is f and valid is None
    p3, f3, valid = ideal_flow(p, f, BARREL)
    assert not np.allclose(f3, f)
    p, f = p[valid], f[valid]  # the random ones near the corners are outside the model
    f3 = f3[valid]
    ok = np.ones(50, bool)
    m0 = tracked_measurement(1, p, p + f, ok, min_tracked=8)
    m1 = tracked_measurement(1, p, p + f, ok, min_tracked=8, camera=PINHOLE)
    for k in ("disp_px", "cov_disp_px2", "points_px", "flow_px"):
        assert np.array_equal(getattr(m0, k), getattr(m1, k)), k
    ok = np.ones(len(p), bool)
    m0 = tracked_measurement(1, p, p + f, ok, min_tracked=8)
    m2 = tracked_measurement(1, p, p + f, ok, min_tracked=8, camera=BARREL)
    assert m2.n_tracked == len(p) and m2.diagnostics["n_outside_lens"] == 0
    np.testing.assert_array_equal(m2.flow_px, m0.flow_px)  # per-feature data as observed
    np.testing.assert_allclose(m2.disp_px, f3.mean(axis=0))


def test_points_beyond_the_fold_of_a_strong_barrel_model_are_dropped() -> None:
    """k1 = -0.3 folds back at r = 0.70 (normalised): a distorted radius beyond that has no
    inverse, so a feature there is dropped instead of undistorted to nonsense."""
    cam = CameraCalib(width=240, height=160, fx=150.0, fy=150.0, cx=120.0, cy=80.0,
                      distortion=(-0.3, 0.0, 0.0, 0.0, 0.0))
    r_fold = np.sqrt(1 / (3 * 0.3)) * (1 - 0.3 / (3 * 0.3)) * 150.0  # max distorted radius, px
    p = np.array([[120.0, 80.0], [120.0 + 0.9 * r_fold, 80.0], [2.0, 2.0], [238.0, 158.0]])
    f = np.full((4, 2), 0.5)
    _, _, valid = ideal_flow(p, f, cam)
    assert valid.tolist() == [True, True, False, False]
    m = tracked_measurement(1, np.tile(p, (3, 1)), np.tile(p + f, (3, 1)), np.ones(12, bool),
                            min_tracked=4, camera=cam)
    assert m.valid and m.n_tracked == 6 and m.diagnostics["n_outside_lens"] == 6
    assert len(m.points_px) == len(m.flow_px) == 6
