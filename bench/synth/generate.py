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

PHENOMENA = ("shadow", "specular", "lowtexture", "repetitive", "objects", "flicker",
             "clutter", "person_shadow", "moving_object", "autoexposure")
#: AE hunting (``autoexposure``): mean jumps per second and their size (stops, +-).
AE_JUMP_RATE_HZ = 0.6
AE_JUMP_STOPS = (0.5, 1.0)
_TRUTH_RATE_HZ = 1000.0  # dense noise-free camera poses in truth.npz (for map_t)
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
        imu: the IMU spec of the ``datasheet`` profile (white noise and bias walk).
        imu_profile: ``"datasheet"`` (``imu``'s noise only) or ``"in_flight"`` (the fitted
            flying IMU of :mod:`bench.synth.imu_model`, whose stated spec replaces ``imu``
            in calib.json).
        imu_time_offset_s: IMU clock lag behind the camera (None: the profile's; the
            datasheet profile has none).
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
    imu_profile: str = "datasheet"
    imu_time_offset_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["imu_profile"] == "datasheet":  # logs from before the profiles keep their keys
            d.pop("imu_profile")
        if d["imu_time_offset_s"] is None:
            d.pop("imu_time_offset_s")
        for key, dflt in (("p1", 0.0), ("p2", 0.0), ("k3", 0.0), ("R_body_camera", None)):
            if d["camera"].get(key) == dflt:
                d["camera"].pop(key)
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
    from bench.synth.imu_model import PROFILES

    if spec.imu_profile not in PROFILES:
        raise DatasetError(f"imu_profile must be one of {', '.join(PROFILES)}, "
                           f"got '{spec.imu_profile}'")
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


def ae_jump_schedule(seed: int, duration_s: float) -> list[tuple[float, float]]:
    """``[(t_s, factor)]``: when the hunting AE jumps and by what exposure x gain factor.

    Jump times are a Poisson process (:data:`AE_JUMP_RATE_HZ`); each jump is
    ``2^(+-U(AE_JUMP_STOPS))``, i.e. 0.5-1 stop brighter or darker. The same seed gives
    the same jumps at every camera rate (times are in seconds, not frames).
    """
    rng = np.random.default_rng([seed, 0xAE])
    out, t = [], 0.0
    while True:
        t += float(rng.exponential(1.0 / AE_JUMP_RATE_HZ))
        if t >= duration_s:
            return out
        stops = float(rng.uniform(*AE_JUMP_STOPS)) * (1 if rng.uniform() < 0.5 else -1)
        out.append((t, 2.0**stops))


def flight_truth(spec: FlightSpec, motion, scene, t_frames_ns: np.ndarray,
                 exposures: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Noise-free geometry of a flight, the content of ``truth.npz`` (bench.exactflow).

    Keys (world frame W, z up; camera frame per docs/conventions.md):
        ``frame_t_ns (F,)``; ``R_world_camera (F, 3, 3)`` and ``c_world_m (F, 3)``: camera
        pose at each frame's exposure mid-point; ``dense_t_ns (M,)``,
        ``dense_q_world_camera_xyzw (M, 4)``, ``dense_c_world_m (M, 3)``: the same at
        1 kHz over the flight; ``K (3, 3)``, ``distortion (5,)`` (k1 k2 p1 p2 k3, OpenCV
        model on normalised coordinates), ``image_size (2,)`` (width, height);
        ``boxes (B, 6)``: static boxes ``x y a b h yaw`` (centre m, half sizes m, height
        m, yaw rad) on the floor plane z = 0; ``moving_box_at_frames (F, 6)`` or
        ``(0, 6)``: the moving object, for reference only; ``exposure_s (F,)``,
        ``gain (F,)`` when given.
    """
    from scipy.spatial.transform import Rotation

    cam = spec.camera
    calib = cam.calib()
    R_bc = calib.R_body_camera

    def pose(t_s: np.ndarray):
        return motion.rotation(t_s).as_matrix() @ R_bc, motion.kinematics(t_s)[0]

    t_f = (np.asarray(t_frames_ns) - T0_NS) * 1e-9
    R_f, c_f = pose(t_f)
    t_d = np.arange(0.0, float(motion.duration_s), 1.0 / _TRUTH_RATE_HZ)
    R_d, c_d = pose(t_d)
    boxes = np.array([[b.x, b.y, b.a, b.b, b.h, b.yaw] for b in scene.static_boxes()],
                     dtype=np.float64).reshape(-1, 6)
    moving = np.zeros((0, 6))
    if scene.mover is not None:
        bs = [scene.mover.box_at(float(t)) for t in t_f]
        moving = np.array([[b.x, b.y, b.a, b.b, b.h, b.yaw] for b in bs])
    out = {"format": np.array("ofbench-truth 1"), "frame_t_ns": np.asarray(t_frames_ns,
                                                                           np.int64),
           "R_world_camera": R_f, "c_world_m": c_f, "dense_t_ns": _ns(T0_NS, t_d),
           "dense_q_world_camera_xyzw": Rotation.from_matrix(R_d).as_quat(),
           "dense_c_world_m": c_d, "K": calib.K, "distortion": np.array(calib.distortion,
                                                                        np.float64),
           "image_size": np.array([cam.width, cam.height], np.int64), "boxes": boxes,
           "moving_box_at_frames": moving}
    if exposures is not None:
        out["exposure_s"] = exposures[:, 0]
        out["gain"] = exposures[:, 1]
    return out


def _scene(spec: FlightSpec, motion, rng_ph: np.random.Generator):
    """The flight's :class:`~bench.synth.phenomena.Scene` (floor extent from the whole
    flight) and the coarse path ``(N, 3)`` it was placed along."""
    from bench.synth import phenomena as ph

    cam = spec.camera
    duration = float(motion.duration_s)
    t_coarse = np.linspace(0.0, duration, int(duration * 50) + 2)
    p_coarse = motion.kinematics(t_coarse)[0]
    if p_coarse[:, 2].min() <= 0.05:
        raise DatasetError(f"{spec.name}: the flight goes below 5 cm altitude")
    half_fov = np.hypot(cam.width / 2 / cam.fx, cam.height / 2 / cam.fy) * 1.3
    reach = np.abs(p_coarse[:, :2]).max() + p_coarse[:, 2].max() * half_fov + 0.1
    scene = ph.Scene(spec, reach_m=float(reach), rng=rng_ph, path_xy=p_coarse[:, :2])
    scene.bind_motion(motion)
    return scene, p_coarse


def spec_from_meta(meta: dict[str, Any]) -> FlightSpec:
    """The :class:`FlightSpec` a generated log's ``meta.json`` records (its key checked).

    Raises:
        DatasetError: not a generated log, or its key does not match this generator
            (generated by another version: regenerate it instead).
    """
    from bench.calib import ImuSpec, RangeSpec
    from bench.synth.render import CameraParams

    prov = meta.get("provenance", {})
    d = dict(prov.get("parameters") or {})
    if prov.get("generator") != "bench.synth" or not d:
        raise DatasetError(f"{meta.get('name')}: not a log generated by bench.synth")
    motion_d = dict(d.pop("motion"))
    kind = motion_d.pop("type")
    if kind == "ReplayParams":
        from bench.synth.replay import ReplayParams

        for key in ("file_sha256", "imu_sha256", "fit"):
            motion_d.pop(key, None)
        motion = ReplayParams(**motion_d)
    else:
        motion = MotionParams(**motion_d)
    rng_d = dict(d.pop("range"))
    rng_d["axis_body"] = tuple(rng_d["axis_body"])
    spec = FlightSpec(motion=motion, camera=CameraParams(**d.pop("camera")),
                      imu=ImuSpec(**d.pop("imu")), range=RangeSpec(**rng_d),
                      phenomena=tuple(d.pop("phenomena")),
                      imu_bias_init_sigma=tuple(d.pop("imu_bias_init_sigma")), **d)
    if spec.key() != prov.get("key"):
        raise DatasetError(f"{meta.get('name')}: its cache key does not match this generator "
                           "(regenerate the log instead)")
    return spec


def backfill_truth(path: str | Path) -> bool:
    """Write ``truth.npz`` into a generated log folder that predates it, without
    rendering (poses and boxes follow from the recorded parameters). Returns False when
    the log already has one. Exposure and gain are not recovered (they need the render).
    """
    from bench.logio import TRUTH_FILE, open_log, write_truth

    path = Path(path)
    if (path / TRUTH_FILE).is_file():
        return False
    log = open_log(path)
    spec = spec_from_meta(log.meta)
    rng_ph = np.random.default_rng(np.random.SeedSequence(spec.seed).spawn(5)[4])
    motion = _make_motion(spec)
    scene, _ = _scene(spec, motion, rng_ph)
    write_truth(path / TRUTH_FILE, flight_truth(spec, motion, scene, log.frame_t_ns))
    return True


def _imu(spec: FlightSpec, motion, duration: float, rng: np.random.Generator):
    """``(t_s, values (N, 6), biases, stated ImuSpec, meta)`` of the flight's IMU: the
    replay's recorded samples, the in-flight model, or the datasheet noise."""
    recorded = getattr(motion, "recorded_imu", lambda: None)()
    profile = None
    if spec.imu_profile != "datasheet":
        from bench.synth.imu_model import load_profile

        profile = load_profile(spec.imu_profile)
    stated = profile.stated if profile is not None else spec.imu
    meta: dict[str, Any] = {"profile": spec.imu_profile}
    if recorded is not None:
        t, vals = recorded
        rate = float(np.round(1.0 / np.median(np.diff(t)), 3))
        meta.update({"source": "recorded", "file": Path(motion.params.imu).name,
                     "R_body_imu": np.asarray(motion.R_body_imu).round(9).tolist()})
        if motion.gyro_rest_bias is not None:  # in the IMU's frame
            meta["gyro_rest_bias_imu_radps"] = motion.gyro_rest_bias.round(7).tolist()
        return t, vals, {}, replace(stated, rate_hz=rate), meta
    if profile is None or not spec.sensor_noise:
        t = np.arange(0.0, duration, 1.0 / stated.rate_hz)
        tt = t - (spec.imu_time_offset_s or 0.0)
        a = motion.kinematics(tt)[2]
        vals, biases = imu_samples(t, motion.rotation(tt), a, motion.body_rates(tt), stated,
                                   rng, noise=spec.sensor_noise,
                                   bias_init_sigma=spec.imu_bias_init_sigma)
        if spec.imu_time_offset_s:
            meta["time_offset_s"] = spec.imu_time_offset_s
        return t, vals, biases, stated, meta if len(meta) > 1 else {}
    from bench.synth.imu_model import in_flight_imu

    t, vals, truth = in_flight_imu(duration, motion, profile, rng,
                                   bias_init_sigma=spec.imu_bias_init_sigma,
                                   time_offset_s=spec.imu_time_offset_s)
    biases = {k: truth.pop(k) for k in ("gyro_bias_init_radps", "accel_bias_init_mps2")}
    meta.update(truth)
    meta["fitted_in_flight_sigma"] = profile.fit.get("synthetic_spread", {})
    return t, vals, biases, stated, meta


def generate_log(spec: FlightSpec, path: str | Path, *,
                 progress: Callable[[int, int], None] | None = None,
                 frame_times_s: np.ndarray | None = None) -> Path:
    """Render and write one log; returns its folder.

    ``progress(done, total)`` is called after every frame. ``frame_times_s``: the frames'
    times (s from the flight's start, increasing) instead of the uniform clock at the
    camera's rate (a twin of a real log, bench.synth.twin, keeps the real frame times).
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
    if frame_times_s is not None:
        ft = np.asarray(frame_times_s, np.float64)
        if (ft.ndim != 1 or len(ft) < 2 or (np.diff(ft) <= 0).any() or ft[0] < 0
                or ft[-1] > duration):
            raise DatasetError(f"{spec.name}: frame times must increase inside the flight "
                               f"(0-{duration:.3f} s)")
        t_frames_ns = T0_NS + np.round(ft * 1e9).astype(np.int64)
        n_frames = len(t_frames_ns)

    scene, p_coarse = _scene(spec, motion, rng_ph)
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

    imu_t, imu, biases, imu_spec, imu_meta = _imu(spec, motion, duration, rng_imu)
    calib = LogCalib(camera=cam.calib(), imu=imu_spec, range=spec.range,
                     mocap=MocapSpec(rate_hz=spec.mocap_rate_hz))
    meta = {
        "name": spec.name,
        "platform": "QDrone2 (synthetic)",
        "trajectory": motion.kind,
        "speed_mps": float(motion.speed_mps),
        "lighting": spec.lighting,
        "scene": spec.scene,
        "split": split_of(spec.scene),
        "rates_hz": {"camera": cam.rate_hz, "imu": imu_spec.rate_hz,
                     "range": spec.range.rate_hz, "mocap": spec.mocap_rate_hz},
        "resolution": [cam.width, cam.height],
        "phenomena": list(spec.phenomena),
        "duration_s": duration,
        "altitude_for_eq16": "range_m is along the sensor axis; altitude = range * cos(tilt)",
    }
    exposures = []
    ae_jumps = ae_jump_schedule(spec.seed, duration) if "autoexposure" in spec.phenomena else []
    path = Path(path)
    with LogWriter(path, calib=calib, meta=meta) as writer:
        for k, t_ns in enumerate(t_frames_ns.tolist()):
            t_mid = (t_ns - T0_NS) * 1e-9
            while ae_jumps and ae_jumps[0][0] <= t_mid:  # the AE loop's register jumps
                renderer.ae_value *= ae_jumps.pop(0)[1]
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
        if imu_meta:
            writer.meta["imu_model"] = imu_meta
        return writer.close(imu=(_ns(T0_NS, imu_t), imu),
                            range_=(_ns(T0_NS, rng_t[valid]), r[valid]),
                            groundtruth=(_ns(T0_NS, mc_t), gt),
                            truth=flight_truth(spec, motion, scene, t_frames_ns, ex))
