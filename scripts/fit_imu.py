"""Fit the ``in_flight`` IMU profile to EuRoC V1_01's real in-flight IMU (issue 30).

    .venv/bin/python scripts/fit_imu.py [--data ../shared/data/euroc_v1_01]
        [--out bench/synth/imu_profiles.json] [--figure docs/img/imu_in_flight.png]

What it does (docs/synthetic.md, "The in-flight IMU"):

1. In-flight span: where the ground truth is more than 0.1 m above its start height, less
   1 s at each end. The recorded IMU (sensor frame S) and the ground-truth motion (a
   replay with the recorded attitude, :mod:`bench.synth.replay`) over it.
2. Real targets per axis: the high-pass per-sample spread ``std(diff(x)) / sqrt(2)`` (the
   first difference removes the flight's own motion), the Welch PSD at 200 Hz, and the
   overlapping Allan deviation of the residual against the ground-truth motion.
3. Model: rotor harmonics ``k = 1..3`` of a hover rotor frequency ``f_hover`` with a
   per-rotor speed spread, the speed following the thrust ``sqrt(|f| / g)`` along the
   real flight, folded at the 200 Hz sampling; plus per-axis white broadband. For each
   ``(f_hover, spread)`` of a grid, each harmonic's aliased spectrum is computed by Monte
   Carlo (the rotor frequencies it takes over the flight, folded, histogrammed at the
   Welch resolution); the per-axis powers are non-negative least squares on the PSD above
   10 Hz (relative error) plus one row that holds the per-sample spread; the grid point
   with the smallest log-PSD misfit over the six channels wins.
4. Validation: the fitted profile run through the generator's own code
   (:func:`bench.synth.imu_model.in_flight_imu`) along the real flight, in S; its
   spread, PSD and Allan deviation against the real ones (the figure) and the datasheet
   profile's.
5. The profile is written in the body frame (FLU, z the thrust axis): EuRoC's IMU has x
   along the thrust axis, so the per-axis amplitudes (x, y, z)_body = (z, y, x)_S.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import optimize, signal

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.calib import ImuSpec  # noqa: E402
from bench.frames import GRAVITY_WORLD_MPS2  # noqa: E402
from bench.synth.imu_model import InFlightProfile, VibrationModel, in_flight_imu  # noqa: E402
from bench.synth.replay import ReplayMotion, ReplayParams, read_trajectory  # noqa: E402
from bench.synth.sensors import imu_samples  # noqa: E402

FS_HZ = 200.0
NPERSEG = 1024
FIT_LO_HZ = 10.0
N_HARMONICS = 3
N_ROTORS = 4  # QDrone2 (the fitted craft, a Firefly, has 6: the amplitudes are rms totals)
ROTOR_WANDER = 0.005
#: body (FLU) axis i is S axis PERM[i] (EuRoC: S x along the thrust axis).
PERM_BODY_FROM_S = (2, 1, 0)
#: ADIS16448 datasheet in-run bias stability (gyro 14.5 deg/h, accel 0.25 mg), taken as
#: the Gauss-Markov bias's std (100 s); scale factor and misalignment: assumed residuals
#: after calibration of the datasheet's order (0.5 %, 0.05 deg), not identifiable here.
BIAS_INSTABILITY = (np.deg2rad(14.5) / 3600, 0.25e-3 * 9.81)
SCALE_SIGMA = 0.005
MISALIGN_RAD = np.deg2rad(0.05)


def spread(x: np.ndarray) -> np.ndarray:
    """Per-axis high-pass per-sample spread: ``std(diff) / sqrt(2)``."""
    return np.diff(x, axis=0).std(0) / np.sqrt(2)


def welch(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return signal.welch(x, fs=FS_HZ, nperseg=NPERSEG, axis=0)


def allan(x: np.ndarray, dt: float, n_tau: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation per column: ``(tau_s (M,), adev (M, C))``."""
    theta = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, 0) * dt])
    n = len(x)
    ms = np.unique(np.logspace(0, np.log10(n // 5), n_tau).astype(int))
    out = []
    for m in ms:
        d = theta[2 * m:] - 2 * theta[m:-m] + theta[:-2 * m]
        out.append(np.sqrt((d**2).sum(0) / (2 * (m * dt) ** 2 * (n - 2 * m))))
    return ms * dt, np.array(out)


def in_flight_span(gt_csv: Path) -> tuple[float, float]:
    """``(start_s, duration_s)`` on the ground truth's clock (from its first sample)."""
    t, p, _ = read_trajectory(gt_csv, "euroc")
    up = p[:, 2] > p[0, 2] + 0.1
    idx = np.flatnonzero(up)
    return float(t[idx[0]] + 1.0), float(t[idx[-1]] - t[idx[0]] - 2.0)


def fold(f_hz: np.ndarray) -> np.ndarray:
    """Frequency seen after sampling at FS_HZ (aliasing)."""
    return np.abs(np.mod(f_hz + FS_HZ / 2, FS_HZ) - FS_HZ / 2)


def component_psd(f_bins: np.ndarray, speed: np.ndarray, f_hover: float, spread_rel: float,
                  k: int, rng: np.random.Generator, n: int = 400_000) -> np.ndarray:
    """One-sided PSD shape (integral = mean power) of harmonic ``k`` over the flight."""
    s = rng.choice(speed, n)
    f = f_hover * (1 + rng.normal(0, spread_rel, n)) * s * (1 + rng.normal(0, ROTOR_WANDER, n))
    w = (f / f_hover) ** 4  # amplitude ~ omega^2
    df = f_bins[1] - f_bins[0]
    edges = np.r_[f_bins - df / 2, f_bins[-1] + df / 2]
    h, _ = np.histogram(fold(k * f), edges, weights=w)
    h = h / n / df
    # Hann window's leakage over neighbouring bins (Welch), normalised.
    kern = np.array([0.25, 0.5, 0.25])
    return np.convolve(h, kern, mode="same")


def narrow_line(x: np.ndarray, thrust: np.ndarray, band_hz: tuple[float, float]) -> dict:
    """Peak frequency in ``band_hz`` per 2 s window: mean, std and its correlation with the
    window's mean thrust (a rotor harmonic follows the thrust; a frame mode does not)."""
    ff, tt, S = signal.spectrogram(x, fs=FS_HZ, nperseg=400, noverlap=200)
    b = (ff > band_hz[0]) & (ff < band_hz[1])
    pk = ff[b][np.argmax(S[b], 0)]
    thr = np.array([thrust[int(max(t0 - 1, 0) * FS_HZ):int((t0 + 1) * FS_HZ)].mean()
                    for t0 in tt])
    return {"band_hz": list(band_hz), "peak_mean_hz": round(float(pk.mean()), 2),
            "peak_std_hz": round(float(pk.std()), 2),
            "corr_with_thrust": round(float(np.corrcoef(pk, thr)[0, 1]), 3)}


def fit_channel(P: np.ndarray, f: np.ndarray, comps: np.ndarray, var_target: float,
                d_gain: np.ndarray) -> tuple[np.ndarray, float]:
    """Non-negative powers of (harmonics..., white) and the mean squared log misfit."""
    band = f >= FIT_LO_HZ
    A = np.c_[comps.T, np.full(len(f), 2.0 / FS_HZ)]  # white of unit variance: 2/fs
    rows = A[band] / P[band, None]
    rhs = np.ones(band.sum())
    # The per-sample spread row: var of diff/sqrt2 = int PSD(f) 2 sin^2(pi f/fs) df.
    df = f[1] - f[0]
    srow = (A * d_gain[:, None]).sum(0) * df / var_target
    wt = np.sqrt(band.sum()) * 3.0
    x, _ = optimize.nnls(np.vstack([rows, wt * srow]), np.r_[rhs, wt])
    model = A @ x
    mis = float(np.mean(np.log(np.maximum(model[band], 1e-30) / P[band]) ** 2))
    return x, mis


def render_doc(profiles: dict) -> str:
    """The 'imu-fit' block of docs/synthetic.md from the package file."""
    p = profiles["in_flight"]
    fit, vib, st = p["fit"], p["vibration"], p["stated"]
    inv = np.argsort(PERM_BODY_FROM_S)  # body order -> S order
    real = np.r_[np.asarray(fit["real_spread"]["gyro_radps"])[inv],
                 np.asarray(fit["real_spread"]["accel_mps2"])[inv]]
    syn = np.r_[np.asarray(fit["synthetic_spread"]["gyro_radps"])[inv],
                np.asarray(fit["synthetic_spread"]["accel_mps2"])[inv]]
    ds = fit["datasheet_spread_S"]
    w = fit["spread_S_40_60_s"]
    rr = fit["replay_residual_S"]
    lines = [
        "Generated by `python scripts/fit_imu.py --doc docs/synthetic.md` from "
        "`bench/synth/imu_profiles.json` (written by `python scripts/fit_imu.py`). "
        f"In-flight span {fit['span_s'][0]:.1f} s + {fit['span_s'][1]:.1f} s of the "
        "ground truth; spread = `std(diff(x)) / sqrt(2)` per axis of EuRoC's sensor frame S; "
        "synthetic = the profile through `in_flight_imu` along the same flight (mean of 5 "
        "seeds); datasheet = today's densities sampled at 200 Hz on the same flight (its gyro "
        "spread above the white noise's 0.0024 rad/s is the ground-truth attitude's own "
        "high-frequency content).",
        "",
        "| axis (S) | real, in flight | in_flight | ratio | datasheet | real, 40-60 s | "
        "in_flight, 40-60 s |",
        "|---|---|---|---|---|---|---|",
    ]
    names = ["gyro x (rad/s)", "gyro y", "gyro z", "accel x (m/s^2)", "accel y", "accel z"]
    for c, n in enumerate(names):
        dg = 4 if c < 3 else 3
        lines.append(f"| {n} | {real[c]:.{dg}f} | {syn[c]:.{dg}f} | {syn[c] / real[c]:.2f} | "
                     f"{ds[c]:.{dg}f} | {w['real'][c]:.{dg}f} | {w['synthetic'][c]:.{dg}f} |")
    lines += [
        "",
        f"Fitted: hover rotor frequency {vib['f_hover_hz']:.1f} Hz (folded to "
        f"{fold(np.array([vib['f_hover_hz']]))[0]:.1f} Hz at 200 Hz; harmonics 2 and 3 to "
        f"{fold(np.array([2 * vib['f_hover_hz']]))[0]:.1f} and "
        f"{fold(np.array([3 * vib['f_hover_hz']]))[0]:.1f} Hz), rotor speed spread "
        f"{vib['rotor_spread']:.2f}, {vib['n_rotors']} rotors, log-PSD misfit "
        f"{fit['log_psd_misfit']:.3f} (mean squared log ratio above {FIT_LO_HZ:.0f} Hz). "
        f"Stated spec (calib.json): gyro {st['gyro_noise_density']:.3g} rad/s/sqrt(Hz), "
        f"accel {st['accel_noise_density']:.3g} m/s^2/sqrt(Hz) at {st['rate_hz']:.0f} Hz "
        f"(datasheet: 1.7e-4 and 2.0e-3).",
        "",
        "The narrow real line of accel y (S), peak per 2 s window in "
        f"{fit['line_accel_y_S']['band_hz']} Hz: {fit['line_accel_y_S']['peak_mean_hz']} "
        f"+- {fit['line_accel_y_S']['peak_std_hz']} Hz, correlation with the thrust "
        f"{fit['line_accel_y_S']['corr_with_thrust']}.",
        "",
        "Replay of the recorded IMU against its ground truth (S axes x, y, z): gyro minus "
        f"attitude derivative: mean {rr['gyro_bias_radps']} rad/s, rms about it "
        f"{rr['gyro_rms_radps']} rad/s, below 2 Hz {rr['gyro_rms_below_2hz_radps']} rad/s; "
        f"accel minus specific force: mean {rr['accel_bias_mps2']} m/s^2, rms below 2 Hz "
        f"{rr['accel_rms_below_2hz_mps2']} m/s^2. EuRoC's own bias estimates over the span "
        f"(ground-truth columns): gyro {rr['groundtruth_gyro_bias_radps']} rad/s, accel "
        f"{rr['groundtruth_accel_bias_mps2']} m/s^2.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared/data/euroc_v1_01")
    ap.add_argument("--out", type=Path, default=ROOT / "bench/synth/imu_profiles.json")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs/img/imu_in_flight.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--doc", type=Path, help="only write the 'imu-fit' block of this doc "
                    "from --out (no fit)")
    args = ap.parse_args(argv)
    if args.doc is not None:
        from bench.report.snippet import replace_block

        replace_block(args.doc, "imu-fit", render_doc(json.loads(args.out.read_text())))
        print(f"wrote block 'imu-fit' of {args.doc}")
        return 0
    gt_csv, imu_csv = args.data / "groundtruth_20hz.csv", args.data / "imu0.csv"
    if not gt_csv.is_file() or not imu_csv.is_file():
        print(f"error: {args.data}: no groundtruth_20hz.csv / imu0.csv", file=sys.stderr)
        return 1
    start, dur = in_flight_span(gt_csv)
    motion = ReplayMotion(ReplayParams(str(gt_csv), format="euroc", start_s=start,
                                       duration_s=dur, altitude_m=None, recentre=False,
                                       imu=str(imu_csv), R_body_imu=np.eye(3).tolist()))
    t, real = motion.recorded_imu()
    dt = 1.0 / FS_HZ
    rot = motion.rotation(t)
    truth = np.hstack([motion.body_rates(t),
                       rot.inv().apply(motion.kinematics(t)[2] - GRAVITY_WORLD_MPS2)])
    resid = real - truth
    speed = np.sqrt(np.linalg.norm(truth[:, 3:], axis=1) / 9.81)
    real_spread = spread(real)
    f, P_real = welch(real)
    d_gain = 2 * np.sin(np.pi * f / FS_HZ) ** 2

    # Grid over the hover rotor frequency and the rotor speed spread.
    rng = np.random.default_rng(args.seed)
    best = None
    for spread_rel in (0.01, 0.02, 0.04, 0.07):
        for f_hover in np.arange(40.0, 250.0, 0.5):
            comps = np.array([component_psd(f, speed, f_hover, spread_rel, k + 1, rng, 60_000)
                              for k in range(N_HARMONICS)])
            fits = [fit_channel(P_real[:, c], f, comps, real_spread[c] ** 2, d_gain)
                    for c in range(6)]
            mis = float(np.mean([m for _, m in fits]))
            if best is None or mis < best[0]:
                best = (mis, f_hover, spread_rel)
    _, f_hover, spread_rel = best
    # Refit the powers at the chosen point with a finer Monte Carlo.
    comps = np.array([component_psd(f, speed, f_hover, spread_rel, k + 1, rng)
                      for k in range(N_HARMONICS)])
    powers = np.array([fit_channel(P_real[:, c], f, comps, real_spread[c] ** 2, d_gain)[0]
                       for c in range(6)])  # (6 channels, harmonics + white)
    amp = np.sqrt(powers)  # rms per component
    print(f"fit: f_hover {f_hover} Hz, rotor spread {spread_rel}, log-PSD misfit "
          f"{best[0]:.3f}")

    def vib_model(perm: tuple[int, int, int]) -> VibrationModel:
        p = list(perm)
        return VibrationModel(
            n_rotors=N_ROTORS, f_hover_hz=float(f_hover), rotor_spread=float(spread_rel),
            rotor_wander=ROTOR_WANDER,
            gyro_harmonic_radps=amp[:3, :N_HARMONICS].T[:, p].round(6).tolist(),
            accel_harmonic_mps2=amp[3:, :N_HARMONICS].T[:, p].round(5).tolist(),
            gyro_broadband_radps=amp[:3, -1][p].round(6).tolist(),
            accel_broadband_mps2=amp[3:, -1][p].round(5).tolist(),
            internal_rate_hz=4000.0, anti_alias_hz=None)

    stated0 = ImuSpec(model="ADIS16448 in flight (fitted to EuRoC V1_01)", rate_hz=FS_HZ)
    prof_s = InFlightProfile(
        name="in_flight", stated=stated0, vibration=vib_model((0, 1, 2)),
        gyro_bias_instability_radps=float(BIAS_INSTABILITY[0]),
        accel_bias_instability_mps2=float(BIAS_INSTABILITY[1]),
        gyro_scale_sigma=SCALE_SIGMA, accel_scale_sigma=SCALE_SIGMA,
        misalignment_sigma_rad=float(MISALIGN_RAD))
    # Validation through the generator's code, along the real flight, in S.
    sims = []
    for seed in range(5):
        _, syn, _ = in_flight_imu(motion.duration_s, motion, prof_s,
                                  np.random.default_rng([args.seed, seed]))
        sims.append(syn[:len(t)])
    syn = sims[0]
    syn_spread = np.mean([spread(s) for s in sims], 0)
    syn_spread_sd = np.std([spread(s) for s in sims], 0)
    ds, _ = imu_samples(t, rot, motion.kinematics(t)[2], motion.body_rates(t), ImuSpec(),
                        np.random.default_rng(args.seed))
    ratio = syn_spread / real_spread
    names = ["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"]
    print("axis     real      in_flight (5 seeds)   ratio   datasheet")
    for c, n in enumerate(names):
        print(f"{n:8s} {real_spread[c]:.4f}   {syn_spread[c]:.4f} +- {syn_spread_sd[c]:.4f}"
              f"   {ratio[c]:.3f}   {spread(ds)[c]:.4f}")
    w = (t >= 40.0 - start) & (t < 60.0 - start)  # the 40-60 s of the recording
    win = {"real": spread(real[w]).round(4).tolist(),
           "synthetic": np.mean([spread(s[w]) for s in sims], 0).round(4).tolist()}
    print("40-60 s of the recording (the issue's table), S gyro x y z, accel x y z:")
    print("  real ", win["real"], "\n  synth", win["synthetic"])
    ok = bool(np.all(np.abs(ratio - 1) <= 0.2))
    print(f"target (every axis within 20 %): {'met' if ok else 'NOT met'}")

    # Stated spec: the RMS over axes of the (body-frame) in-flight spread as a density.
    sg = float(np.sqrt(np.mean(syn_spread[:3] ** 2)) * np.sqrt(dt))
    sa = float(np.sqrt(np.mean(syn_spread[3:] ** 2)) * np.sqrt(dt))
    stated = replace(stated0, gyro_noise_density=round(sg, 7), accel_noise_density=round(sa, 6))
    perm = list(PERM_BODY_FROM_S)
    gyro_resid = resid[:, :3] - resid[:, :3].mean(0)
    gt_rows = np.loadtxt(gt_csv, delimiter=",", comments="#")
    gt_t = (gt_rows[:, 0] - gt_rows[0, 0]) * 1e-9
    gt_bias = np.median(gt_rows[(gt_t >= start) & (gt_t <= start + dur), 11:17], 0)
    b, a = signal.butter(4, 2.0, fs=FS_HZ)  # below the vibration: the motion's own band
    acc_lp = signal.filtfilt(b, a, resid[:, 3:], axis=0)
    fit = {
        "data": "EuRoC V1_01_easy imu0.csv + groundtruth_20hz.csv",
        "span_s": [round(start, 3), round(dur, 3)],
        "method": "scripts/fit_imu.py",
        "log_psd_misfit": round(best[0], 4),
        "spread_S_40_60_s": win,
        "line_accel_y_S": narrow_line(real[:, 4], np.linalg.norm(truth[:, 3:], axis=1),
                                      (20.0, 35.0)),
        "datasheet_spread_S": spread(ds).round(4).tolist(),
        "axes": "body x, y, z = EuRoC S z, y, x (spreads listed in body order)",
        "real_spread": {"gyro_radps": real_spread[:3][perm].round(5).tolist(),
                        "accel_mps2": real_spread[3:][perm].round(4).tolist()},
        "synthetic_spread": {"gyro_radps": syn_spread[:3][perm].round(5).tolist(),
                             "accel_mps2": syn_spread[3:][perm].round(4).tolist()},
        "replay_residual_S": {
            "gyro_bias_radps": resid[:, :3].mean(0).round(5).tolist(),
            "gyro_rms_radps": gyro_resid.std(0).round(5).tolist(),
            "gyro_rms_below_2hz_radps": signal.filtfilt(b, a, gyro_resid, axis=0).std(0)
            .round(5).tolist(),
            "accel_rms_below_2hz_mps2": (acc_lp - acc_lp.mean(0)).std(0).round(4).tolist(),
            "accel_bias_mps2": resid[:, 3:].mean(0).round(4).tolist(),
            # EuRoC's own bias estimates (ground-truth columns b_w, b_a), median over the span
            "groundtruth_gyro_bias_radps": gt_bias[:3].round(5).tolist(),
            "groundtruth_accel_bias_mps2": gt_bias[3:].round(4).tolist()},
    }
    prof = replace(prof_s, stated=stated, vibration=vib_model(PERM_BODY_FROM_S), fit=fit)
    d = prof.to_dict()
    d.pop("name")
    args.out.write_text(json.dumps({"in_flight": d}, indent=1) + "\n")
    print(f"wrote {args.out}")
    print(json.dumps(fit["replay_residual_S"]))

    # Figure: PSD per channel, Allan deviation of the residual, spreads.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, P_syn = welch(syn)
    _, P_ds = welch(ds)
    fig, axs = plt.subplots(3, 3, figsize=(13, 10), constrained_layout=True)
    order = [3, 4, 5, 0, 1, 2]
    for j, c in enumerate(order):
        ax = axs.flat[j]
        ax.semilogy(f, P_real[:, c], "k", lw=1, label="EuRoC V1_01 (real)")
        ax.semilogy(f, P_syn[:, c], "r", lw=1, alpha=0.8, label="in_flight (synthetic)")
        ax.semilogy(f, P_ds[:, c], "b--", lw=1, label="datasheet (synthetic)")
        unit = "(m/s^2)^2/Hz" if c >= 3 else "(rad/s)^2/Hz"
        ax.set(title=f"{names[c]} (S frame) PSD", xlabel="Hz", ylabel=unit)
        ax.axvline(FIT_LO_HZ, color="0.7", lw=0.5)
    axs.flat[0].legend(fontsize=8)
    syn_res = syn - truth  # the synthetic samples' times are within 5 ms of the real ones
    ds_res = ds - truth
    for j, (sl, unit) in enumerate(((slice(3, 6), "m/s^2"), (slice(0, 3), "rad/s"))):
        ax = axs.flat[6 + j]
        for x, style, lab in ((resid, "k", "real - truth"), (syn_res, "r", "in_flight"),
                              (ds_res, "b--", "datasheet")):
            tau, ad = allan(x[:, sl], dt)
            for i in range(3):
                ax.loglog(tau, ad[:, i], style, lw=0.8 + 0.4 * i, alpha=0.8,
                          label=lab if i == 0 else None)
        ax.set(title=f"{'accel' if j == 0 else 'gyro'} Allan deviation (x, y, z: thin to "
               "thick)", xlabel="tau (s)", ylabel=unit)
        ax.legend(fontsize=8)
    ax = axs.flat[8]
    xs = np.arange(6)
    ax.bar(xs - 0.2, real_spread / real_spread, 0.4, color="k", label="real")
    ax.bar(xs + 0.2, ratio, 0.4, color="r", label="in_flight / real")
    ax.axhspan(0.8, 1.2, color="g", alpha=0.15)
    ax.set_xticks(xs, names, rotation=30)
    ax.set(title="per-sample spread, synthetic / real (band: +-20 %)", ylim=(0, 1.5))
    ax.legend(fontsize=8)
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=80)
    print(f"wrote {args.figure}")
    return 0 if ok else 2


if __name__ == "__main__":
    sys.exit(main())
