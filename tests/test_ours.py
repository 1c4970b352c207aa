"""Tests of the proposed method (methods/ours): network, patches, threshold, scoring,
labels, estimator and trainer."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bench.errors import BenchError, ParameterError
from bench.logio import open_log
from methods.ours import CnnPrunedOrbEstimator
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
from methods.ours.scoring import (
    ALIASES,
    PatchScorer,
    kept_set_agreement,
    probe_batches,
    probe_patches,
)
from methods.ours.threshold import AdaptiveThreshold, update_threshold
from tests.conftest import make_tiny_log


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


@pytest.mark.parametrize("shape", [(400, 640), (40, 50), (20, 20)])
def test_patches_equal_a_padded_copy_everywhere(shape):
    # the reference: pad the whole frame (what extraction no longer does) and slice
    rng = np.random.default_rng(1)
    h, w = shape
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    pts = np.c_[rng.uniform(-2, w + 2, 200), rng.uniform(-2, h + 2, 200)]
    pad = cv2.copyMakeBorder(img, 16, 16, 16, 16, cv2.BORDER_REFLECT_101)
    col = np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1)
    ref = np.stack([pad[r:r + 32, c:c + 32] for r, c in zip(row, col, strict=True)])
    np.testing.assert_array_equal(extract_patches(img, pts, normalise=False), ref)
    x = ref.astype(np.float64)
    want = (x - x.mean(axis=(1, 2), keepdims=True)) / np.maximum(
        x.std(axis=(1, 2), keepdims=True), 1e-3)
    got = extract_patches(img, pts)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-4)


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
def _skip_unavailable(backend: str) -> None:
    from bench.inference import unavailable_reason

    why = unavailable_reason(ALIASES[backend])
    if why:
        pytest.skip(f"{backend}: {why}")


@pytest.mark.parametrize("backend", ["channels_last", "onnx", "openvino"])
def test_backends_agree_with_eager(backend: str):
    _skip_unavailable(backend)
    net = FeatureScoreNet().eval()
    x = probe_patches(300, seed=5)
    ref = PatchScorer(net, backend="eager").score(x)
    scorer = PatchScorer(net, backend=backend)
    got = scorer.score(x)
    assert got.shape == (300,) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)
    assert scorer.score(x[:0]).shape == (0,)
    # the scores are the caller's: the next call must not overwrite them
    again = got.copy()
    scorer.score(x[::-1].copy())
    np.testing.assert_array_equal(got, again)
    assert scorer.backend == backend and scorer.precision == "f32"


def test_auto_backend_records_its_choice_and_bad_name():
    from bench.machine import run_threads

    scorer = PatchScorer(FeatureScoreNet(), backend="auto")
    assert scorer.backend in ALIASES and scorer.max_abs_diff <= 1e-2
    rep = scorer.report
    assert rep["backend"] == scorer.backend and rep["threads"] == run_threads()
    chosen = rep["backend_candidates"][ALIASES[scorer.backend]]
    assert chosen["ok"] and chosen["kept_agreement"] >= 0.99 and chosen["ms"] > 0
    # every reduced-precision candidate is either unavailable (with why) or checked
    for name in ("openvino_bf16", "torch_bf16"):
        c = rep["backend_candidates"][name]
        assert ("why" in c) if not c["available"] else ("kept_agreement" in c)
    with pytest.raises(ParameterError, match="backend"):
        PatchScorer(FeatureScoreNet(), backend="tpu")


def test_threads_zero_means_the_runs_pinned_count(monkeypatch):
    import bench.machine

    monkeypatch.setattr(bench.machine, "_PINNED", 1)
    assert PatchScorer(FeatureScoreNet(), backend="onnx", threads=0).threads == 1
    monkeypatch.setattr(bench.machine, "_PINNED", 2)
    assert PatchScorer(FeatureScoreNet(), backend="onnx", threads=0).threads == 2
    assert PatchScorer(FeatureScoreNet(), backend="onnx", threads=1).threads == 1


def test_cpu_without_bf16_falls_back_cleanly(no_bf16):
    with pytest.raises(ModelError, match="bf16"):
        PatchScorer(FeatureScoreNet(), backend="torch_bf16")
    scorer = PatchScorer(FeatureScoreNet(), backend="auto")
    assert scorer.precision == "f32"
    assert "bf16" in scorer.report["backend_candidates"]["torch_bf16"]["why"]


def test_kept_set_agreement_counts_flips_at_every_threshold():
    ref = [(np.linspace(0.0, 1.0, 1000, dtype=np.float32),)]
    same = kept_set_agreement(ref, [(ref[0][0] + 1e-7,)])
    assert same["ok"] and same["kept_agreement"] == 1.0
    # push 2 % of the candidates just across tau = 0.7: kept sets differ on 2 %
    bad = ref[0][0].copy()
    idx = np.flatnonzero(bad <= 0.7)[-20:]
    bad[idx] = 0.705
    out = kept_set_agreement(ref, [(bad,)])
    assert not out["ok"] and out["kept_agreement"] == pytest.approx(0.98, abs=1e-3)
    assert out["max_score_diff"] == pytest.approx(float(np.max(0.705 - ref[0][0][idx])))


def test_probe_batches_are_photograph_patches():
    batches = probe_batches()
    assert len(batches) >= 5
    for b in batches:
        assert b.dtype == np.float32 and b.shape[1:] == (32, 32)
        np.testing.assert_allclose(b.mean(axis=(1, 2)), 0.0, atol=1e-4)
    # real image structure: neighbouring pixels correlate (white noise would give ~0)
    x = np.concatenate(batches)
    corr = np.mean(x[:, :, 1:] * x[:, :, :-1])
    assert corr > 0.3


# --------------------------------------------------------------------------- estimator
def _run(est, path: Path) -> list:
    flight = open_log(path)
    est.reset(flight.calib.camera)
    return [est.process(f) for f in flight.iter_frames()]


def test_estimator_without_pruning_equals_orb_lk(tmp_path: Path):
    from methods.orb_lk import OrbLkEstimator

    save_weights(FeatureScoreNet().eval(), tmp_path / "w.pt", {})
    path = make_tiny_log(tmp_path)
    keep_all = {"weights": str(tmp_path / "w.pt"), "tau0": 0.0, "tau_min": 0.0, "tau_max": 0.0}
    est = CnnPrunedOrbEstimator(keep_all)
    # By default ours runs orb_lk's detector and tracker: only the pruning may differ.
    shared = {k: v for k, v in est.conf.items() if k in OrbLkEstimator.default_conf}
    assert shared == dict(OrbLkEstimator.default_conf)
    ours, base = _run(est, path), _run(OrbLkEstimator(), path)
    assert not ours[0].valid and ours[1].diagnostics["tau"] == 0.0
    for a, b in zip(ours[1:], base[1:], strict=True):
        assert a.valid and b.valid and a.n_detected == b.n_detected == a.n_selected
        np.testing.assert_allclose(a.disp_px, b.disp_px, atol=1e-6)
        assert a.scores.shape == (a.n_tracked,) and a.extras["candidates_px"].shape[1] == 2


def test_shipped_estimator_prunes_and_tracks(tmp_path: Path):
    path = make_tiny_log(tmp_path, n_frames=8)
    est = CnnPrunedOrbEstimator({"n_target": 20, "alpha": 1e-3})
    ms = _run(est, path)
    taus = [m.diagnostics["tau"] for m in ms[1:]]
    assert all(0.5 <= t <= 0.8 for t in taus)
    # the checks under `if m.valid` below must run: a textured exact flight tracks
    n_valid = sum(m.valid for m in ms[1:])
    assert n_valid >= len(ms[1:]) - 1, [m.valid for m in ms]
    for m in ms[1:]:
        assert m.n_tracked <= m.n_selected <= m.n_detected
        assert m.n_selected == int((m.extras["candidate_scores"] > m.diagnostics["tau"]).sum())
        if m.valid:  # constant-velocity flight: every tracked feature moves alike
            np.testing.assert_allclose(m.flow_px.mean(axis=0), m.disp_px)
            assert np.all(m.scores > m.diagnostics["tau"])
    ident = est.identity()
    assert ident["backend"] in ALIASES and ident["threads"] >= 1 and ident["precision"]
    with pytest.raises(ParameterError):
        CnnPrunedOrbEstimator({"backend": 3})


# ----------------------------------------------------------------------------- trainer
def test_tuning_replay_reproduces_the_estimator(tmp_path: Path):
    from methods.ours.tune import record_log, replay

    torch.manual_seed(3)
    save_weights(FeatureScoreNet().eval(), tmp_path / "w.pt", {})
    path = make_tiny_log(tmp_path, n_frames=10)
    conf = {"weights": str(tmp_path / "w.pt"), "tau0": 0.5, "n_target": 30, "alpha": 2e-3,
            "tau_min": 0.3, "tau_max": 0.8}
    direct = _run(CnnPrunedOrbEstimator(conf), path)
    flight = open_log(path)
    est = CnnPrunedOrbEstimator(conf)
    replayed = replay(record_log(flight, est), flight.frame_t_ns, est.conf)
    assert len({m.diagnostics["tau"] for m in direct[1:]}) > 1  # the threshold does move
    for a, b in zip(direct, replayed, strict=True):
        assert (a.valid, a.n_detected, a.n_selected, a.n_tracked) == \
               (b.valid, b.n_detected, b.n_selected, b.n_tracked)
        assert a.diagnostics.get("tau") == b.diagnostics.get("tau")
        if a.valid:
            np.testing.assert_array_equal(a.disp_px, b.disp_px)


def test_timing_script_writes_a_trace(tmp_path: Path, capsys):
    from methods.ours.timing import main as timing_main

    path = make_tiny_log(tmp_path, n_frames=6)
    assert timing_main([str(path), "--csv", str(tmp_path / "t.csv")]) == 0
    out = capsys.readouterr().out
    assert "ratio" in out and "score" in out
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0] == "frame,t_ns,n_detected,n_selected,n_tracked,tau" and len(rows) == 6


def test_tuning_choice_prefers_regulation_when_no_setting_regulates() -> None:
    """Where some settings let tau move, the most accurate of those wins; where none
    does, the one whose tau sits at a bound least, whatever its accuracy."""
    from methods.ours.tune import choose

    def row(n: int, v: float, b: float) -> dict:
        return {"n_target": n, "vel_rmse_mps": v, "tau_at_bound_frac": b}

    rows = [row(200, 0.040, 0.44), row(600, 0.032, 0.83), row(100, 0.047, 0.56)]
    best, rule = choose(rows, 0.2)
    assert best["n_target"] == 200 and "at a bound least" in rule
    rows.append(row(50, 0.050, 0.15))
    rows.append(row(80, 0.045, 0.18))
    best, rule = choose(rows, 0.2)
    assert best["n_target"] == 80 and "where tau moves" in rule
