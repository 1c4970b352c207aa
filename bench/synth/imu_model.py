"""IMU profiles: ``datasheet`` (white noise and bias walk only) and ``in_flight`` (a flying
IMU: rotor vibration aliased into the samples, bias instability, scale factor,
misalignment, time offset), fitted by ``scripts/fit_imu.py`` (docs/synthetic.md).

The ``in_flight`` model, per log:

* Rotor speed follows the commanded thrust: rotor ``i`` turns at
  ``f_i(t) = f_hover (1 + d_i) sqrt(|f(t)| / g) (1 + w_i(t))`` with ``|f|`` the norm of
  the trajectory's specific force (thrust per mass, ``T ~ omega^2``), ``d_i`` a per-rotor
  offset (``N(0, rotor_spread)``: rotors of one craft differ, and yaw control splits
  them) and ``w_i`` a slow Ornstein-Uhlenbeck wander (``rotor_wander``, 0.5 s).
* Each rotor shakes the IMU at ``k f_i`` for the harmonics ``k = 1..K``, per axis with the
  profile's amplitude (rms over the rotors) times ``(f_i / f_hover)^2`` (unbalance force
  ``~ omega^2``) and a random phase per rotor, harmonic and axis; plus a broadband
  per-axis white part (frame and motor noise).
* That physical signal (true motion + vibration) is simulated at ``internal_rate_hz``,
  scaled and misaligned (``(I + diag(s) + M)``, drawn per log), optionally low-passed
  (``anti_alias_hz``: a causal Butterworth, as the sensor's own filter) and then sampled at
  the output rate by picking every n-th sample: vibration above Nyquist folds down.
* Then the sensor's white noise and bias random walk (the datasheet terms), a turn-on
  bias, a first-order Gauss-Markov bias instability and the time offset (the sample
  stamped ``t`` measured the motion at ``t - time_offset_s``).

The profile's ``stated`` spec is what the log's ``calib.json`` declares (and the filter's
process noise reads): noise densities ``sigma_sample * sqrt(1 / rate)`` of the in-flight
per-sample spread, so a filter that trusts the log is not overconfident.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from bench.calib import ImuSpec
from bench.errors import DatasetError

#: The package file scripts/fit_imu.py writes.
PROFILES_FILE = Path(__file__).with_name("imu_profiles.json")
PROFILES = ("datasheet", "in_flight")
_G_MPS2 = 9.81
_WANDER_TAU_S = 0.5


@dataclass(frozen=True)
class VibrationModel:
    """Rotor vibration (per axis x, y, z of the IMU) and the sampling chain."""

    n_rotors: int = 4
    f_hover_hz: float = 100.0
    rotor_spread: float = 0.03
    rotor_wander: float = 0.005
    accel_harmonic_mps2: list[list[float]] = field(default_factory=list)  # [k][axis] rms
    gyro_harmonic_radps: list[list[float]] = field(default_factory=list)
    accel_broadband_mps2: list[float] = field(default_factory=lambda: [0.0] * 3)
    gyro_broadband_radps: list[float] = field(default_factory=lambda: [0.0] * 3)
    internal_rate_hz: float = 4000.0
    anti_alias_hz: float | None = None
    anti_alias_order: int = 2


@dataclass(frozen=True)
class InFlightProfile:
    """Everything the ``in_flight`` IMU draws from; ``stated`` goes into calib.json."""

    name: str
    stated: ImuSpec
    vibration: VibrationModel
    gyro_bias_instability_radps: float = 0.0
    accel_bias_instability_mps2: float = 0.0
    bias_instability_tau_s: float = 100.0
    gyro_scale_sigma: float = 0.0
    accel_scale_sigma: float = 0.0
    misalignment_sigma_rad: float = 0.0
    time_offset_s: float = 0.0
    fit: dict[str, Any] = field(default_factory=dict)  # what the fit measured (provenance)

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InFlightProfile:
        d = dict(d)
        try:
            stated = ImuSpec(**d.pop("stated"))
            vib = VibrationModel(**d.pop("vibration"))
            known = {f.name for f in fields(cls)}
            bad = set(d) - known
            if bad:
                raise DatasetError(f"IMU profile: unknown keys {sorted(bad)}")
            return cls(stated=stated, vibration=vib, **d)
        except (KeyError, TypeError) as exc:
            raise DatasetError(f"IMU profile: malformed entry ({exc})") from exc


def load_profile(name: str, path: Path = PROFILES_FILE) -> InFlightProfile:
    """The named non-datasheet profile from the package file."""
    if name not in PROFILES:
        raise DatasetError(f"imu_profile must be one of {', '.join(PROFILES)}, got '{name}'")
    if name == "datasheet":
        raise DatasetError("the datasheet profile is the FlightSpec's ImuSpec, not a file entry")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot read IMU profiles ({exc}); run "
                           "scripts/fit_imu.py") from exc
    if name not in data:
        raise DatasetError(f"{path}: no '{name}' profile (run scripts/fit_imu.py)")
    return InFlightProfile.from_dict({"name": name, **data[name]})


def _ou(rng: np.random.Generator, n: int, dt: float, sigma: float, tau: float,
        shape: tuple[int, ...] = ()) -> np.ndarray:
    """``(n, *shape)`` stationary first-order Gauss-Markov samples (std ``sigma``)."""
    phi = np.exp(-dt / tau)
    e = rng.normal(0.0, sigma * np.sqrt(1 - phi**2), (n, *shape))
    e[0] = rng.normal(0.0, sigma, shape)
    return signal.lfilter([1.0], [1.0, -phi], e, axis=0)


def vibration(t_s: np.ndarray, f_specific_norm_mps2: np.ndarray, vib: VibrationModel,
              rng: np.random.Generator) -> np.ndarray:
    """``(N, 6)`` gyro (rad/s) and accel (m/s^2) vibration at uniform times ``t_s``.

    Args:
        f_specific_norm_mps2: ``(N,)`` norm of the specific force (commanded thrust / mass).
    """
    n = len(t_s)
    dt = float(t_s[1] - t_s[0])
    out = np.zeros((n, 6))
    amp_g = np.asarray(vib.gyro_harmonic_radps, float).reshape(-1, 3)
    amp_a = np.asarray(vib.accel_harmonic_mps2, float).reshape(-1, 3)
    n_h = max(len(amp_g), len(amp_a))
    speed = np.sqrt(np.maximum(f_specific_norm_mps2, 0.0) / _G_MPS2)
    # sin with a random phase has rms 1/sqrt(2); the rotors add in power.
    scale = np.sqrt(2.0 / vib.n_rotors)
    for _ in range(vib.n_rotors):
        d_i = rng.normal(0.0, vib.rotor_spread)
        w_i = _ou(rng, n, dt, vib.rotor_wander, _WANDER_TAU_S) if vib.rotor_wander > 0 else 0.0
        f_i = vib.f_hover_hz * (1 + d_i) * speed * (1 + w_i)
        phase = 2 * np.pi * np.cumsum(f_i) * dt
        gain = (f_i / vib.f_hover_hz) ** 2
        for k in range(n_h):
            psi = rng.uniform(0, 2 * np.pi, 6)
            s = np.sin((k + 1) * phase[:, None] + psi[None, :]) * gain[:, None]
            a = np.r_[amp_g[k] if k < len(amp_g) else np.zeros(3),
                      amp_a[k] if k < len(amp_a) else np.zeros(3)]
            out += scale * a[None, :] * s
    bb = np.r_[vib.gyro_broadband_radps, vib.accel_broadband_mps2]
    out += rng.normal(0.0, 1.0, (n, 6)) * bb[None, :]
    return out


def sample_chain(x_internal: np.ndarray, vib: VibrationModel, step: int) -> np.ndarray:
    """The sensor's sampling: optional causal anti-alias low-pass, then every ``step``-th
    sample (no decimation filter beyond it: what is above Nyquist aliases)."""
    if vib.anti_alias_hz is not None:
        sos = signal.butter(vib.anti_alias_order, vib.anti_alias_hz, "low",
                            fs=vib.internal_rate_hz, output="sos")
        zi = signal.sosfilt_zi(sos)[:, :, None] * x_internal[0][None, None, :]
        x_internal = signal.sosfilt(sos, x_internal, axis=0, zi=zi)[0]
    return x_internal[::step]


def in_flight_imu(duration_s: float, motion, profile: InFlightProfile,
                  rng: np.random.Generator, *, bias_init_sigma: tuple[float, float] = (0.0, 0.0),
                  time_offset_s: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """``(t_s (N,), values (N, 6), truth)`` of the in-flight IMU over ``[0, duration_s)``.

    ``motion`` has ``kinematics(t)``, ``rotation(t)`` and ``body_rates(t)``
    (:class:`bench.synth.motion.Motion` or a replay). ``truth`` holds the drawn biases,
    scale factors and misalignment (stored in meta.json).
    """
    from bench.frames import GRAVITY_WORLD_MPS2

    vib = profile.vibration
    rate = float(profile.stated.rate_hz)
    step = int(round(vib.internal_rate_hz / rate))
    if step < 1 or abs(step * rate - vib.internal_rate_hz) > 1e-6 * vib.internal_rate_hz:
        raise DatasetError(f"IMU profile {profile.name}: internal rate {vib.internal_rate_hz} "
                           f"Hz is not a multiple of the output rate {rate} Hz")
    offset = profile.time_offset_s if time_offset_s is None else time_offset_s
    t_out = np.arange(0.0, duration_s, 1.0 / rate)
    # The filter's settling (causal low-pass) happens before the first sample.
    pre = 0.05 if vib.anti_alias_hz is not None else 0.0
    n_pre = int(round(pre * vib.internal_rate_hz / step)) * step
    t_int = (np.arange(len(t_out) * step + n_pre) - n_pre) / vib.internal_rate_hz - offset
    _, _, a = motion.kinematics(t_int)
    rot = motion.rotation(t_int)
    f_body = rot.inv().apply(a - GRAVITY_WORLD_MPS2)
    phys = np.hstack([motion.body_rates(t_int), f_body])
    phys += vibration(t_int, np.linalg.norm(f_body, axis=1), vib, rng)
    # Scale factor and misalignment (small-angle skew, drawn per sensor triad).
    truth: dict[str, Any] = {}
    for j, (what, s_sig) in enumerate((("gyro", profile.gyro_scale_sigma),
                                       ("accel", profile.accel_scale_sigma))):
        s = rng.normal(0.0, s_sig, 3)
        m = rng.normal(0.0, profile.misalignment_sigma_rad, 6)
        M = np.eye(3) + np.diag(s)
        M[[0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]] += m
        phys[:, 3 * j:3 * j + 3] = phys[:, 3 * j:3 * j + 3] @ M.T
        truth[f"{what}_scale"] = s.tolist()
        truth[f"{what}_misalignment"] = M.tolist()
    out = sample_chain(phys, vib, step)[n_pre // step:][:len(t_out)]
    n, dt = len(t_out), 1.0 / rate
    st = profile.stated
    dens = _datasheet_densities()
    bg0 = rng.normal(0.0, bias_init_sigma[0], 3)
    ba0 = rng.normal(0.0, bias_init_sigma[1], 3)
    bias_g = bg0 + np.cumsum(rng.normal(0.0, st.gyro_random_walk * np.sqrt(dt), (n, 3)), 0)
    bias_a = ba0 + np.cumsum(rng.normal(0.0, st.accel_random_walk * np.sqrt(dt), (n, 3)), 0)
    if profile.gyro_bias_instability_radps > 0:
        bias_g = bias_g + _ou(rng, n, dt, profile.gyro_bias_instability_radps,
                              profile.bias_instability_tau_s, (3,))
    if profile.accel_bias_instability_mps2 > 0:
        bias_a = bias_a + _ou(rng, n, dt, profile.accel_bias_instability_mps2,
                              profile.bias_instability_tau_s, (3,))
    out[:, :3] += bias_g + rng.normal(0.0, dens[0] / np.sqrt(dt), (n, 3))
    out[:, 3:] += bias_a + rng.normal(0.0, dens[1] / np.sqrt(dt), (n, 3))
    truth.update({"gyro_bias_init_radps": bg0.tolist(), "accel_bias_init_mps2": ba0.tolist(),
                  "time_offset_s": offset})
    return t_out, out, truth


def _datasheet_densities() -> tuple[float, float]:
    """The sensor's own white noise under the vibration (ADIS16448 datasheet, ImuSpec)."""
    d = ImuSpec()
    return d.gyro_noise_density, d.accel_noise_density
