"""Network costs alone: ours' patch CNN for 100 / 300 / 500 patches, its patch
extraction, and SuperPoint's dense forward pass at 640x400.

Timing does not depend on weight values, so untrained (seeded random) weights stand in
when no shipped weights exist yet; ``extra_info["weights"]`` says which were used.
"""

from __future__ import annotations

import pytest

N_PATCHES = (100, 300, 500)
CNN_BACKENDS_FULL = ("onnx", "openvino", "channels_last", "eager")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "cnn_backend" in metafunc.fixturenames:
        full = metafunc.config.getoption("--perf-mode") == "full"
        metafunc.parametrize("cnn_backend", CNN_BACKENDS_FULL if full else ("auto",))


def _ours_model():
    torch = pytest.importorskip("torch")
    model_mod = pytest.importorskip("methods.ours.model")
    if model_mod.DEFAULT_WEIGHTS.is_file():
        model, _ = model_mod.load_weights(model_mod.DEFAULT_WEIGHTS)
        return model, model_mod.DEFAULT_WEIGHTS.name
    torch.manual_seed(0)
    return model_mod.FeatureScoreNet().eval(), "random-init (timing only)"


@pytest.mark.parametrize("n", N_PATCHES)
def test_ours_cnn_scoring(benchmark, perf, n: int, cnn_backend: str) -> None:
    """``PatchScorer.score`` on ``(n, 32, 32)`` normalised patches (network forward only)."""
    scoring = pytest.importorskip("methods.ours.scoring")
    model, weights = _ours_model()
    try:
        scorer = scoring.PatchScorer(model, backend=cnn_backend, threads=perf.threads)
    except Exception as exc:  # an optional backend may be missing on this machine
        pytest.skip(f"backend {cnn_backend} unavailable: {exc}")
    benchmark.group = "ours:cnn-scoring"
    patches = scoring.probe_patches(n)
    perf.run(benchmark, scorer.score, "cnn", args_fn=lambda: (patches,), n_patches=n,
             backend=scorer.backend, weights=weights, resolution="32x32 patches")


def test_ours_patch_extraction(benchmark, perf, image_pair) -> None:
    """ORB candidates (500) -> normalised 32x32 patches on the 640x400 frame."""
    cv2 = pytest.importorskip("cv2")
    patches = pytest.importorskip("methods.ours.patches")
    img = image_pair[0]
    kps = cv2.ORB_create(nfeatures=500).detect(img, None)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2)
    benchmark.group = "ours:cnn-scoring"
    perf.run(benchmark, patches.extract_patches, "cnn", args_fn=lambda: (img, pts),
             n_patches=int(len(pts)), resolution=f"{img.shape[1]}x{img.shape[0]}",
             backend="numpy")


def test_superpoint_forward(benchmark, perf, image_pair) -> None:
    """``SuperPointNet`` forward (heatmap + descriptors) on one 640x400 frame, eager torch."""
    torch = pytest.importorskip("torch")
    sp = pytest.importorskip("methods.superpoint.model")
    torch.manual_seed(0)
    net = sp.SuperPointNet(batch_norm=True).eval()
    img = image_pair[0]
    x = torch.from_numpy(img).float().div_(255.0)[None, None]

    def forward() -> None:
        with torch.inference_mode():
            net(x)

    benchmark.group = "superpoint:forward"
    perf.run(benchmark, forward, "heavy", resolution=f"{img.shape[1]}x{img.shape[0]}",
             backend="torch-eager", weights="random-init (timing only)",
             torch_threads=torch.get_num_threads())
