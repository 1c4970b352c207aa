"""``bench twin``: a synthetic twin of a log, checked on a synthetic log whose truth is
known (its trajectory, camera, frame clock, floor, exposure), and on a short real segment
when ../shared/data is there."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.cli import main
from bench.logio import open_log
from bench.metrics import resample
from bench.synth import phenomena
from bench.synth.generate import FlightSpec, _make_motion, _scene, generate_log, spec_from_meta
from bench.synth.motion import MotionParams
from bench.synth.render import CameraParams
from bench.synth.scenes import mosaic_texture
from bench.synth.twin import frame_pairs, ncc

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "ris_flight"
MAPPING = ROOT / "bench" / "importers" / "ris_flight.mapping.yaml"

CAM = CameraParams(width=160, height=100, fx=130.0, fy=130.0, cx=80.0, cy=50.0,
                   k1=-0.05, k2=0.01, rate_hz=30.0)


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory):
    """A synthetic "real" log with dropped frames, and its twin (built once)."""
    tmp = tmp_path_factory.mktemp("twin")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
        mp.setenv("OFBENCH_CACHE", str(tmp / "cache"))
        spec = FlightSpec("src", MotionParams("circle", 0.4, 3.5, hover_s=0.2, ramp_s=0.5),
                          scene="gravel", camera=CAM)
        src = generate_log(spec, tmp / "src")
        # A real camera drops frames: so does this one (frames.csv rows 20-22 and 50).
        p = src / "frames.csv"
        lines = p.read_text().splitlines()
        p.write_text("\n".join(ln for k, ln in enumerate(lines)
                               if k - 1 not in (20, 21, 22, 50)) + "\n")
        assert main(["twin", str(src), str(tmp / "twin"), "--texel-mm", "3"]) == 0
        motion = _make_motion(spec)
        albedo = _scene(spec, motion, np.random.default_rng(0))[0].albedo
        yield {"src": src, "out": tmp / "twin", "tmp": tmp, "albedo": albedo, "mp": mp}


def test_twin_reproduces_the_logs_trajectory_camera_and_clock(made) -> None:
    out = made["out"]
    src, twin = open_log(made["src"]), open_log(out / "src_twin")
    doc = json.loads((out / "twin.json").read_text())
    dt = doc["real_t_ns_minus_twin_t_ns"]
    # Every source frame the replay can fly (0.5 s margins at the ground truth's ends) has
    # its twin at the same time, the dropped ones included (none extra).
    t_src = src.frame_t_ns[(src.frame_t_ns >= src.groundtruth.t_ns[0] + 0.55e9)
                           & (src.frame_t_ns <= src.groundtruth.t_ns[-1] - 0.55e9)]
    np.testing.assert_array_equal(twin.frame_t_ns + dt, t_src)
    assert doc["frames"]["twin"] == len(twin) and doc["frames"]["real"] == len(src)
    assert np.diff(twin.frame_t_ns).max() > 3.5e9 / 30  # frames 20-22 stay dropped
    # The same camera (intrinsics, distortion, mounting) and IMU / range specs.
    assert twin.calib.camera.to_dict() == src.calib.camera.to_dict()
    assert twin.calib.imu == src.calib.imu and twin.calib.range == src.calib.range
    # The twin flies the source's trajectory: poses at the frames within 2 mm / 0.3 deg.
    a, ok_a = resample(src.groundtruth, t_src, max_gap_s=None)
    b, ok_b = resample(twin.groundtruth, twin.frame_t_ns, max_gap_s=None)
    assert ok_a.all() and ok_b.all()
    assert np.abs(a.p_world_m - b.p_world_m).max() < 2e-3
    dq = (Rotation.from_quat(a.q_world_body[:, [1, 2, 3, 0]]).inv()
          * Rotation.from_quat(b.q_world_body[:, [1, 2, 3, 0]])).magnitude()
    assert np.rad2deg(dq).max() < 0.3
    # Its frames look like the source's at the same time; the source's 1 s away do not.
    pairs = frame_pairs(src, twin, dt)
    c = [ncc(src.read_image(i), twin.read_image(j)) for i, j in pairs[2:-2:8]]
    assert min(c) > 0.6, c
    i, j = pairs[len(pairs) // 2]
    assert ncc(src.read_image(i - 30), twin.read_image(j)) < 0.5 * min(c)
    assert spec_from_meta(twin.meta).scene.startswith("mosaic:")
    assert doc["fidelity"]["pairs"] == len(twin)


def test_the_mosaic_recovers_the_floor(made) -> None:
    out = made["out"]
    meta = json.loads((out / "floor_mosaic.json").read_text())
    assert meta["coverage"] > 0.5
    true = made["albedo"]
    mosaic = mosaic_texture(f"mosaic:{out / 'floor_mosaic.png'}", true.shape[0])
    seen = cv2.erode((np.abs(mosaic - mosaic.mean()) > 1e-4).astype(np.uint8),
                     np.ones((25, 25), np.uint8)) > 0
    assert seen.sum() > 2e5  # texels (~0.2 m^2) seen by the flight

    def band(x: np.ndarray) -> np.ndarray:
        """The floor at 5-20 texels (~5-19 mm): what the source camera resolves (a pixel
        sees 7.7 mm of floor at 1 m with fx = 130 px)."""
        x = x.astype(np.float64)
        return cv2.GaussianBlur(x, (0, 0), 5.0) - cv2.GaussianBlur(x, (0, 0), 20.0)

    def corr(m: np.ndarray) -> float:
        a, b = band(m)[seen], band(true)[seen]
        return float(np.corrcoef(a, b)[0, 1])

    assert corr(mosaic) > 0.75, corr(mosaic)
    # Not any texture correlates: the floor shifted by 5 cm does not.
    assert corr(np.roll(mosaic, 50, axis=1)) < 0.3


def test_a_wrong_calibration_shows_in_the_twin(made) -> None:
    """A mounting 8 degrees off blurs the mosaic and the twin's frames drift from the log's."""
    tmp = made["tmp"]
    bad = tmp / "bad"
    shutil.copytree(made["src"], bad)
    c = json.loads((bad / "calib.json").read_text())
    tilt = cv2.Rodrigues(np.array([np.deg2rad(8.0), 0.0, 0.0]))[0]
    c["camera"]["R_body_camera"] = (np.asarray(c["camera"]["R_body_camera"]) @ tilt).tolist()
    (bad / "calib.json").write_text(json.dumps(c))
    assert main(["twin", str(bad), str(tmp / "bad_t"), "--texel-mm", "3"]) == 0
    src = open_log(made["src"])
    ncc_of = {}
    for name, out in (("good", made["out"]), ("bad", tmp / "bad_t")):
        twin = open_log(next(out.glob("*_twin")))
        dt = json.loads((out / "twin.json").read_text())["real_t_ns_minus_twin_t_ns"]
        ncc_of[name] = np.mean([ncc(src.read_image(i), twin.read_image(j))
                                for i, j in frame_pairs(src, twin, dt)[::8]])
    assert ncc_of["bad"] < ncc_of["good"] - 0.1, ncc_of


def test_twin_errors(tmp_path: Path) -> None:
    assert main(["twin", str(tmp_path / "none"), str(tmp_path / "o")]) == 1
    assert main(["twin", str(tmp_path), str(tmp_path / "o"), "--frame-step", "0"]) == 1


@pytest.mark.slow
def test_the_exposure_is_found_from_motion_blur(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """A log exposed 12 ms (fixed) at up to ~400 px/s: the blur fit finds about that."""
    from bench.synth.twin import exposure_from_blur, floor_z_m

    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    cam = CameraParams(width=160, height=100, fx=130.0, fy=130.0, cx=80.0, cy=50.0,
                       k1=-0.05, k2=0.01, rate_hz=30.0, exposure_min_s=0.012,
                       exposure_max_s=0.012)
    spec = FlightSpec("fast", MotionParams("line1d", 2.0, 4.0, altitude_m=0.7, hover_s=0.3,
                                           ramp_s=0.5, amplitude_m=1.0),
                      scene="gravel", camera=cam)
    log = open_log(generate_log(spec, tmp_path / "fast"))
    est = exposure_from_blur(log, floor_z_m(log))
    assert est["spearman_sharpness_speed"] < -0.3, est
    lo, hi = est["exposure_range_s"]
    assert 0.006 <= est["exposure_s"] <= 0.024 and lo <= 0.012 + 0.003 and hi >= 0.012 - 0.003, est


@pytest.mark.slow
@pytest.mark.skipif(not SHARED.is_dir() or not MAPPING.is_file(),
                    reason="needs ../shared/data/ris_flight and its import mapping")
def test_twin_of_a_short_real_segment(tmp_path: Path) -> None:
    """Import 150 frames of ris_flight (its stated camera, IMU and range derived from
    mocap), build its twin: the real frame times, camera and trajectory carry over."""
    real = tmp_path / "real"
    bench = [sys.executable, "-m", "bench"]
    subprocess.run([*bench, "import", "folder", str(SHARED / "frames"), str(real),
                    "--mocap", str(SHARED / "mocap_data.mat"), "--mapping", str(MAPPING),
                    "--mocap-offset-s", "-0.084", "--derive", "gyro", "accel", "range",
                    "--max-frames", "150", "--force", "--no-progress"],
                   check=True, cwd=ROOT, capture_output=True)
    assert main(["twin", str(real), str(tmp_path / "twin")]) == 0
    r = open_log(real)
    twin = open_log(next((tmp_path / "twin").glob("*_twin")))
    doc = json.loads((tmp_path / "twin" / "twin.json").read_text())
    np.testing.assert_array_equal(twin.frame_t_ns + doc["real_t_ns_minus_twin_t_ns"],
                                  r.frame_t_ns)
    assert twin.calib.camera.to_dict() == r.calib.camera.to_dict()
    assert "mocap" in r.calib.imu.model  # the real log's IMU is derived from mocap
    assert 0 < doc["camera_estimates"]["exposure"]["exposure_s"] < 1 / 55
    a, _ = resample(r.groundtruth, r.frame_t_ns, max_gap_s=None)
    b, _ = resample(twin.groundtruth, twin.frame_t_ns, max_gap_s=None)
    dz = doc["floor_z_m"]
    assert np.abs(a.p_world_m - [0, 0, dz] - b.p_world_m).max() < 0.01
