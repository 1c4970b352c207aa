"""IMU, range finder and motion capture from the exact motion (physics.md).

* IMU: gyro = body rates, accel = specific force ``R_B_W (a_W - g_W)``; white noise
  ``sigma_c / sqrt(dt)`` and a bias random walk ``b += sigma_bc sqrt(dt) n`` with the
  ADIS16448 densities of EuRoC's imu.yaml (:class:`bench.calib.ImuSpec`).
* Range: distance along the sensor axis (body -z) to the ground ``h / cos(tilt)`` (or to
  the top of a box it points at), Gaussian noise, no reading outside ``[min, max]``.
* Mocap: true pose plus sub-millimetre noise, in the y-up mocap frame, with the exact
  velocity.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from bench.calib import ImuSpec, MocapSpec, RangeSpec
from bench.frames import GRAVITY_WORLD_MPS2, matrix_to_quat_wxyz


def imu_samples(t_s: np.ndarray, rotation: Rotation, a_world_mps2: np.ndarray,
                rates_body_radps: np.ndarray, spec: ImuSpec, rng: np.random.Generator, *,
                noise: bool = True, bias_init_sigma: tuple[float, float] = (0.0, 0.0)
                ) -> tuple[np.ndarray, dict]:
    """``(N, 6)`` gyro (rad/s) and accel (m/s^2) in the body frame, and the true biases.

    Args:
        t_s: ``(N,)`` uniformly spaced sample times.
        rotation: ``R_world_body`` at those times.
        a_world_mps2: ``(N, 3)`` world acceleration.
        rates_body_radps: ``(N, 3)`` exact body rates.
        bias_init_sigma: 1-sigma turn-on bias of gyro (rad/s) and accel (m/s^2).
    """
    f_body = rotation.inv().apply(a_world_mps2 - GRAVITY_WORLD_MPS2)
    out = np.hstack([rates_body_radps, f_body])
    biases = {"gyro_bias_init_radps": [0.0] * 3, "accel_bias_init_mps2": [0.0] * 3}
    if not noise:
        return out, biases
    n = len(t_s)
    dt = float(np.median(np.diff(t_s)))
    bg0 = rng.normal(0.0, bias_init_sigma[0], 3)
    ba0 = rng.normal(0.0, bias_init_sigma[1], 3)
    walk_g = np.cumsum(rng.normal(0.0, spec.gyro_random_walk * np.sqrt(dt), (n, 3)), 0)
    walk_a = np.cumsum(rng.normal(0.0, spec.accel_random_walk * np.sqrt(dt), (n, 3)), 0)
    white_g = rng.normal(0.0, spec.gyro_noise_density / np.sqrt(dt), (n, 3))
    white_a = rng.normal(0.0, spec.accel_noise_density / np.sqrt(dt), (n, 3))
    out[:, :3] += bg0 + walk_g + white_g
    out[:, 3:] += ba0 + walk_a + white_a
    biases = {"gyro_bias_init_radps": bg0.tolist(), "accel_bias_init_mps2": ba0.tolist()}
    return out, biases


def range_samples(p_world_m: np.ndarray, rotation: Rotation, spec: RangeSpec,
                  rng: np.random.Generator, *, noise: bool = True,
                  height_fn: Callable[[np.ndarray], np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Range along the sensor axis: ``(valid mask (N,), range_m (N,))``.

    ``height_fn(xy (N, 2)) -> (N,)`` gives the floor height (3-D objects); default 0.
    The ray hits the floor at the point it points at (tilt moves it off the nadir).
    """
    axis_w = rotation.apply(np.asarray(spec.axis_body, dtype=float))
    down = -axis_w[:, 2]  # cos(tilt) for a body-down sensor
    ok = down > 1e-3
    r = np.where(ok, p_world_m[:, 2] / np.where(ok, down, 1.0), np.inf)
    if height_fn is not None:
        # Two fixed-point steps: the hit point depends on the height it hits.
        for _ in range(2):
            hit = p_world_m[:, :2] + axis_w[:, :2] * np.where(ok, r, 0.0)[:, None]
            r = np.where(ok, (p_world_m[:, 2] - height_fn(hit)) / np.where(ok, down, 1.0), np.inf)
    if noise:
        r = r + rng.normal(0.0, spec.sigma_m, r.shape)
    valid = ok & (r >= spec.min_m) & (r <= spec.max_m)
    return valid, r


def mocap_samples(p_world_m: np.ndarray, rotation: Rotation, v_world_mps: np.ndarray,
                  spec: MocapSpec, rng: np.random.Generator, *, noise: bool = True
                  ) -> np.ndarray:
    """``(N, 10)`` rows ``p (3), q_wxyz (4), v (3)`` of the body in the mocap frame M.

    Pose noise: isotropic Gaussian position (``sigma_pos_m``) and a small random rotation
    (``sigma_rot_rad`` per axis); the velocity is exact (stored as ground truth).
    """
    R_wm = np.asarray(spec.R_world_mocap)
    t_wm = np.asarray(spec.t_world_mocap_m)
    p = p_world_m
    rot = rotation
    if noise:
        p = p + rng.normal(0.0, spec.sigma_pos_m, p.shape)
        rot = rot * Rotation.from_rotvec(rng.normal(0.0, spec.sigma_rot_rad, p.shape))
    p_m = (p - t_wm) @ R_wm  # R_wm^T (p - t)
    q_m = matrix_to_quat_wxyz(R_wm.T[None] @ rot.as_matrix())
    v_m = v_world_mps @ R_wm
    return np.hstack([p_m, q_m, v_m])
