"""Log format v1: writer/reader round trip and every validation error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.errors import LogError
from bench.frames import R_WORLD_MOCAP_YUP
from bench.logio import open_log
from tests.conftest import make_tiny_log


def test_round_trip(tmp_path: Path) -> None:
    path = make_tiny_log(tmp_path, n_frames=8, v_world_mps=(0.2, 0.1))
    log = open_log(path)
    assert len(log) == 8
    assert log.meta["format_version"] == 1 and log.meta["trajectory"] == "line2d"
    cam = log.calib.camera
    assert (cam.width, cam.height) == (160, 100)
    np.testing.assert_allclose(cam.R_body_camera, np.diag([-1.0, 1.0, -1.0]))
    np.testing.assert_allclose(log.calib.mocap.R_world_mocap, R_WORLD_MOCAP_YUP)
    # Ground truth comes back in the world frame (stored in the y-up mocap frame).
    gt = log.groundtruth
    np.testing.assert_allclose(gt.v_world_mps[0], [0.2, 0.1, 0.0], atol=1e-9)
    np.testing.assert_allclose(gt.p_world_m[:, 2], 1.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(gt.q_world_body[:, 0]), 1.0, atol=1e-9)
    frames = list(log.iter_frames())
    assert [f.index for f in frames] == list(range(8))
    assert frames[0].dt_s is None and len(frames[0].imu) == 0
    for f in frames[1:]:
        assert f.dt_s == pytest.approx(1 / 30, abs=1e-6)
        assert 30 <= len(f.imu) <= 36  # 1 kHz IMU between 30 Hz frames
        assert f.imu.t_ns[0] > frames[f.index - 1].t_ns and f.imu.t_ns[-1] <= f.t_ns
        np.testing.assert_allclose(f.imu.accel_body_mps2[:, 2], 9.81)
        assert f.range_m == pytest.approx(1.0) and f.range_t_ns <= f.t_ns
    assert frames[3].image.dtype == np.uint8 and frames[3].image.shape == (100, 160)


def test_writer_is_deterministic(tmp_path: Path) -> None:
    a = make_tiny_log(tmp_path / "a", n_frames=4)
    b = make_tiny_log(tmp_path / "b", n_frames=4)
    for f in sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file()):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_epoch_timestamps_survive(tmp_path: Path) -> None:
    path = make_tiny_log(tmp_path, n_frames=3)
    for name in ("imu.csv", "range.csv", "groundtruth.csv", "frames.csv"):
        p = path / name
        lines = p.read_text().splitlines()
        out = [lines[0]] + [str(int(ln.split(",", 1)[0]) + 1_700_000_000_000_000_001) + ","
                            + ln.split(",", 1)[1] for ln in lines[1:]]
        p.write_text("\n".join(out) + "\n")
    log = open_log(path)
    assert int(log.frame_t_ns[0]) == 1_000_000_000 + 1_700_000_000_000_000_001


def _break(path: Path, name: str, fn) -> None:
    p = path / name
    p.write_text(fn(p.read_text()))


def _swap_rows(text: str, i: int, j: int) -> str:
    lines = text.splitlines()
    lines[i], lines[j] = lines[j], lines[i]
    return "\n".join(lines) + "\n"


def _dup_row(text: str, i: int) -> str:
    lines = text.splitlines()
    lines.insert(i, lines[i])
    return "\n".join(lines) + "\n"


def _nan_in(text: str, row: int) -> str:
    lines = text.splitlines()
    parts = lines[row].split(",")
    parts[2] = "nan"
    lines[row] = ",".join(parts)
    return "\n".join(lines) + "\n"


CASES = {
    "missing meta": (lambda p: (p / "meta.json").unlink(), "meta.json: missing file"),
    "missing calib": (lambda p: (p / "calib.json").unlink(), "calib.json: missing file"),
    "missing imu": (lambda p: (p / "imu.csv").unlink(), "imu.csv: missing file"),
    "missing gt": (lambda p: (p / "groundtruth.csv").unlink(), "groundtruth.csv: missing file"),
    "missing frames.csv": (lambda p: (p / "frames.csv").unlink(), "frames.csv: missing file"),
    "missing frame": (lambda p: (p / "frames" / "000003.png").unlink(),
                      "000003.png: missing frame"),
    "wrong size frame": (lambda p: cv2.imwrite(str(p / "frames" / "000002.png"),
                                               np.zeros((50, 80), np.uint8)),
                         "000002.png: frame is 80x50"),
    "colour frame": (lambda p: cv2.imwrite(str(p / "frames" / "000002.png"),
                                           np.zeros((100, 160, 3), np.uint8)),
                     "frame is a 8-bit RGB PNG; the log format needs 8-bit grayscale"),
    "not a png": (lambda p: (p / "frames" / "000001.png").write_bytes(b"garbage" * 10),
                  "000001.png: not a PNG"),
    "non-monotonic imu": (lambda p: _break(p, "imu.csv", lambda t: _swap_rows(t, 5, 6)),
                          "imu.csv: non-monotonic timestamp"),
    "duplicate frame stamp": (lambda p: _break(p, "frames.csv", lambda t: _dup_row(t, 2)),
                              "frames.csv: duplicate timestamp"),
    "nan in imu": (lambda p: _break(p, "imu.csv", lambda t: _nan_in(t, 7)),
                   "imu.csv: NaN or infinite value in data row 7"),
    "nan in gt": (lambda p: _break(p, "groundtruth.csv", lambda t: _nan_in(t, 3)),
                  "groundtruth.csv: NaN"),
    "gt short": (lambda p: _break(p, "groundtruth.csv",
                                  lambda t: "\n".join(t.splitlines()[:20]) + "\n"),
                 "ground truth spans"),
    "empty log": (lambda p: (p / "frames.csv").write_text("t_ns,file\n"),
                  "has 0 frame(s); a velocity needs at least 2"),
    "empty imu": (lambda p: (p / "imu.csv").write_text((p / "imu.csv").read_text()
                                                       .splitlines()[0] + "\n"),
                  "imu.csv: no data rows"),
    "bad header": (lambda p: _break(p, "range.csv", lambda t: "time,range\n" + t.split("\n", 1)[1]),
                   "range.csv: header"),
    "bad json": (lambda p: (p / "calib.json").write_text("{not json"), "calib.json: invalid JSON"),
    "bad rotation": (lambda p: _break(p, "calib.json", lambda t: t.replace('"fx"', '"fx_"')),
                     "calib.json: camera.fx is missing"),
    "not a log": (lambda p: _break(p, "meta.json", lambda t: json.dumps({"format": "x"})),
                  "not an ofbench-log log"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_validation_errors(tmp_path: Path, case: str) -> None:
    path = make_tiny_log(tmp_path, n_frames=6)
    breaker, message = CASES[case]
    breaker(path)
    with pytest.raises(LogError) as err:
        open_log(path)
    text = str(err.value)
    assert message in text
    assert "\n" not in text  # one line


def test_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such log folder"):
        open_log(tmp_path / "nope")


def test_corrupt_pixels_fail_on_decode(tmp_path: Path) -> None:
    path = make_tiny_log(tmp_path, n_frames=4)
    f = path / "frames" / "000002.png"
    data = f.read_bytes()
    f.write_bytes(data[:40])  # header intact, pixel data gone
    log = open_log(path)  # headers validate at open ...
    with pytest.raises(LogError, match="000002.png: frame 2 is corrupt or unreadable"):
        list(log.iter_frames())  # ... the pixels fail when streamed, naming the file


def test_partial_write_leaves_no_log(tmp_path: Path) -> None:
    from bench.logio import LogWriter

    path = make_tiny_log(tmp_path, n_frames=3)
    log = open_log(path)
    with pytest.raises(RuntimeError), LogWriter(tmp_path / "x", calib=log.calib, meta={}) as w:
        w.add_frame(0, log.read_image(0))
        raise RuntimeError("interrupted")
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()
    shutil.rmtree(path)
