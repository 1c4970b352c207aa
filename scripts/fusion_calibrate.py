"""Calibrate the back-end's camera noise on the train suite, and re-fuse offline.

The front-end pass is the expensive part; fusion is cheap. So the front-ends run once
and their measurements are stored; the fusion is then re-run from them as often as a
calibration or a before/after comparison needs (the same ``run_backend`` and
``evaluate`` as ``bench run``, so the numbers are the suite's)::

    # 1. front-ends once per suite (measurements -> DIR/<suite>/<log>__<method>.npz)
    python scripts/fusion_calibrate.py measure --suite train --methods orb_lk,fpc,ours \\
        --out reports/fusion_meas
    # 2. the calibration (train only): prints the chosen values and the search
    python scripts/fusion_calibrate.py calibrate reports/fusion_meas/train
    # 3. NEES / fused / raw RMSE per log and method under any fusion settings
    python scripts/fusion_calibrate.py fuse reports/fusion_meas/default --set cam_noise=fixed

How the values are chosen (docs/backend.md, "Calibration"): against the truth, frame by
frame, not by tuning the filter's NEES. Each stored frame's camera velocity ``z`` is
compared with the true one (the frame interval's mean), ``e = z - z_true``, under the
covariance the back-end would use, ``R(theta)``; the statistic is the per-frame
``NIS = e^T R^-1 e``, whose median should be 1.386 (chi-square, 2 dof). Medians, so the
garbage frames the gate rejects do not set the noise of the good ones.

1. ``cam_feature_corr`` and ``cam_floor_px`` (the shared tracker's methods ``orb_lk``,
   ``ours``, with the outliers' pull on): the grid point minimising the mean over
   (log, method) of ``log(median NIS / 1.386)^2``;
2. ``fpc``'s own covariance (``methods.fpc.estimator.disp_covariance``): the grid point
   ``(fpc.cov_k, fpc.cov_floor_px, fpc.cov_yaw_k)`` minimising the same objective on
   ``fpc`` (its peak term, floor and yaw smear); ``cam_default_px`` (what a method that
   reports nothing gets) the same on ``fpc`` without its covariance;
3. ``cam_time_corr``: the median over all (log, method) of the lag-1 autocorrelation of
   ``e / sigma`` under those values (what the time factor stands for; not fitted to the
   NEES);
4. ``cam_bias_frac``, ``cam_bias_tau_s`` (the slow error's bias states): the grid point
   whose autocorrelation ``(1 - f) rho^L + f exp(-L dt / tau)`` is nearest the measured
   autocorrelation of ``e / sigma`` at lags up to 1 s over every (log, method) (least
   absolute deviation). The NEES that results is then reported (``fuse``), not tuned.

``fpc``'s measurements are stored with the pieces of its covariance in ``diagnostics``
(peak term at ``cov_k = 1``, the yaw smear at ``cov_yaw_k = 1``); ``fuse`` rebuilds it
with the plug-in's defaults, or ``--fpc-k``, ``--fpc-floor``, ``--fpc-yaw-k`` (all 0:
no covariance, ``cam_default_px`` applies). A subset re-measured with ``--force`` is
recorded in the manifest's ``updates``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from bench.backend import run_backend
from bench.estimator import Measurement
from bench.logio import open_log
from bench.measurements_io import decode, encode
from bench.metrics import evaluate
from bench.names import safe_component
from bench.results import atomic_write_bytes

TRACKED = ("orb_lk", "ours")


def _strip(m: Measurement) -> Measurement:
    """What the back-end reads of a measurement (figures' data dropped, float32 flows)."""
    f32 = (lambda a: None if a is None else np.asarray(a, np.float32))  # noqa: E731
    return dataclasses.replace(m, points_px=f32(m.points_px), flow_px=f32(m.flow_px),
                               scores=None, extras={},
                               diagnostics={k: v for k, v in m.diagnostics.items()
                                            if not k.startswith("stage_")})


def measure(args: argparse.Namespace) -> int:
    from bench.registry import resolve
    from bench.suites import suite_logs, suite_name

    infos = resolve(args.methods.split(","))
    paths = suite_logs(args.suite, generate=False, progress=False)
    if args.match:  # a subset: logs whose name contains one of the patterns
        pats = args.match.split(",")
        paths = [p for p in paths if any(q in Path(p).name for q in pats)]
    if args.reverse:  # a second process from the other end (both skip stored results)
        paths = paths[::-1]
    from bench.machine import git_commit

    out = Path(args.out) / Path(suite_name(args.suite)).name  # a log folder: its name
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "manifest.json"  # what the stored measurements came from
    entry = {"commit": git_commit(), "methods": args.methods, "conf": args.conf or []}
    if not manifest.is_file():
        manifest.write_text(json.dumps(entry, indent=1))
    elif args.force:  # a re-measured subset: recorded next to the original pass
        man = json.loads(manifest.read_text())
        man.setdefault("updates", []).append({**entry, "match": args.match})
        manifest.write_text(json.dumps(man, indent=1))
    method_conf: dict[str, dict[str, Any]] = {}
    for key, value in _overrides(args.conf).items():  # METHOD.KEY=VALUE
        meth, _, k = key.partition(".")
        method_conf.setdefault(meth, {})[k] = value
    for path in paths:
        log = open_log(path)
        n = len(log) if args.max_frames is None else min(len(log), args.max_frames)
        for info in infos:
            dest = out / safe_component(f"{log.name}__{info.name}.npz", f"{path}: log name")
            if dest.is_file() and not args.force:
                continue
            conf = {**(FPC_STORED if info.name == "fpc" else {}),
                    **method_conf.get(info.name, {})}
            est = info.load()(conf)
            est.reset(log.calib.camera)
            ms = [_strip(est.process(fr)) for fr in log.iter_frames(stop=n)]
            est.close()
            # bench.measurements_io: no pickle, so a shared DIR cannot run code
            atomic_write_bytes(dest, encode({"log": str(path), "method": info.name,
                                             "n_frames": n, "measurements": ms}))
            print(f"{log.name} {info.name}: {n} frames", flush=True)
    return 0


def _load(path: Path) -> dict[str, Any]:
    return decode(path.read_bytes(), str(path))


#: fpc's configuration for a stored pass: every covariance piece at unit weight (in
#: ``diagnostics``), so that any weights can be applied offline (:func:`_adjusted`).
FPC_STORED = {"cov_k": 1.0, "cov_floor_px": 0.0, "cov_yaw_k": 1.0}
#: The keys of fpc's covariance weights.
FPC_KEYS = ("cov_k", "cov_floor_px", "cov_yaw_k")


def fpc_weights(k: float | None = None, floor: float | None = None,
                yaw_k: float | None = None) -> dict[str, float]:
    """fpc's covariance weights: the plug-in's defaults unless given."""
    from methods.fpc.estimator import PhaseCorrelationEstimator

    dc = PhaseCorrelationEstimator.default_conf
    given = dict(zip(FPC_KEYS, (k, floor, yaw_k), strict=True))
    return {key: float(dc[key] if given[key] is None else given[key]) for key in FPC_KEYS}


def _adjusted(rec: Mapping[str, Any], *, fpc: Mapping[str, float] | None,
              drop_cov: bool) -> list[Measurement]:
    ms = rec["measurements"]
    if drop_cov:
        return [dataclasses.replace(m, cov_disp_px2=None, sigma_px=None) for m in ms]
    if rec["method"] == "fpc" and fpc is not None:
        from methods.fpc.estimator import disp_covariance

        if any(m.valid and "cov_yaw_u_px2" not in m.diagnostics for m in ms):
            raise SystemExit(f"{rec['log']}: a stored fpc pass without the covariance "
                             "pieces (measured before the yaw term): re-measure it")
        return [dataclasses.replace(m, cov_disp_px2=disp_covariance(
            m.diagnostics, k=fpc["cov_k"], floor_px=fpc["cov_floor_px"],
            yaw_k=fpc["cov_yaw_k"])) if m.valid else m for m in ms]
    return ms


def _consistency(res: Any, log: Any) -> dict[str, Any]:
    """Where a result's inconsistency sits: NEES per state block (p, v, attitude; 3 dof
    each, mean and median over frames), and the raw measurement's own consistency
    against the truth: ``e = z - z_true`` (planar camera velocity; the truth is the
    frame interval's mean, the trapezoid of the ground-truth velocity),
    ``e^T R_cam^-1 e`` (expected 2), the part of it that is a bias (``mean(e)`` against
    the mean ``R_cam``), the lag-1 autocorrelation of ``e / sigma`` (white: 0), and
    the RMS of ``e`` against the RMS sigma."""
    from bench.metrics import attitude_error, nees, resample

    est = res.estimate
    gt, ok = resample(log.groundtruth, est.t_ns)
    out: dict[str, Any] = {}
    P = res.P[ok]
    errs = {"p": gt.p_world_m - est.p_world_m[ok], "v": gt.v_world_mps - est.v_world_mps[ok],
            "att": attitude_error(est.q_world_body[ok], gt.q_world_body)}
    for i, (name, e) in enumerate(errs.items()):
        n = nees(e, P[:, 3 * i:3 * i + 3, 3 * i:3 * i + 3])
        out[f"nees_{name}_mean"] = float(n.mean())
        out[f"nees_{name}_median"] = float(np.median(n))
    z_true, has_truth = _truth(res, log)
    k1 = np.nonzero(has_truth)[0]
    z, C = res.v_camera_mps[k1], res.cov_camera_mps2[k1]
    fin = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(C.reshape(-1, 4)), axis=1)
    e, C = z[fin] - z_true[k1][fin], C[fin]
    if len(e) > 3:
        mn = nees(e, C)
        out["meas_nis_mean"] = float(mn.mean())
        out["meas_nis_median"] = float(np.median(mn))
        out["meas_bias_nis"] = float(nees(e.mean(axis=0)[None], C.mean(axis=0)[None])[0])
        out["meas_err_rms_mps"] = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
        out["meas_sigma_rms_mps"] = float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2))))
        w = e / np.sqrt(np.diagonal(C, axis1=1, axis2=2))
        out["meas_lag1_corr"] = float(np.mean([np.corrcoef(w[1:, a], w[:-1, a])[0, 1]
                                               for a in range(2)]))
    return out


class _ImuSwapped:
    """A log with its IMU (samples and stated spec) replaced; everything else its own."""

    def __init__(self, log: Any, imu: Any, calib: Any) -> None:
        self._log, self.imu, self.calib = log, imu, calib

    def __getattr__(self, key: str) -> Any:
        return getattr(self._log, key)

    def __len__(self) -> int:
        return len(self._log)


def with_imu_profile(log: Any, profile: str) -> Any:
    """A generated log with the IMU that ``bench.synth`` draws for it under another
    profile (``in_flight``: vibration, bias, scale, time offset; its stated spec in
    calib): the same flight, frames and front-end measurements, another IMU. Drawn from
    the log's own spec and seed (the generator's IMU stream)."""
    from bench.logio import SensorSeries
    from bench.synth.generate import T0_NS, _imu, _make_motion, spec_from_meta

    spec = dataclasses.replace(spec_from_meta(log.meta), imu_profile=profile)
    motion = _make_motion(spec)
    rng_imu = np.random.default_rng(np.random.SeedSequence(spec.seed).spawn(5)[1])
    t, vals, _, stated, _ = _imu(spec, motion, float(motion.duration_s), rng_imu)
    imu = SensorSeries(T0_NS + np.round(t * 1e9).astype(np.int64), vals)
    return _ImuSwapped(log, imu, dataclasses.replace(log.calib, imu=stated))


def fuse_one(path: str, fusion: Mapping[str, Any], fpc: Mapping[str, float] | None = None,
             drop_cov: bool = False, imu_profile: str | None = None) -> dict[str, Any]:
    """Metrics and fusion counts of one stored (log, method) under ``fusion`` (``fpc``:
    its covariance weights, :func:`fpc_weights`; ``imu_profile``: the log's IMU drawn
    again under that profile, :func:`with_imu_profile`)."""
    rec = _load(Path(path))
    log = open_log(rec["log"])
    if imu_profile is not None:
        log = with_imu_profile(log, imu_profile)
    res = run_backend(log, _adjusted(rec, fpc=fpc, drop_cov=drop_cov), fusion)
    m = {**evaluate(res, log.groundtruth), **_consistency(res, log)}
    keep = ("nees_mean", "nees_frac_in_95", "vel_rmse_mps", "meas_vel_rmse_mps", "pos_rmse_m",
            "n_cam_rejected", "n_cam_forced", "n_range_rejected", "n_range_forced",
            "cam_reject_frac", "cam_nis_out95_frac", "nis_cam_mean", "nees_p_mean",
            "nees_v_mean", "nees_att_mean", "nees_p_median", "nees_v_median",
            "nees_att_median", "meas_nis_mean", "meas_nis_median", "meas_bias_nis",
            "meas_err_rms_mps", "meas_sigma_rms_mps", "meas_lag1_corr")
    return {"log": log.name, "method": rec["method"], **{k: m.get(k) for k in keep},
            "cam_scale_median": res.stats.get("cam_scale_median")}


def _truth(res: Any, log: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(F, 2)`` true planar camera velocity (the frame interval's mean: trapezoid of the
    ground-truth velocity, at the frame's attitude; NaN at frame 0) and ``(F,)`` ok."""
    from bench.fusion.eskf import quat_to_R_batch
    from bench.metrics import resample

    gt, ok = resample(log.groundtruth, res.t_ns)
    out = np.full((len(res.t_ns), 2), np.nan)
    idx = np.nonzero(ok)[0]
    keep = np.isin(idx - 1, idx)
    k1 = idx[keep]
    vel = dict(zip(idx.tolist(), gt.v_world_mps, strict=True))
    v_mean = np.array([0.5 * (vel[k] + vel[k - 1]) for k in k1.tolist()]).reshape(-1, 3)
    R_cb = np.asarray(log.calib.camera.R_body_camera, dtype=float).T
    R_wb = quat_to_R_batch(gt.q_world_body[keep])
    out[k1] = np.einsum("ij,nkj,nk->ni", R_cb, R_wb, v_mean)[:, :2]
    return out, np.isfinite(out[:, 0])


#: The filter frames_one reads each frame's z from (its gyro-bias and attitude enter z):
#: v0.3's conservative camera noise, fixed here so that a calibration does not depend on
#: the defaults it produces.
READING_FILTER = {"cam_floor_px": 0.3, "cam_default_px": 0.6}


def frames_one(path: str, fusion: Mapping[str, Any], drop_cov: bool = False
               ) -> dict[str, Any]:
    """Per-frame pieces of the camera covariance of one stored (log, method), for a fit
    against the truth without re-running the filter: the error ``e = z - z_true``
    ``(F, 2)``, the covariance with no floor and no correlations ``base`` ``(F, 2, 2)``,
    the displacement part ``A = J_d cov_disp J_d^T`` (what the feature correlation
    scales), ``B = J_d J_d^T`` (what a floor of 1 px adds) and ``n_tracked``."""
    from bench.backend import resolve_conf

    rec = _load(Path(path))
    log = open_log(rec["log"])
    # the filter runs with its floor (without one it is overconfident, diverges, and its
    # gyro-bias and attitude estimates, which enter z, go wrong); the floor is then
    # taken out of the covariance again
    # (and the covariance as reported: no innovation-based scale, which would fold the
    # filter's innovations into what is calibrated against the truth)
    conf = {**READING_FILTER, **fusion, "cam_feature_corr": 0.0, "cam_time_corr": 0.0,
            "cam_outlier_pull": False, "cam_median_gap": False, "cam_adapt": False}
    floor = resolve_conf(log, conf)["cam_default_px" if drop_cov else "cam_floor_px"]
    res = run_backend(log, _adjusted(rec, fpc=None, drop_cov=drop_cov), conf)
    z_true, ok = _truth(res, log)
    cam = log.calib.camera
    dt = np.r_[np.nan, np.diff(res.t_ns) * 1e-9]
    jd = (res.h_m / dt)[:, None] * np.array([1.0 / cam.fx, 1.0 / cam.fy])  # |diag J_d|
    B = np.einsum("fi,ij->fij", jd ** 2, np.eye(2))
    ms = _adjusted(rec, fpc=None, drop_cov=drop_cov)
    cd = np.array([np.zeros((2, 2)) if m.cov_disp_px2 is None else m.cov_disp_px2
                   for m in ms])
    A = jd[:, :, None] * cd * jd[:, None, :]
    # fpc: its covariance's pieces at unit weight (peak term, yaw smear), for step 2
    pk, yaw = np.zeros((len(ms), 2, 2)), np.zeros((len(ms), 2, 2))
    for i, m in enumerate(ms):
        if rec["method"] == "fpc" and m.valid and "cov_yaw_u_px2" in m.diagnostics:
            from methods.fpc.estimator import covariance_pieces

            pk[i], yaw[i] = covariance_pieces(m.diagnostics)
    A_pk = jd[:, :, None] * pk * jd[:, None, :]
    Y = jd[:, :, None] * yaw * jd[:, None, :]
    n = np.array([m.n_tracked for m in ms], dtype=float)
    from bench.fusion.noise import mean_flow_pull_px

    pull = np.array([np.zeros(2) if m.flow_px is None or m.points_px is None else
                     mean_flow_pull_px(m.points_px, m.flow_px) for m in ms]) * jd
    from bench.backend import median_gap_px

    # the mean-median gap, where the back-end adds it (cam_median_gap)
    use_gap = resolve_conf(log, fusion)["cam_median_gap"]
    gap = np.array([np.zeros(2) if not use_gap or m.flow_px is None or m.points_px is None
                    else median_gap_px(m.points_px, m.flow_px) for m in ms]) * jd
    good = ok & np.all(np.isfinite(res.v_camera_mps), axis=1) & np.isfinite(res.h_m)
    good &= np.all(np.isfinite(res.cov_camera_mps2.reshape(-1, 4)), axis=1)
    return {"log": log.name, "method": rec["method"], "e": (res.v_camera_mps - z_true)[good],
            "base": (res.cov_camera_mps2 - floor ** 2 * B)[good], "A": A[good], "B": B[good],
            "n": n[good], "z": res.v_camera_mps[good], "pull": pull[good], "gap": gap[good],
            "A_pk": A_pk[good], "Y": Y[good], "frame": np.nonzero(good)[0],
            "dt_s": float(np.nanmedian(dt))}


def fuse_many(files: Sequence[Path], fusion: Mapping[str, Any], *,
              fpc: Mapping[str, float] | None = None, drop_cov: bool = False,
              jobs: int = 2, imu_profile: str | None = None) -> list[dict[str, Any]]:
    args = [(str(f), dict(fusion), fpc, drop_cov, imu_profile) for f in files]
    if jobs <= 1:
        return [fuse_one(*a) for a in args]
    with ProcessPoolExecutor(jobs) as pool:
        return list(pool.map(fuse_one, *zip(*args, strict=True)))


def _files(folder: Path, methods: Sequence[str]) -> list[Path]:
    files = sorted(p for p in folder.glob("*.npz") if p.stem.split("__")[-1] in methods)
    if not files and any(folder.glob("*.pkl")):
        sys.exit(f"{folder}: measurements pickled by an older version of this script (not "
                 "loaded: a pickle can run code); if the folder is yours, convert it once: "
                 f"python scripts/fusion_calibrate.py convert {folder} --trust-pickles")
    return files


def convert(args: argparse.Namespace) -> int:
    """An older version's pickled measurements (``*.pkl``) rewritten as ``.npz``."""
    import pickle

    if not args.trust_pickles:
        sys.exit("loading a pickle runs its code: pass --trust-pickles for a folder you made")
    n = 0
    for p in sorted(Path(args.meas).glob("*.pkl")):
        with open(p, "rb") as f:
            rec = pickle.load(f)  # noqa: S301 - the user vouched for the folder
        atomic_write_bytes(p.with_suffix(".npz"), encode(rec))
        p.unlink()
        n += 1
    print(f"{n} converted in {args.meas}")
    return 0


#: Median of a chi-square with 2 dof: the per-frame NIS's expected median.
MEDIAN_CHI2_2 = 1.3863
#: The calibration's grids.
GRID_FEATURE_CORR = (0.0, 0.02, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)
GRID_FLOOR_PX = (0.0, 0.01, 0.02, 0.03, 0.05, 0.1, 0.2, 0.3)
GRID_DEFAULT_PX = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8)
GRID_FPC_K = (0.0, 1.0, 2.0, 3.0, 5.0, 8.0)
GRID_FPC_FLOOR_PX = (0.0, 0.1, 0.15, 0.2, 0.25, 0.3)
GRID_FPC_YAW_K = (0.0, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0)


def _fpc_R(d: Mapping[str, Any], k: float, floor: float, yaw_k: float) -> np.ndarray:
    """fpc's per-frame covariance (no time factor) under these weights, from frames_one's
    pieces: ``base + k^2 A_pk + floor^2 B + yaw_k^2 Y``."""
    return d["base"] + k ** 2 * d["A_pk"] + floor ** 2 * d["B"] + yaw_k ** 2 * d["Y"]


def _fpc_grid(frames: Sequence[Mapping[str, Any]]
              ) -> tuple[tuple[float, float, float], list[dict[str, Any]]]:
    """``(cov_k, cov_floor_px, cov_yaw_k)`` minimising the mean over logs of
    ``log(median NIS / 1.386)^2`` (as :func:`_grid`), and the trace."""
    trace = []
    for k in GRID_FPC_K:
        for f in GRID_FPC_FLOOR_PX:
            for y in GRID_FPC_YAW_K:
                if k == f == y == 0:
                    continue
                logs = [math.log(np.median(_frame_nis(d, _fpc_R(d, k, f, y))) / MEDIAN_CHI2_2)
                        for d in frames]
                trace.append({"x": [k, f, y], "objective": float(np.mean(np.square(logs))),
                              "bias": float(np.mean(logs))})
    best = min(trace, key=lambda t: t["objective"])
    return tuple(best["x"]), trace


def _frame_R(d: Mapping[str, Any], corr: float, floor: float) -> np.ndarray:
    """The per-frame covariance (no time factor) with these values, from frames_one's
    pieces: ``base + c (n - 1) A + floor^2 B + p p^T + g g^T`` (``g`` the mean-median
    gap, zero unless ``cam_median_gap``)."""
    pp = np.einsum("fi,fj->fij", d["pull"], d["pull"])
    pp = pp + np.einsum("fi,fj->fij", d["gap"], d["gap"])
    return (d["base"] + corr * np.maximum(d["n"] - 1, 0)[:, None, None] * d["A"]
            + floor ** 2 * d["B"] + pp)


def _frame_nis(d: Mapping[str, Any], R: np.ndarray) -> np.ndarray:
    return np.einsum("fi,fij,fj->f", d["e"], np.linalg.inv(R), d["e"])


def _lag1(d: Mapping[str, Any], R: np.ndarray) -> float:
    w = d["e"] / np.sqrt(np.diagonal(R, axis1=1, axis2=2))
    return float(np.mean([np.corrcoef(w[1:, a], w[:-1, a])[0, 1] for a in range(2)]))


#: Lags (s) over which step 4 fits the slow error's autocorrelation, and its grids.
ACF_MAX_LAG_S = 1.0
GRID_BIAS_FRAC = tuple(round(0.05 * i, 2) for i in range(19))
GRID_BIAS_TAU_S = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0)


def _acf(d: Mapping[str, Any], R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lags in frames, autocorrelation)`` of ``e / sigma`` (mean of the two axes), at
    lags 1 .. ``ACF_MAX_LAG_S``; pairs of frames both fused (a gap is not bridged)."""
    w = d["e"] / np.sqrt(np.diagonal(R, axis1=1, axis2=2))
    w = np.clip(w, -5.0, 5.0)  # one gross error does not set the correlation
    frame = np.asarray(d["frame"])  # increasing frame indices of the fused frames
    n_lag = max(1, int(round(ACF_MAX_LAG_S / d["dt_s"])))
    lags, acf = [], []
    for lag in range(1, n_lag + 1):
        b = np.minimum(np.searchsorted(frame, frame + lag), len(frame) - 1)
        a = np.nonzero(frame[b] == frame + lag)[0]  # frames whose frame + lag was fused
        if len(a) < 20:
            break
        b = b[a]
        acf.append(np.mean([np.corrcoef(w[a, k], w[b, k])[0, 1] for k in range(2)]))
        lags.append(lag)
    return np.array(lags), np.array(acf)


def _bias_grid(acfs: Sequence[tuple[np.ndarray, np.ndarray, float]], rho: float
               ) -> tuple[tuple[float, float], list[dict[str, Any]]]:
    """``(cam_bias_frac f, cam_bias_tau_s tau)`` whose autocorrelation
    ``(1 - f) rho^L + f exp(-L dt / tau)`` (lag ``L`` frames; ``rho`` the lag-1 factor's
    value) is nearest the measured ones: least absolute deviation over every (log,
    method, lag), robust to a log whose error is one long bias."""
    trace = []
    for f in GRID_BIAS_FRAC:
        for tau in GRID_BIAS_TAU_S:
            if f == 0 and tau != GRID_BIAS_TAU_S[0]:
                continue
            dev = [np.abs((1 - f) * rho ** lags + f * np.exp(-lags * dt / tau) - acf)
                   for lags, acf, dt in acfs]
            trace.append({"x": [f, tau], "objective": float(np.mean(np.concatenate(dev)))})
    best = min(trace, key=lambda t: t["objective"])
    return (best["x"][0], best["x"][1]), trace


def _grid(frames: Sequence[Mapping[str, Any]], points: Sequence[tuple[float, float]],
          *, pull: bool = True) -> tuple[tuple[float, float], list[dict[str, float]]]:
    """The grid point minimising the mean of ``log(median NIS / 1.386)^2``, and the trace."""
    trace = []
    for corr, floor in points:
        logs = []
        for d in frames:
            dd = d if pull else {**d, "pull": np.zeros_like(d["pull"]),
                                 "gap": np.zeros_like(d["gap"])}
            logs.append(math.log(np.median(_frame_nis(dd, _frame_R(dd, corr, floor)))
                                 / MEDIAN_CHI2_2))
        trace.append({"x": [corr, floor], "objective": float(np.mean(np.square(logs))),
                      "bias": float(np.mean(logs))})
    best = min(trace, key=lambda t: t["objective"])
    return (best["x"][0], best["x"][1]), trace


def calibrate(args: argparse.Namespace) -> int:
    folder = Path(args.meas)
    base = _overrides(args.set)
    files = _files(folder, (*TRACKED, "fpc"))
    a = [(str(f), base, f.stem.endswith("__fpc")) for f in files]
    with ProcessPoolExecutor(max(args.jobs, 1)) as pool:
        frames = list(pool.map(frames_one, *zip(*a, strict=True)))
    tracked = [d for d in frames if d["method"] in TRACKED]
    fpc = [d for d in frames if d["method"] == "fpc"]
    (corr, floor), t1 = _grid(tracked, [(c, f) for c in GRID_FEATURE_CORR
                                        for f in GRID_FLOOR_PX])
    print(f"1. cam_feature_corr {corr:g}, cam_floor_px {floor:g} "
          f"(objective {min(t['objective'] for t in t1):.3f})", flush=True)
    (_, dflt), t2 = _grid(fpc, [(0.0, x) for x in GRID_DEFAULT_PX], pull=False)
    (fk, ff, fy), t3 = _fpc_grid(fpc)
    print(f"2. cam_default_px {dflt:g} on fpc without its covariance; fpc's own: cov_k "
          f"{fk:g}, cov_floor_px {ff:g}, cov_yaw_k {fy:g} "
          f"(objective {min(t['objective'] for t in t3):.3f})", flush=True)
    per_log, lags, acfs = [], [], []
    for d in frames:
        R = (_fpc_R(d, fk, ff, fy) if d["method"] == "fpc" else _frame_R(d, corr, floor))
        nis = _frame_nis(d, R)
        lag = _lag1(d, R)
        lags.append(lag)
        acfs.append((*_acf(d, R), d["dt_s"]))
        per_log.append({"log": d["log"], "method": d["method"], "n_frames": len(nis),
                        "nis_median_ratio": float(np.median(nis) / MEDIAN_CHI2_2),
                        "nis_mean_half": float(np.mean(nis) / 2), "lag1": lag,
                        "acf": [round(float(x), 4) for x in acfs[-1][1]],
                        "dt_s": d["dt_s"]})
    rho = float(np.median(lags))
    print(f"3. cam_time_corr {rho:.3f} (median lag-1 over {len(lags)} logs x methods)")
    (bf, btau), t4 = _bias_grid(acfs, round(rho, 2))
    print(f"4. cam_bias_frac {bf:g}, cam_bias_tau_s {btau:g} (autocorrelation up to "
          f"{ACF_MAX_LAG_S:g} s; mean absolute deviation "
          f"{min(t['objective'] for t in t4):.3f}, "
          f"{next(t['objective'] for t in t4 if t['x'][0] == 0):.3f} without)")
    out = {"suite": folder.name, "settings": base,
           "chosen": {"cam_feature_corr": corr, "cam_floor_px": floor,
                      "cam_default_px": dflt, "cam_time_corr": round(rho, 2),
                      "cam_bias_frac": bf, "cam_bias_tau_s": btau,
                      "fpc.cov_k": fk, "fpc.cov_floor_px": ff, "fpc.cov_yaw_k": fy},
           "grid_tracked": t1, "grid_fpc": t2, "grid_fpc_cov": t3, "grid_bias": t4,
           "per_log": per_log}
    print(json.dumps(out["chosen"]))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    if args.store:
        from bench.fusion.tables import data_path

        data_path(args.store).write_text(json.dumps(out, indent=1) + "\n")
        print(f"stored {data_path(args.store)}")
    return 0


def fuse(args: argparse.Namespace) -> int:
    folder = Path(args.meas)
    methods = args.methods.split(",") if args.methods else ("orb_lk", "fpc", "ours")
    fpc = fpc_weights(args.fpc_k, args.fpc_floor, args.fpc_yaw_k)  # defaults unless given
    rows = fuse_many(_files(folder, methods), _overrides(args.set), fpc=fpc,
                     drop_cov=args.drop_cov, jobs=args.jobs, imu_profile=args.imu_profile)
    cols = ("nees_mean", "nees_frac_in_95", "vel_rmse_mps", "meas_vel_rmse_mps",
            "n_cam_rejected", "n_cam_forced", "n_range_rejected")
    if args.diag:
        cols = ("nees_mean", "nees_p_mean", "nees_v_mean", "nees_att_mean", "nees_v_median",
                "meas_nis_mean", "meas_nis_median", "meas_bias_nis", "meas_lag1_corr",
                "meas_err_rms_mps", "meas_sigma_rms_mps", "n_cam_rejected", "n_cam_forced")
    print("| log | method | " + " | ".join(cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    for r in sorted(rows, key=lambda r: (r["method"], r["log"])):
        print(f"| {r['log']} | {r['method']} | " + " | ".join(
            f"{float(r[c]):.4g}" if r.get(c) is not None else "-" for c in cols) + " |")
    for meth in methods:
        rs = [r for r in rows if r["method"] == meth]
        if rs:
            worse = sum(r["vel_rmse_mps"] > r["meas_vel_rmse_mps"] for r in rs)
            nn = [r["nees_mean"] / 9 for r in rs]
            print(f"{meth}: nees_mean/9 mean {np.mean(nn):.3f} median {np.median(nn):.3f} "
                  f"(in [0.5, 2] on {sum(0.5 <= x <= 2 for x in nn)}/{len(rs)} logs), "
                  f"rejected cam {sum(r['n_cam_rejected'] for r in rs):.0f} "
                  f"range {sum(r['n_range_rejected'] for r in rs):.0f}, "
                  f"mean vel_rmse {np.mean([r['vel_rmse_mps'] for r in rs]):.4f} "
                  f"raw {np.mean([r['meas_vel_rmse_mps'] for r in rs]):.4f}, "
                  f"fused worse than raw on {worse}/{len(rs)} logs")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    if args.store:
        from bench.fusion.tables import data_path
        from bench.machine import git_commit

        man = folder / "manifest.json"
        mf = json.loads(man.read_text()) if man.is_file() else {}
        rec = {"suite": folder.name, "settings": _overrides(args.set), "fpc": fpc,
               "drop_cov": bool(args.drop_cov), "commit": mf.get("commit"),
               "imu_profile": args.imu_profile,
               "remeasured": [f"{u['methods']} at {u['commit']}" for u in mf.get("updates", [])],
               "fused_commit": git_commit(),
               "rows": sorted(rows, key=lambda r: (r["method"], r["log"]))}
        dest = data_path(args.store)
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.with_suffix(".tmp").write_text(json.dumps(rec, indent=1) + "\n")
        dest.with_suffix(".tmp").replace(dest)
        print(f"stored {dest}")
    return 0


def render_doc(args: argparse.Namespace) -> int:
    from bench.fusion.tables import write_doc

    names = write_doc(args.doc)
    print(f"{args.doc}: rendered {', '.join(names) or 'no fusion-* block'}")
    return 0


def _overrides(items: Sequence[str] | None) -> dict[str, Any]:
    import yaml

    out = {}
    for item in items or ():
        key, _, value = item.partition("=")
        out[key.removeprefix("fusion.")] = yaml.safe_load(value)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("measure", help="run the front-ends once, store their measurements")
    p.add_argument("--suite", required=True)
    p.add_argument("--methods", default="orb_lk,fpc,ours")
    p.add_argument("--out", default="reports/fusion_meas")
    p.add_argument("--max-frames", type=int)
    p.add_argument("--match", help="only logs whose name contains one of these (a,b,...)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--reverse", action="store_true", help="logs in reverse order")
    p.add_argument("--conf", action="append",
                   help="METHOD.KEY=VALUE: a method parameter (repeatable), e.g. "
                   "ours.weights=methods/ours/weights/ours_v2.pt")
    for name, helptext in (("calibrate", "choose the noise defaults on stored measurements"),
                           ("fuse", "re-fuse stored measurements, print the metrics")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("meas", help="folder of stored measurements (DIR/<suite>)")
        p.add_argument("--set", action="append", help="fusion.key=value (repeatable)")
        p.add_argument("--jobs", type=int, default=2)
        p.add_argument("--json")
        if name == "fuse":
            for opt, key in (("--fpc-k", "cov_k"), ("--fpc-floor", "cov_floor_px"),
                             ("--fpc-yaw-k", "cov_yaw_k")):
                p.add_argument(opt, type=float, help=f"fpc.{key} (default the plug-in's)")
        if name == "calibrate":
            p.add_argument("--store", metavar="NAME",
                           help="write the result to docs/data/fusion_NAME.json")
        if name == "fuse":
            p.add_argument("--methods")
            p.add_argument("--store", metavar="NAME",
                           help="write the rows to docs/data/fusion_NAME.json (the docs' "
                           "fusion blocks render from it)")
            p.add_argument("--diag", action="store_true",
                           help="NEES per state block and the measurement against the truth")
            p.add_argument("--imu-profile", choices=("datasheet", "in_flight"),
                           help="the generated logs' IMU drawn again under this profile "
                                "(bench.synth; same flight, frames and measurements)")
            p.add_argument("--drop-cov", action="store_true",
                           help="remove the methods' covariance (the default noise applies)")
    p = sub.add_parser("render", help="re-render a doc's fusion-* blocks from docs/data")
    p.add_argument("--doc", default="docs/backend.md")
    p = sub.add_parser("convert", help="rewrite an older version's *.pkl measurements as .npz")
    p.add_argument("meas", help="folder of stored measurements (DIR/<suite>)")
    p.add_argument("--trust-pickles", action="store_true",
                   help="required: the folder is yours (loading a pickle runs its code)")
    p = sub.add_parser("from-run", help="a bench run's stored front-end passes as a "
                       "measurement folder (no front-end runs again)")
    p.add_argument("run", help="run directory of `bench run` (its measurements/)")
    p.add_argument("--out", required=True, help="DIR: passes go to DIR/<log>/")
    p.add_argument("--trial", type=int, default=0, help="the trial taken per method")
    args = ap.parse_args(argv)
    return {"measure": measure, "calibrate": calibrate, "fuse": fuse,
            "render": render_doc, "convert": convert, "from-run": from_run}[args.cmd](args)


def from_run(args: argparse.Namespace) -> int:
    """Every ok result's stored pass of a ``bench run`` (trial ``--trial``) written as
    ``DIR/<log>/<log>__<method>.npz``, the same files ``measure`` writes, so that
    ``fuse`` re-fuses a run's front-ends under any settings (a real flight: the
    methods ran once, with the runner)."""
    from bench.machine import git_commit
    from bench.results import ResultStore

    store = ResultStore(Path(args.run))
    n = 0
    for r in store.all():
        if r.get("status") != "ok" or int(r.get("trial", 0)) != args.trial:
            continue
        rec = store.get_measurements(r["mkey"])
        if rec is None:
            print(f"{r['log']['name']} {r['method']['name']}: no stored pass", flush=True)
            continue
        out = Path(args.out) / safe_component(Path(r["log"]["path"]).name, "log name")
        out.mkdir(parents=True, exist_ok=True)
        man = out / "manifest.json"
        if not man.is_file():
            man.write_text(json.dumps({"commit": git_commit(), "methods": "from-run",
                                       "run": str(args.run)}, indent=1))
        ms = rec["measurements"]
        dest = out / safe_component(f"{r['log']['name']}__{r['method']['name']}.npz",
                                    "log name")
        atomic_write_bytes(dest, encode({"log": r["log"]["path"], "method": rec["method"],
                                         "n_frames": len(ms), "measurements": ms}))
        n += 1
    print(f"{n} passes -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
