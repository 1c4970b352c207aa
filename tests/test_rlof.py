"""rlof: the contrib build alone provides cv2, the shared ORB candidates, sub-pixel
accuracy on photographs, the forward-backward option."""

from __future__ import annotations

from importlib import metadata

import cv2
import numpy as np
import pytest
from skimage import data

from bench.errors import ParameterError
from methods.orb_lk import OrbLkEstimator
from methods.rlof import RlofEstimator
from tests.test_orb_lk import crop, run_pair, shifted


def test_only_the_contrib_build_is_installed() -> None:
    """Both wheels install a cv2 package; whichever came last wins, so the plain one
    next to contrib can silently remove cv2.optflow (docs/baselines.md, OpenCV build)."""
    assert metadata.version("opencv-contrib-python-headless")
    for plain in ("opencv-python-headless", "opencv-python", "opencv-contrib-python"):
        with pytest.raises(metadata.PackageNotFoundError):
            metadata.version(plain)
    assert hasattr(cv2.optflow, "calcOpticalFlowSparseRLOF")


def test_tracks_the_shared_orb_candidates() -> None:
    img = data.gravel()
    a, b = crop(img), shifted(img, 1.3, -0.4)
    ref = run_pair(OrbLkEstimator(), a, b)
    m = run_pair(RlofEstimator({"n_features": OrbLkEstimator().conf["n_features"]}), a, b)
    assert m.n_detected == ref.n_detected > 100  # the same ORB candidates at the same count
    own = run_pair(RlofEstimator(), a, b)  # the default: its own, smaller budget
    assert own.n_detected == RlofEstimator().conf["n_features"] < ref.n_detected
    assert m.points_px.shape == m.flow_px.shape == (m.n_tracked, 2)
    np.testing.assert_allclose(m.disp_px, m.flow_px.mean(axis=0))


@pytest.mark.parametrize("name", ["gravel", "brick", "grass", "camera"])
def test_subpixel_accuracy_on_photographs(name: str) -> None:
    img = getattr(data, name)()
    rng = np.random.default_rng(1)
    est = RlofEstimator()
    for du, dv in rng.uniform(-3, 3, (3, 2)):
        m = run_pair(est, crop(img), shifted(img, du, dv))
        assert m.valid and m.n_tracked > 100
        err = np.hypot(*(m.disp_px - [du, dv]))
        assert err < 0.06, f"{name}: shift ({du:.3f}, {dv:.3f}) measured {m.disp_px}"


def test_forward_backward_check_rejects_an_occluder() -> None:
    img = data.gravel()
    a, b = crop(img), shifted(img, 1.4, -0.7)
    b[50:200, 50:200] = np.random.default_rng(0).integers(0, 256, (150, 150))
    plain = run_pair(RlofEstimator(), a, b)
    fb = run_pair(RlofEstimator({"fb_threshold_px": 0.5}), a, b)
    assert fb.n_tracked < plain.n_tracked
    assert np.hypot(*(fb.disp_px - [1.4, -0.7])) < np.hypot(*(plain.disp_px - [1.4, -0.7]))


def test_cross_support_region_runs_on_grey_frames_and_bad_parameters_are_refused() -> None:
    img = data.gravel()
    m = run_pair(RlofEstimator({"support_region": "cross"}), crop(img), shifted(img, 1.0, 0.5))
    assert m.valid and np.hypot(*(m.disp_px - [1.0, 0.5])) < 0.1
    for bad in ({"solver": "fast"}, {"support_region": "round"}, {"small_window": 2},
                {"norm_sigma0": 8.0}, {"fb_threshold_px": -1.0}, {"n_features": 0}):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            RlofEstimator(bad)
