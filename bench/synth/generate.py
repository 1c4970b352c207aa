"""One synthetic QDrone2 flight -> one v1 log folder (bench.logio.LogWriter)."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.calib import ImuSpec, LogCalib, MocapSpec, RangeSpec
from bench.errors import DatasetError
from bench.logio import LogWriter
from bench.synth import GENERATOR_VERSION
from bench.synth.motion import Motion, MotionParams
from bench.synth.render import LIGHT_EPS, CameraParams, MipTexture, Renderer, check_camera
from bench.synth.scenes import TEXEL_M, split_of
from bench.synth.sensors import imu_samples, mocap_samples, range_samples

log = logging.getLogger(__name__)

PHENOMENA = ("shadow", "specular", "lowtexture", "repetitive", "objects", "flicker")
T0_NS = 1_700_000_000_000_000_000  # epoch-like start: exercises int64 timestamps
_FRAME_START_S = 0.1  # first frame; sensors start at 0 s


@dataclass(frozen=True)
class FlightSpec:
    """Everything that determines one generated log (its hash is the cache key).

    Attributes:
        name: log folder name.
        motion: the commanded flight, or a replay (``bench.synth.replay.ReplayParams``).
        scene: ground texture (``bench.synth.scenes``).
        lighting: ``"normal"`` or ``"low"``.
        phenomena: switched-on subset of :data:`PHENOMENA`.
        camera: camera and sensor model.
        seed: seed of every random draw (noise, jitter, phenomena placement).
        sensor_noise: IMU, range and mocap noise on (camera noise is ``camera.noise``).
        flicker_depth: relative light modulation at 100 Hz when ``flicker`` is on.
        imu_bias_init_sigma: turn-on bias 1-sigma (gyro rad/s, accel m/s^2).
    """

    name: str
    motion: Any
    scene: str = "gravel"
    lighting: str = "normal"
    phenomena: tuple[str, ...] = ()
    camera: CameraParams = field(default_factory=CameraParams)
    seed: int = 0
    sensor_noise: bool = True
    flicker_depth: float = 0.15
    imu_bias_init_sigma: tuple[float, float] = (2e-3, 2e-2)
    imu: ImuSpec = field(default_factory=ImuSpec)
    range: RangeSpec = field(default_factory=RangeSpec)
    mocap_rate_hz: float = 120.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["motion"] = {"type": type(self.motion).__name__, **self.motion.to_dict()}
        d["phenomena"] = list(self.phenomena)
        d["imu_bias_init_sigma"] = list(self.imu_bias_init_sigma)
        d["range"]["axis_body"] = list(self.range.axis_body)
        return d

    def key(self) -> str:
        """Cache key: hash of the generator version and every parameter."""
        blob = json.dumps({"generator": GENERATOR_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def with_(self, **changes: Any) -> FlightSpec:
        return replace(self, **changes)


def _check(spec: FlightSpec) -> None:
    split_of(spec.scene)
    if spec.lighting not in LIGHT_EPS:
        raise DatasetError(f"lighting must be one of {', '.join(LIGHT_EPS)}, "
                           f"got '{spec.lighting}'")
    bad = set(spec.phenomena) - set(PHENOMENA)
    if bad:
        raise DatasetError(f"unknown phenomena {sorted(bad)} (known: {', '.join(PHENOMENA)})")
    check_camera(spec.camera)


def _make_motion(spec: FlightSpec):
    if isinstance(spec.motion, MotionParams):
        return Motion(spec.motion)
    from bench.synth.replay import ReplayMotion

    return ReplayMotion(spec.motion)


def _ns(t0_ns: int, t_s: np.ndarray) -> np.ndarray:
    return t0_ns + np.rint(np.asarray(t_s) * 1e9).astype(np.int64)


def generate_log(spec: FlightSpec, path: str | Path, *,
                 progress: Callable[[int, int], None] | None = None) -> Path:
    """Render and write one log; returns its folder.

    ``progress(done, total)`` is called after every frame.
    """
    _check(spec)
    from bench.synth import phenomena as ph

    # Independent streams per sensor (SeedSequence children: NumPy >= 1.17).
    rng_cam, rng_imu, rng_rng, rng_mc, rng_ph = (
        np.random.default_rng(child) for child in np.random.SeedSequence(spec.seed).spawn(5))
    motion = _make_motion(spec)
    cam = spec.camera
    duration = float(motion.duration_s)
    period_ns = int(round(1e9 / cam.rate_hz))
    n_frames = int((duration - 2 * _FRAME_START_S) * 1e9 // period_ns) + 1
    if n_frames < 2:
        raise DatasetError(f"{spec.name}: flight too short for two frames")
    t_frames_ns = T0_NS + int(_FRAME_START_S * 1e9) + period_ns * np.arange(n_frames)

    # Floor extent and mip levels from the whole flight.
    t_coarse = np.linspace(0.0, duration, int(duration * 50) + 2)
    p_coarse = motion.kinematics(t_coarse)[0]
    if p_coarse[:, 2].min() <= 0.05:
        raise DatasetError(f"{spec.name}: the flight goes below 5 cm altitude")
    half_fov = np.hypot(cam.width / 2 / cam.fx, cam.height / 2 / cam.fy) * 1.3
    reach = np.abs(p_coarse[:, :2]).max() + p_coarse[:, 2].max() * half_fov + 0.1
    scene = ph.Scene(spec, reach_m=float(reach), rng=rng_ph, path_xy=p_coarse[:, :2])
    scene.bind_motion(motion)
    finest = p_coarse[:, 2].min() * 0.95 / cam.fx
    keep_from = int(np.clip(np.round(np.log2(finest / TEXEL_M)), 0, 3))
    texture = MipTexture(scene.albedo, TEXEL_M, n_levels=4, keep_from=keep_from)
    renderer = Renderer(cam, texture, light_eps=LIGHT_EPS[spec.lighting],
                        flicker_depth=spec.flicker_depth if "flicker" in spec.phenomena else 0.0,
                        flicker_phase_rad=float(rng_ph.uniform(0, 2 * np.pi)), rng=rng_cam)
    R_bc = cam.calib().R_body_camera

    def cam_pose(t_s: np.ndarray):
        p = motion.kinematics(t_s)[0]
        R_wb = motion.rotation(t_s).as_matrix()
        return R_wb @ R_bc, p

    calib = LogCalib(camera=cam.calib(), imu=spec.imu, range=spec.range,
                     mocap=MocapSpec(rate_hz=spec.mocap_rate_hz))
    meta = {
        "name": spec.name,
        "platform": "QDrone2 (synthetic)",
        "trajectory": motion.kind,
        "speed_mps": float(motion.speed_mps),
        "lighting": spec.lighting,
        "scene": spec.scene,
        "split": split_of(spec.scene),
        "rates_hz": {"camera": cam.rate_hz, "imu": spec.imu.rate_hz,
                     "range": spec.range.rate_hz, "mocap": spec.mocap_rate_hz},
        "resolution": [cam.width, cam.height],
        "phenomena": list(spec.phenomena),
        "duration_s": duration,
        "altitude_for_eq16": "range_m is along the sensor axis; altitude = range * cos(tilt)",
    }
    exposures = []
    path = Path(path)
    with LogWriter(path, calib=calib, meta=meta) as writer:
        for k, t_ns in enumerate(t_frames_ns.tolist()):
            t_mid = (t_ns - T0_NS) * 1e-9
            T, gain = renderer.exposure()
            R_ends, c_ends = cam_pose(np.array([t_mid - T / 2, t_mid + T / 2]))
            Hs = [ph.H_of(renderer, R_ends[i], c_ends[i]) for i in range(2)]
            n_sub = renderer.n_subframes(renderer.pixel_motion(Hs)) if T > 0 else 1
            t_sub = t_mid + T * ((np.arange(n_sub) + 0.5) / n_sub - 0.5) if n_sub > 1 \
                else np.array([t_mid])
            R_sub, c_sub = cam_pose(t_sub)
            R_mid, c_mid = cam_pose(np.array([t_mid]))
            depth = c_mid[0, 2] / max(-R_mid[0][2, 2], 1e-3)
            radiance = renderer.render_radiance(list(R_sub), list(c_sub), depth / cam.fx,
                                                overlays=scene.overlay_fn(t_sub, cam_pose))
            radiance = scene.lighting(renderer, radiance, R_mid[0], c_mid[0], t_mid)
            img = renderer.expose(renderer.distort(radiance), T, gain,
                                  renderer.flicker_factor(t_mid, T))
            writer.add_frame(t_ns, img)
            exposures.append((T, gain, n_sub))
            if progress is not None:
                progress(k + 1, n_frames)
        imu_t = np.arange(0.0, duration, 1.0 / spec.imu.rate_hz)
        p, v, a = motion.kinematics(imu_t)
        rot = motion.rotation(imu_t)
        imu, biases = imu_samples(imu_t, rot, a, motion.body_rates(imu_t), spec.imu, rng_imu,
                                  noise=spec.sensor_noise,
                                  bias_init_sigma=spec.imu_bias_init_sigma)
        rng_t = np.arange(0.0, duration, 1.0 / spec.range.rate_hz)
        valid, r = range_samples(motion.kinematics(rng_t)[0], motion.rotation(rng_t),
                                 spec.range, rng_rng, noise=spec.sensor_noise,
                                 height_fn=scene.height_fn)
        mc_t = np.arange(0.0, duration, 1.0 / spec.mocap_rate_hz)
        pm, vm, _ = motion.kinematics(mc_t)
        gt = mocap_samples(pm, motion.rotation(mc_t), vm, calib.mocap, rng_mc,
                           noise=spec.sensor_noise)
        ex = np.array(exposures)
        writer.meta["camera_exposure"] = {
            "exposure_ms_median": float(np.median(ex[:, 0]) * 1e3),
            "gain_median": float(np.median(ex[:, 1])),
            "subframes_median": float(np.median(ex[:, 2])),
            "n_frames": n_frames,
        }
        writer.meta["provenance"] = {"generator": "bench.synth", "generator_version":
                                     GENERATOR_VERSION, "seed": spec.seed, "key": spec.key(),
                                     "parameters": spec.to_dict(), "imu_biases": biases}
        return writer.close(imu=(_ns(T0_NS, imu_t), imu),
                            range_=(_ns(T0_NS, rng_t[valid]), r[valid]),
                            groundtruth=(_ns(T0_NS, mc_t), gt))
