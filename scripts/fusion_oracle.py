"""The back-end alone: fuse an exact-flow front-end on a generated log and see what is left.

A grid of points on every frame, their exact flow into the next frame
(:class:`bench.exactflow.ExactFlow`) plus white pixel noise of ``--sigma-px``, reported
as such (``cov_disp_px2 = sigma^2 / N``): a front-end without bias, blur or failures.
Whatever the fusion still gets wrong here is the back-end's (observability, model).
Printed per setting: fused and raw planar velocity RMSE, the mean 9-state NEES / 9, the
velocity error in the body frame (what the camera sees) and the final yaw error against
the filter's 1-sigma::

    python scripts/fusion_oracle.py datasets/cache/default/spiral_0.5mps_normal
    python scripts/fusion_oracle.py LOG --set cam_bias_frac=0 --set cam_time_corr=0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def oracle_measurements(log, sigma_px: float, seed: int = 0) -> list:
    """One :class:`bench.estimator.Measurement` per frame from the exact flow of a 12 x 8
    grid (40 px from the border) plus ``N(0, sigma_px)`` per feature and axis."""
    from bench.estimator import Measurement
    from bench.exactflow import ExactFlow

    ex = ExactFlow.from_log(log)
    if ex is None:
        raise SystemExit(f"{log.name}: no truth.npz (not a generated log)")
    w, h = ex.image_size
    gx, gy = np.meshgrid(np.linspace(40, w - 40, 12), np.linspace(40, h - 40, 8))
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    rng = np.random.default_rng(seed)
    out = [Measurement.invalid(int(log.frame_t_ns[0]))]
    for k in range(1, len(ex)):
        flow = ex.map(k - 1, k, pts) - pts
        ok = np.all(np.isfinite(flow), axis=1)
        n = int(ok.sum())
        f = flow[ok] + rng.normal(0.0, sigma_px, (n, 2))
        out.append(Measurement(t_ns=int(log.frame_t_ns[k]), valid=n >= 8,
                               disp_px=f.mean(axis=0), n_detected=n, n_selected=n,
                               n_tracked=n, points_px=pts[ok], flow_px=f,
                               cov_disp_px2=np.eye(2) * sigma_px ** 2 / max(n, 1)))
    return out


def summarise(log, ms: list, fusion: dict) -> dict[str, float]:
    from bench.backend import run_backend
    from bench.fusion.eskf import quat_to_R_batch
    from bench.metrics import attitude_error, evaluate, resample

    res = run_backend(log, ms, fusion)
    m = evaluate(res, log.groundtruth)
    est = res.estimate
    gt, ok = resample(log.groundtruth, est.t_ns)
    R_gt, R_est = quat_to_R_batch(gt.q_world_body), quat_to_R_batch(est.q_world_body[ok])
    vb_err = (np.einsum("nji,nj->ni", R_est, est.v_world_mps[ok])
              - np.einsum("nji,nj->ni", R_gt, gt.v_world_mps))
    yaw = attitude_error(est.q_world_body[ok], gt.q_world_body)[:, 2]
    return {"fused": m["vel_rmse_mps"], "raw": m["meas_vel_rmse_mps"],
            "nees9": m["nees_mean"] / 9,
            "body": float(np.sqrt(np.mean(np.sum(vb_err[:, :2] ** 2, axis=1)))),
            "yaw_end": float(yaw[-1]), "yaw_sigma_end": float(np.sqrt(res.P[ok][-1][8, 8]))}


def main(argv: list[str] | None = None) -> None:
    import yaml

    from bench.logio import open_log

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", type=Path)
    p.add_argument("--sigma-px", type=float, default=0.3)
    p.add_argument("--set", action="append", default=[], help="fusion.key=value")
    a = p.parse_args(argv)
    fusion = {}
    for item in a.set:
        key, _, value = item.partition("=")
        fusion[key.removeprefix("fusion.")] = yaml.safe_load(value)
    log = open_log(a.log)
    s = summarise(log, oracle_measurements(log, a.sigma_px), fusion)
    print(f"{log.name} (exact flow + {a.sigma_px:g} px, fusion {fusion or 'defaults'}): "
          f"fused {s['fused']:.4f} m/s, raw {s['raw']:.4f} m/s, NEES/9 {s['nees9']:.2f}, "
          f"body-frame planar velocity error {s['body']:.4f} m/s, final yaw error "
          f"{1e3 * s['yaw_end']:+.0f} mrad (1-sigma {1e3 * s['yaw_sigma_end']:.0f})")


if __name__ == "__main__":
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    main()
