"""The scene a flight sees: floor albedo plus the phenomena that mislead feature trackers."""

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

    def __init__(self, spec, *, reach_m: float, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        size = max(TEXTURE_MIN_SIZE, int(np.ceil(2 * reach_m / TEXEL_M / 64)) * 64)
        self.albedo = cached_scene_texture(spec.scene, size)
        self.height_fn = None
        on = set(spec.phenomena)
        # One ceiling lamp (an area light, so shadows have a penumbra) near the centre.
        self.lamp_w = np.array([*rng.uniform(-0.6, 0.6, 2), 2.8])
        self.lamp_radius_m = 0.05
        self.direct_fraction = 0.6  # of the floor irradiance that comes from the lamp
        self.shadow = "shadow" in on
        self._motion = None

    def bind_motion(self, motion) -> None:
        """The flight, for phenomena that depend on the drone's own pose (its shadow)."""
        self._motion = motion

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
        return None

    def lighting(self, renderer: Renderer, radiance: np.ndarray, R_world_camera: np.ndarray,
                 c_world_m: np.ndarray, t_s: float) -> np.ndarray:
        """Radiance with shadow and specular highlights applied (canvas pixels)."""
        if not self.shadow:
            return radiance
        # Light varies smoothly (penumbrae of centimetres): evaluate on 4x4 blocks.
        step = 4
        g = self.ground_points(renderer, H_of(renderer, R_world_camera, c_world_m), step)
        irr = 1.0 - self.direct_fraction * self._drone_shadow(g, t_s)
        w, h = renderer.canvas_size
        big = cv2.resize(irr.astype(np.float32), (g.shape[1] * step, g.shape[0] * step),
                         interpolation=cv2.INTER_LINEAR)[:h, :w]
        return radiance * big
