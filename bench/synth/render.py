"""Camera image formation over the ground plane (physics.md, "Image formation").

Per frame: sub-frame renders of the plane-induced homography ``H = K [r1 r2 t] A`` from
the mip level matching the pixel footprint (cv2.warpPerspective), averaged over the
exposure (motion blur, consecutive sub-frames < 1 px apart); radial distortion through
remap tables computed once; cos^4 vignetting; mains flicker integrated over the
exposure; photon shot noise (Poisson), read noise, gain, 8-bit quantisation; an
auto-exposure that lengthens the exposure first, then raises the gain.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import DatasetError
from bench.frames import R_BODY_CAMERA_THESIS

#: Scene irradiance as signal electrons per second in a centre pixel at albedo 1.
LIGHT_EPS = {"normal": 2.0e6, "low": 1.5e5}


@dataclass(frozen=True)
class CameraParams:
    """Downward global-shutter grayscale camera (OV9281-class sensor, thesis 3.1).

    Defaults are the binned 640x400 mode of the thesis calibration (fx = fy = 1050 at
    1280x800 halved). Exposure, gain and noise follow a sensor model in electrons.
    """

    width: int = 640
    height: int = 400
    fx: float = 525.0
    fy: float = 525.0
    cx: float = 320.0
    cy: float = 200.0
    k1: float = -0.02  # mild barrel distortion on normalised coordinates
    k2: float = 0.004
    rate_hz: float = 30.0
    blur: bool = True
    noise: bool = True
    vignetting: bool = True
    full_well_e: float = 10000.0
    read_noise_e: float = 3.0
    ae_target: float = 0.42  # mean brightness the auto-exposure holds (fraction of 255)
    ae_damping: float = 0.6  # exponent of the proportional AE step (1 = dead-beat)
    exposure_min_s: float = 2e-5
    exposure_max_s: float = 0.014
    gain_max: float = 8.0
    flicker_hz: float = 100.0  # mains 50 Hz -> 100 Hz light modulation
    subframe_px: float = 0.8  # max image motion between consecutive sub-frames
    # A real camera's full model (a twin, bench.synth.twin); left out of the cache key at
    # these defaults, so earlier logs keep their keys.
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    R_body_camera: list | None = None  # 3x3 rows; None: the thesis mounting

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def distortion(self) -> np.ndarray:
        """OpenCV ``(k1, k2, p1, p2, k3)``."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)

    def calib(self) -> CameraCalib:
        R_bc = (R_BODY_CAMERA_THESIS.copy() if self.R_body_camera is None
                else np.asarray(self.R_body_camera, dtype=float))
        return CameraCalib(width=self.width, height=self.height, fx=self.fx, fy=self.fy,
                           cx=self.cx, cy=self.cy, distortion=tuple(self.distortion.tolist()),
                           R_body_camera=R_bc)


def homography_img_ground(K: np.ndarray, R_world_camera: np.ndarray,
                          c_world_m: np.ndarray, *, z_m: float = 0.0) -> np.ndarray:
    """``(3, 3)`` map from plane points ``(X, Y, 1)`` at height ``z_m`` to pixels.

    ``x ~ K R_C_W (X_W - c_W)`` with ``X_W = (X, Y, z)``: ``H = K [r1 r2 r3 z + t]``.
    """
    R_cw = R_world_camera.T
    t = -R_cw @ c_world_m
    return K @ np.column_stack([R_cw[:, 0], R_cw[:, 1], R_cw[:, 2] * z_m + t])


class MipTexture:
    """Gaussian pyramid of a ground albedo map centred on the world origin.

    Level L has texels ``s0 2^L`` wide; texel ``(i, j)`` of every level sits at
    ``(X0 + s0 2^L j, Y0 + s0 2^L i)`` (cv2.pyrDown keeps index 0 aligned).
    """

    def __init__(self, albedo: np.ndarray, texel_m: float, *, n_levels: int = 4,
                 keep_from: int = 0) -> None:
        self.s0 = texel_m
        n = albedo.shape[0]
        self.X0 = self.Y0 = -texel_m * (n - 1) / 2
        self.extent_m = texel_m * n
        levels = [np.ascontiguousarray(albedo, dtype=np.float32)]
        for _ in range(1, n_levels):
            levels.append(cv2.pyrDown(levels[-1]))
        # Levels finer than any frame needs are dropped to save memory.
        self.levels = [lv if i >= keep_from else None for i, lv in enumerate(levels)]
        self.mean = float(albedo.mean())

    def level_for(self, footprint_m: float) -> int:
        """The level whose texel is closest (in log scale) to a pixel's footprint."""
        lv = int(np.clip(np.round(np.log2(footprint_m / self.s0)), 0, len(self.levels) - 1))
        while self.levels[lv] is None:
            lv += 1
        return lv

    def A(self, level: int) -> np.ndarray:
        s = self.s0 * 2**level
        return np.array([[s, 0.0, self.X0], [0.0, s, self.Y0], [0.0, 0.0, 1.0]])


class Renderer:
    """Turns camera poses into 8-bit frames; holds the remap tables and AE state."""

    def __init__(self, cam: CameraParams, texture: MipTexture, *, light_eps: float,
                 flicker_depth: float = 0.0, flicker_phase_rad: float = 0.0,
                 rng: np.random.Generator) -> None:
        self.cam = cam
        self.tex = texture
        self.light_eps = light_eps
        self.flicker_depth = flicker_depth
        self.flicker_phase = flicker_phase_rad
        self.rng = rng
        self.K = cam.calib().K
        self._build_maps()
        # Initial AE from the expected mean signal, so the first frame is exposed sensibly.
        gain_dn_per_e = 255.0 / cam.full_well_e
        self.dn_per_e = gain_dn_per_e
        mean_signal = texture.mean * float(self.vignette.mean()) * light_eps * gain_dn_per_e
        self.ae_value = cam.ae_target * 255.0 / max(mean_signal, 1e-9)  # exposure x gain

    # ---------------------------------------------------------------- geometry
    def _build_maps(self) -> None:
        cam = self.cam
        uu, vv = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                             np.arange(cam.height, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], 1)[:, None, :]
        dist = cam.distortion
        if not dist.any():
            und = pts[:, 0, :].copy()
        else:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            und = cv2.undistortPoints(pts, self.K, dist, None, None, self.K, crit)[:, 0, :]
        xn = (und[:, 0] - cam.cx) / cam.fx
        yn = (und[:, 1] - cam.cy) / cam.fy
        cos4 = 1.0 / (1.0 + xn**2 + yn**2) ** 2
        self.vignette = (cos4 if cam.vignetting else np.ones_like(cos4)).reshape(
            cam.height, cam.width).astype(np.float32)
        self.ray_xy = np.stack([xn, yn], 1).reshape(cam.height, cam.width, 2)
        if not dist.any():
            self.margin = 0
            self.maps = None
            self.K_canvas = self.K
            return
        lo = np.floor(und.min(0)) - 2
        hi = np.ceil(und.max(0) - [cam.width - 1, cam.height - 1]) + 2
        m = int(max(0, -lo.min(), hi.max()))
        self.margin = m
        self.K_canvas = self.K + np.array([[0, 0, m], [0, 0, m], [0, 0, 0]])
        mx = (und[:, 0] + m).reshape(cam.height, cam.width).astype(np.float32)
        my = (und[:, 1] + m).reshape(cam.height, cam.width).astype(np.float32)
        self.maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)

    @property
    def canvas_size(self) -> tuple[int, int]:
        return self.cam.width + 2 * self.margin, self.cam.height + 2 * self.margin

    def pixel_motion(self, Hs: list[np.ndarray]) -> float:
        """Largest displacement (px) of the image corners and centre between two homographies."""
        w, h = self.canvas_size
        g = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1], [w / 2, h / 2, 1]]).T
        a, b = Hs
        pa = np.linalg.inv(a) @ g
        pb = b @ pa
        pb = pb[:2] / pb[2]
        return float(np.max(np.linalg.norm(pb - g[:2], axis=0)))

    def render_radiance(self, R_wc: list[np.ndarray], c_w: list[np.ndarray],
                        footprint_m: float, overlays=None) -> np.ndarray:
        """Mean over sub-frames of the ground albedo seen through each pose (canvas size).

        ``overlays(img, H_ground, K_canvas, i)`` may composite 3-D objects into sub-frame i.
        """
        lv = self.tex.level_for(footprint_m)
        src = self.tex.levels[lv]
        A = self.tex.A(lv)
        acc = None
        for i, (R, c) in enumerate(zip(R_wc, c_w, strict=True)):
            H = homography_img_ground(self.K_canvas, R, c)
            img = cv2.warpPerspective(src, H @ A, self.canvas_size, flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REFLECT)
            if overlays is not None:
                overlays(img, H, self.K_canvas, i)
            acc = img if acc is None else acc + img
        return acc / len(R_wc)

    def distort(self, canvas: np.ndarray) -> np.ndarray:
        """Canvas (ideal pinhole, with margin) -> distorted output image."""
        if self.maps is None:
            return canvas
        return cv2.remap(canvas, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    # ---------------------------------------------------------------- sensor
    @property
    def exposure_cap_s(self) -> float:
        """Longest exposure (s): the sensor's, or 95 % of the frame period at high rates
        (a global-shutter sensor cannot expose longer than a frame; 7.9 ms at 120 Hz)."""
        return min(self.cam.exposure_max_s, 0.95 / self.cam.rate_hz)

    def exposure(self) -> tuple[float, float]:
        """``(T_exp s, analogue gain >= 1)`` the AE chose for the next frame."""
        cam = self.cam
        T = float(np.clip(self.ae_value, cam.exposure_min_s, self.exposure_cap_s))
        gain = float(np.clip(self.ae_value / T, 1.0, cam.gain_max))
        return T, gain

    def flicker_factor(self, t_mid_s: float, T_s: float) -> float:
        """Mean light level over ``[t - T/2, t + T/2]`` of ``1 + m cos(2 pi f t + phi)``."""
        if self.flicker_depth == 0.0:
            return 1.0
        w = 2 * np.pi * self.cam.flicker_hz
        return 1.0 + self.flicker_depth * np.cos(w * t_mid_s + self.flicker_phase) * np.sinc(
            self.cam.flicker_hz * T_s)

    def expose(self, radiance: np.ndarray, T_s: float, gain: float, light: float) -> np.ndarray:
        """Radiance (albedo x relative irradiance) -> uint8 frame; updates the AE."""
        cam = self.cam
        electrons = radiance * self.vignette * (self.light_eps * light * T_s)
        if cam.noise:
            electrons = self._shot_noise(electrons.astype(np.float32))
        electrons = np.minimum(electrons, cam.full_well_e)  # the well saturates
        if cam.noise:
            electrons += cam.read_noise_e * self.rng.standard_normal(electrons.shape,
                                                                     dtype=np.float32)
        dn = electrons * (self.dn_per_e * gain)
        img = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
        measured = max(float(img.mean()), 0.5)
        step = (cam.ae_target * 255.0 / measured) ** cam.ae_damping
        self.ae_value = float(np.clip(self.ae_value * step, cam.exposure_min_s,
                                      self.exposure_cap_s * cam.gain_max))
        return img

    def _shot_noise(self, mean_e: np.ndarray) -> np.ndarray:
        """Poisson photon counts. Above 50 e- the normal approximation (variance = mean,
        error in any moment < 1 %) replaces the slow exact sampler."""
        out = mean_e + np.sqrt(mean_e) * self.rng.standard_normal(mean_e.shape, dtype=np.float32)
        low = mean_e < 50.0
        if low.any():
            out[low] = self.rng.poisson(mean_e[low])
        return out

    def n_subframes(self, motion_px: float) -> int:
        """Sub-frames so that consecutive ones move less than ``subframe_px``."""
        if not self.cam.blur:
            return 1
        return max(1, int(np.ceil(motion_px / self.cam.subframe_px)) + 1)


def check_camera(cam: CameraParams) -> None:
    """DatasetError for a camera that cannot be rendered."""
    if cam.width < 16 or cam.height < 16 or cam.fx <= 0 or cam.fy <= 0 or cam.rate_hz <= 0:
        raise DatasetError("camera needs width, height >= 16 and positive fx, fy, rate_hz")
