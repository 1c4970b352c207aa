"""``fusion.height_source``: what scales the flow on a log with no range sensor."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_fusion_noise import PROP, _disp_log

from bench.backend import HEIGHT_MOCAP_FLAG, backend_flags, run_backend
from bench.errors import ParameterError
from bench.logio import SensorSeries
from bench.metrics import evaluate

#: the flight tilts by up to ~0.5 rad: h = r cos(tilt), as _disp_log's flow assumes
CONF = PROP


def _no_range(log):
    """The same flight as a log whose range sensor is missing (as EuRoC's)."""
    empty = SensorSeries(np.zeros(0, np.int64), np.zeros((0, 1)))
    return dataclasses.replace(log, range=empty)


@pytest.fixture(scope="module")
def flight():
    return _disp_log(0, lambda k: 0.3, duration_s=4.0)


def test_without_range_the_default_drops_every_camera_update(flight):
    log, ms = flight
    res = run_backend(_no_range(log), ms, CONF)
    assert res.stats["n_cam_updates"] == 0
    assert res.stats["n_no_range"] == len(ms) - 1
    assert backend_flags(res.stats) == []


def test_mocap_height_scales_the_flow_and_is_flagged(flight):
    log, ms = flight
    bare = _no_range(log)
    ref = evaluate(run_backend(log, ms, CONF), log.groundtruth)
    with_range = evaluate(run_backend(log, ms, {**CONF, "height_source": "mocap"}),
                          log.groundtruth)
    # the ground-truth height is at least as good a scale as the 1 cm range sensor
    assert with_range["meas_vel_rmse_mps"] <= 1.05 * ref["meas_vel_rmse_mps"]
    imu_only = evaluate(run_backend(bare, ms, CONF), log.groundtruth)
    res = run_backend(bare, ms, {**CONF, "height_source": "mocap"})
    m = evaluate(res, log.groundtruth)
    assert res.stats["n_cam_updates"] == len(ms) - 1 and res.stats["n_no_range"] == 0
    assert res.conf["height_source"] == "mocap"
    assert backend_flags(res.stats) == [HEIGHT_MOCAP_FLAG]
    assert m["vel_rmse_mps"] < 0.2 * imu_only["vel_rmse_mps"]
    # no range update: p_z rests on the IMU, but the filter stays consistent
    assert 0.3 * 9 < m["nees_mean"] < 3 * 9


def test_state_height_uses_the_filters_altitude_and_its_variance(flight):
    log, ms = flight
    with_range = run_backend(log, ms, {**CONF, "height_source": "state"})
    rng = run_backend(log, ms, CONF)
    m_state = evaluate(with_range, log.groundtruth)
    m_rng = evaluate(rng, log.groundtruth)
    assert with_range.stats["n_cam_updates"] == len(ms) - 1
    assert backend_flags(with_range.stats) == []
    # with the range updates keeping p_z, the filter's own height is as good a scale
    assert m_state["vel_rmse_mps"] < 1.2 * m_rng["vel_rmse_mps"]
    # no range sensor: the camera is still fused, with a covariance that grows with
    # the height's uncertainty (the IMU alone holds p_z)
    bare = run_backend(_no_range(log), ms, {**CONF, "height_source": "state"})
    assert bare.stats["n_cam_updates"] == len(ms) - 1
    ok = np.isfinite(bare.cov_camera_mps2[:, 0, 0])
    tr = np.trace(bare.cov_camera_mps2[ok], axis1=1, axis2=2)
    tr_rng = np.trace(rng.cov_camera_mps2[ok], axis1=1, axis2=2)
    assert np.mean(tr[-20:]) > np.mean(tr_rng[-20:])
    imu_only = evaluate(run_backend(_no_range(log), ms, CONF), log.groundtruth)
    assert (evaluate(bare, log.groundtruth)["vel_rmse_mps"]
            < 0.25 * imu_only["vel_rmse_mps"])


def test_height_source_is_checked(flight):
    log, ms = flight
    with pytest.raises(ParameterError, match="height_source must be one of range, mocap"):
        run_backend(log, ms, {"height_source": "sonar"})


def test_a_log_without_range_warns_once_at_the_default(flight, caplog):
    log, ms = flight
    with caplog.at_level("WARNING", logger="bench.backend"):
        run_backend(_no_range(log), ms, CONF)
    assert sum("no range readings" in r.getMessage() for r in caplog.records) == 1
    caplog.clear()
    with caplog.at_level("WARNING", logger="bench.backend"):
        run_backend(_no_range(log), ms, {**CONF, "height_source": "state"})
    assert not caplog.records
