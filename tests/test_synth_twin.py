"""``bench twin``: a synthetic twin of a log, checked on a synthetic log whose truth is known."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.cli import main
from bench.logio import open_log
from bench.synth import phenomena
from bench.synth.generate import FlightSpec, generate_log, spec_from_meta
from bench.synth.motion import MotionParams
from bench.synth.render import CameraParams

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ris_flight"


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised correlation of the band-passed images (texture, not vignetting)."""
    def band(x: np.ndarray) -> np.ndarray:
        x = x.astype(np.float64)
        return cv2.GaussianBlur(x, (0, 0), 1.0) - cv2.GaussianBlur(x, (0, 0), 6.0)

    a, b = band(a), band(b)
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def _pairs(src, twin, out: Path) -> list[tuple[int, int]]:
    """(source frame, twin frame) at the same time (twin.json's clock offset)."""
    dt = json.loads((out / "twin.json").read_text())["real_t_ns_minus_twin_t_ns"]
    t_src = twin.frame_t_ns + dt
    i = np.abs(src.frame_t_ns[None, :] - t_src[:, None]).argmin(1)
    ok = np.abs(src.frame_t_ns[i] - t_src) < 1e6
    return [(int(a), int(b)) for a, b in zip(i[ok], np.flatnonzero(ok), strict=True)]


@pytest.fixture
def source_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    cam = CameraParams(width=160, height=100, fx=130.0, fy=130.0, cx=80.0, cy=50.0,
                       k1=-0.05, k2=0.01, rate_hz=30.0)
    spec = FlightSpec("src", MotionParams("circle", 0.4, 3.5, hover_s=0.2, ramp_s=0.5),
                      scene="gravel", camera=cam)
    return generate_log(spec, tmp_path / "src")


def test_twin_of_a_synthetic_log_reproduces_its_frames(source_log: Path,
                                                        tmp_path: Path) -> None:
    out = tmp_path / "twin"
    assert main(["twin", str(source_log), str(out), "--texel-mm", "3"]) == 0
    src, twin = open_log(source_log), open_log(out / "src_twin")
    mosaic = json.loads((out / "floor_mosaic.json").read_text())
    assert mosaic["coverage"] > 0.5
    # The twin keeps the source's camera (intrinsics, distortion, mounting), rate and specs.
    assert twin.calib.camera.to_dict() == src.calib.camera.to_dict()
    assert twin.calib.imu == src.calib.imu and twin.calib.range == src.calib.range
    np.testing.assert_allclose(np.diff(twin.frame_t_ns).mean(), np.diff(src.frame_t_ns).mean(),
                               rtol=1e-3)
    # Its frames look like the source's at the same time (floor mosaicked through the true
    # poses); the source's frame 1 s away does not.
    pairs = _pairs(src, twin, out)
    assert len(pairs) >= len(src) - 2 * 0.5 * 30 - 2  # all but the replay's 0.5 s margins
    ncc = [_ncc(src.read_image(i), twin.read_image(j)) for i, j in pairs[2:-2:8]]
    assert min(ncc) > 0.6, ncc
    i, j = pairs[len(pairs) // 2]
    assert _ncc(src.read_image(i - 30), twin.read_image(j)) < 0.5 * min(ncc)
    assert spec_from_meta(twin.meta).scene.startswith("mosaic:")


def test_a_wrong_calibration_shows_in_the_twin(source_log: Path, tmp_path: Path) -> None:
    """A mounting 8 degrees off blurs the mosaic and the twin's frames drift from the log's."""
    bad = tmp_path / "bad"
    shutil.copytree(source_log, bad)
    c = json.loads((bad / "calib.json").read_text())
    R = np.asarray(c["camera"]["R_body_camera"])
    tilt = cv2.Rodrigues(np.array([np.deg2rad(8.0), 0.0, 0.0]))[0]
    c["camera"]["R_body_camera"] = (R @ tilt).tolist()
    (bad / "calib.json").write_text(json.dumps(c))
    assert main(["twin", str(source_log), str(tmp_path / "good_t"), "--texel-mm", "3"]) == 0
    assert main(["twin", str(bad), str(tmp_path / "bad_t"), "--texel-mm", "3"]) == 0
    src = open_log(source_log)
    good, off = open_log(tmp_path / "good_t/src_twin"), open_log(tmp_path / "bad_t/bad_twin")
    n_good = np.mean([_ncc(src.read_image(i), good.read_image(j))
                      for i, j in _pairs(src, good, tmp_path / "good_t")[::8]])
    n_bad = np.mean([_ncc(src.read_image(i), off.read_image(j))
                     for i, j in _pairs(src, off, tmp_path / "bad_t")[::8]])
    assert n_bad < n_good - 0.1, (n_good, n_bad)


def test_twin_errors(tmp_path: Path) -> None:
    assert main(["twin", str(tmp_path / "none"), str(tmp_path / "o")]) == 1
    assert main(["twin", str(tmp_path), str(tmp_path / "o"), "--frame-step", "0"]) == 1

