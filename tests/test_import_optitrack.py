"""Motive CSV reader on the real export (tests/fixtures/optitrack_motive, BSD-3) and variants
derived from it here: millimetres, Euler angles, two rigid bodies, lost tracking, malformed."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.errors import LogError
from bench.frames import R_WORLD_MOCAP_YUP
from bench.importers.optitrack import read_motive_csv

REAL = Path(__file__).parent / "fixtures" / "optitrack_motive" / "sample_optitrack_take.csv"
HEADER_ROWS = 7  # metadata, blank, type, name, id, property, column row


def rows() -> list[list[str]]:
    with open(REAL, newline="") as f:
        return list(csv.reader(f))


def write(path: Path, table: list[list[str]]) -> Path:
    with open(path, "w", newline="") as f:
        csv.writer(f, lineterminator="\r\n").writerows(table)
    return path


def set_meta(table: list[list[str]], key: str, value: str) -> None:
    meta = table[0]
    meta[meta.index(key) + 1] = value


def test_real_export():
    take = read_motive_csv(REAL)
    assert take.body == "Rigid Body 1" and take.bodies == ["Rigid Body 1"]
    assert take.rate_hz == 120.0 and len(take.table) == 250
    np.testing.assert_array_equal(take.table.t_ns[:3], [0, 8_333_000, 16_667_000])
    np.testing.assert_allclose(take.table.values[0, :3], [0.060002, 0.019150, 0.076611])
    # Motive writes X, Y, Z, W: the first sample is (~0, ~0, ~0, -1) -> w = -1.
    np.testing.assert_allclose(take.table.values[0, 3:], [-1.0, 3.5e-5, 1.6e-5, -3.0e-5],
                               atol=1e-8)
    np.testing.assert_allclose(take.R_world_mocap, R_WORLD_MOCAP_YUP)
    assert take.header["Format Version"] == "1.21"


def test_motive_2x_header_labels(tmp_path):
    t = rows()
    set_meta(t, "Format Version", "1.23")
    t[2][1], t[3][1], t[4][1], t[6][1] = "Type", "Name", "ID", "Time (Seconds)"
    take = read_motive_csv(write(tmp_path / "v123.csv", t))
    np.testing.assert_allclose(take.table.values, read_motive_csv(REAL).table.values)


def test_t0_and_alignment_parameters():
    take = read_motive_csv(REAL, t0_ns=5_000_000_000, R_world_mocap=np.eye(3))
    assert take.table.t_ns[0] == 5_000_000_000
    np.testing.assert_allclose(take.R_world_mocap, np.eye(3))


def test_millimetres_variant(tmp_path):
    t = rows()
    set_meta(t, "Length Units", "Millimeters")
    for r in t[HEADER_ROWS:]:
        r[6:9] = [f"{float(x) * 1000:.3f}" for x in r[6:9]]
    take = read_motive_csv(write(tmp_path / "mm.csv", t))
    np.testing.assert_allclose(take.table.values[:, :3], read_motive_csv(REAL).table.values[:, :3],
                               atol=1e-6)


@pytest.mark.parametrize("order", ["XYZ", "ZYX"])
def test_euler_variant_matches_quaternions(tmp_path, order):
    t = rows()
    set_meta(t, "Rotation Type", order)
    q_xyzw = np.array([[float(x) for x in r[2:6]] for r in t[HEADER_ROWS:]])
    # Give the body a real attitude so the test is not about identity rotations.
    R = Rotation.from_euler("xyz", [12.0, -25.0, 40.0], degrees=True) \
        * Rotation.from_quat(q_xyzw)
    ang = R.as_euler(order, degrees=True)  # intrinsic, angles in the order applied
    by_axis = {a: ang[:, i] for i, a in enumerate(order)}
    for k, r in enumerate(t):
        if k >= 2:
            del r[5]  # drop the rigid body's W column (rows 0-1: metadata and blank)
        if k >= HEADER_ROWS:
            r[2:5] = [f"{by_axis[a][k - HEADER_ROWS]:.6f}" for a in "XYZ"]
    take = read_motive_csv(write(tmp_path / "euler.csv", t))
    got = Rotation.from_quat(take.table.values[:, [4, 5, 6, 3]])
    assert np.rad2deg((got.inv() * R).magnitude()).max() < 1e-3


def test_two_rigid_bodies(tmp_path):
    t = rows()
    for k, r in enumerate(t[2:], start=2):
        block = r[2:10]
        if k == 3:
            block = ["drone"] * 8
        elif k >= HEADER_ROWS:
            block = block[:4] + [f"{float(x) + 1.0:.6f}" for x in block[4:7]] + block[7:]
        r.extend(block)
    t[0][t[0].index("Rotation Type") + 1] = "Quaternion"
    path = write(tmp_path / "two.csv", t)
    with pytest.raises(LogError, match=r"2 rigid bodies \(Rigid Body 1, drone\); choose one"):
        read_motive_csv(path)
    drone = read_motive_csv(path, body="drone")
    np.testing.assert_allclose(drone.table.values[:, :3],
                               read_motive_csv(REAL).table.values[:, :3] + 1.0, atol=1e-6)
    assert read_motive_csv(path, body="Rigid Body 1").bodies == ["Rigid Body 1", "drone"]


def test_untracked_frames_are_dropped_and_reported(tmp_path):
    t = rows()
    for r in t[HEADER_ROWS + 10: HEADER_ROWS + 15]:
        r[2:10] = [""] * 8
    take = read_motive_csv(write(tmp_path / "lost.csv", t))
    assert len(take.table) == 245
    assert take.report.fixes == ["lost.csv: dropped 5 frames where 'Rigid Body 1' was not tracked"]


def _no_frame_row(t):
    del t[HEADER_ROWS - 1]


def _bad_units(t):
    set_meta(t, "Length Units", "Furlongs")


def _text_cell(t):
    t[HEADER_ROWS + 3][6] = "oops"


def _bad_rotation_type(t):
    set_meta(t, "Rotation Type", "Rodrigues")


def _not_motive(t):
    t[0][0] = "Version"


def _no_position(t):
    for r in t[2:HEADER_ROWS - 1]:
        r[6:9] = ["Marker"] * 3 if r is t[2] else r[6:9]


def _never_tracked(t):
    for r in t[HEADER_ROWS:]:
        r[2:10] = [""] * 8


@pytest.mark.parametrize("breakage, match", [
    (_no_frame_row, r"no 'Frame,Time,...' column row"),
    (_bad_units, r"unknown Length Units 'Furlongs'"),
    (_text_cell, r"non-numeric value in rigid body 'Rigid Body 1'"),
    (_bad_rotation_type, r"unknown Rotation Type 'Rodrigues'"),
    (_not_motive, r"not a Motive CSV export"),
    (_no_position, r"lacks Position columns X,Y,Z"),
    (_never_tracked, r"'Rigid Body 1' is never tracked"),
])
def test_malformed_exports_are_one_line(tmp_path, breakage, match):
    t = rows()
    breakage(t)
    path = write(tmp_path / "bad.csv", t)
    with pytest.raises(LogError, match=match) as exc:
        read_motive_csv(path)
    assert "\n" not in str(exc.value) and "bad.csv" in str(exc.value)


def test_unknown_body_and_missing_file(tmp_path):
    with pytest.raises(LogError, match=r"no rigid body 'drone' \(has: Rigid Body 1\)"):
        read_motive_csv(REAL, body="drone")
    with pytest.raises(LogError, match="Motive CSV not found"):
        read_motive_csv(tmp_path / "nope.csv")
