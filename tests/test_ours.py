"""Tests of the proposed method (methods/ours): network, patches, threshold, scoring,
labels, estimator and trainer."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bench.calib import CameraCalib
from bench.errors import BenchError, DatasetError, ParameterError
from bench.frames import R_BODY_CAMERA_THESIS
from bench.logio import open_log
from methods.ours import CnnPrunedOrbEstimator
from methods.ours.labels import LabelConf, balance, euroc_reader, sequence_labels, window_labels
from methods.ours.model import (
    N_PARAMS,
    FeatureScoreNet,
    ModelError,
    check_param_count,
    count_params,
    flops_per_patch,
    load_weights,
    save_weights,
)
from methods.ours.patches import extract_patches
from methods.ours.scoring import PatchScorer, probe_patches
from methods.ours.threshold import AdaptiveThreshold, update_threshold
from methods.ours.train import main as train_main
from methods.ours.train import roc_auc
from tests.conftest import make_tiny_log, render_plane, tiny_texture


# ----------------------------------------------------------------------------- network
def test_parameter_count_is_the_thesis_figure():
    net = FeatureScoreNet()
    assert count_params(net) == N_PARAMS == 136_001
    fc1 = net.head[1]
    assert fc1.in_features == 2048 and fc1.out_features == 64
    # FC1 holds ~96% of the parameters (thesis 3.6)
    assert 0.95 < sum(p.numel() for p in fc1.parameters()) / N_PARAMS < 0.97


def test_parameter_check_raises_a_bench_error():
    net = FeatureScoreNet()
    net.extra = torch.nn.Linear(2, 2)
    with pytest.raises(ModelError, match="136001"):
        check_param_count(net)


def test_flops_per_patch_and_output_range():
    flops = flops_per_patch()
    # 2 x MACs: conv1 294,912 + conv2 2,359,296 + fc1 262,144 + fc2 128
    assert flops == 2_916_480
    s = FeatureScoreNet().eval()(torch.randn(7, 1, 32, 32))
    assert s.shape == (7,) and torch.all((s >= 0) & (s <= 1))


def test_weights_roundtrip_and_bad_file(tmp_path: Path):
    net = FeatureScoreNet().eval()
    save_weights(net, tmp_path / "w.pt", {"note": "x"})
    net2, meta = load_weights(tmp_path / "w.pt")
    x = torch.randn(3, 1, 32, 32)
    assert torch.equal(net(x), net2(x)) and meta == {"note": "x"}
    with pytest.raises(ModelError, match="not found"):
        load_weights(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ModelError, match="not a feature-score weight file"):
        load_weights(tmp_path / "junk.pt")


# ----------------------------------------------------------------------------- patches
def test_patches_match_slicing_and_are_normalised():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (60, 80), dtype=np.uint8)
    pts = np.array([[40.2, 30.4], [16.0, 16.0], [63.0, 43.0]])
    raw = extract_patches(img, pts, normalise=False)
    assert raw.dtype == np.uint8 and raw.shape == (3, 32, 32)
    for p, (u, v) in zip(raw, np.rint(pts).astype(int), strict=True):
        np.testing.assert_array_equal(p, img[v - 16:v + 16, u - 16:u + 16])
    norm = extract_patches(img, pts)
    np.testing.assert_allclose(norm.mean(axis=(1, 2)), 0, atol=1e-5)
    np.testing.assert_allclose(norm.std(axis=(1, 2)), 1, atol=1e-4)


def test_patches_at_borders_reflect_and_flat_patches_are_finite():
    img = np.arange(50 * 40, dtype=np.uint8).reshape(50, 40)
    raw = extract_patches(img, np.array([[0.0, 0.0], [39.0, 49.0]]), normalise=False)
    pad = cv2.copyMakeBorder(img, 16, 16, 16, 16, cv2.BORDER_REFLECT_101)
    np.testing.assert_array_equal(raw[0], pad[0:32, 0:32])
    np.testing.assert_array_equal(raw[1], pad[49:81, 39:71])
    flat = extract_patches(np.full((40, 40), 7, np.uint8), np.array([[20.0, 20.0]]))
    assert np.all(flat == 0)
    assert extract_patches(img, np.zeros((0, 2))).shape == (0, 32, 32)
    with pytest.raises(BenchError):
        extract_patches(np.zeros((4, 4, 3), np.uint8), np.zeros((1, 2)))
    with pytest.raises(BenchError):
        extract_patches(img, np.array([[np.nan, 1.0]]))


# --------------------------------------------------------------------------- threshold
def test_threshold_update_is_algorithm_1():
    assert update_threshold(0.6, 120, n_target=100, alpha=1e-3) == pytest.approx(0.62)
    assert update_threshold(0.6, 80, n_target=100, alpha=1e-3) == pytest.approx(0.58)
    assert update_threshold(0.6, 100, n_target=100, alpha=1e-3) == 0.6
    assert update_threshold(0.79, 1000, n_target=100, alpha=1e-3) == 0.8
    assert update_threshold(0.51, 0, n_target=100, alpha=1e-3) == 0.5
    thr = AdaptiveThreshold(tau0=0.5, n_target=50, alpha=0.01)
    assert [round(thr.update(n), 6) for n in (60, 60, 40, 0)] == [0.6, 0.7, 0.6, 0.5]
    thr.reset()
    assert thr.tau == 0.5
    with pytest.raises(ParameterError):
        AdaptiveThreshold(tau0=0.9, n_target=50, alpha=0.01)


# ----------------------------------------------------------------------------- scoring
@pytest.mark.parametrize("backend", ["channels_last", "onnx"])
def test_backends_agree_with_eager(backend: str):
    net = FeatureScoreNet().eval()
    x = probe_patches(300, seed=5)
    ref = PatchScorer(net, backend="eager").score(x)
    got = PatchScorer(net, backend=backend).score(x)
    assert got.shape == (300,) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)
    assert PatchScorer(net, backend=backend).score(x[:0]).shape == (0,)


def test_auto_backend_and_bad_name():
    scorer = PatchScorer(FeatureScoreNet(), backend="auto")
    assert scorer.backend in ("onnx", "channels_last") and scorer.max_abs_diff <= 1e-5
    with pytest.raises(ParameterError, match="backend"):
        PatchScorer(FeatureScoreNet(), backend="tpu")
