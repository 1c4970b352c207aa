"""The filter on a front-end whose covariance is wrong in size (issue 29) and on an IMU
whose noise is the in-flight one (issue 30): the innovation-based camera scale
(``cam_adapt``) and the process noise from the log's stated IMU spec. Each test has
today's filter (or a wrong spec) fail the check that the default passes."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_fusion import CONSISTENT, simulate
from test_fusion_noise import _disp_log

from bench.backend import run_backend
from bench.calib import ImuSpec
from bench.metrics import evaluate

#: _disp_log's flight is built with the thesis derotation and the cos-tilt altitude;
#: everything else (noise terms, bias states, gate, adaptation) at the defaults.
GEOM = {"altitude": "range_cos_tilt", "derotation": "thesis", "init_sigma_p_m": 1e-5,
        "init_sigma_v_mps": 1e-5, "init_sigma_att_rad": 1e-5}
SIGMA_PX = 0.5


def _figures(log, ms, conf) -> dict[str, float]:
    res = run_backend(log, ms, {**GEOM, **conf})
    m = evaluate(res, log.groundtruth)
    return {"nees9": m["nees_mean"] / 9, "rej": m["cam_reject_frac"],
            "fused": m["vel_rmse_mps"], "raw": m["meas_vel_rmse_mps"],
            "scale": res.stats["cam_scale_median"]}


def test_a_front_end_5x_off_its_reported_sigma_is_scaled_not_rejected():
    """Pixel errors 5x the sigma the front-end reports (a covariance calibrated on other
    images): today's filter rejects a third to a half of the camera and leaves the NEES
    band; with the adaptive scale under 5 % is rejected, the NEES is in band and the
    fused velocity beats the raw one, on every seed."""
    old, new = [], []
    for seed in range(3):
        log, ms = _disp_log(seed, lambda k: SIGMA_PX, reported_px_of_k=lambda k: SIGMA_PX / 5)
        old.append(_figures(log, ms, {"cam_adapt": False}))
        new.append(_figures(log, ms, {}))
    assert np.mean([o["rej"] for o in old]) > 0.2, old
    assert np.mean([o["nees9"] for o in old]) > 2, old
    for n in new:
        assert n["rej"] < 0.05 and 0.5 < n["nees9"] < 2 and n["fused"] <= n["raw"], new
        # the variance scale found is of the order of the truth's (25, less the time
        # factor's 3 that the back-end already applies)
        assert 3 < n["scale"] < 25, new


def test_a_calibrated_front_end_is_left_as_reported():
    """Errors at the reported sigma: the scale stays at 1 and the result is today's."""
    for seed in range(2):
        log, ms = _disp_log(seed, lambda k: SIGMA_PX)
        old, new = _figures(log, ms, {"cam_adapt": False}), _figures(log, ms, {})
        assert new["scale"] == 1.0, new
        assert abs(new["nees9"] / old["nees9"] - 1) < 0.05, (old, new)
        assert abs(new["fused"] / old["fused"] - 1) < 0.05, (old, new)


def test_gross_outliers_keep_zero_weight_under_the_scale():
    """The 5x-off front-end with 4 % of its frames 40 px off (a mismatch): the scale,
    a median, is not set by them, the gate still rejects them, and the velocity stays
    what it is without them."""
    for seed in range(2):
        log, ms = _disp_log(seed, lambda k: SIGMA_PX, reported_px_of_k=lambda k: SIGMA_PX / 5)
        bad = set(range(20, len(ms), 25))
        junk = [dataclasses.replace(m, disp_px=np.asarray(m.disp_px) + [40.0, -30.0])
                if k in bad else m for k, m in enumerate(ms)]
        clean, dirty = _figures(log, ms, {}), _figures(log, junk, {})
        res = run_backend(log, junk, {**GEOM})
        assert res.stats["n_cam_rejected"] >= len(bad) - 1, res.stats
        assert res.stats["n_cam_forced"] == 0
        assert abs(np.log(dirty["scale"] / clean["scale"])) < np.log(1.5), (clean, dirty)
        assert dirty["fused"] < 1.2 * clean["fused"], (clean, dirty)


def test_process_noise_is_the_logs_stated_imu_spec():
    """An IMU with in-flight noise (gyro 10x, accelerometer 25x the datasheet's white
    noise): a log that states the datasheet spec gives a filter far outside the NEES band
    (the camera's scale cannot absorb it, and must not); one that states the in-flight
    spec, as bench/synth's in-flight profile does, is in band with the same defaults."""
    ds = ImuSpec()
    fl = dataclasses.replace(ds, model="in flight",
                             gyro_noise_density=10 * ds.gyro_noise_density,
                             accel_noise_density=25 * ds.accel_noise_density)
    nees = {"datasheet": [], "in_flight": []}
    for seed in range(3):
        log, ms = simulate(seed, duration_s=6.0, spec=fl)
        for name, stated in (("datasheet", ds), ("in_flight", fl)):
            lg = dataclasses.replace(log, calib=dataclasses.replace(log.calib, imu=stated))
            res = run_backend(lg, ms, CONSISTENT)
            assert res.conf["accel_noise_density"] == stated.accel_noise_density
            nees[name].append(evaluate(res, log.groundtruth)["nees_mean"] / 9)
    assert 0.5 < np.mean(nees["in_flight"]) < 2, nees
    assert np.mean(nees["datasheet"]) > 5, nees


def test_the_floor_height_a_derived_range_states_is_the_filters():
    """A range derived from mocap against a floor at z = 0.2 m (as `bench calibrate`
    re-derives it), the floor stated in the log's provenance: the filter's height model
    takes it (no range rejected, NEES in band); told the floor is at 0 (the former
    default) it rejects the range and leaves the band."""
    from bench.fusion.eskf import quat_to_R_batch
    from bench.metrics import resample

    log, ms = simulate(1, duration_s=4.0)
    gt, _ = resample(log.groundtruth, log.range.t_ns, max_gap_s=None)
    cos_t = quat_to_R_batch(gt.q_world_body)[:, 2, 2]  # the ray (0, 0, -1) against down
    r = log.range.values.copy()
    r[:, 0] -= 0.2 / cos_t
    floor = dataclasses.replace(log, range=dataclasses.replace(log.range, values=r),
                                meta={"provenance": {"derived": {"range": {
                                    "floor_z_m": 0.2}}}})
    stated = run_backend(floor, ms, CONSISTENT)
    assert stated.conf["ground_z_m"] == 0.2
    zero = run_backend(floor, ms, {**CONSISTENT, "ground_z_m": 0.0})
    assert stated.stats["n_range_rejected"] == 0 and zero.stats["n_range_rejected"] > 50
    assert 0.5 < evaluate(stated, log.groundtruth)["nees_mean"] / 9 < 2
    assert evaluate(zero, log.groundtruth)["nees_mean"] / 9 > 5
