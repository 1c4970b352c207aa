"""``bench evaluate`` on TUM and EuRoC files; trajectory file I/O round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import make_tiny_log
from scipy.spatial.transform import Rotation
from test_align import fake_trajectory

from bench.align import Alignment
from bench.cli import main
from bench.errors import BenchError
from bench.trajectory import Trajectory
from bench.trajio import read_euroc, read_trajectory, read_tum, write_euroc, write_tum


def _epoch(traj: Trajectory) -> Trajectory:
    # EuRoC-like epoch timestamps: 1.4e18 ns does not survive a float64 round trip
    return Trajectory(traj.t_ns + 1_403_636_579_763_555_584, traj.p_world_m,
                      traj.q_world_body, traj.v_world_mps)


def test_tum_and_euroc_round_trip_exactly(tmp_path):
    traj = _epoch(fake_trajectory())
    a = read_tum(write_tum(tmp_path / "a.txt", traj))
    b = read_euroc(write_euroc(tmp_path / "b.csv", traj))
    for r in (a, b):
        np.testing.assert_array_equal(r.t_ns, traj.t_ns)
        np.testing.assert_allclose(r.p_world_m, traj.p_world_m, atol=1e-8)
        np.testing.assert_allclose(np.abs(np.sum(r.q_world_body * traj.q_world_body, 1)), 1.0,
                                   atol=1e-8)
    assert a.v_world_mps is None
    np.testing.assert_allclose(b.v_world_mps, traj.v_world_mps, atol=1e-8)


def test_reads_published_layouts(tmp_path):
    # TUM: scalar last; EuRoC ground truth: scalar first, velocity and biases after it
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()  # xyzw
    (tmp_path / "t.txt").write_text(
        "# comment\n1305031102.175304 1.0 2.0 3.0 " + " ".join(map(str, q)) + "\n"
        "1305031102.2 1.5 2.0 3.0 " + " ".join(map(str, q)) + "\n")
    t = read_trajectory(tmp_path / "t.txt")
    assert t.t_ns[0] == 1_305_031_102_175_304_000
    np.testing.assert_allclose(t.q_world_body[0], [q[3], q[0], q[1], q[2]])
    (tmp_path / "gt.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
        "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
        "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
        "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
        "1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,"
        "-0.082152,-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,"
        "0.136696,0.075593\n")
    e = read_trajectory(tmp_path / "gt.csv")
    assert e.t_ns[0] == 1403636580838555648
    np.testing.assert_allclose(e.v_world_mps[0], [-0.027876, 0.033207, 0.800006])
    assert np.isclose(e.q_world_body[0, 0], 0.534108, atol=1e-5)


@pytest.mark.parametrize("content, match", [
    ("1.0 2 3\n", "expected 8 fields"),
    ("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", "strictly increasing"),
    ("1.0 0 0 0 0 0 0 3\n", "norm"),
    ("abc 0 0 0 0 0 0 1\n", "not a number"),
    ("# only a comment\n", "no poses"),
])
def test_bad_tum_files_raise_one_line_errors(tmp_path, content, match):
    (tmp_path / "bad.txt").write_text(content)
    with pytest.raises(BenchError, match=match):
        read_trajectory(tmp_path / "bad.txt")


def test_cli_tum_vs_euroc_with_alignment(tmp_path, capsys):
    gt = _epoch(fake_trajectory(n=400))
    write_euroc(tmp_path / "gt.csv", gt)
    R = Rotation.from_euler("z", 35, degrees=True).as_matrix()
    moved = Alignment("x", R, np.array([3.0, -1.0, 0.5])).apply(gt)
    # estimate at its own (offset) times, ~ every other GT sample: interpolation needed
    keep = np.arange(1, len(gt) - 1, 2)
    est = Trajectory(moved.t_ns[keep] + 3_000_000, moved.p_world_m[keep],
                     moved.q_world_body[keep])
    write_tum(tmp_path / "est.txt", est)
    assert main(["evaluate", str(tmp_path / "gt.csv"), str(tmp_path / "est.txt"),
                 "--json"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert raw["pos_rmse_m"] > 1.0 and raw["vel_rmse_mps"] is None
    assert main(["evaluate", str(tmp_path / "gt.csv"), str(tmp_path / "est.txt"),
                 "--align", "posyaw", "--json", "--derive-velocity"]) == 0
    al = json.loads(capsys.readouterr().out)
    # the 3 ms time offset against a ~1.3 m/s wiggle leaves a few millimetres
    assert al["align"] == "posyaw" and al["pos_rmse_m"] < 0.01
    assert al["n_samples"] == len(keep) and al["vel_rmse_mps"] < 0.05
    assert main(["evaluate", str(tmp_path / "gt.csv"), str(tmp_path / "est.txt"),
                 "--align", "se3"]) == 0
    out = capsys.readouterr().out
    assert "align: se3" in out and "pos_rmse_m" in out


def test_cli_log_folder_as_gt_and_errors(tmp_path, capsys):
    log = make_tiny_log(tmp_path)
    from bench.logio import open_log

    g = open_log(log).groundtruth
    write_tum(tmp_path / "est.txt", g)
    assert main(["evaluate", str(log), str(tmp_path / "est.txt"), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["pos_rmse_m"] < 1e-6  # the log's GT in world frame, mocap alignment applied
    assert main(["evaluate", str(log / "groundtruth.csv"), str(tmp_path / "est.txt")]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(log), str(tmp_path / "missing.txt")]) == 1
    err = capsys.readouterr().err
    assert "no such trajectory file" in err and "Traceback" not in err
    assert main(["evaluate", str(log), str(tmp_path / "est.txt"), "--max-gap", "-1"]) == 1
    (tmp_path / "far.txt").write_text("5.0 0 0 0 0 0 0 1\n6.0 0 0 0 0 0 0 1\n")
    assert main(["evaluate", str(log), str(tmp_path / "far.txt")]) == 1
    assert "clocks" in capsys.readouterr().err
