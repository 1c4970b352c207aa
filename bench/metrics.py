"""Accuracy metrics: RMSE (thesis eq. 30), drift per travelled metre, NEES.

Ground truth is resampled to the estimate's timestamps by interpolation (linear for
position and velocity, slerp for attitude), never nearest neighbour; an estimate
sample is dropped unless both bracketing ground-truth samples lie within ``max_gap_s``
(or it coincides with one), so nothing is interpolated across a mocap dropout.

Metric keys returned by :func:`evaluate` / :func:`evaluate_trajectories`
(documented in docs/backend.md): ``pos_rmse_m`` (3-D), ``pos_rmse_xy_m`` (planar),
``pos_rmse_{x,y,z}_m``, ``vel_rmse_mps`` (planar), ``vel_rmse_{x,y,z}_mps``,
``meas_vel_rmse_mps`` and ``meas_vel_rmse_{x,y}_mps`` (the camera measurement chained to
the world, before fusion; scored against the frame interval's mean velocity when it is a
flow), ``n_meas``, ``drift_pct``, ``path_length_m``, ``nees_mean``
(9 dof: p, v, attitude), ``nees_pos_mean`` (3 dof), ``nees_frac_in_95``, ``n_samples``,
``duration_s``, ``align`` (method name), ``align_scale``; from the back-end's gate
(:func:`evaluate` only): ``n_cam_rejected``, ``n_cam_forced``, ``cam_reject_frac``,
``cam_nis_out95_frac``, ``nis_cam_mean``, and the same for ``range``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import chi2

from bench.align import compute_alignment
from bench.errors import BenchError
from bench.frames import quat_wxyz_to_matrix
from bench.trajectory import Trajectory

if TYPE_CHECKING:
    from bench.backend import BackendResult

#: Sub-trajectory lengths for drift, as fractions of the evaluated path length.
DRIFT_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)
#: Drift is NaN when the path is shorter than this (per-metre figures explode).
MIN_DRIFT_PATH_M = 0.5


def resample(gt: Trajectory, t_ns: np.ndarray, *,
             max_gap_s: float | None = 0.05) -> tuple[Trajectory, np.ndarray]:
    """Ground truth interpolated at ``t_ns``.

    Args:
        gt: ground-truth trajectory (strictly increasing ``t_ns``).
        t_ns: ``(N,)`` int64 query times.
        max_gap_s: largest allowed distance to each bracketing sample; None: no limit.

    Returns:
        ``(trajectory at t_ns[mask], mask (N,) bool)``.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    g = np.asarray(gt.t_ns, dtype=np.int64)
    if len(g) == 0:
        raise BenchError("ground truth is empty")
    i = np.clip(np.searchsorted(g, t_ns, side="right") - 1, 0, len(g) - 1)
    j = np.minimum(i + 1, len(g) - 1)
    inside = (t_ns >= g[0]) & (t_ns <= g[-1])
    exact = g[i] == t_ns
    if max_gap_s is None:
        near = np.ones(len(t_ns), bool)
    else:
        gap_ns = max_gap_s * 1e9
        near = ((t_ns - g[i]) <= gap_ns) & ((g[j] - t_ns) <= gap_ns)
    mask = inside & (exact | near)
    tq = t_ns[mask]
    # float seconds relative to the first GT sample keep ns resolution for epoch clocks
    gs = (g - g[0]) * 1e-9
    ts = (tq - g[0]) * 1e-9
    p = np.stack([np.interp(ts, gs, gt.p_world_m[:, k]) for k in range(3)], axis=1)
    v = None
    if gt.v_world_mps is not None:
        v = np.stack([np.interp(ts, gs, gt.v_world_mps[:, k]) for k in range(3)], axis=1)
    if len(g) == 1:
        q = np.repeat(gt.q_world_body, len(tq), axis=0)
    else:
        rot = Rotation.from_quat(gt.q_world_body[:, [1, 2, 3, 0]])
        q = Slerp(gs, rot)(ts).as_quat()[:, [3, 0, 1, 2]] if len(tq) else np.zeros((0, 4))
    return Trajectory(tq, p, q.reshape(-1, 4), v), mask


def rmse(err: np.ndarray) -> float:
    """Thesis eq. 30: ``sqrt(mean_k ||e_k||^2)`` of ``(N, d)`` or ``(N,)`` errors; NaN if empty."""
    e = np.asarray(err, dtype=float)
    if e.shape[0] == 0:
        return float("nan")
    e = e.reshape(e.shape[0], -1)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def attitude_error(q_est: np.ndarray, q_gt: np.ndarray) -> np.ndarray:
    """``(N, 3)`` local attitude error ``Log(R_est^T R_gt)`` (rad), the EKF's convention."""
    R_e = quat_wxyz_to_matrix(q_est)
    R_g = quat_wxyz_to_matrix(q_gt)
    return Rotation.from_matrix(np.swapaxes(R_e, -1, -2) @ R_g).as_rotvec()


def relative_drift(p_est: np.ndarray, p_gt: np.ndarray, *,
                   fractions: tuple[float, ...] = DRIFT_FRACTIONS,
                   min_path_m: float = MIN_DRIFT_PATH_M) -> tuple[float, float]:
    """Relative position error per travelled metre over sub-trajectories, in percent.

    For every start sample and every length ``L = f * path_length``, the sub-trajectory
    ends at the first sample whose travelled ground-truth distance reaches ``L``; its error
    is ``|| (p_est[j] - p_est[i]) - (p_gt[j] - p_gt[i]) || / travelled(i, j)``. The drift
    is the mean over all of them, times 100 (world frame; no re-alignment at the start).

    Returns:
        ``(drift_pct, path_length_m)``; drift is NaN for paths under ``min_path_m``.
    """
    step = np.linalg.norm(np.diff(p_gt, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    total = float(cum[-1]) if len(cum) else 0.0
    if total < min_path_m:
        return float("nan"), total
    ratios = []
    for f in fractions:
        j = np.searchsorted(cum, cum + f * total, side="left")
        ok = j < len(cum)
        i, j = np.nonzero(ok)[0], j[ok]
        if len(i) == 0:
            continue
        d_err = (p_est[j] - p_est[i]) - (p_gt[j] - p_gt[i])
        ratios.append(np.linalg.norm(d_err, axis=1) / (cum[j] - cum[i]))
    if not ratios:
        return float("nan"), total
    return float(np.mean(np.concatenate(ratios)) * 100.0), total


def nees(err: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``e^T P^-1 e`` of ``(N, d)`` errors, ``(N, d, d)`` P."""
    sol = np.linalg.solve(P, err[..., None])[..., 0]
    return np.einsum("nd,nd->n", err, sol)


def evaluate_trajectories(est: Trajectory, gt: Trajectory, *, align: str = "none",
                          max_gap_s: float = 0.05, P: np.ndarray | None = None,
                          v_meas_world_mps: np.ndarray | None = None,
                          meas_interval: bool = False) -> dict[str, float | str]:
    """Every metric of an estimated trajectory against ground truth (keys: module doc).

    Args:
        est: estimate (``v_world_mps`` optional).
        gt: ground truth, any rate; resampled to ``est.t_ns``.
        align: alignment method (:mod:`bench.align`), applied to ``est`` before errors.
        max_gap_s: see :func:`resample`.
        P: ``(N, 15, 15)`` EKF covariance at ``est.t_ns`` (for NEES, ``align="none"`` only:
            an aligned estimate no longer has that covariance).
        v_meas_world_mps: ``(N, 3)`` raw measurement in W, NaN where invalid.
        meas_interval: the measurement at sample ``i`` is the mean velocity over
            ``[t_(i-1), t_i]`` (a flow between two frames), so it is scored against the
            ground truth's mean there (the trapezoid of its velocity at both ends), not
            against the instant ``t_i``: on a curve the two differ by half an interval of
            acceleration, which would otherwise count as the front-end's error.
    """
    gt_s, mask = resample(gt, est.t_ns, max_gap_s=max_gap_s)
    n = int(mask.sum())
    if n == 0:
        raise BenchError("no estimate sample lies within the ground truth's time span "
                         f"(max gap {max_gap_s} s): are the clocks the same?")
    e = Trajectory(est.t_ns[mask], est.p_world_m[mask], est.q_world_body[mask],
                   None if est.v_world_mps is None else est.v_world_mps[mask])
    al = compute_alignment(e, gt_s, align)
    e = al.apply(e)
    dp = e.p_world_m - gt_s.p_world_m
    out: dict[str, float | str] = {
        "align": al.method, "align_scale": float(al.s), "n_samples": float(n),
        "duration_s": float((e.t_ns[-1] - e.t_ns[0]) * 1e-9),
        "pos_rmse_m": rmse(dp), "pos_rmse_xy_m": rmse(dp[:, :2]),
        "pos_rmse_x_m": rmse(dp[:, 0]), "pos_rmse_y_m": rmse(dp[:, 1]),
        "pos_rmse_z_m": rmse(dp[:, 2]),
    }
    nan = float("nan")
    if e.v_world_mps is not None and gt_s.v_world_mps is not None:
        dv = e.v_world_mps - gt_s.v_world_mps
        out.update(vel_rmse_mps=rmse(dv[:, :2]), vel_rmse_x_mps=rmse(dv[:, 0]),
                   vel_rmse_y_mps=rmse(dv[:, 1]), vel_rmse_z_mps=rmse(dv[:, 2]))
    else:
        out.update(vel_rmse_mps=nan, vel_rmse_x_mps=nan, vel_rmse_y_mps=nan,
                   vel_rmse_z_mps=nan)
    out.update(meas_vel_rmse_mps=nan, meas_vel_rmse_x_mps=nan, meas_vel_rmse_y_mps=nan,
               n_meas=0.0)
    if v_meas_world_mps is not None and gt_s.v_world_mps is not None:
        vm = al.apply_vectors(np.asarray(v_meas_world_mps)[mask])
        ref = gt_s.v_world_mps
        if meas_interval:
            t_prev = np.concatenate([est.t_ns[:1], est.t_ns[:-1]])[mask]
            g_prev, ok_prev = resample(gt, t_prev, max_gap_s=max_gap_s)
            v_prev = np.full_like(ref, np.nan)
            if g_prev.v_world_mps is not None:
                v_prev[ok_prev] = g_prev.v_world_mps
            ref = 0.5 * (ref + v_prev)
        ok = np.all(np.isfinite(vm), axis=1) & np.all(np.isfinite(ref), axis=1)
        dm = vm[ok] - ref[ok]
        out.update(meas_vel_rmse_mps=rmse(dm[:, :2]), meas_vel_rmse_x_mps=rmse(dm[:, 0]),
                   meas_vel_rmse_y_mps=rmse(dm[:, 1]), n_meas=float(ok.sum()))
    drift, path = relative_drift(e.p_world_m, gt_s.p_world_m)
    out.update(drift_pct=drift, path_length_m=path)
    out.update(nees_mean=nan, nees_pos_mean=nan, nees_frac_in_95=nan)
    if (P is not None and al.method == "none" and gt_s.v_world_mps is not None
            and e.v_world_mps is not None):
        Pm = np.asarray(P)[mask]
        err9 = np.concatenate([gt_s.p_world_m - e.p_world_m, gt_s.v_world_mps - e.v_world_mps,
                               attitude_error(e.q_world_body, gt_s.q_world_body)], axis=1)
        n9 = nees(err9, Pm[:, :9, :9])
        lo, hi = chi2.ppf([0.025, 0.975], 9)
        out.update(nees_mean=float(n9.mean()),
                   nees_pos_mean=float(nees(err9[:, :3], Pm[:, :3, :3]).mean()),
                   nees_frac_in_95=float(np.mean((n9 >= lo) & (n9 <= hi))))
    return out


def nees_per_sample(est: Trajectory, gt: Trajectory, P: np.ndarray, *,
                    max_gap_s: float = 0.05) -> np.ndarray:
    """``(N,)`` 9-dof NEES (p, v, attitude) at each of ``est.t_ns``; NaN without ground truth.

    The per-frame values whose mean is ``nees_mean`` (``align = none``).
    """
    out = np.full(len(est.t_ns), np.nan)
    gt_s, mask = resample(gt, est.t_ns, max_gap_s=max_gap_s)
    if not mask.any() or est.v_world_mps is None or gt_s.v_world_mps is None:
        return out
    err9 = np.concatenate([gt_s.p_world_m - est.p_world_m[mask],
                           gt_s.v_world_mps - est.v_world_mps[mask],
                           attitude_error(est.q_world_body[mask], gt_s.q_world_body)], axis=1)
    out[mask] = nees(err9, np.asarray(P)[mask][:, :9, :9])
    return out


def gate_metrics(stats: dict) -> dict[str, float]:
    """Innovation-test figures of a back-end result's ``stats`` (keys: module doc).

    ``*_reject_frac``: rejected / tested updates; ``*_nis_out95_frac``: tested updates
    whose NIS lies outside the two-sided 95 % chi-square band (expected 0.05).
    """
    out: dict[str, float] = {}
    for s in ("cam", "range"):
        acc, rej = stats.get(f"n_{s}_updates", 0), stats.get(f"n_{s}_rejected", 0)
        n = acc + rej
        out[f"n_{s}_rejected"] = float(rej)
        out[f"n_{s}_forced"] = float(stats.get(f"n_{s}_forced", 0))
        out[f"{s}_reject_frac"] = rej / n if n else float("nan")
        out[f"{s}_nis_out95_frac"] = (stats.get(f"n_{s}_nis_out95", 0) / n if n
                                      else float("nan"))
        out[f"nis_{s}_mean"] = float(stats.get(f"nis_{s}_mean", float("nan")))
    return out


def evaluate(result: BackendResult, gt: Trajectory, *, align: str = "none",
             max_gap_s: float = 0.05) -> dict[str, float | str]:
    """Metrics of one back-end result against ground truth (keys: module doc)."""
    # a flow measures the frame interval's mean velocity (fusion.cam_time = interval); a
    # method that gives v_camera_mps itself is taken at the frame time, as by the filter
    interval = (result.conf.get("cam_time") == "interval"
                and not result.stats.get("n_direct", 0))
    out = evaluate_trajectories(result.estimate, gt, align=align, max_gap_s=max_gap_s,
                                P=result.P, v_meas_world_mps=result.v_world_meas_mps,
                                meas_interval=interval)
    out.update(gate_metrics(result.stats))
    return out
