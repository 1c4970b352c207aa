"""Each phenomenon is switchable and does what its physics says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.logio import open_log
from bench.synth import phenomena
from bench.synth.generate import FlightSpec, generate_log
from bench.synth.motion import MotionParams
from bench.synth.objects import Box, place_boxes
from bench.synth.render import CameraParams

CAM = CameraParams(width=160, height=100, fx=200.0, fy=200.0, cx=80.0, cy=50.0, noise=False)


# Renders over a small floor cached in a temporary folder (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("small_synth_floor")


def _frames(tmp_path: Path, phen: tuple[str, ...], **kw) -> tuple[np.ndarray, object]:
    spec = FlightSpec("p", MotionParams("line1d", 0.3, 0.8, hover_s=0.1, ramp_s=0.2,
                                        amplitude_m=0.2), scene="mat_eval", camera=CAM,
                      phenomena=phen, sensor_noise=False, seed=5, **kw)
    log = open_log(generate_log(spec, tmp_path / "-".join(phen or ("none",))))
    return np.stack([log.read_image(i) for i in range(len(log))]).astype(float), log


def test_phenomena_are_switchable_and_change_the_image(tmp_path: Path) -> None:
    base, _ = _frames(tmp_path, ())
    for name in ("shadow", "specular", "lowtexture", "repetitive", "objects"):
        img, log = _frames(tmp_path, (name,))
        assert log.meta["phenomena"] == [name]
        assert np.abs(img - base).mean() > 0.5, name


def test_shadow_darkens_and_specular_brightens(tmp_path: Path) -> None:
    base, _ = _frames(tmp_path, ())
    shadow, _ = _frames(tmp_path, ("shadow",))
    spec, _ = _frames(tmp_path, ("specular",))
    # The auto-exposure compensates part of it, so compare the darkest / brightest parts.
    assert np.percentile(shadow - base, 2) < -10
    assert np.percentile(spec - base, 99.5) > 10


def test_low_texture_removes_gradients(tmp_path: Path) -> None:
    base, _ = _frames(tmp_path, ())
    flat, _ = _frames(tmp_path, ("lowtexture",))
    g = [np.abs(np.diff(x, axis=2)).mean() for x in (base, flat)]
    assert g[1] < 0.9 * g[0]


def test_flicker_modulates_frame_brightness(tmp_path: Path) -> None:
    steady, _ = _frames(tmp_path, ())
    flick, _ = _frames(tmp_path, ("flicker",), flicker_depth=0.3)
    ratio = flick.mean(axis=(1, 2)) / steady.mean(axis=(1, 2))
    assert ratio.std() > 0.03  # 100 Hz sampled at 30 Hz with ~5 ms exposures


def test_boxes_raise_the_floor_under_the_range_sensor() -> None:
    spec = FlightSpec("p", MotionParams("line1d", 0.3, 1.0), phenomena=("objects",),
                      scene="mat_eval", camera=CAM)
    scene = phenomena.Scene(spec, reach_m=0.5, rng=np.random.default_rng(0),
                            path_xy=np.zeros((3, 2)))
    boxes = scene.boxes.boxes
    assert scene.height_fn is not None and len(boxes) > 0
    tops = scene.height_fn(np.array([[b.x, b.y] for b in boxes] + [[5.0, 5.0]]))
    assert np.allclose(tops, [b.h for b in boxes] + [0.0])


def test_box_geometry_and_placement() -> None:
    b = Box(0.0, 0.0, 0.1, 0.05, 0.2, 0.0)
    assert b.footprint_contains(np.array([[0.09, 0.04], [0.11, 0.0]])).tolist() == [True, False]
    faces = b.faces()
    assert len(faces) == 5 and np.allclose(faces[-1][3], [0, 0, 1])
    for o, e1, e2, n in faces:  # normals point out of the box
        assert np.dot(n, o + 0.5 * (e1 + e2) - [0, 0, 0.1]) > 0
    boxes = place_boxes(np.zeros((5, 2)), np.random.default_rng(0), n=4)
    assert len(boxes) == 4
    assert all(np.hypot(p.x, p.y) < 0.6 for p in boxes)


def test_new_phenomena_are_switchable_and_change_the_image(tmp_path: Path) -> None:
    base, _ = _frames(tmp_path, ())
    for name in ("clutter", "person_shadow", "moving_object", "autoexposure"):
        img, log = _frames(tmp_path, (name,))
        assert log.meta["phenomena"] == [name]
        assert np.abs(img - base).mean() > 0.5, name


def test_clutter_is_tall_and_raises_the_range_floor() -> None:
    spec = FlightSpec("p", MotionParams("line1d", 0.3, 1.0), phenomena=("objects", "clutter"),
                      scene="mat_eval", camera=CAM, seed=3)
    scene = phenomena.Scene(spec, reach_m=0.5, rng=np.random.default_rng(0),
                            path_xy=np.zeros((3, 2)))
    only_objects = phenomena.Scene(spec.with_(phenomena=("objects",)), reach_m=0.5,
                                   rng=np.random.default_rng(0), path_xy=np.zeros((3, 2)))
    boxes = scene.static_boxes()
    small = only_objects.static_boxes()
    assert boxes[:len(small)] == small  # switching clutter on leaves the objects alone
    tall = boxes[len(small):]
    assert len(tall) >= 2 and all(0.1 <= b.h <= 0.5 for b in tall)
    assert max(b.h for b in tall) > 0.2
    tops = scene.height_fn(np.array([[b.x, b.y] for b in tall]))
    assert np.allclose(tops, [b.h for b in tall])


def test_person_shadow_sweeps_at_walking_speed() -> None:
    from bench.synth.motion import Motion

    person = phenomena.WalkingPerson(np.random.default_rng(4))
    motion = Motion(MotionParams("line1d", 0.5, 6.0))
    person.bind(motion)
    assert 0.9 <= abs(person.speed_mps) <= 1.3
    xy = np.stack(np.meshgrid(np.linspace(-1.5, 1.5, 121), np.linspace(-1.5, 1.5, 121)), -1)
    aim = motion.kinematics(np.array([person.t_cross_s]))[0][0, :2]
    occ = [person.occlusion(xy, person.t_cross_s + dt) for dt in (-3.0, 0.0)]
    at_aim = person.occlusion(aim[None], person.t_cross_s)[0]
    assert at_aim > 0.9  # the shadow crosses the drone's position at the crossing time
    assert occ[0].max() < 0.05 < occ[1].mean()  # 3 s earlier it was off this 3 m floor
    assert np.any((occ[1] > 0.05) & (occ[1] < 0.95))  # soft edges (area light)
    # The person stays out of the drone's way: >= 1.2 m from it when crossing.
    assert np.linalg.norm(person.position(person.t_cross_s) - aim) >= 1.2 - 1e-9


def test_moving_object_drives_at_its_speed() -> None:
    from bench.synth.motion import Motion

    mover = phenomena.MovingBox(np.zeros((3, 2)), np.random.default_rng(2))
    mover.bind(Motion(MotionParams("line1d", 0.5, 6.0)))
    a, b = mover.box_at(1.0), mover.box_at(2.0)
    assert 0.2 <= np.hypot(b.x - a.x, b.y - a.y) <= 0.5
    assert 0.04 <= a.h <= 0.09


def test_autoexposure_jumps_then_recovers(tmp_path: Path) -> None:
    from bench.synth.generate import ae_jump_schedule

    jumps = ae_jump_schedule(1, 100.0)
    assert 30 < len(jumps) < 100  # 0.6 per second
    stops = np.abs(np.log2([f for _, f in jumps]))
    assert stops.min() >= 0.5 and stops.max() <= 1.0
    spec = FlightSpec("p", MotionParams("line1d", 0.0, 4.0, hover_s=0.1, ramp_s=0.2),
                      scene="mat_eval", camera=CAM, phenomena=("autoexposure",),
                      sensor_noise=False, seed=1)
    path = generate_log(spec, tmp_path / "ae")
    log = open_log(path)
    mean = np.array([log.read_image(i).mean() for i in range(len(log))])
    jump_frames = [int(np.searchsorted((log.frame_t_ns - log.frame_t_ns[0]) * 1e-9 + 0.1, t))
                   for t, _ in ae_jump_schedule(1, 4.0)]
    assert jump_frames
    step = np.abs(np.diff(np.log2(mean)))
    for k in jump_frames:
        if 1 <= k < len(mean) - 5:
            assert step[k - 1] > 0.3  # a visible 0.5-1 stop step at the jump
            assert abs(np.log2(mean[k + 5] / mean[k - 1])) < 0.15  # the loop pulls it back
