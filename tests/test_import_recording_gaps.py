"""Importer gaps closed on a real recording (issue 29, docs/real_flights.md): frame ids in
the image file names, a capture loop that stalls, mocap dropouts (an all-zero row, rows
holding the last pose) and an attitude whose frame is not the positions'."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation
from test_import_matlab import CALIB, MAPPING, QUIET, signals, write_frames

from bench.errors import LogError
from bench.frames import R_WORLD_MOCAP_YUP
from bench.importers.common import ConvertOptions, ImportReport, convert
from bench.importers.matlab import read_matlab
from bench.importers.stamps import fit_clock, ids_from_names
from bench.logio import open_log


def test_ids_from_names_keep_a_gap():
    ids = ids_from_names(["test1800.png", "test1801.png", "test1803.png"])
    np.testing.assert_array_equal(ids, [1800, 1801, 1803])
    with pytest.raises(LogError, match="has no number in its name"):
        ids_from_names(["frame.png"])


def _stalling_camera(rng, n_ids=900, rate_hz=60.0):
    """500 Hz logger rows of the current frame id of a 60 fps camera whose loop skips
    frames now and then (each skip adds whole periods), seen 0-12 ms late."""
    period = 1.0 / rate_hz
    k = np.arange(n_ids)
    skips = np.zeros(n_ids)
    for at in (200, 420, 430, 700):  # stalls of 5, 3, 8 and 12 periods
        skips[at:] += {200: 5, 420: 3, 430: 8, 700: 12}[at]
    t_true = 1.0 + (k + skips) * period
    seen = t_true + rng.uniform(0.0, 0.012, n_ids)
    t_mc = np.arange(0.9, t_true[-1] + 0.05, 0.002)
    ids = np.searchsorted(seen, t_mc, side="right") - 1.0
    ids[ids < 0] = np.nan
    return t_mc, ids, t_true


def test_stall_aware_clock_follows_skipped_frames():
    t_mc, ids, t_true = _stalling_camera(np.random.default_rng(3))
    t_ns = np.round(t_mc * 1e9).astype(np.int64)
    want = np.arange(100, 850)
    truth = np.round(t_true[want] * 1e9).astype(np.int64)
    rep = ImportReport()
    line, _ = fit_clock(ids, t_ns, len(want), rep, image_ids=want)
    stall, fit = fit_clock(ids, t_ns, len(want), rep, image_ids=want, stalls=True)
    err_line = np.abs(line - truth - np.median(line - truth)) / 1e6
    err_stall = np.abs(stall - truth - np.median(stall - truth)) / 1e6
    assert abs(fit.rate_hz - 60.0) < 0.1
    assert np.median(err_stall) < 5.0  # ms: the latency jitter, not the stalls
    assert err_line.max() > 60.0  # a line cannot follow 28 skipped frames
    assert err_stall.max() < 0.3 * err_line.max()
    assert any("stall-aware clock fit" in m for m in rep.notes)


def test_dropouts_and_attitude_frame_through_the_mapping(tmp_path):
    s = signals()
    m = s.pop("optitrack")
    q = m[4:8].T * np.sign(m[4:8].T[:, :1])
    mocap = {"time": m[0], "X": m[1].copy(), "Y": m[2].copy(), "Z": m[3].copy(),
             "qx": q[:, 1].copy(), "qy": q[:, 2].copy(), "qz": q[:, 3].copy()}
    for key in ("X", "Y", "Z", "qx", "qy", "qz"):
        mocap[key][0] = 0.0  # the logger's fill value before the body is seen
        mocap[key][10:13] = mocap[key][9]  # the logger held the last pose
    s["mocap"] = mocap
    write_frames(tmp_path / "frames")
    scipy.io.savemat(tmp_path / "m.mat", s)
    R_att = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    spec = {"time": "mocap.time", "position": ["mocap.X", "mocap.Y", "mocap.Z"],
            "quaternion": ["mocap.qx", "mocap.qy", "mocap.qz"]}

    def run(extra: dict, out: str):
        src = read_matlab(tmp_path / "m.mat", {**MAPPING, "mocap": {**spec, **extra}},
                          calib=CALIB, R_world_mocap=R_WORLD_MOCAP_YUP, base_dir=tmp_path)
        convert(src, tmp_path / out, QUIET)
        return src.report, open_log(tmp_path / out).groundtruth

    rep, gt = run({"dropouts": ["zero", "repeat"], "attitude_frame": R_att.tolist()}, "a")
    fixes = " ".join(rep.fixes)
    assert "dropped 1 all-zero rows" in fixes and "dropped 3 rows repeating" in fixes
    _, ref = run({}, "b")
    assert len(gt) == len(ref) - 4
    keep = np.ones(len(ref), bool)
    keep[[0, 10, 11, 12]] = False
    np.testing.assert_allclose(gt.p_world_m, ref.p_world_m[keep], atol=1e-12)
    # the attitude alone is turned: R_mocap_body = R_att @ R(q)
    R_w = Rotation.from_quat(ref.q_world_body[keep][:, [1, 2, 3, 0]]).as_matrix()
    want = R_WORLD_MOCAP_YUP @ R_att @ R_WORLD_MOCAP_YUP.T @ R_w
    got = Rotation.from_quat(gt.q_world_body[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(got, want, atol=1e-9)
    with pytest.raises(LogError, match="mocap.dropouts must list any of zero, repeat"):
        run({"dropouts": ["gaps"]}, "c")
    with pytest.raises(LogError, match="mocap.attitude_frame must be"):
        run({"attitude_frame": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "d")


def test_first_id_names_needs_an_image_folder(tmp_path):
    s = signals()
    t_mc = s["optitrack"][0]
    frame_t = s.pop("cam_time")
    ids = np.searchsorted(frame_t, t_mc, side="right") - 1.0
    ids[ids < 0] = np.nan
    s["optitrack"] = np.vstack([s["optitrack"], ids])
    write_frames(tmp_path / "frames")
    scipy.io.savemat(tmp_path / "f.mat", s)
    mapping = {**MAPPING, "camera": {"images": "frames", "stamps": "clock_fit", "frame_id": 7,
                                     "first_id": "names"}}
    src = read_matlab(tmp_path / "f.mat", mapping, calib=CALIB,
                      R_world_mocap=R_WORLD_MOCAP_YUP, base_dir=tmp_path)
    assert any("frame ids from the image file names" in n for n in src.report.notes)
    convert(src, tmp_path / "out", ConvertOptions(progress=False))
    assert len(open_log(tmp_path / "out")) > 2
