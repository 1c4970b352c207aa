"""Rendering agrees with its own truth: LK displacements vs the plane-induced homography."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.logio import open_log
from bench.synth import selfcheck
from bench.synth.generate import FlightSpec, generate_log
from bench.synth.motion import Motion, MotionParams
from bench.synth.render import CameraParams, MipTexture
from bench.synth.scenes import TEXEL_M

SMALL = {"width": 320, "height": 200, "fx": 400.0, "fy": 400.0, "cx": 160.0, "cy": 100.0}


# Renders over a small floor cached in a temporary folder (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("small_synth_floor")


def lk_errors(path: Path, spec: FlightSpec) -> np.ndarray:
    """|LK displacement - H_{k+1} H_k^-1 prediction| (px) over consecutive frames."""
    return selfcheck.lk_errors(open_log(path), Motion(spec.motion))


def _spec(camera: CameraParams, kind: str = "circle", **kw) -> FlightSpec:
    return FlightSpec("lk", MotionParams(kind, 0.5, 0.9, hover_s=0.0, ramp_s=0.3),
                      scene="mat_eval", camera=camera, sensor_noise=False, **kw)


@pytest.mark.parametrize("kind", ["line2d", "circle"])
def test_ideal_camera_matches_homography(tmp_path: Path, kind: str) -> None:
    """Blur, noise, distortion, vignetting off: median LK error below 0.1 px."""
    cam = CameraParams(**SMALL, k1=0.0, k2=0.0, blur=False, noise=False, vignetting=False)
    spec = _spec(cam, kind)
    err = lk_errors(generate_log(spec, tmp_path / "log"), spec)
    assert len(err) > 1000
    assert np.median(err) < 0.1


def test_realistic_camera_stays_close_to_truth(tmp_path: Path) -> None:
    """Everything on (distortion included in the prediction): still sub-pixel."""
    spec = _spec(CameraParams(**SMALL))
    err = lk_errors(generate_log(spec, tmp_path / "log"), spec)
    assert np.median(err) < 0.3


def test_wrong_truth_is_detected(tmp_path: Path) -> None:
    """The check can fail: predicting with a 20 % wrong altitude is caught."""
    cam = CameraParams(**SMALL, k1=0.0, k2=0.0, blur=False, noise=False, vignetting=False)
    spec = _spec(cam, "line1d")
    path = generate_log(spec, tmp_path / "log")
    wrong = spec.with_(motion=MotionParams("line1d", 0.5, 0.9, hover_s=0.0, ramp_s=0.3,
                                           altitude_m=1.2))
    assert np.median(lk_errors(path, wrong)) > 0.2


def test_low_light_lengthens_exposure_then_raises_gain(tmp_path: Path) -> None:
    metas = {}
    for light in ("normal", "low"):
        spec = _spec(CameraParams(**SMALL), lighting=light)
        metas[light] = open_log(generate_log(spec, tmp_path / light)).meta["camera_exposure"]
    assert metas["normal"]["gain_median"] == 1.0
    cap_ms = CameraParams().exposure_max_s * 1e3
    assert metas["normal"]["exposure_ms_median"] < 0.8 * cap_ms
    assert metas["low"]["exposure_ms_median"] == pytest.approx(cap_ms)  # at the AE's cap
    assert metas["low"]["gain_median"] > 2.0
    assert metas["low"]["subframes_median"] > metas["normal"]["subframes_median"]  # more blur


def test_mip_level_matches_footprint() -> None:
    tex = MipTexture(np.random.default_rng(0).random((256, 256), dtype=np.float32), TEXEL_M)
    assert tex.level_for(TEXEL_M) == 0
    assert tex.level_for(2 * TEXEL_M) == 1
    assert tex.level_for(4.2 * TEXEL_M) == 2
    # Level texels stay aligned with level 0 (pyrDown keeps index 0).
    assert np.allclose(tex.A(1) @ [0, 0, 1], tex.A(0) @ [0, 0, 1])
    assert np.allclose(tex.A(1) @ [1, 0, 1], tex.A(0) @ [2, 0, 1])


def test_motion_blur_scales_with_exposure(tmp_path: Path) -> None:
    """A blurred frame of a fast pass is smoother than the sharp one (less gradient energy)."""
    sharp = CameraParams(**SMALL, noise=False, blur=False)
    spec = FlightSpec("b", MotionParams("line1d", 0.7, 0.6, hover_s=0.0, ramp_s=0.1),
                      scene="mat_eval", lighting="low", camera=sharp, sensor_noise=False)
    a = open_log(generate_log(spec, tmp_path / "a")).read_image(10).astype(float)
    spec_b = spec.with_(camera=CameraParams(**SMALL, noise=False, blur=True))
    b = open_log(generate_log(spec_b, tmp_path / "b")).read_image(10).astype(float)
    assert np.abs(np.diff(b, axis=1)).mean() < 0.8 * np.abs(np.diff(a, axis=1)).mean()
