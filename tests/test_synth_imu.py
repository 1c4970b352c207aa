"""The in-flight IMU model, the IMU profiles and replay with a recorded IMU (issue 30)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from bench.calib import ImuSpec
from bench.errors import DatasetError
from bench.frames import GRAVITY_WORLD_MPS2, R_BODY_CAMERA_THESIS
from bench.logio import open_log
from bench.synth import phenomena
from bench.synth.generate import FlightSpec, _imu, generate_log
from bench.synth.imu_model import (
    InFlightProfile,
    VibrationModel,
    in_flight_imu,
    load_profile,
    sample_chain,
    vibration,
)
from bench.synth.motion import Motion, MotionParams
from bench.synth.render import CameraParams
from bench.synth.replay import ReplayMotion, ReplayParams, read_imu

ROOT = Path(__file__).resolve().parents[1]
EUROC = ROOT.parent / "shared" / "data" / "euroc_v1_01"


def _peak_hz(x: np.ndarray, fs: float) -> float:
    f, P = signal.welch(x, fs=fs, nperseg=1024)
    return float(f[np.argmax(P)])


def _one_line(f_hz: float, **kw) -> VibrationModel:
    return VibrationModel(n_rotors=1, f_hover_hz=f_hz, rotor_spread=0.0, rotor_wander=0.0,
                          accel_harmonic_mps2=[[1.0, 0.0, 0.0]], gyro_harmonic_radps=[[0.0] * 3],
                          **kw)


def test_vibration_aliases_and_follows_thrust() -> None:
    vib = _one_line(230.0)
    t = np.arange(0, 20.0, 1 / vib.internal_rate_hz)
    rng = np.random.default_rng(0)
    x = vibration(t, np.full(len(t), 9.81), vib, rng)
    # The line itself at the internal rate, and folded to 230 - 200 = 30 Hz at 200 Hz.
    assert _peak_hz(x[:, 3], vib.internal_rate_hz) == pytest.approx(230.0, abs=4.0)
    y = sample_chain(x, vib, 20)
    assert _peak_hz(y[:, 3], 200.0) == pytest.approx(30.0, abs=0.5)
    assert y[:, 3].std() == pytest.approx(1.0, rel=0.05)  # rms amplitude kept when aliased
    # Four times the thrust: twice the rotor speed, four times the amplitude (omega^2).
    x4 = vibration(t, np.full(len(t), 4 * 9.81), vib, rng)
    assert _peak_hz(x4[:, 3], vib.internal_rate_hz) == pytest.approx(460.0, abs=4.0)
    assert x4[:, 3].std() == pytest.approx(4.0, rel=0.05)
    # An anti-alias filter at 60 Hz takes the folded line down by far more than 20 dB.
    aa = replace(vib, anti_alias_hz=60.0, anti_alias_order=4)
    assert sample_chain(x, aa, 20)[200:, 3].std() < 0.1 * y[:, 3].std()


def _motion() -> Motion:
    return Motion(MotionParams("circle", 0.5, 6.0, radius_m=0.4, seed=3))


def test_in_flight_profile_reproduces_its_fitted_spread() -> None:
    prof = load_profile("in_flight")
    assert prof.stated.rate_hz == 200.0
    _, x, truth = in_flight_imu(6.0, _motion(), prof, np.random.default_rng(1))
    spread = np.diff(x, axis=0).std(0) / np.sqrt(2)
    fitted = prof.fit["synthetic_spread"]
    want = np.r_[fitted["gyro_radps"], fitted["accel_mps2"]]
    # A hover-like circle (thrust near g) reproduces the fitted spread per axis.
    assert np.all(np.abs(spread / want - 1) < 0.25), (spread, want)
    assert np.asarray(truth["gyro_misalignment"]).shape == (3, 3)
    # The stated densities are that spread (RMS over axes) as a density at 200 Hz.
    assert prof.stated.accel_noise_density == pytest.approx(
        np.sqrt(np.mean(np.square(fitted["accel_mps2"])) / 200.0), rel=0.01)


def test_bias_scale_and_offset_terms() -> None:
    zero = VibrationModel(accel_harmonic_mps2=[[0.0] * 3], gyro_harmonic_radps=[[0.0] * 3])
    base = InFlightProfile("t", ImuSpec(rate_hz=200.0, gyro_random_walk=0.0,
                                        accel_random_walk=0.0), zero)
    m = _motion()
    t, clean, _ = in_flight_imu(6.0, m, base, np.random.default_rng(0))
    rot = m.rotation(t)
    f_true = rot.inv().apply(m.kinematics(t)[2] - GRAVITY_WORLD_MPS2)
    # Without vibration: the datasheet white only (2e-3 * sqrt(200) = 0.028 m/s^2).
    assert (clean[:, 3:] - f_true).std(0) == pytest.approx([0.0283] * 3, rel=0.1)
    scaled = replace(base, accel_scale_sigma=0.05)
    _, xs, tr = in_flight_imu(6.0, m, scaled, np.random.default_rng(0))
    gain = np.asarray(tr["accel_misalignment"]).diagonal()
    assert np.abs(gain - 1).max() > 0.005
    assert np.mean(xs[:, 5]) == pytest.approx(gain[2] * np.mean(f_true[:, 2]), rel=0.01)
    # Bias instability: a slow drift, much larger than the white noise's mean over 1 s.
    unstable = replace(base, accel_bias_instability_mps2=0.05, bias_instability_tau_s=30.0)
    _, xb, _ = in_flight_imu(6.0, m, unstable, np.random.default_rng(0))
    assert np.abs((xb - clean)[:, 3:].mean(0)).max() > 0.005
    # Time offset: the sample stamped t measured the motion at t - offset.
    spec = FlightSpec("o", m.params, sensor_noise=False, imu_time_offset_s=0.02)
    t, vals, _, _, meta = _imu(spec, m, 6.0, np.random.default_rng(0))
    np.testing.assert_allclose(vals[:, :3], m.body_rates(t - 0.02), atol=1e-9)
    assert meta["time_offset_s"] == 0.02


def test_profiles_in_specs_and_keys() -> None:
    m = MotionParams("line1d", 0.5, 6.0)
    ds = FlightSpec("a", m)
    assert "imu_profile" not in ds.to_dict()  # datasheet logs keep their cache keys
    assert "imu_time_offset_s" not in ds.to_dict()
    fl = FlightSpec("a", m, imu_profile="in_flight")
    assert fl.key() != ds.key() and fl.to_dict()["imu_profile"] == "in_flight"
    with pytest.raises(DatasetError, match="imu_profile must be one of"):
        load_profile("bogus")


def test_in_flight_log_states_its_spec(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    cam = CameraParams(width=96, height=64, fx=200.0, fy=200.0, cx=48.0, cy=32.0)
    spec = FlightSpec("fl", MotionParams("line1d", 0.5, 1.0, hover_s=0.2, ramp_s=0.3),
                      scene="mat_eval", camera=cam, imu_profile="in_flight")
    log = open_log(generate_log(spec, tmp_path / "log"))
    prof = load_profile("in_flight")
    assert log.calib.imu == prof.stated
    assert np.median(np.diff(log.imu.t_ns)) == pytest.approx(5e6, abs=1)
    assert log.meta["imu_model"]["profile"] == "in_flight"
    from bench.synth.generate import spec_from_meta

    assert spec_from_meta(log.meta) == spec
    # The profile changes the IMU only: the same seed renders the same frames.
    ds = open_log(generate_log(spec.with_(imu_profile="datasheet"), tmp_path / "ds"))
    assert (tmp_path / "ds/frames.csv").read_bytes() == (tmp_path / "log/frames.csv").read_bytes()
    assert np.array_equal(ds.read_image(3), log.read_image(3))
    assert ds.calib.imu == ImuSpec() and len(ds.imu.t_ns) > 4 * len(log.imu.t_ns)


def test_imu_ab_block_is_its_json_rendered() -> None:
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import imu_ab
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    from bench.report.snippet import blocks

    text = {b.name: b.text for b in blocks(ROOT / "docs/synthetic.md")}["imu-ab"]
    data = json.loads((ROOT / "docs/data/imu_ab.json").read_text())
    assert text == imu_ab.render(data)
    assert {r["case"] for r in data["rows"]} >= {"datasheet", "in_flight"}


def test_imu_fit_block_is_the_package_file_rendered() -> None:
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import fit_imu
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    from bench.report.snippet import blocks

    text = {b.name: b.text for b in blocks(ROOT / "docs/synthetic.md")}["imu-fit"]
    profiles = json.loads((ROOT / "bench/synth/imu_profiles.json").read_text())
    assert text == fit_imu.render_doc(profiles)
    fit = profiles["in_flight"]["fit"]
    ratio = np.r_[fit["synthetic_spread"]["gyro_radps"], fit["synthetic_spread"]["accel_mps2"]] \
        / np.r_[fit["real_spread"]["gyro_radps"], fit["real_spread"]["accel_mps2"]]
    assert np.all(np.abs(ratio - 1) <= 0.2)  # the target, as stored


@pytest.mark.skipif(not EUROC.is_dir(), reason=f"{EUROC} absent (real EuRoC V1_01 data)")
def test_replay_with_euroc_recorded_imu(tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    gt, imu = EUROC / "groundtruth_20hz.csv", EUROC / "imu0.csv"
    r = ReplayMotion(ReplayParams(str(gt), start_s=40.0, duration_s=10.0, imu=str(imu)))
    t, vals = r.recorded_imu()
    assert len(t) == pytest.approx(2000, abs=2)
    # S's x is up: the levelled body's z is S's x within the hover tilt (about 22 deg).
    R_bs = r.R_body_imu
    assert R_bs[2, 0] > 0.85
    # The thesis's downward camera in that body looks down all along.
    R_wc = r.rotation(t).as_matrix() @ R_BODY_CAMERA_THESIS
    assert np.mean(R_wc[:, 2, 2]) < -0.95
    # Gyro against the attitude derivative: a constant bias (the ground truth's own
    # bias estimate) plus the vibration; below 2 Hz almost nothing is left.
    resid_g = (vals[:, :3] - r.body_rates(t)) @ R_bs  # back in S
    bias_gt = np.loadtxt(gt, delimiter=",", comments="#")[:, 11:14]
    np.testing.assert_allclose(resid_g.mean(0), np.median(bias_gt, 0), atol=0.004)
    b, a = signal.butter(4, 2.0, fs=200.0)
    assert signal.filtfilt(b, a, resid_g - resid_g.mean(0), axis=0).std(0).max() < 0.01
    # A pre-flight gyro calibration on the still first 4 s removes that bias.
    rc = ReplayMotion(ReplayParams(str(gt), start_s=40.0, duration_s=10.0, imu=str(imu),
                                   imu_rest_s=4.0))
    tc, vc = rc.recorded_imu()
    assert np.abs((vc[:, :3] - rc.body_rates(tc)).mean(0)).max() < 0.003
    with pytest.raises(DatasetError, match="not a still pre-flight segment"):
        ReplayMotion(ReplayParams(str(gt), start_s=40.0, duration_s=10.0, imu=str(imu),
                                  imu_rest_s=30.0))
    # Accel against the specific force, below 2 Hz (the vibration is above).
    f = r.rotation(t).inv().apply(r.kinematics(t)[2] - GRAVITY_WORLD_MPS2)
    resid_a = signal.filtfilt(b, a, vals[:, 3:] - f, axis=0)
    assert np.abs(resid_a.mean(0)).max() < 0.3
    assert (resid_a - resid_a.mean(0)).std(0).max() < 0.1
    # The generator writes the recorded samples as the log's IMU.
    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    cam = CameraParams(width=96, height=64, fx=200.0, fy=200.0, cx=48.0, cy=32.0)
    spec = FlightSpec("eu", ReplayParams(str(gt), start_s=40.0, duration_s=0.6, imu=str(imu)),
                      scene="mat_eval", camera=cam)
    log = open_log(generate_log(spec, tmp_path / "log"))
    assert log.calib.imu.rate_hz == pytest.approx(200.0, rel=1e-3)
    assert log.meta["imu_model"]["source"] == "recorded"
    t2, v2 = ReplayMotion(spec.motion).recorded_imu()
    np.testing.assert_allclose(log.imu.values, v2, atol=1e-9)
    raw = read_imu(imu)[1][:len(v2) + 20_000]  # the file's samples in S, through R_body_imu
    R_log = np.asarray(log.meta["imu_model"]["R_body_imu"])
    i0 = int(np.argmin(np.abs(raw[:, :3] @ R_log.T - v2[0, :3]).sum(1)))
    np.testing.assert_allclose(raw[i0:i0 + len(v2)] @ np.kron(np.eye(2), R_log).T, v2,
                               atol=1e-7)


def test_bad_recorded_imu(tmp_path: Path) -> None:
    f = tmp_path / "t.txt"
    t = np.arange(0, 5, 0.01)
    np.savetxt(f, np.c_[t, np.zeros((len(t), 3)) + [0, 0, 1], np.tile([0, 0, 0, 1], (len(t), 1))])
    with pytest.raises(DatasetError, match="recorded IMU file not found"):
        ReplayMotion(ReplayParams(str(f), imu=str(tmp_path / "none.csv")))
    with pytest.raises(DatasetError, match="R_body_imu"):
        (tmp_path / "imu.csv").write_text("\n".join(f"{int(x * 1e9)},0,0,0,0,0,9.8"
                                                    for x in t) + "\n")
        ReplayMotion(ReplayParams(str(f), imu=str(tmp_path / "imu.csv"),
                                  R_body_imu=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]))


@pytest.mark.slow
@pytest.mark.skipif(not EUROC.is_dir(), reason=f"{EUROC} absent (real EuRoC V1_01 data)")
def test_fit_script_meets_its_target(tmp_path: Path) -> None:
    out, fig = tmp_path / "p.json", tmp_path / "f.png"
    run = subprocess.run([sys.executable, str(ROOT / "scripts/fit_imu.py"), "--out", str(out),
                          "--figure", str(fig)], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr  # 2: some axis outside 20 %
    shipped = json.loads((ROOT / "bench/synth/imu_profiles.json").read_text())
    assert json.loads(out.read_text()) == shipped  # the package file is this script's output
    assert fig.stat().st_size > 10_000
