"""``bench calibrate``: what a log does not state, recovered from its own images and mocap.

A generated flight through a strong barrel lens (k1 = -0.3) is given a calib.json that is
wrong the way a real recording's is (the mounting turned by 90 degrees about the optical
axis and off by a small rotation, the focal length 5 % too long, no distortion) and a
ground truth stamped 20 ms late; calibrate must find the truth (issue 29's targets)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench import calibrate as cal
from bench.cli import main
from bench.logio import open_log

TRUTH_F_PX = 240.0
TRUTH_K1 = -0.3
OFFSET_NS = cal.TRUTH_OFFSET_NS


@pytest.fixture(scope="module")
def wrong_log(tmp_path_factory) -> tuple[Path, np.ndarray]:
    log = tmp_path_factory.mktemp("cal") / "log"
    return log, cal.make_truth_case(log)


def test_axis_aligned_candidates():
    rots = cal.axis_rotations()
    assert len(rots) == 24
    assert len({R.tobytes() for R in rots}) == 24
    assert all(np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1) for R in rots)
    conventions = cal.attitude_frames()
    assert len(conventions) == 16 and np.allclose(conventions[0][0], np.eye(3))
    R = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix() @ rots[7]
    assert np.allclose(cal.nearest_axis_rotation(R), rots[7])


@pytest.mark.slow
def test_recovers_the_truth(wrong_log, capsys):
    log, R_true = wrong_log
    res = cal.calibrate(log)
    print(cal.format_result(res))  # the docs quote it (docs/real_flights.md)
    est = res.estimates
    assert res.attitude_ok
    assert np.array_equal(res.R_axis, R_true)  # the mounting, exactly
    assert res.refine_deg < 3 * res.refine_sigma_deg + 0.5
    assert abs(est["offset_s"].value - OFFSET_NS / 1e6) < 2.0  # ms
    assert abs(est["f_px"].value / TRUTH_F_PX - 1) < 0.01
    assert abs(est["k1"].value - TRUTH_K1) < 0.02
    assert abs(est["floor_z_m"].value) < 0.01
    # the fit explains the flow: far better than the calib.json it started from
    assert res.median_px < 0.5 * res.median_initial_px


def test_write_keeps_the_old_files_and_moves_the_clock(wrong_log, tmp_path):
    """--write with the (true) mounting held (one candidate: fast): calib.json and
    groundtruth.csv replaced, the old files beside them, the log still valid."""
    log = tmp_path / "log"
    shutil.copytree(wrong_log[0], log)
    doc = json.loads((log / "calib.json").read_text())
    doc["camera"]["R_body_camera"] = wrong_log[1].tolist()  # held: give it right
    (log / "calib.json").write_text(json.dumps(doc))
    before = open_log(log)
    res = cal.calibrate(log, fix=("mounting", "pp", "k2"), stride=2)
    d_ms = res.estimates["offset_s"].value
    assert abs(d_ms - OFFSET_NS / 1e6) < 5.0
    done = cal.write(res)
    assert (log / "calib.json.before-calibrate").is_file()
    assert (log / "groundtruth.csv.before-calibrate").is_file()
    after = open_log(log)
    shift = before.groundtruth.t_ns - after.groundtruth.t_ns
    assert np.all(shift == int(round(d_ms * 1e6)))
    assert after.calib.camera.fx == pytest.approx(res.estimates["f_px"].value)
    assert after.meta["provenance"]["calibrated"][-1]["estimates"]["k1"]["value"] == \
        pytest.approx(res.estimates["k1"].value)
    assert any("calib.json updated" in line for line in done)
    cal.write(res)  # a second write keeps the first backup and adds another
    assert (log / "calib.json.before-calibrate.1").is_file()


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path / "nope")]) == 1
    assert "no such log folder" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path), "--crop"]) == 1
    assert "--crop changes the log: give it with --write" in capsys.readouterr().err


def test_consistent_frames_is_the_longest_good_run():
    def w(a, off, med):
        return {"first_frame": a, "last_frame": a + 9, "offset_ms": off, "median_px": med,
                "median_at_global_px": med}

    res = cal.CalibrationResult.__new__(cal.CalibrationResult)
    res.estimates = {"offset_s": cal.Estimate("", 50.0, 1.0, 0.0, "ms")}
    res.median_px = 0.6
    res.windows = [w(0, 52, 0.6), w(10, 49, 0.7), w(20, 120, 3.0), w(30, 50, 0.6),
                   w(40, 51, 0.5), w(50, 48, 0.6), w(60, -80, 4.0)]
    assert cal.consistent_frames(res) == (30, 60)
    res.windows = [w(0, 52, 0.6), w(10, 49, 0.7)]
    assert cal.consistent_frames(res) is None
