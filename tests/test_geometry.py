"""Geometry: eq. 1-5 and 15-18 by hand, exact derotation, rotations over rendered texture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import render_plane, tiny_texture
from scipy.spatial.transform import Rotation

from bench import geometry as g
from bench.calib import CameraCalib
from bench.errors import BenchError
from bench.frames import R_BODY_CAMERA_THESIS, R_FLU_FRD, R_FRD_CAMERA_THESIS, euler_zyx_to_matrix

R_BC = R_BODY_CAMERA_THESIS


def _calib(w: int = 320, h: int = 240, dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> CameraCalib:
    f = 0.82 * w
    return CameraCalib(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2, cy=(h - 1) / 2,
                       distortion=tuple(dist))


def test_eq16_hand_computed():
    # v = -(h / f) disp / dt: -(2/500)*10/0.01 = -4.0, -(2/400)*(-5)/0.01 = 2.5
    v = g.flow_to_velocity(np.array([10.0, -5.0]), 0.01, 2.0, 500.0, 400.0)
    np.testing.assert_allclose(v, [-4.0, 2.5])
    vv = g.flow_to_velocity(np.array([[10.0, -5.0], [0.0, 1.0]]), np.array([0.01, 0.02]),
                            np.array([2.0, 1.0]), 500.0, 400.0)
    np.testing.assert_allclose(vv, [[-4.0, 2.5], [0.0, -0.125]])


def test_eq17_18_hand_computed():
    # v_corr = (v_x - w_y h, v_y + w_x h) = (1 - 0.2*2, 2 + 0.1*2)
    v = g.compensate_rotation(np.array([1.0, 2.0]), np.array([0.1, 0.2, 0.3]), 2.0)
    np.testing.assert_allclose(v, [0.6, 2.2])


@pytest.mark.parametrize("axis", [0, 1])
def test_eq17_18_sign_matches_motion_field(axis):
    # at the principal point xdot = -v_x/h - w_y, ydot = -v_y/h + w_x (physics.md):
    # a pure camera rotation must compensate to zero, a translation must survive
    h, f, dt = 1.5, 400.0, 0.01
    w = np.zeros(3)
    w[axis] = 0.7
    v_true = np.array([0.3, -0.2])
    xdot = -v_true[0] / h - w[1]
    ydot = -v_true[1] / h + w[0]
    disp = f * np.array([xdot, ydot]) * dt
    v_opt = g.flow_to_velocity(disp, dt, h, f, f)
    np.testing.assert_allclose(g.compensate_rotation(v_opt, w, h), v_true, atol=1e-12)
    assert not np.allclose(v_opt, v_true)


def test_eq1_mounting_and_flow_sign_are_separate_facts():
    # eq. 1 in FLU is the thesis's FRD matrix re-expressed: a proper rotation
    np.testing.assert_allclose(R_BC, np.diag([-1.0, 1.0, -1.0]))
    np.testing.assert_allclose(R_FLU_FRD @ R_FRD_CAMERA_THESIS, R_BC)
    assert np.isclose(np.linalg.det(R_BC), 1.0)
    # flying forward (+x body) at level: camera moves -x_cam, ground features move +u
    v_cam = R_BC.T @ np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(v_cam, [-1.0, 0.0, 0.0])
    h, f, dt = 1.0, 500.0, 0.02
    disp = -(f / h) * v_cam[:2] * dt  # features move opposite to the camera
    assert disp[0] > 0
    v2 = g.flow_to_velocity(disp, dt, h, f, f)
    np.testing.assert_allclose(v2, v_cam[:2])
    # flying left (+y body): image down = body left, so the camera moves +y_cam
    np.testing.assert_allclose(R_BC.T @ np.array([0.0, 1.0, 0.0]), [0.0, 1.0, 0.0])


def test_eq2_4_5_chain():
    R_wb = euler_zyx_to_matrix(0.0, 0.0, np.pi / 2)  # yaw 90 deg: body x = world y
    v_cam = np.array([-1.0, 0.0, 0.0])  # forward in the body
    np.testing.assert_allclose(g.camera_to_world(v_cam, R_BC, R_wb), [0.0, 1.0, 0.0],
                               atol=1e-12)
    # batched attitudes and the lever arm: w = (0, 0, 1) rad/s, camera 0.1 m ahead
    Rs = np.stack([np.eye(3), R_wb])
    out = g.camera_to_world(np.tile(v_cam, (2, 1)), R_BC, Rs,
                            w_body_radps=np.array([0.0, 0.0, 1.0]),
                            t_body_camera_m=np.array([0.1, 0.0, 0.0]))
    # camera velocity = v_b + w x t = v_b + (0, 0.1, 0): subtracted back out
    np.testing.assert_allclose(out, [[1.0, -0.1, 0.0], [0.1, 1.0, 0.0]], atol=1e-12)
    # body -> camera rates
    np.testing.assert_allclose(g.body_to_camera_rate(np.array([1.0, 2.0, 3.0]), R_BC),
                               [-1.0, 2.0, -3.0])


def test_altitude_and_tilt():
    R = euler_zyx_to_matrix(np.deg2rad(30.0), 0.0, 0.7)
    axis = np.array([0.0, 0.0, -1.0])
    assert np.isclose(g.range_cos_tilt(R, axis), np.cos(np.deg2rad(30.0)))
    assert g.altitude(2.0, mode="range") == 2.0
    assert np.isclose(g.altitude(2.0, mode="range_cos_tilt", R_world_body=R),
                      2.0 * np.cos(np.deg2rad(30.0)))
    with pytest.raises(BenchError):
        g.altitude(1.0, mode="nope")


def test_camera_rotation_between_matches_frame_chain():
    R_wb0 = euler_zyx_to_matrix(0.1, -0.2, 0.3)
    dR = Rotation.from_rotvec([0.02, -0.01, 0.05]).as_matrix()
    R_wb1 = R_wb0 @ dR
    expect = (R_wb1 @ R_BC).T @ (R_wb0 @ R_BC)
    np.testing.assert_allclose(g.camera_rotation_between(dR, R_BC), expect, atol=1e-12)


def test_derotation_removes_pure_rotation_exactly():
    calib = _calib()
    rng = np.random.default_rng(1)
    p0 = rng.uniform([0, 0], [calib.width, calib.height], (50, 2))
    R = Rotation.from_rotvec([0.03, -0.02, 0.05]).as_matrix()
    H = g.infinite_homography(calib.K, R)
    p1 = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), H).reshape(-1, 2)
    np.testing.assert_allclose(g.derotate_flow(p0, p1 - p0, calib.K, R), 0.0, atol=1e-9)
    # identity rotation keeps any flow
    flow = rng.normal(size=(50, 2))
    np.testing.assert_allclose(g.derotate_flow(p0, flow, calib.K, np.eye(3)), flow)


def test_undistort_flow_recovers_ideal_points():
    calib = _calib(dist=(-0.2, 0.05, 0.001, -0.001, 0.0))
    rng = np.random.default_rng(2)
    ideal0 = rng.uniform([40, 30], [280, 210], (30, 2))
    ideal1 = ideal0 + rng.normal(0, 3, (30, 2))

    def distort(p):
        xy = (p - [calib.cx, calib.cy]) / [calib.fx, calib.fy]
        obj = np.column_stack([xy, np.ones(len(p))])
        out, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), calib.K,
                                   np.asarray(calib.distortion))
        return out.reshape(-1, 2)

    d0, d1 = distort(ideal0), distort(ideal1)
    assert np.abs(d0 - ideal0).max() > 1.0  # the distortion is not negligible
    p0, f = g.undistort_flow(d0, d1 - d0, calib)
    np.testing.assert_allclose(p0, ideal0, atol=1e-3)
    np.testing.assert_allclose(f, ideal1 - ideal0, atol=1e-3)
    p0, f = g.undistort_flow(d0, d1 - d0, _calib())  # no distortion: unchanged
    np.testing.assert_allclose(f, d1 - d0)


def test_measured_velocity_fallbacks():
    calib = _calib()
    kw = dict(calib=calib, dt_s=0.01, h_m=1.0, w_body_radps=np.zeros(3), R_b0_b1=np.eye(3))
    v, how = g.measured_camera_velocity(disp_px=np.array([2.0, 0.0]), derotation="exact", **kw)
    assert how == "thesis"  # no per-feature data: falls back
    np.testing.assert_allclose(v, [-2.0 / calib.fx / 0.01, 0.0])
    with pytest.raises(BenchError):
        g.measured_camera_velocity(disp_px=None, **kw)
    with pytest.raises(BenchError):
        g.measured_camera_velocity(disp_px=np.zeros(2), derotation="magic", **kw)


# --------------------------------------------------------------------- rendered texture
def _track(img0: np.ndarray, img1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p0 = cv2.goodFeaturesToTrack(img0, 400, 0.01, 7, blockSize=7)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(img0, img1, p0, None, winSize=(21, 21), maxLevel=3,
                                         criteria=(cv2.TERM_CRITERIA_EPS
                                                   | cv2.TERM_CRITERIA_COUNT, 40, 0.001))
    ok = st[:, 0] == 1
    p0, p1 = p0[ok, 0], p1[ok, 0]
    return p0, p1 - p0


def _render_pair(R_wb1: np.ndarray, c1: np.ndarray, calib: CameraCalib, h: float = 1.0):
    tex = tiny_texture(3)
    texel = h / calib.fx / 1.5
    c0 = np.array([0.0, 0.0, h])
    img0 = render_plane(tex, texel, calib, R_BC, c0)
    img1 = render_plane(tex, texel, calib, R_wb1 @ R_BC, c1)
    return _track(img0, img1)


@pytest.mark.parametrize("kind", ["yaw", "roll"])
def test_pure_rotation_over_texture_gives_near_zero_velocity(kind):
    calib = _calib()
    h, dt = 1.0, 1.0 / 30.0
    angle = np.deg2rad(3.0 if kind == "yaw" else 2.0)
    rotvec = np.array([0.0, 0.0, angle]) if kind == "yaw" else np.array([angle, 0.0, 0.0])
    dR = Rotation.from_rotvec(rotvec).as_matrix()
    p0, flow = _render_pair(dR, np.array([0.0, 0.0, h]), calib)  # camera centre fixed
    assert len(p0) > 100
    kw = dict(calib=calib, dt_s=dt, h_m=h, w_body_radps=rotvec / dt, R_b0_b1=dR,
              disp_px=flow.mean(axis=0), points_px=p0, flow_px=flow)
    rot_speed = h / calib.fx * np.sqrt(np.mean(np.sum(flow ** 2, 1))) / dt  # ~ h * w
    v_raw = g.flow_to_velocity(flow.mean(axis=0), dt, h, calib.fx, calib.fy)
    v_thesis, _ = g.measured_camera_velocity(derotation="thesis", **kw)
    v_exact, how = g.measured_camera_velocity(derotation="exact", **kw)
    assert how == "exact"
    if kind == "roll":
        # uncompensated, a 60 deg/s roll reads as ~1 m/s of false velocity
        assert np.linalg.norm(v_raw) > 0.8
        # the thesis's first order leaves the (1 + y^2) term: a few percent
        assert np.linalg.norm(v_thesis) < 0.12 * np.linalg.norm(v_raw)
    else:
        assert rot_speed > 0.5  # the rotational flow is large; its mean is not
        assert np.linalg.norm(v_thesis) < 0.1 * rot_speed
    assert np.linalg.norm(v_exact) < 0.015  # a few hundredths of a pixel of LK error


def test_translation_over_texture_recovers_world_velocity():
    # the whole chain on a rendered pair: eq. 16 sign, eq. 2 mounting, eq. 4 attitude
    calib = _calib()
    h, dt = 1.0, 1.0 / 30.0
    v_world = np.array([0.6, -0.3, 0.0])
    p0, flow = _render_pair(np.eye(3), np.array([0.0, 0.0, h]) + v_world * dt, calib)
    v_cam, _ = g.measured_camera_velocity(calib=calib, dt_s=dt, h_m=h,
                                          w_body_radps=np.zeros(3), R_b0_b1=np.eye(3),
                                          disp_px=flow.mean(axis=0))
    out = g.camera_to_world(np.array([*v_cam, 0.0]), R_BC, np.eye(3))
    np.testing.assert_allclose(out, v_world, atol=0.01)
