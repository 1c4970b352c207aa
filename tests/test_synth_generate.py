"""Generated logs: determinism, the log format, metadata, sensors against the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.errors import DatasetError
from bench.frames import quat_wxyz_to_matrix
from bench.logio import open_log
from bench.synth.generate import FlightSpec, generate_log
from bench.synth.motion import MotionParams
from bench.synth.render import CameraParams

TINY = CameraParams(width=160, height=100, fx=200.0, fy=200.0, cx=80.0, cy=50.0)


# Renders over a small floor cached in a temporary folder (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("small_synth_floor")


def _spec(**kw) -> FlightSpec:
    base = {"name": "t", "motion": MotionParams("spiral", 0.5, 1.2, hover_s=0.1, ramp_s=0.3,
                                               radius_m=0.3),
            "scene": "mat_eval", "camera": TINY, "phenomena": ("shadow", "flicker"), "seed": 7}
    return FlightSpec(**{**base, **kw})


def _files(path: Path) -> dict[str, bytes]:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*"))
            if f.is_file()}


def test_same_seed_gives_byte_identical_logs(tmp_path: Path) -> None:
    a = _files(generate_log(_spec(), tmp_path / "a"))
    b = _files(generate_log(_spec(), tmp_path / "b"))
    assert a.keys() == b.keys() and len(a) > 10
    assert all(a[k] == b[k] for k in a)
    c = _files(generate_log(_spec(seed=8), tmp_path / "c"))
    assert c["frames/000005.png"] != a["frames/000005.png"]
    assert c["imu.csv"] != a["imu.csv"]


def test_log_opens_and_carries_metadata(tmp_path: Path) -> None:
    log = open_log(generate_log(_spec(lighting="low"), tmp_path / "log"))
    m = log.meta
    assert m["platform"] == "QDrone2 (synthetic)"
    assert (m["trajectory"], m["speed_mps"], m["lighting"]) == ("spiral", 0.5, "low")
    assert (m["scene"], m["split"]) == ("mat_eval", "eval")
    assert m["resolution"] == [160, 100] and m["phenomena"] == ["shadow", "flicker"]
    assert m["rates_hz"] == {"camera": 30.0, "imu": 1000.0, "range": 40.0, "mocap": 120.0}
    prov = m["provenance"]
    assert prov["seed"] == 7 and prov["key"] == _spec(lighting="low").key()
    assert prov["parameters"]["camera"]["width"] == 160
    assert len(log) == 31
    assert np.allclose(np.diff(log.frame_t_ns), round(1e9 / 30), atol=1)
    assert np.all(np.diff(log.imu.t_ns) == 1_000_000)
    frame = next(iter(log.iter_frames(start=1, stop=2)))
    assert frame.image.shape == (100, 160) and 30 < frame.image.mean() < 200
    assert len(frame.imu) == 33 or len(frame.imu) == 34


def test_sensors_agree_with_ground_truth(tmp_path: Path) -> None:
    log = open_log(generate_log(_spec(sensor_noise=False), tmp_path / "log"))
    gt = log.groundtruth
    R = quat_wxyz_to_matrix(gt.q_world_body)
    # Range (exact sensors) = altitude / cos(tilt) at the mocap samples it coincides with.
    common, ir, ig = np.intersect1d(log.range.t_ns, gt.t_ns, return_indices=True)
    assert len(common) > 10
    cos_tilt = R[ig, 2, 2]
    assert np.allclose(log.range.values[ir, 0] * cos_tilt, gt.p_world_m[ig, 2], atol=1e-5)
    # Accelerometer: specific force R^T (a - g); mocap velocity differentiates to a.
    common, ii, ig = np.intersect1d(log.imu.t_ns, gt.t_ns, return_indices=True)
    a_w = np.gradient(gt.v_world_mps, gt.t_ns * 1e-9, axis=0)[ig]
    f_b = np.einsum("nji,nj->ni", R[ig], a_w - [0.0, 0.0, -9.81])
    assert np.abs(f_b - log.imu.values[ii, 3:])[2:-2].max() < 0.02
    # Mocap position is stored in the y-up frame and maps back to altitude ~1 m.
    assert 0.7 < gt.p_world_m[:, 2].mean() < 1.3


def test_noisy_range_has_its_spec_noise(tmp_path: Path) -> None:
    log = open_log(generate_log(_spec(phenomena=()), tmp_path / "log"))
    gt = log.groundtruth
    common, ir, ig = np.intersect1d(log.range.t_ns, gt.t_ns, return_indices=True)
    R = quat_wxyz_to_matrix(gt.q_world_body[ig])
    res = log.range.values[ir, 0] - gt.p_world_m[ig, 2] / R[:, 2, 2]
    assert 0.003 < res.std() < 0.03  # VL53L1X-class 1 cm


def test_bad_specs_are_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="unknown scene"):
        generate_log(_spec(scene="carpet"), tmp_path / "x")
    with pytest.raises(DatasetError, match="lighting"):
        generate_log(_spec(lighting="dusk"), tmp_path / "x")
    with pytest.raises(DatasetError, match="phenomena"):
        generate_log(_spec(phenomena=("rain",)), tmp_path / "x")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("rate_hz", [60.0, 120.0])
def test_high_camera_rates_end_to_end(tmp_path: Path, rate_hz: float) -> None:
    cam = CameraParams(width=96, height=64, fx=120.0, fy=120.0, cx=48.0, cy=32.0,
                       rate_hz=rate_hz)
    spec = FlightSpec("hr", MotionParams("aggressive", 1.0, 0.6, hover_s=0.1, ramp_s=0.2,
                                         amplitude_m=0.2), scene="mat_eval", camera=cam,
                      lighting="low", seed=2)
    log = open_log(generate_log(spec, tmp_path / f"hr{rate_hz:g}"))
    assert len(log) == int(0.4e9 // round(1e9 / rate_hz)) + 1
    assert log.meta["rates_hz"]["camera"] == rate_hz
    period = np.diff(log.frame_t_ns)
    assert np.abs(period - 1e9 / rate_hz).max() <= 1
    from bench.logio import read_truth

    truth = read_truth(log.path)
    # Low light wants the 14 ms cap; a global shutter cannot expose longer than a frame.
    assert truth["exposure_s"].max() <= 0.95 / rate_hz + 1e-12
    assert truth["exposure_s"].max() == pytest.approx(min(0.014, 0.95 / rate_hz))
    assert np.array_equal(truth["frame_t_ns"], log.frame_t_ns)

