"""Replay of TUM and EuRoC trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.errors import DatasetError
from bench.logio import open_log
from bench.synth import phenomena
from bench.synth.generate import FlightSpec, generate_log
from bench.synth.motion import Motion, MotionParams
from bench.synth.render import CameraParams
from bench.synth.replay import FIT_PAD_S, ReplayMotion, ReplayParams, read_trajectory


def _recording(tmp_path: Path, fmt: str) -> tuple[Path, Motion]:
    m = Motion(MotionParams("circle", 0.5, 6.0, radius_m=0.4, jitter_pos_m=0.0, seed=1))
    t = np.arange(0.0, 6.0, 0.01)
    p = m.kinematics(t)[0]
    q = m.rotation(t).as_quat()  # xyzw
    f = tmp_path / f"rec.{fmt}"
    if fmt == "tum":
        np.savetxt(f, np.c_[t + 1e3, p, q], header="t x y z qx qy qz qw")
    else:
        rows = np.c_[np.zeros(len(t)), p, q[:, [3, 0, 1, 2]]]
        lines = [f"{int(1e18 + ti * 1e9)}," + ",".join(f"{x:.9f}" for x in r[1:])
                 for ti, r in zip(t, rows, strict=True)]
        f.write_text("#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z\n" + "\n".join(lines) + "\n")
    return f, m


@pytest.mark.parametrize("fmt", ["tum", "euroc"])
def test_replay_reproduces_the_recording(tmp_path: Path, fmt: str) -> None:
    f, m = _recording(tmp_path, fmt)
    t, p, _ = read_trajectory(f)
    assert t[0] == 0.0 and len(t) == 600
    r = ReplayMotion(ReplayParams(str(f), recentre=False, altitude_m=None))
    # The flight keeps FIT_PAD_S away from the recording's ends (no spline end effect).
    assert r.duration_s == pytest.approx(6.0 - 0.01 - 2 * FIT_PAD_S, abs=0.01)
    tt = np.arange(0.0, r.duration_s, 0.05)
    pr, vr, ar = r.kinematics(tt)
    p0, v0, a0 = m.kinematics(tt + FIT_PAD_S)
    assert np.abs(pr - p0).max() < 1e-4
    assert np.abs(vr - v0).max() < 5e-3
    assert np.abs(ar - a0).max() < 0.05
    # Heading follows the recorded yaw (circle: body x along the velocity).
    yaw_err = np.angle(np.exp(1j * (r.yaw(tt) - m.yaw(tt + FIT_PAD_S))))
    assert np.abs(yaw_err).max() < 0.02
    v_true = m.kinematics(np.arange(FIT_PAD_S, 6.0 - FIT_PAD_S, 0.01))[1]
    assert r.speed_mps == pytest.approx(np.linalg.norm(v_true[:, :2], axis=1).mean(), abs=2e-3)


def test_replay_recentres_and_sets_altitude(tmp_path: Path) -> None:
    f, _ = _recording(tmp_path, "tum")
    r = ReplayMotion(ReplayParams(str(f), altitude_m=1.2, start_s=1.0, duration_s=3.0))
    p = r.kinematics(np.linspace(0, r.duration_s, 100))[0]
    assert r.duration_s == pytest.approx(3.0, abs=0.02)
    assert np.median(p[:, 2]) == pytest.approx(1.2, abs=0.01)
    assert np.abs(p[:, :2].mean(0)).max() < 0.1


def test_replay_log_is_generated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    f, _ = _recording(tmp_path, "euroc")
    cam = CameraParams(width=96, height=64, fx=200.0, fy=200.0, cx=48.0, cy=32.0)
    spec = FlightSpec("rp", ReplayParams(str(f), start_s=1.0, duration_s=0.6), scene="mat_eval",
                      camera=cam)
    log = open_log(generate_log(spec, tmp_path / "log"))
    assert log.meta["trajectory"] == "replay"
    assert log.meta["provenance"]["parameters"]["motion"]["file_sha256"]
    assert 11 <= len(log) <= 13  # (0.6 s - 2 x 0.1 s margins) at 30 Hz


def test_bad_replay_files_are_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not found"):
        read_trajectory(tmp_path / "none.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(DatasetError, match=">= 10 rows"):
        read_trajectory(bad)
    bad.write_text("\n".join(f"{5 - i} 0 0 1 0 0 0 1" for i in range(12)))
    with pytest.raises(DatasetError, match="increasing"):
        read_trajectory(bad)
    bad.write_text("a b c\n")
    with pytest.raises(DatasetError, match="not a TUM"):
        read_trajectory(bad)


def test_heading_of_an_x_up_body_frame(tmp_path: Path) -> None:
    """EuRoC-like IMU frame (x up): the heading comes from a horizontal axis."""
    t = np.arange(0.0, 3.0, 0.01)
    yaw = 0.3 * t
    # Body x = world up, body z = heading direction, body y = z x x.
    R = np.zeros((len(t), 3, 3))
    R[:, :, 0] = [0.0, 0.0, 1.0]
    R[:, :, 2] = np.c_[np.cos(yaw), np.sin(yaw), np.zeros(len(t))]
    R[:, :, 1] = np.cross(R[:, :, 2], R[:, :, 0])
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    f = tmp_path / "xup.txt"
    np.savetxt(f, np.c_[t, np.zeros((len(t), 2)), np.ones(len(t)), q])
    r = ReplayMotion(ReplayParams(str(f)))
    tt = np.linspace(0.0, 2.0, 20)
    assert np.allclose(np.diff(r.yaw(tt)) / np.diff(tt), 0.3, atol=0.01)


@pytest.mark.parametrize("noise_m", [0.0, 3e-4])
def test_replayed_body_rates_stay_within_the_recorded_ones(tmp_path: Path,
                                                           noise_m: float) -> None:
    """No end effect of the spline fit: the gyro of a replay never exceeds the recording's
    rates (the natural spline's zero end acceleration once gave a 23 rad/s spike)."""
    m = Motion(MotionParams("aggressive", 1.0, 12.0, seed=3))
    t = np.arange(0.0, 12.0, 0.005)  # 200 Hz mocap
    p = m.kinematics(t)[0] + np.random.default_rng(0).normal(0.0, noise_m, (len(t), 3))
    q = m.rotation(t).as_quat()
    f = tmp_path / "aggr.txt"
    np.savetxt(f, np.c_[t, p, q])
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(q)
    recorded = np.linalg.norm((rot[:-1].inv() * rot[1:]).as_rotvec(), axis=1) / 0.005
    limit = (1.05 if noise_m == 0 else 1.3) * recorded.max()
    for kw in ({"start_s": 3.0, "duration_s": 5.0}, {"start_s": 6.0}, {}):
        r = ReplayMotion(ReplayParams(str(f), **kw))
        tt = np.arange(0.0, r.duration_s, 0.001)
        w = np.linalg.norm(r.body_rates(tt), axis=1)
        assert w.max() < limit, (kw, w.max(), recorded.max())
        wanted = kw.get("duration_s") or 12.0 - kw.get("start_s", 0.0)
        assert wanted - 2 * FIT_PAD_S - 0.01 <= r.duration_s <= wanted
