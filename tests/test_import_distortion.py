"""Lens distortion: a generated flight with strong barrel distortion (k1 = -0.3) with the
lens ignored by the methods, undistorted in the methods and re-imported with
``--undistort``; the velocity error of each, with the same flight through a pinhole lens
as the reference (scripts/distortion_table.py's measurement, on a small floor here)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calib import CameraCalib

pytestmark = pytest.mark.usefixtures("small_synth_floor")


def test_undistort_points_and_maps_agree():
    cam = CameraCalib(width=240, height=160, fx=150.0, fy=150.0, cx=120.0, cy=80.0,
                      distortion=(-0.3, 0.0, 0.0, 0.0, 0.0))
    import cv2

    ideal = np.array([[10.0, 12.0], [200.0, 140.0], [120.0, 80.0]])
    x = (ideal - [120.0, 80.0]) / 150.0
    r2 = np.sum(x * x, axis=1, keepdims=True)
    distorted = x * (1 - 0.3 * r2) * 150.0 + [120.0, 80.0]
    np.testing.assert_allclose(cam.undistort_points_px(distorted), ideal, atol=1e-6)
    m1, m2 = cam.undistort_maps()
    maps = cv2.convertMaps(m1, m2, cv2.CV_32FC1)
    for (u, v), (du, dv) in zip(ideal.astype(int), distorted, strict=True):
        assert abs(maps[0][v, u] - du) < 0.1 and abs(maps[1][v, u] - dv) < 0.1


@pytest.mark.slow
def test_barrel_distortion_velocity_error_before_and_after(tmp_path, capsys):
    """The docs/importers.md table's measurement (scripts/distortion_table.py) on a small
    floor. fpc (a global translation model, no per-feature data): the distortion costs
    accuracy when ignored, and undistorting it, in the method or at import, wins that
    back. orb_lk's rows are printed, not asserted: on these 60-frame flights its raw
    measurement is dominated by a few outlier frames on every lens (docs/importers.md),
    and the back-end undistorted its per-feature flow even when the method ignored the
    lens, so its fused differences are within that noise."""
    from bench.logio import open_log
    from scripts.distortion_table import METHODS as TABLE_METHODS
    from scripts.distortion_table import measure, render

    data = measure(tmp_path)
    for seed in (1, 2):
        assert not open_log(tmp_path / "logs" / f"undistort{seed}").calib.camera.has_distortion
        assert open_log(tmp_path / "logs" / f"in-method{seed}").calib.camera.has_distortion
    with capsys.disabled():
        print("\n" + render(data))
    for m in TABLE_METHODS:
        assert set(data["rows"][m]) == {"pinhole", "ignored", "in-method", "undistort"}, m
        assert all(v["n_logs"] == 2 for v in data["rows"][m].values()), m
    fused = {lens: v["vel_rmse_mps"] for lens, v in data["rows"]["fpc"].items()}
    assert fused["ignored"] > fused["pinhole"]
    assert fused["undistort"] < fused["ignored"]
    assert fused["in-method"] < fused["ignored"]
