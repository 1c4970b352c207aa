"""Flight motion: C3 reference trajectories and the attitude a multirotor needs.

Positions, velocities and accelerations are analytic (phase jets of a smooth-step ramp
into sinusoids), so the IMU derived from them integrates back to the poses. Attitude
follows the dynamics: the thrust axis (body z) is ``(a_W - g_W)`` normalised, yaw is held
or follows the heading, and a small smooth jitter (sums of sinusoids) is added to
position and attitude, as a real hover never is still. Body rates are the exact
derivative of that attitude (central difference of an analytic function; error about
2e-6 rad/s, measured against a 10x smaller step).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from bench.errors import DatasetError
from bench.frames import GRAVITY_WORLD_MPS2

KINDS = ("line1d", "line2d", "circle", "spiral", "aggressive")
_RATE_STEP_S = 5e-4  # central-difference half step for body rates


@dataclass(frozen=True)
class MotionParams:
    """A commanded flight (thesis section 3.3).

    Attributes:
        kind: ``line1d``, ``line2d``, ``circle``, ``spiral`` or ``aggressive``.
        speed_mps: commanded speed: peak speed of a back-and-forth, cruise speed of a
            circle or spiral, rms speed of an aggressive path (horizontal).
        duration_s: flight length, including the initial hover.
        altitude_m: mean height of the body above the ground plane z = 0.
        hover_s: hover before the ramp starts.
        ramp_s: smooth-step (C3, septic) ramp from hover to the commanded motion.
        amplitude_m: back-and-forth half-stroke (line1d along x; line2d x, y = half);
            largest excursion per horizontal axis of an aggressive path.
        radius_m: circle / spiral radius.
        spiral_dz_m: spiral altitude half-range (altitude_m +- spiral_dz_m).
        spiral_period_s: period of the spiral's up-and-down.
        yaw_rad: held yaw (line1d, line2d) or offset from the heading (circle, spiral).
        jitter_pos_m: rms per axis of the smooth position jitter.
        jitter_att_rad: rms per axis of the smooth attitude jitter.
        seed: seed of the jitter (and of an aggressive path's shape).
    """

    kind: str
    speed_mps: float
    duration_s: float
    altitude_m: float = 1.0
    hover_s: float = 1.0
    ramp_s: float = 2.0
    amplitude_m: float = 0.6
    radius_m: float = 0.5
    spiral_dz_m: float = 0.2
    spiral_period_s: float = 10.0
    yaw_rad: float = 0.0
    jitter_pos_m: float = 0.003
    jitter_att_rad: float = 0.005
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def _smoothstep7(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Septic smooth step on [0, 1]: ``(S_int, s, s')`` with S_int = integral of s from 0."""
    x = np.clip(x, 0.0, 1.0)
    s = x**4 * (35 - 84 * x + 70 * x**2 - 20 * x**3)
    ds = 140 * x**3 * (1 - x) ** 3
    S = x**5 * (7 - 14 * x + 10 * x**2 - 2.5 * x**3)
    return S, s, ds


def _sin_jet(amp: float, th, thd, thdd, phase: float = 0.0):
    """``amp sin(th + phase)`` and its first two time derivatives."""
    s, c = np.sin(th + phase), np.cos(th + phase)
    return amp * s, amp * c * thd, amp * (c * thdd - s * thd**2)


def attitude_from_accel(a_world_mps2: np.ndarray, yaw_rad: np.ndarray, *,
                        jitter_rpy_rad: np.ndarray | None = None) -> Rotation:
    """Multirotor attitude ``R_world_body``: body z along the thrust ``a_W - g_W``.

    Args:
        a_world_mps2: ``(N, 3)`` world acceleration.
        yaw_rad: ``(N,)`` yaw (ZYX convention, thesis eq. 3).
        jitter_rpy_rad: ``(N, 3)`` roll, pitch, yaw offsets added to the angles, or None.
    """
    f = np.asarray(a_world_mps2, dtype=float) - GRAVITY_WORLD_MPS2
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    # Thrust direction in the yaw-rotated frame: Rz(-yaw) f = Ry(pitch) Rx(roll) e_z.
    dx = cy * f[:, 0] + sy * f[:, 1]
    dy = -sy * f[:, 0] + cy * f[:, 1]
    pitch = np.arctan2(dx, f[:, 2])
    roll = np.arctan2(-dy, np.hypot(dx, f[:, 2]))
    jit = np.zeros((len(f), 3)) if jitter_rpy_rad is None else jitter_rpy_rad
    return Rotation.from_euler("ZYX", np.stack([yaw_rad + jit[:, 2], pitch + jit[:, 1],
                                                roll + jit[:, 0]], 1))


def body_rates(rotation_fn, t_s: np.ndarray) -> np.ndarray:
    """``(N, 3)`` body rates (rad/s, body frame) of an analytic attitude ``rotation_fn(t)``."""
    t = np.asarray(t_s, dtype=float)
    r0, r1 = rotation_fn(t - _RATE_STEP_S), rotation_fn(t + _RATE_STEP_S)
    return (r0.inv() * r1).as_rotvec() / (2 * _RATE_STEP_S)


class _AggressiveShape:
    """Shape of an ``aggressive`` path: incommensurate sinusoids in the phase theta.

    x and y are each two sinusoids (relative frequencies 1, 1.4-1.9 and 1.2-1.5,
    2.1-2.6), z one small one (+- 5 cm), the yaw a sinusoid of +- 0.6 rad: a
    non-repeating swept path with turns, reversals and changing heading, as in
    aggressive manual flight in a lab. Per axis the excursion is scaled to ``amp_m``
    and the base rate so that the rms horizontal speed is the commanded one (the peak
    is about 1.6x). With 0.6 m excursions, 1.0 m/s gives accelerations up to about
    4.5 m/s^2 (tilt up to 25 deg) and body rates up to 1.5-2.3 rad/s; 1.5 m/s gives up
    to about 10 m/s^2 (45 deg) and 4-5 rad/s (seeds 0-2, measured).
    """

    def __init__(self, seed: int, amp_m: float, speed_mps: float) -> None:
        rng = np.random.default_rng([seed, 0xA66])  # own stream: jitter draws unchanged
        self.freq = {0: np.array([1.0, rng.uniform(1.4, 1.9)]),
                     1: np.array([rng.uniform(1.2, 1.5), rng.uniform(2.1, 2.6)]),
                     2: np.array([rng.uniform(1.1, 1.5)]), "yaw": np.array([0.9])}
        self.phase = {k: rng.uniform(0, 2 * np.pi, len(f)) for k, f in self.freq.items()}
        self.weight = {0: np.array([1.0, 0.3]), 1: np.array([1.0, 0.25]), 2: np.array([1.0]),
                       "yaw": np.array([1.0])}
        th = np.linspace(0.0, 400.0, 200_001)  # long enough to bound any flight's span
        for axis in (0, 1):
            x = self._sum(axis, th, 1.0)
            self.weight[axis] = self.weight[axis] * amp_m / np.abs(x).max()
        self.weight[2] = self.weight[2] * 0.05
        self.weight["yaw"] = self.weight["yaw"] * 0.6
        dx = np.gradient(self._sum(0, th, 1.0), th)
        dy = np.gradient(self._sum(1, th, 1.0), th)
        self.omega = speed_mps / float(np.sqrt(np.mean(dx**2 + dy**2)))  # rad/s of theta

    def _sum(self, key, th: np.ndarray, _unused: float) -> np.ndarray:
        return (self.weight[key] * np.sin(np.outer(th, self.freq[key]) + self.phase[key])).sum(1)

    def jets(self, key, th: np.ndarray, thd: np.ndarray, thdd: np.ndarray):
        """``(x, x', x'')`` of one axis (or the yaw) from the phase jet."""
        out = [np.zeros_like(th) for _ in range(3)]
        for w, f, ph in zip(self.weight[key], self.freq[key], self.phase[key], strict=True):
            for i, v in enumerate(_sin_jet(w, f * th, f * thd, f * thdd, ph)):
                out[i] = out[i] + v
        return out


class Motion:
    """Evaluates a :class:`MotionParams` flight at arbitrary times (seconds from start)."""

    def __init__(self, params: MotionParams) -> None:
        if params.kind not in KINDS:
            raise DatasetError(f"unknown trajectory '{params.kind}' (known: {', '.join(KINDS)})")
        if params.speed_mps < 0 or params.duration_s <= 0 or params.altitude_m <= 0:
            raise DatasetError("trajectory needs speed >= 0, duration > 0, altitude > 0")
        self.params = params
        rng = np.random.default_rng(params.seed)
        # Jitter: three sinusoids per axis, amplitudes scaled to the requested rms.
        self._jp = self._jitter_terms(rng, params.jitter_pos_m, (0.15, 1.2))
        self._ja = self._jitter_terms(rng, params.jitter_att_rad, (0.4, 3.0))
        self._aggr = (_AggressiveShape(params.seed, params.amplitude_m, params.speed_mps)
                      if params.kind == "aggressive" else None)

    @property
    def kind(self) -> str:
        return self.params.kind

    @property
    def speed_mps(self) -> float:
        return self.params.speed_mps

    @property
    def duration_s(self) -> float:
        return self.params.duration_s

    @staticmethod
    def _jitter_terms(rng: np.random.Generator, rms: float, band_hz: tuple[float, float]):
        freq = rng.uniform(*band_hz, size=(3, 3))
        phase = rng.uniform(0, 2 * np.pi, size=(3, 3))
        amp = np.full((3, 3), rms * np.sqrt(2.0 / 3.0))  # 3 sines of amp a: rms a*sqrt(3/2)
        return 2 * np.pi * freq, phase, amp

    def _phase(self, t: np.ndarray, omega: float):
        """Phase jet ``(th, th', th'')`` of a motion ramped in from hover."""
        p = self.params
        x = (t - p.hover_s) / p.ramp_s
        S, s, ds = _smoothstep7(x)
        E = p.ramp_s * S + np.maximum(t - p.hover_s - p.ramp_s, 0.0)
        return omega * E, omega * s, omega * ds / p.ramp_s

    def kinematics(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(p, v, a)``, each ``(N, 3)``: world-frame position m, velocity m/s, accel m/s^2."""
        p = self.params
        t = np.asarray(t_s, dtype=float)
        z = np.zeros_like(t)
        pos = [z.copy(), z.copy(), z + p.altitude_m]
        vel = [z.copy(), z.copy(), z.copy()]
        acc = [z.copy(), z.copy(), z.copy()]

        def add(axis: int, jet) -> None:
            pos[axis] = pos[axis] + jet[0]
            vel[axis] = vel[axis] + jet[1]
            acc[axis] = acc[axis] + jet[2]

        if p.kind == "line1d":
            add(0, _sin_jet(p.amplitude_m, *self._phase(t, p.speed_mps / p.amplitude_m)))
        elif p.kind == "line2d":
            # 1:2 Lissajous: reverses once along x and twice along y per period; the peak
            # speed (at the centre) is the commanded one.
            ax, ay = p.amplitude_m, p.amplitude_m / 2
            th = self._phase(t, p.speed_mps / np.hypot(ax, 2 * ay))
            add(0, _sin_jet(ax, *th))
            add(1, _sin_jet(ay, 2 * th[0], 2 * th[1], 2 * th[2]))
        elif p.kind == "aggressive":
            th = self._phase(t, self._aggr.omega)
            for axis in range(3):
                add(axis, self._aggr.jets(axis, *th))
        else:
            th = self._phase(t, p.speed_mps / p.radius_m)
            add(0, _sin_jet(p.radius_m, *th, phase=np.pi / 2))
            add(1, _sin_jet(p.radius_m, *th))
            if p.kind == "spiral":
                add(2, _sin_jet(p.spiral_dz_m, *self._phase(t, 2 * np.pi / p.spiral_period_s)))
        w, ph, amp = self._jp
        for axis in range(3):
            for k in range(3):
                add(axis, _sin_jet(amp[axis, k], w[axis, k] * t, w[axis, k], 0.0, ph[axis, k]))
        return np.stack(pos, 1), np.stack(vel, 1), np.stack(acc, 1)

    def yaw(self, t_s: np.ndarray) -> np.ndarray:
        """Commanded yaw (rad): held, or the heading of a circle / spiral plus offset."""
        p = self.params
        t = np.asarray(t_s, dtype=float)
        if p.kind in ("circle", "spiral"):
            th = self._phase(t, p.speed_mps / p.radius_m)[0]
            return th + np.pi / 2 + p.yaw_rad  # body x along the velocity (counter-clockwise)
        if p.kind == "aggressive":
            return p.yaw_rad + self._aggr.jets("yaw", *self._phase(t, self._aggr.omega))[0]
        return np.full_like(t, p.yaw_rad)

    def rotation(self, t_s: np.ndarray) -> Rotation:
        """``R_world_body`` at ``t_s`` (N,): thrust along (a - g), commanded yaw, jitter."""
        t = np.asarray(t_s, dtype=float)
        w, ph, amp = self._ja
        jit = np.stack([(amp[i] * np.sin(np.outer(t, w[i]) + ph[i])).sum(1) for i in range(3)], 1)
        return attitude_from_accel(self.kinematics(t)[2], self.yaw(t), jitter_rpy_rad=jit)

    def body_rates(self, t_s: np.ndarray) -> np.ndarray:
        """``(N, 3)`` body angular rate (rad/s), body frame: d/dt of :meth:`rotation`."""
        return body_rates(self.rotation, t_s)
