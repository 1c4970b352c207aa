"""Tests of the labels and the trainer of ``ours`` (methods/ours: labels, train, fit)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bench.calib import CameraCalib
from bench.errors import DatasetError
from bench.frames import R_BODY_CAMERA_THESIS
from bench.logio import open_log
from bench.tracking import TRACKER_DEFAULTS
from methods.ours import CnnPrunedOrbEstimator
from methods.ours.labels import (
    REASON_ERR,
    REASON_LK,
    REASON_OK,
    LabelConf,
    Tracks,
    deployed_tracker,
    euroc_reader,
    labels_of,
    sequence_tracks,
    track_window,
)
from methods.ours.model import N_PARAMS, load_weights
from methods.ours.patches import normalise_patches
from methods.ours.train import frame_auc, min_eig_score, roc_auc, scene_folds, split_val
from methods.ours.train import main as train_main
from tests.conftest import make_tiny_log, render_plane, tiny_texture


def _render(n: int, seed: int, px_per_frame: float, size: tuple[int, int]) -> list:
    """``n`` frames of a level flight over ``tiny_texture(seed)`` (render_plane), the
    image moving ``px_per_frame`` along u per frame."""
    h, w = size
    f = 180.0
    calib = CameraCalib(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2, cy=(h - 1) / 2)
    tex = tiny_texture(seed, 512)
    return [render_plane(tex, 1.0 / f, calib, R_BODY_CAMERA_THESIS,
                         np.array([0.0, px_per_frame * k / f, 1.0])) for k in range(n)]


def _sequence(n: int = 12, seed: int = 0, size: tuple[int, int] = (160, 220)) -> list:
    """Frames moving 1.5 px/frame; the right third is fresh noise every frame (its
    features cannot survive), the rest a static ground texture (its features do)."""
    rng = np.random.default_rng(seed)
    h, w = size
    frames = []
    for img in _render(n, seed, 1.5, size):
        noise = cv2.GaussianBlur(rng.integers(0, 256, (h, w // 3)).astype(np.uint8), (3, 3), 0)
        img[:, w - w // 3:] = noise
        frames.append(img)
    return frames


class _ShiftFlow:
    """A reference flow that moves every pixel by ``d`` px per frame (a flat floor)."""

    def __init__(self, d: np.ndarray) -> None:
        self.d = np.asarray(d, np.float64)

    def map(self, i: int, j: int, points_px: np.ndarray) -> np.ndarray:
        return np.asarray(points_px, np.float64) + (j - i) * self.d


# ------------------------------------------------------------------------------ labels
def test_label_conf_is_the_deployed_tracker():
    conf = LabelConf()
    est = CnnPrunedOrbEstimator()
    assert conf.tracker_conf() == {k: est.conf[k] for k in TRACKER_DEFAULTS}
    small = LabelConf(tracker=deployed_tracker({"n_features": 300}))
    assert small.tracker_conf()["n_features"] == 300
    # thresholds are applied on reading: they do not change the tracking cache key
    assert replace(conf, drift_max_px=0.1).track_key() == conf.track_key()
    assert replace(conf, horizon=4).track_key() != conf.track_key()


def test_fb_labels_separate_stable_from_changing_regions():
    frames = _sequence()
    conf = LabelConf()
    tr = track_window(frames[:conf.horizon + 1], conf)
    y, cen, reason = labels_of(tr, conf)
    assert tr.patches.shape[1:] == (32, 32) and tr.patches.dtype == np.uint8
    assert tr.ref == "" and np.isnan(tr.err_ref).all() and len(y) == len(tr) > 50
    u, w = tr.points_px[:, 0], frames[0].shape[1]
    stable, changing = (u < w - w // 3 - 20) & ~cen, (u > w - w // 3 + 20) & ~cen
    assert stable.sum() > 20 and changing.sum() > 20
    assert y[stable].mean() > 0.9 and y[changing].mean() < 0.1
    assert set(reason[changing & (y == 0)]) <= {REASON_LK, REASON_ERR}
    with pytest.raises(DatasetError):
        track_window(frames[:3], conf)


def test_exact_flow_drift_rejects_features_that_do_not_move_with_the_floor():
    frames = _render(6, 0, 2.0, (160, 220))
    blob = tiny_texture(9, 256)[:160, :70]
    for img in frames:  # a textured "shadow" fixed in the image while the floor moves
        img[:, 150:] = blob
    conf = LabelConf()
    d = np.array([0.0, -2.0])  # the floor's image motion per frame (camera moves +y)
    p0 = cv2.goodFeaturesToTrack(frames[0][:, :120], 30, 0.01, 8).reshape(-1, 1, 2)
    p1, _, _ = cv2.calcOpticalFlowPyrLK(frames[0], frames[1], p0, None)
    np.testing.assert_allclose(np.median((p1 - p0)[:, 0], axis=0), d, atol=0.1)
    fb = track_window(frames, conf)
    ex = track_window(frames, conf, flow=_ShiftFlow(d), ref="exact")
    y_fb, cen_fb, _ = labels_of(fb, conf)
    y_ex, cen_ex, reason = labels_of(ex, conf)
    on_blob, floor = ex.points_px[:, 0] > 160, ex.points_px[:, 0] < 130
    assert on_blob.sum() > 10
    assert y_fb[(fb.points_px[:, 0] > 160) & ~cen_fb].mean() > 0.9  # FB alone keeps them
    assert y_ex[on_blob & ~cen_ex].mean() < 0.1
    assert (reason[on_blob & ~cen_ex & (y_ex == 0)] == REASON_ERR).all()
    assert y_ex[floor & ~cen_ex].mean() > 0.9
    # the drift is cumulative: after step j a still feature is j * 2 px off
    still = on_blob & np.isfinite(ex.err_ref[:, 2])
    np.testing.assert_allclose(ex.err_ref[still, 2], 6.0, atol=0.5)


def test_labels_of_thresholds_censoring_and_reasons():
    L = 3
    inf, nan = np.inf, np.nan
    err = np.array([[0.1, 0.2, 0.3],   # survives
                    [0.1, 2.0, 2.5],   # drifts at step 2
                    [0.1, inf, inf],   # LK lost at step 2
                    [0.1, nan, nan],   # left the view at step 2, fine before: censored
                    [3.0, nan, nan]],  # failed at step 1, then left: a failure
                   np.float32)
    tr = Tracks(np.zeros((5, 32, 32), np.uint8), np.zeros((5, 2), np.float32),
                np.zeros(5, np.int32), np.zeros(5, np.float32), err, err.copy(),
                np.array([4, 4, 4, 2, 2], np.int8), np.full(5, -1, np.int8),
                np.zeros(5, bool), "exact")
    conf = LabelConf(horizon=L, drift_max_px=1.0)
    y, cen, reason = labels_of(tr, conf)
    assert y.tolist() == [1, 0, 0, 0, 0] and cen.tolist() == [False] * 3 + [True, False]
    assert reason.tolist() == [REASON_OK, REASON_ERR, REASON_LK, REASON_OK, REASON_ERR]
    y2, cen2, _ = labels_of(tr, replace(conf, drift_max_px=5.0))
    assert y2.tolist() == [1, 1, 0, 0, 0] and cen2.tolist() == [False] * 3 + [True] * 2


def test_tracks_leaving_the_image_are_censored():
    frames = _render(6, 3, 12.0, (160, 220))  # 12 px/frame: a strip leaves the view
    conf = LabelConf()
    tr = track_window(frames, conf, flow=_ShiftFlow([0.0, -12.0]), ref="exact")
    y, cen, _ = labels_of(tr, conf)
    assert cen.sum() > 0 and y[~cen].mean() > 0.8
    assert (tr.exit_step[cen] <= conf.horizon).all()


def test_sequence_tracks_and_euroc_reader(tmp_path: Path):
    frames = _sequence(14)
    conf = LabelConf(stride=4)
    tr = sequence_tracks(lambda i: frames[i], len(frames), conf)
    y, cen, _ = labels_of(tr, conf)
    assert 0.2 < y[~cen].mean() < 0.9 and sorted(set(tr.window)) == [0, 4, 8]
    cam = _write_euroc(tmp_path / "seq", frames)
    read, n, name = euroc_reader(tmp_path / "seq")
    assert n == 14 and name == "seq" and read(0).shape == frames[0].shape
    np.testing.assert_array_equal(read(5), frames[5])
    (cam / "data" / "0000000005.png").unlink()
    with pytest.raises(DatasetError, match="missing"):
        euroc_reader(tmp_path / "seq")
    with pytest.raises(DatasetError, match="EuRoC"):
        euroc_reader(tmp_path)


def _write_euroc(root: Path, frames: list) -> Path:
    cam = root / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    lines = ["#timestamp [ns],filename"]
    for k, img in enumerate(frames):
        cv2.imwrite(str(cam / "data" / f"{k:010d}.png"), img)
        lines.append(f"{1_000_000_000 + k * 50_000_000},{k:010d}.png")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    return cam


# ----------------------------------------------------------------------------- metrics
def test_roc_auc_frame_auc_and_min_eig():
    y = np.array([0, 0, 1, 1], np.uint8)
    assert roc_auc(y, np.array([0.1, 0.2, 0.3, 0.4])) == 1.0
    assert roc_auc(y, np.array([0.4, 0.3, 0.2, 0.1])) == 0.0
    assert roc_auc(y, np.array([0.5, 0.5, 0.5, 0.5])) == 0.5
    assert np.isnan(roc_auc(np.ones(3, np.uint8), np.arange(3.0)))
    # two frames: one ranked perfectly, one inversely; a third with one class is skipped
    yy = np.array([0, 1] * 5 + [1, 0] * 5 + [1] * 10, np.uint8)
    s = np.array([0, 1] * 10 + [0.5] * 10, float)
    fr = np.repeat([0, 1, 2], 10)
    assert frame_auc(yy, s, fr) == (0.5, 2)
    flat = np.full((1, 32, 32), 100, np.uint8)
    i, j = np.indices((32, 32))
    checker = ((i // 4 + j // 4) % 2 * 200).astype(np.uint8)[None]
    stripes = (j // 4 % 2 * 200).astype(np.uint8)[None]  # an edge: the aperture problem
    me = min_eig_score(np.concatenate([flat, checker, stripes]))
    assert me[0] == 0 and me[1] > 100 and me[2] == 0


def test_scene_splits_are_disjoint_and_seeded():
    scenes = [f"s{i}" for i in range(10)]
    folds = scene_folds(scenes, 3, 0)
    assert sorted(sum(folds, [])) == sorted(scenes) and folds == scene_folds(scenes, 3, 0)
    tr, va = split_val(scenes, 0.2, 1)
    assert len(va) == 2 and not set(tr) & set(va) and sorted(tr + va) == sorted(scenes)


def test_augmentation_is_seeded_and_normalised():
    from methods.ours.fit import augment_batch, build_augment, normalise_torch

    raw = torch.from_numpy(np.stack(_render(1, 0, 0.0, (64, 64))[0:1] * 8)[:, :32, :32])
    aug = build_augment()
    outs = []
    for _ in range(2):
        torch.manual_seed(5)
        outs.append(augment_batch(raw, aug, torch.Generator().manual_seed(5)))
    assert torch.equal(outs[0], outs[1]) and outs[0].shape == (8, 1, 32, 32)
    np.testing.assert_allclose(outs[0].mean((1, 2, 3)).numpy(), 0, atol=1e-4)
    assert not torch.equal(outs[0][0], outs[0][1])  # each patch gets its own draw
    x = raw.numpy()
    np.testing.assert_allclose(normalise_torch(torch.from_numpy(x)[:, None].float())[:, 0],
                               normalise_patches(x), atol=1e-5)


# ----------------------------------------------------------------------------- trainer
def test_train_model_is_deterministic_and_stops_early(tmp_path: Path):
    import argparse

    from methods.ours.fit import train_model

    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (256, 32, 32)).astype(np.uint8)
    y = (np.arange(256) % 2).astype(np.uint8)  # random labels: validation cannot improve
    args = argparse.Namespace(seed=3, epochs=6, patience=1, batch=64, lr=1e-3,
                              no_augment=False, fresh=True)
    runs = [train_model(x[:192], y[:192], x[192:], y[192:], args, tmp_path / f"{k}.ckpt",
                        "t") for k in range(2)]
    for pa, pb in zip(runs[0][0].parameters(), runs[1][0].parameters(), strict=True):
        assert torch.equal(pa, pb)
    model, hist, best = runs[0]
    assert len(hist) < 6 and best == int(np.argmin([h["val_loss"] for h in hist])) + 1
    assert (tmp_path / "0.ckpt").is_file()  # the per-epoch checkpoint a resume reads


def test_trainer_end_to_end_is_grouped_by_scene(tmp_path: Path, capsys):
    for s in range(4):
        _write_euroc(tmp_path / f"seq{s}", _sequence(12, seed=s))
    args = ["--suite", "none", "--epochs", "1", "--max-windows", "1", "--per-log", "40",
            "--folds", "2", "--eval-frames", "1", "--no-cache", "--threads", "1",
            "--out", str(tmp_path / "w.pt")]
    for s in range(4):
        args += ["--euroc", str(tmp_path / f"seq{s}")]
    assert train_main(args) == 0
    model, meta = load_weights(tmp_path / "w.pt")
    assert meta["params"] == N_PARAMS and len(meta["final"]["history"]) == 1
    stats = json.loads((tmp_path / "w.json").read_text())
    for fold in stats["cv"]["folds"]:  # no scene on two sides of a split
        parts = [set(fold[k]) for k in ("test_scenes", "val_scenes", "train_scenes")]
        assert not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
    held = stats["cv"]["heldout"]["per_sequence"]
    assert len(held) == 4 and all("auc_cnn" in v and "frame_auc_cnn" in v for v in held.values())
    assert len(stats["data"]["labels"]["per_sequence"]) == 4
    assert stats["command"].startswith("bench train ours --suite none")
    assert (tmp_path / "w.onnx").is_file() and not list(tmp_path.glob("*.ckpt"))
    assert "held-out" in capsys.readouterr().out
    with pytest.raises(DatasetError, match="at least 2 scenes"):
        train_main(["--suite", "none", "--euroc", str(tmp_path / "seq0")])


def test_trainer_refuses_evaluation_logs(tmp_path: Path):
    path = make_tiny_log(tmp_path)  # meta split "eval"
    with pytest.raises(DatasetError, match="evaluation"):
        train_main(["--suite", "none", "--logs", str(path), str(path)])


def test_log_source_without_truth_uses_forward_backward(tmp_path: Path):
    from methods.ours.train import log_source

    path = make_tiny_log(tmp_path)
    meta = json.loads((path / "meta.json").read_text())
    meta["split"] = "train"  # an imported training recording: no truth.npz
    (path / "meta.json").write_text(json.dumps(meta))
    src = log_source(path, "log")
    assert src.ref == "" and src.flow is None and src.scene == "noise"
    tr = sequence_tracks(src.read, src.n_frames, LabelConf(), flow=src.flow, ref=src.ref)
    y, cen, _ = labels_of(tr, LabelConf())
    assert len(tr) > 20 and y[~cen].mean() > 0.8  # a clean constant-velocity flight
    assert open_log(path).name == "tiny"


def test_mocap_ground_reprojection_matches_an_exact_flight(tmp_path: Path):
    # the fallback reference where bench.exactflow is unavailable
    from methods.ours.groundtruth import GroundReprojector

    flight = open_log(make_tiny_log(tmp_path, n_frames=6, v_world_mps=(0.6, 0.3)))
    g = GroundReprojector(flight)
    a, b = flight.read_image(0), flight.read_image(3)
    p0 = cv2.goodFeaturesToTrack(a, 50, 0.01, 8).reshape(-1, 1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, winSize=(21, 21), maxLevel=3)
    ok = st.ravel() == 1
    err = np.linalg.norm(p1[ok, 0] - g.map(0, 3, p0[ok, 0]), axis=1)
    moved = np.linalg.norm(p1[ok, 0] - p0[ok, 0], axis=1)
    assert np.median(moved) > 3 and np.median(err) < 0.1
    np.testing.assert_allclose(g.map(2, 2, p0[:, 0]), p0[:, 0], atol=1e-6)
