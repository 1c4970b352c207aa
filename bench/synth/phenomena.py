"""The scene a flight sees: floor albedo plus the phenomena that mislead feature trackers.

Each phenomenon is physically motivated and switched on by name (``FlightSpec.phenomena``):

* ``shadow``: the drone's own shadow from the ceiling lamp (an area light: soft edges).
  It moves with the drone, so features on its edge report zero motion.
* ``specular``: a glossy floor coat reflects the lamp (Blinn-Phong lobe); the highlight
  sits near the mirror point between lamp and camera, so it moves with the camera.
* ``lowtexture``: matte, nearly uniform patches (tape, paper) where corners vanish.
* ``repetitive``: patches of a periodic dot grid (a rubber mat) whose period is close to
  the per-frame image motion: the aperture / aliasing trap of trackers.
* ``objects``: small boxes on the floor; parallax breaks the plane-induced homography.
* ``flicker``: mains light modulation at 100 Hz (in :mod:`bench.synth.render`).
* ``clutter``: lab boxes and crates 0.1-0.5 m tall (at 1 m altitude their tops move up
  to twice as fast in the image as the floor); the range sensor reads their tops.
* ``person_shadow``: a person (1.75 m tall) walks at about 1 m/s between a side light
  (a window or wall lamp, 2.4 m high, 3 m from the flight area) and the flight area;
  the large soft shadow sweeps across the floor independently of the drone.
* ``moving_object``: a low textured box (a floor robot) drives straight across the
  flight area at 0.2-0.5 m/s: features on it move with it, not with the floor.
* ``autoexposure``: the AE loop hunts: at random times (Poisson) its exposure x gain
  product jumps by 0.5-1 stop, then the loop pulls it back over a few frames (in
  :mod:`bench.synth.generate`).
"""

from __future__ import annotations

import cv2
import numpy as np

from bench.synth.render import Renderer, homography_img_ground
from bench.synth.scenes import TEXEL_M, cached_scene_texture

TEXTURE_MIN_SIZE = 3584  # texels (3.4 m): one floor per scene shared by all its logs


def H_of(renderer: Renderer, R_world_camera: np.ndarray, c_world_m: np.ndarray) -> np.ndarray:
    """Ground -> canvas-pixel homography of a camera pose."""
    return homography_img_ground(renderer.K_canvas, R_world_camera, c_world_m)


class Scene:
    """Floor albedo and the switched-on phenomena of one flight."""

    def __init__(self, spec, *, reach_m: float, rng: np.random.Generator,
                 path_xy: np.ndarray | None = None) -> None:
        self.spec = spec
        self.rng = rng
        size = max(TEXTURE_MIN_SIZE, int(np.ceil(2 * reach_m / TEXEL_M / 64)) * 64)
        self.albedo = cached_scene_texture(spec.scene, size)
        self.height_fn = None
        on = set(spec.phenomena)
        # Placement draws come from their own stream, so switching one phenomenon on
        # never changes the draws of the others.
        extra = np.random.default_rng([spec.seed, 0x5EED])
        path = np.zeros((1, 2)) if path_xy is None else path_xy
        if "lowtexture" in on:
            self.albedo = low_texture_patches(self.albedo, path, extra)
        if "repetitive" in on:
            self.albedo = repetitive_patches(self.albedo, path, extra)
        self.boxes = None
        from bench.synth.objects import BoxRenderer, place_boxes

        if "objects" in on:
            self.boxes = BoxRenderer(place_boxes(path, extra), extra)
            self.height_fn = self.boxes.height_at
        if "clutter" in on:
            r_cl = np.random.default_rng([spec.seed, 0xC1])  # own stream: objects unchanged
            tall = BoxRenderer(place_boxes(path, r_cl, n=CLUTTER_N, half_size_m=(0.06, 0.20),
                                           height_m=CLUTTER_HEIGHT_M, offset_m=0.45,
                                           avoid=tuple(self.boxes.boxes if self.boxes else ())),
                               r_cl, face_texels=256)
            if self.boxes is None:
                self.boxes = tall
            else:
                self.boxes.extend(tall)
            self.height_fn = self.boxes.height_at
        self.mover = None
        if "moving_object" in on:
            self.mover = MovingBox(path, np.random.default_rng([spec.seed, 0x30B]))
        self.person = None
        if "person_shadow" in on:
            self.person = WalkingPerson(np.random.default_rng([spec.seed, 0x9E5]))
        self.specular = "specular" in on
        self.spec_gain = 0.8  # peak highlight relative to a white diffuse floor
        self.spec_exponent = 250.0
        # One ceiling lamp (an area light, so shadows have a penumbra) near the centre.
        self.lamp_w = np.array([*rng.uniform(-0.6, 0.6, 2), 2.8])
        self.lamp_radius_m = 0.05
        self.direct_fraction = 0.6  # of the floor irradiance that comes from the lamp
        self.shadow = "shadow" in on
        self._motion = None

    def bind_motion(self, motion) -> None:
        """The flight, for phenomena that depend on the drone's own pose (its shadow) or
        on the flight's timing (the walking person, the moving object)."""
        self._motion = motion
        if self.person is not None:
            self.person.bind(motion)
        if self.mover is not None:
            self.mover.bind(motion)

    def static_boxes(self) -> list:
        """Boxes that stand still on the floor (``objects`` and ``clutter``)."""
        return [] if self.boxes is None else list(self.boxes.boxes)

    @staticmethod
    def ground_points(renderer: Renderer, H: np.ndarray, step: int = 1) -> np.ndarray:
        """``(h / step, w / step, 2)`` world XY on the floor seen by canvas pixels.

        With ``step > 1`` the samples sit at the centres of ``step x step`` blocks, so
        ``cv2.resize(..., INTER_LINEAR)`` of a map computed on them is aligned.
        """
        w, h = renderer.canvas_size
        off = (step - 1) / 2
        uu, vv = np.meshgrid(np.arange(-(-w // step)) * step + off,
                             np.arange(-(-h // step)) * step + off)
        Hi = np.linalg.inv(H)
        X = Hi[0, 0] * uu + Hi[0, 1] * vv + Hi[0, 2]
        Y = Hi[1, 0] * uu + Hi[1, 1] * vv + Hi[1, 2]
        Z = Hi[2, 0] * uu + Hi[2, 1] * vv + Hi[2, 2]
        return np.stack([X / Z, Y / Z], -1)

    def _drone_shadow(self, g_xy: np.ndarray, t_s: float) -> np.ndarray:
        """Fraction (0..1) of the lamp hidden by the drone for floor points ``g_xy``.

        The floor point sees the lamp through the drone's plane at height z_d: the point
        where that ray crosses the plane, in body-yaw coordinates, is tested against an
        X-frame quadrotor (hub, arms, spinning-rotor disks that pass half the light).
        The area light blurs the edge by ``lamp_radius * z_d / lamp_z`` in that plane.
        """
        p, _, _ = self._motion.kinematics(np.array([t_s]))
        yaw = float(self._motion.rotation(np.array([t_s])).as_euler("ZYX")[0, 0])
        z_d = p[0, 2]
        L = self.lamp_w
        s = z_d / L[2]
        q = g_xy + (L[:2] - g_xy) * s - p[0, :2]
        c, sn = np.cos(yaw), np.sin(yaw)
        x = c * q[..., 0] + sn * q[..., 1]
        y = -sn * q[..., 0] + c * q[..., 1]
        soft = self.lamp_radius_m * s

        def inside(dist: np.ndarray) -> np.ndarray:  # signed distance (m, <0 inside)
            return np.clip(0.5 - dist / (2 * soft), 0.0, 1.0)

        arm = 0.16  # hub-to-rotor distance (m), QDrone2-sized
        occ = inside(np.hypot(x, y) - 0.07)
        for ang in (np.pi / 4, 3 * np.pi / 4):
            u = np.abs(np.cos(ang) * x + np.sin(ang) * y)
            v = np.abs(-np.sin(ang) * x + np.cos(ang) * y)
            occ = np.maximum(occ, inside(np.maximum(u - arm, v - 0.012)))
        for ang in np.arange(4) * np.pi / 2 + np.pi / 4:
            rx, ry = arm * np.cos(ang), arm * np.sin(ang)
            occ = np.maximum(occ, 0.5 * inside(np.hypot(x - rx, y - ry) - 0.075))
        return occ

    def overlay_fn(self, t_sub: np.ndarray, cam_pose):
        """Compositor of 3-D objects into each sub-frame, or None."""
        if self.boxes is None and self.mover is None:
            return None
        R_sub, c_sub = cam_pose(t_sub)
        boxes = self.boxes if self.boxes is not None else self.mover.renderer
        mover = self.mover

        def overlay(img: np.ndarray, H: np.ndarray, K: np.ndarray, i: int) -> None:
            extra = () if mover is None else ((mover.box_at(float(t_sub[i])), mover.texture),)
            boxes.composite(img, K, R_sub[i], c_sub[i], extra)

        return overlay

    def _specular(self, g_xy: np.ndarray, c_world_m: np.ndarray) -> np.ndarray:
        """Blinn-Phong highlight of the lamp on a glossy floor at points ``g_xy``."""
        G = np.concatenate([g_xy, np.zeros(g_xy.shape[:-1] + (1,))], -1)
        l_dir = self.lamp_w - G
        v_dir = c_world_m - G
        h = l_dir / np.linalg.norm(l_dir, axis=-1, keepdims=True) + \
            v_dir / np.linalg.norm(v_dir, axis=-1, keepdims=True)
        n_dot_h = h[..., 2] / np.linalg.norm(h, axis=-1)
        return self.spec_gain * np.clip(n_dot_h, 0.0, 1.0) ** self.spec_exponent

    def lighting(self, renderer: Renderer, radiance: np.ndarray, R_world_camera: np.ndarray,
                 c_world_m: np.ndarray, t_s: float) -> np.ndarray:
        """Radiance with shadow and specular highlights applied (canvas pixels)."""
        if not (self.shadow or self.specular or self.person is not None):
            return radiance
        # Light varies smoothly (penumbrae of centimetres): evaluate on 4x4 blocks.
        step = 4
        g = self.ground_points(renderer, H_of(renderer, R_world_camera, c_world_m), step)
        w, h = renderer.canvas_size

        def full(small: np.ndarray) -> np.ndarray:
            return cv2.resize(small.astype(np.float32), (g.shape[1] * step, g.shape[0] * step),
                              interpolation=cv2.INTER_LINEAR)[:h, :w]

        shadowed = self._drone_shadow(g, t_s) if self.shadow else None
        if shadowed is not None:
            radiance = radiance * full(1.0 - self.direct_fraction * shadowed)
        if self.specular:
            # The highlight needs the lamp to reach the floor point: where the drone
            # shadows the floor, it dims the highlight too.
            spec = self._specular(g, c_world_m)
            if shadowed is not None:
                spec = spec * (1.0 - shadowed)
            radiance = radiance + full(spec)
        if self.person is not None:
            radiance = radiance * full(1.0 - self.person.light_fraction
                                       * self.person.occlusion(g, t_s))
        return radiance


CLUTTER_N = 4
CLUTTER_HEIGHT_M = (0.10, 0.50)


class WalkingPerson:
    """A person walking between a side light and the flight area (``person_shadow``).

    Geometry (world frame, metres): the side light (a window or wall lamp, an area
    source of radius ``light_radius_m``) hangs ``light_height_m`` up, ``light_dist_m``
    from where the drone is at the crossing time ``t_cross_s``, at a random azimuth. The
    person is a vertical cylinder (radius ``radius_m``, height ``height_m``) walking at
    ``speed_mps`` (0.9-1.3 m/s) on a straight line perpendicular to the light direction,
    ``walk_dist_m`` (1.0-1.8 m) from the light, so the body stays 1.2-2 m from the drone
    while its shadow, cast away from the light, reaches ``walk_dist_m * Lz / (Lz - h)``
    (3.7x) as far: over the flight area. The light gives ``light_fraction`` (0.35) of the
    floor irradiance, so the umbra is 35 % darker; its penumbra is tens of centimetres
    wide (area source far from the occluder). Only the shadow is rendered, not the body;
    the ceiling lamp's shadow of the person is not modelled.
    """

    light_fraction = 0.35
    light_height_m = 2.4
    light_dist_m = 3.0
    light_radius_m = 0.15
    radius_m = 0.2
    height_m = 1.75

    def __init__(self, rng: np.random.Generator) -> None:
        self.azimuth = float(rng.uniform(0, 2 * np.pi))
        self.walk_dist_m = float(rng.uniform(1.0, 1.8))
        self.speed_mps = float(rng.uniform(0.9, 1.3)) * (1 if rng.uniform() < 0.5 else -1)
        self.cross_fraction = float(rng.uniform(0.3, 0.7))
        self.light_w = None

    def bind(self, motion) -> None:
        self.t_cross_s = self.cross_fraction * float(motion.duration_s)
        aim = motion.kinematics(np.array([self.t_cross_s]))[0][0, :2]
        self.dir_w = np.array([np.cos(self.azimuth), np.sin(self.azimuth)])  # light -> aim
        self.light_w = np.array([*(aim - self.light_dist_m * self.dir_w), self.light_height_m])
        self.cross_w = self.light_w[:2] + self.walk_dist_m * self.dir_w
        self.walk_dir_w = np.array([-self.dir_w[1], self.dir_w[0]])

    def position(self, t_s: float) -> np.ndarray:
        """``(2,)`` world XY (m) of the person's axis at ``t_s``."""
        return self.cross_w + self.walk_dir_w * self.speed_mps * (t_s - self.t_cross_s)

    def occlusion(self, g_xy: np.ndarray, t_s: float) -> np.ndarray:
        """Fraction (0..1) of the side light the person hides from floor points ``g_xy``.

        The ray from a floor point g to the light is ``g + s (L - g)``; it passes the
        cylinder for ``s <= h / Lz``. Its horizontal closest approach to the axis at
        parameter s* gives the signed distance; the area light blurs the edge over
        ``s* light_radius`` in the occluder's plane (0 at the feet: a contact shadow).
        """
        L = self.light_w
        q = self.position(t_s)
        d = L[:2] - g_xy
        s_max = min(self.height_m / L[2], 1.0)
        s = np.clip(((q - g_xy) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-9), 0.0, s_max)
        dist = np.linalg.norm(g_xy + s[..., None] * d - q, axis=-1) - self.radius_m
        soft = np.maximum(s * self.light_radius_m, 1e-3)
        return np.clip(0.5 - dist / (2 * soft), 0.0, 1.0)


class MovingBox:
    """A floor robot (``moving_object``): a low textured box driving in a straight line.

    Half sizes 0.10-0.16 m, height 0.04-0.09 m, speed 0.2-0.5 m/s along its heading, at
    a random direction through a point near the flight path, which it passes at
    30-70 % of the flight. Motion blur follows from drawing it at each sub-frame's time.
    The range sensor does not see it (it models static heights only).
    """

    def __init__(self, path_xy: np.ndarray, rng: np.random.Generator) -> None:
        from bench.synth.objects import BoxRenderer

        self.through_w = path_xy[rng.integers(len(path_xy))] + rng.uniform(-0.2, 0.2, 2)
        self.heading = float(rng.uniform(0, 2 * np.pi))
        self.speed_mps = float(rng.uniform(0.2, 0.5))
        self.half_m = tuple(float(x) for x in rng.uniform(0.10, 0.16, 2))
        self.height_m = float(rng.uniform(0.04, 0.09))
        self.cross_fraction = float(rng.uniform(0.3, 0.7))
        self.renderer = BoxRenderer([self.box_at(0.0, t_pass_s=0.0)], rng, face_texels=128)
        self.texture = self.renderer.textures[0]
        self.renderer.boxes, self.renderer.textures = [], []  # drawn via ``extra`` only
        self.t_pass_s = 0.0

    def bind(self, motion) -> None:
        self.t_pass_s = self.cross_fraction * float(motion.duration_s)

    def box_at(self, t_s: float, t_pass_s: float | None = None):
        """The box posed at ``t_s`` (world frame)."""
        from bench.synth.objects import Box

        tp = self.t_pass_s if t_pass_s is None else t_pass_s
        c = self.through_w + self.speed_mps * (t_s - tp) * np.array(
            [np.cos(self.heading), np.sin(self.heading)])
        return Box(float(c[0]), float(c[1]), self.half_m[0], self.half_m[1], self.height_m,
                   self.heading)


def _patch_mask(shape: tuple[int, int], path_xy: np.ndarray, rng: np.random.Generator, *,
                n: int, radius_m: tuple[float, float], edge_m: float) -> np.ndarray:
    """``(H, W)`` soft mask (0..1) of irregular blobs near the flight path."""
    size = shape[0]
    ds = 8  # blobs are drawn on an 8x coarser grid, then smoothly upsampled
    small = np.zeros((size // ds + 1, size // ds + 1), np.float32)
    centre = (size - 1) / 2
    for _ in range(n):
        x, y = path_xy[rng.integers(len(path_xy))] + rng.uniform(-0.3, 0.3, 2)
        r = rng.uniform(*radius_m)
        axes = (int(r / TEXEL_M / ds), int(r * rng.uniform(0.5, 1.0) / TEXEL_M / ds))
        c = (int((x / TEXEL_M + centre) / ds), int((y / TEXEL_M + centre) / ds))
        cv2.ellipse(small, c, axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
    small = cv2.GaussianBlur(small, (0, 0), max(edge_m / TEXEL_M / ds, 0.5))
    return cv2.resize(small, (size, size), interpolation=cv2.INTER_LINEAR)


def low_texture_patches(albedo: np.ndarray, path_xy: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
    """Matte patches: contrast drops to 4 % of the floor's around a uniform grey."""
    m = _patch_mask(albedo.shape, path_xy, rng, n=6, radius_m=(0.12, 0.3), edge_m=0.01)
    flat = float(rng.uniform(0.35, 0.65)) + 0.04 * (albedo - albedo.mean())
    return (albedo + m * (flat - albedo)).astype(np.float32)


def repetitive_patches(albedo: np.ndarray, path_xy: np.ndarray,
                       rng: np.random.Generator, *, period_m: float = 0.022) -> np.ndarray:
    """Patches of a dot grid (period ``period_m``, anti-aliased analytic dots)."""
    m = _patch_mask(albedo.shape, path_xy, rng, n=5, radius_m=(0.15, 0.35), edge_m=0.004)
    size = albedo.shape[0]
    coord = (np.arange(size, dtype=np.float32) - (size - 1) / 2) * TEXEL_M / period_m
    fx = coord - np.round(coord)
    d = np.sqrt(fx[None, :] ** 2 + fx[:, None] ** 2) * (period_m / TEXEL_M)  # texels
    r = 0.3 * period_m / TEXEL_M
    dots = np.clip(r - d + 0.5, 0.0, 1.0)  # one-texel anti-aliased edge
    grid = 0.8 - 0.65 * dots
    return (albedo + m * (grid - albedo)).astype(np.float32)
