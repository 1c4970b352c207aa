"""Exact flow from a generated log's truth.npz: homography, parallax, LK, sensors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.exactflow import ExactFlow
from bench.frames import R_BODY_CAMERA_THESIS, quat_wxyz_to_matrix
from bench.logio import open_log, read_truth
from bench.synth.generate import FlightSpec, generate_log
from bench.synth.motion import MotionParams
from bench.synth.render import CameraParams
from tests.conftest import make_tiny_log

pytestmark = pytest.mark.usefixtures("small_synth_floor")

CAM = CameraParams(width=192, height=120, fx=160.0, fy=160.0, cx=96.0, cy=60.0)


def _log(tmp_path: Path, phen: tuple[str, ...] = (), cam: CameraParams = CAM,
         speed_mps: float = 0.4, **kw):
    spec = FlightSpec("ef", MotionParams("line2d", speed_mps, 0.9, hover_s=0.1, ramp_s=0.3,
                                         amplitude_m=0.2), scene="gravel", camera=cam,
                      phenomena=phen, sensor_noise=False, seed=11, **kw)
    return open_log(generate_log(spec, tmp_path / ("-".join(phen) or "flat")))


def _grid(w: int, h: int, step: int = 7) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(4, w - 4, step), np.arange(4, h - 4, step))
    return np.c_[uu.ravel(), vv.ravel()].astype(float)


def test_flat_log_matches_the_plane_homography(tmp_path: Path) -> None:
    cam = CameraParams(**{**CAM.to_dict(), "k1": 0.0, "k2": 0.0})
    log = _log(tmp_path, cam=cam)
    ef = ExactFlow.from_log(log)
    assert ef is not None and len(ef) == len(log)
    assert np.array_equal(ef.frame_t_ns, log.frame_t_ns)
    pts = _grid(cam.width, cam.height)
    for i, j in ((0, 1), (3, 9), (10, 2)):
        H = ef.homography(i, j)
        ph = np.c_[pts, np.ones(len(pts))] @ H.T
        assert np.abs(ef.map(i, j, pts) - ph[:, :2] / ph[:, 2:]).max() < 0.01
    # map_t at the frame times is the same mapping (interpolated dense poses).
    got = ef.map_t(int(log.frame_t_ns[3]), int(log.frame_t_ns[9]), pts)
    assert np.abs(got - ef.map(3, 9, pts)).max() < 0.01


def test_truth_poses_match_the_noise_free_ground_truth(tmp_path: Path) -> None:
    log = _log(tmp_path)
    ef = ExactFlow.from_log(log)
    gt = log.groundtruth
    for k in (0, len(log) // 2, len(log) - 1):
        t = int(log.frame_t_ns[k])
        n = int(np.argmin(np.abs(gt.t_ns - t)))
        assert abs(int(gt.t_ns[n]) - t) < 100  # 120 Hz mocap samples every 30 Hz frame
        R_wb = ef.R_world_camera[k] @ R_BODY_CAMERA_THESIS.T
        assert np.abs(ef.c_world_m[k] - gt.p_world_m[n]).max() < 1e-6
        assert np.abs(R_wb - quat_wxyz_to_matrix(gt.q_world_body[n])).max() < 1e-6


def test_distortion_round_trip(tmp_path: Path) -> None:
    ef = ExactFlow.from_log(_log(tmp_path))
    assert ef.distortion[0] == CAM.k1
    pts = _grid(CAM.width, CAM.height, 11)
    assert np.abs(ef.distort(ef.undistort(pts)) - pts).max() < 1e-9
    # the renderer's table (OpenCV) agrees with the fixed-point inverse
    und = cv2.undistortPoints(pts[:, None], ef.K, ef.distortion, P=ef.K)[:, 0]
    xy = ef.undistort(pts)
    assert np.abs(xy * [CAM.fx, CAM.fy] + [CAM.cx, CAM.cy] - und).max() < 1e-3


def test_boxes_give_the_parallax_of_their_height() -> None:
    """Level camera translating by T at height Z: floor flow f T / Z, top f T / (Z - h)."""
    K = np.array([[200.0, 0, 100], [0, 200.0, 80], [0, 0, 1]])
    R = np.tile(R_BODY_CAMERA_THESIS, (2, 1, 1))  # level, looking down
    c = np.array([[0.0, 0.0, 1.0], [0.05, 0.0, 1.0]])
    box = np.array([[0.0, 0.0, 0.15, 0.1, 0.4, 0.3]])
    ef = ExactFlow(frame_t_ns=[0, 1], R_world_camera=R, c_world_m=c, K=K,
                   distortion=np.zeros(5), image_size=(200, 160), boxes=box)
    flat = ExactFlow(frame_t_ns=[0, 1], R_world_camera=R, c_world_m=c, K=K,
                     distortion=np.zeros(5), image_size=(200, 160))
    centre = np.array([[100.0, 80.0]])
    d_box = np.linalg.norm(ef.map(0, 1, centre) - centre)
    d_floor = np.linalg.norm(flat.map(0, 1, centre) - centre)
    assert d_floor == pytest.approx(200 * 0.05 / 1.0, rel=1e-9)
    assert d_box == pytest.approx(200 * 0.05 / 0.6, rel=1e-9)
    far = np.array([[5.0, 5.0]])  # beyond the box: the floor, same as the flat model
    assert np.allclose(ef.map(0, 1, far), flat.map(0, 1, far))
    X, which = ef.surface_points(R[0], c[0], centre)
    assert which[0] == 0 and X[0, 2] == pytest.approx(0.4)
    # A floor point hidden behind the box in frame 1 is reported as not visible.
    c2 = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 1.0]])
    ef2 = ExactFlow(frame_t_ns=[0, 1], R_world_camera=R, c_world_m=c2, K=K,
                    distortion=np.zeros(5), image_size=(200, 160), boxes=box)
    behind = flat.project(R[0], c2[0], np.array([[-0.25, 0.0, 0.0]]))
    _, vis = ef2.map_visible(0, 1, behind)
    assert not vis[0]


def _lk_errors(log, ef: ExactFlow, *, on_boxes: bool | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LK (forward-backward checked) minus the exact and the floor-only predictions, and
    the predicted parallax (exact minus floor-only), px, per tracked feature."""
    flat = ExactFlow(frame_t_ns=ef.frame_t_ns, R_world_camera=ef.R_world_camera,
                     c_world_m=ef.c_world_m, K=ef.K, distortion=ef.distortion,
                     image_size=ef.image_size)
    e_exact, e_flat, parallax = [], [], []
    for i in range(0, len(log) - 1, 2):
        a, b = log.read_image(i), log.read_image(i + 1)
        pts = cv2.goodFeaturesToTrack(a, 300, 0.01, 4)[:, 0].astype(np.float32)
        q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts[:, None], None, winSize=(15, 15),
                                            maxLevel=2)
        r, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, q, None, winSize=(15, 15), maxLevel=2)
        ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(r[:, 0] - pts, axis=1) < 0.2)
        if on_boxes is not None:
            _, which = ef.surface_points(ef.R_world_camera[i], ef.c_world_m[i], pts)
            ok &= (which >= 0) == on_boxes
        exact, floor = ef.map(i, i + 1, pts), flat.map(i, i + 1, pts)
        e_exact.append(np.linalg.norm(q[:, 0] - exact, axis=1)[ok])
        e_flat.append(np.linalg.norm(q[:, 0] - floor, axis=1)[ok])
        parallax.append(np.linalg.norm(exact - floor, axis=1)[ok])
    return np.concatenate(e_exact), np.concatenate(e_flat), np.concatenate(parallax)


def test_lk_on_a_clean_log_agrees_with_exact_flow(tmp_path: Path) -> None:
    log = _log(tmp_path)
    e, _, _ = _lk_errors(log, ExactFlow.from_log(log))
    assert len(e) > 500
    assert np.median(e) < 0.1 and np.percentile(e, 90) < 0.3


def test_lk_on_tall_boxes_follows_exact_flow_not_the_floor(tmp_path: Path) -> None:
    log = _log(tmp_path, ("clutter",), speed_mps=1.0)
    ef = ExactFlow.from_log(log)
    assert len(ef.boxes) > 0 and (ef.boxes[:, 4] >= 0.1).all() and (ef.boxes[:, 4] <= 0.5).all()
    e, e_flat, parallax = _lk_errors(log, ef, on_boxes=True)
    big = parallax > 1.0  # box features whose parallax exceeds a pixel
    assert big.sum() > 30
    assert np.median(e[big]) < 0.3
    # LK sees the parallax the plane model misses, by the amount exact flow predicts.
    assert np.median(e_flat[big]) > 1.0
    assert np.median(np.abs(e_flat[big] - parallax[big])) < 0.3


def test_logs_without_truth_give_none(tiny_log: Path) -> None:
    assert read_truth(tiny_log) is None
    assert ExactFlow.from_log(tiny_log) is None
    assert ExactFlow.from_log(open_log(tiny_log)) is None


def test_backfilled_truth_equals_the_generated_one(tmp_path: Path) -> None:
    from bench.synth.generate import backfill_truth

    log = _log(tmp_path, ("clutter", "moving_object"))
    written = read_truth(log.path)
    (log.path / "truth.npz").unlink()
    assert backfill_truth(log.path)
    again = read_truth(log.path)
    assert set(written) - set(again) == {"exposure_s", "gain"}
    for k, v in again.items():
        assert np.array_equal(v, written[k]), k
    assert not backfill_truth(log.path)  # already there
    from bench.synth.truth import main

    (log.path / "truth.npz").unlink()
    assert main([str(log.path.parent)]) == 0 and read_truth(log.path) is not None
    other = make_tiny_log(tmp_path)  # not generated by bench.synth: skipped, exit 1
    assert main([str(other)]) == 1 and read_truth(other) is None
