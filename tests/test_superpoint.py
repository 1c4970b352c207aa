"""SuperPoint baseline: network, public weight layouts, back-ends, estimator, trainer."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
nn = torch.nn
fn = torch.nn.functional

from bench.errors import BenchError, ParameterError  # noqa: E402
from bench.estimator import Frame, ImuBatch  # noqa: E402
from bench.logio import open_log  # noqa: E402
from methods.superpoint import model, weights  # noqa: E402
from tests.conftest import make_tiny_log  # noqa: E402


# --------------------------------------------------------------- reference public layouts
class MagicLeapRef(nn.Module):
    """Magic Leap's SuperPointNet layout (conv1a ... convDb, no batch norm)."""

    def __init__(self) -> None:
        super().__init__()
        for name, c_in, c_out, k, *_ in model.LAYERS:
            setattr(self, name, nn.Conv2d(c_in, c_out, k, padding=k // 2))

    def forward(self, x):
        r, pool = fn.relu, lambda t: fn.max_pool2d(t, 2, 2)
        x = pool(r(self.conv1b(r(self.conv1a(x)))))
        x = pool(r(self.conv2b(r(self.conv2a(x)))))
        x = pool(r(self.conv3b(r(self.conv3a(x)))))
        x = r(self.conv4b(r(self.conv4a(x))))
        semi = self.convPb(r(self.convPa(x)))
        desc = self.convDb(r(self.convDa(x)))
        return semi, desc / desc.norm(dim=1, keepdim=True)


def _vgg(c_in, c_out, k, relu=True):
    layers = [("conv", nn.Conv2d(c_in, c_out, k, padding=k // 2)),
              ("activation", nn.ReLU() if relu else nn.Identity()),
              ("bn", nn.BatchNorm2d(c_out, eps=1e-3))]
    return nn.Sequential(OrderedDict(layers))


class RpautratRef(nn.Module):
    """The rpautrat PyTorch port layout (backbone / detector / descriptor VGG blocks)."""

    def __init__(self) -> None:
        super().__init__()
        ch = [1, 64, 64, 128, 128]
        blocks = []
        for i in range(1, 5):
            layers = [_vgg(ch[i - 1], ch[i], 3), _vgg(ch[i], ch[i], 3)]
            if i < 4:
                layers.append(nn.MaxPool2d(2, 2))
            blocks.append(nn.Sequential(*layers))
        self.backbone = nn.Sequential(*blocks)
        self.detector = nn.Sequential(_vgg(128, 256, 3), _vgg(256, 65, 1, relu=False))
        self.descriptor = nn.Sequential(_vgg(128, 256, 3), _vgg(256, 256, 1, relu=False))

    def forward(self, x):
        f = self.backbone(x)
        return self.detector(f), fn.normalize(self.descriptor(f), p=2, dim=1)


def _ref_heatmap(semi):
    """Magic Leap's decoding: softmax, drop dustbin, (Hc, Wc, 8, 8) -> (H, W)."""
    dense = torch.softmax(semi, 1)[0, :-1]
    hc, wc = dense.shape[1:]
    return dense.permute(1, 2, 0).reshape(hc, wc, 8, 8).permute(0, 2, 1, 3).reshape(8 * hc, 8 * wc)


def _randomise(net: nn.Module, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, v in net.state_dict().items():
        if k.endswith("num_batches_tracked"):
            sd[k] = v
        elif k.endswith("running_var"):
            sd[k] = torch.rand(v.shape, generator=g) + 0.5
        else:
            sd[k] = torch.randn(v.shape, generator=g) * 0.1
    net.load_state_dict(sd, strict=True)  # the keys and shapes ARE the public layout
    return sd


@pytest.mark.parametrize(("ref_cls", "layout"), [(MagicLeapRef, "magicleap"),
                                                  (RpautratRef, "rpautrat")])
def test_public_layout_loads_with_identical_outputs(tmp_path, ref_cls, layout):
    ref = ref_cls().eval()
    sd = _randomise(ref, seed=3)
    path = tmp_path / f"{layout}.pth"
    torch.save(sd, path)
    net, info = weights.load_weights(path)
    assert info.layout == layout and len(info.sha256) == 64
    assert net.batch_norm == (layout == "rpautrat")
    x = torch.rand(1, 1, 48, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        semi, desc_ref = ref(x)
        heat, desc = net(x)
    torch.testing.assert_close(heat[0], _ref_heatmap(semi), rtol=0, atol=1e-6)
    torch.testing.assert_close(desc, desc_ref, rtol=0, atol=1e-6)


def test_layout_errors(tmp_path):
    ref = MagicLeapRef()
    sd = ref.state_dict()
    bad = tmp_path / "bad.pth"
    torch.save({**sd, "convPb.weight": torch.zeros(10, 256, 1, 1)}, bad)
    with pytest.raises(BenchError, match="shape"):
        weights.load_weights(bad)
    torch.save({k: v for k, v in sd.items() if k != "conv3a.bias"}, bad)
    with pytest.raises(BenchError, match="missing"):
        weights.load_weights(bad)
    torch.save({"foo.weight": torch.zeros(1)}, bad)
    with pytest.raises(BenchError, match="known layout"):
        weights.load_weights(bad)
    bad.write_text("not a torch file")
    with pytest.raises(BenchError, match="not a readable"):
        weights.load_weights(bad)
    with pytest.raises(BenchError, match="not found"):
        weights.load_weights(tmp_path / "missing.pth")


def test_parameter_count_matches_architecture():
    net = model.SuperPointNet(batch_norm=False)
    expected = sum(c_in * c_out * k * k + c_out for _, c_in, c_out, k, *_ in model.LAYERS)
    assert model.count_parameters(net) == expected
    assert 1.2e6 < expected < 1.4e6
    bn = model.SuperPointNet(batch_norm=True)
    assert model.count_parameters(bn) == expected + 2 * sum(c for _, _, c, *_ in model.LAYERS)
    # FLOPs scale with the pixel count (a fully convolutional net)
    f1, f4 = model.flops_per_frame(net, 32, 48), model.flops_per_frame(net, 64, 96)
    assert f4 == 4 * f1 and f1 > 2 * 32 * 48 * 64 * 64 * 9


def test_depth_to_space_order():
    logits = torch.full((1, 65, 2, 3), -20.0)
    logits[0, 8 * 5 + 2, 1, 2] = 20.0  # cell (1, 2), dy=5, dx=2 -> pixel (row 13, col 18)
    heat = model.logits_to_heatmap(logits)[0]
    assert heat.shape == (16, 24)
    assert tuple(np.argwhere(heat.numpy() > 0.5)[0]) == (13, 18)


def test_extract_keypoints_nms_border_threshold_topk():
    heat = np.zeros((40, 50), np.float32)
    heat[10, 10], heat[11, 12] = 0.9, 0.5  # 0.5 is suppressed by the 0.9 within radius 4
    heat[10, 30], heat[2, 25], heat[30, 40] = 0.6, 0.8, 0.02
    kp = model.extract_keypoints(heat, nms_radius=4, border_px=4, threshold=0.015, top_k=10)
    np.testing.assert_array_equal(kp.points_px, [[10, 10], [30, 10], [40, 30]])
    np.testing.assert_allclose(kp.scores, [0.9, 0.6, 0.02])
    kp = model.extract_keypoints(heat, nms_radius=4, border_px=0, threshold=0.1, top_k=2)
    np.testing.assert_array_equal(kp.points_px, [[10, 10], [25, 2]])
    kp = model.extract_keypoints(heat, nms_radius=0, border_px=0, threshold=0.4, top_k=0)
    assert len(kp.points_px) == 4  # 0.9, 0.8, 0.6, 0.5


def test_sample_descriptors_at_cell_centres():
    desc = fn.normalize(torch.randn(1, 256, 3, 4), dim=1)
    pts = np.array([[8 * 2 + 3.5, 8 * 1 + 3.5], [3.5, 3.5]], np.float32)
    out = model.sample_descriptors(desc, pts)
    np.testing.assert_allclose(out[0], desc[0, :, 1, 2].numpy(), atol=1e-6)
    np.testing.assert_allclose(out[1], desc[0, :, 0, 0].numpy(), atol=1e-6)
    assert model.sample_descriptors(desc, np.zeros((0, 2))).shape == (0, 256)


def test_onnx_matches_torch():
    from methods.superpoint.onnx_backend import OnnxBackend, TorchBackend, choose_backend

    torch.manual_seed(0)
    net = model.SuperPointNet().eval()
    img = np.random.default_rng(0).random((48, 72), dtype=np.float32)
    h_t, d_t = TorchBackend(net, threads=1)(img)
    h_o, d_o = OnnxBackend(net, threads=1)(img)
    np.testing.assert_allclose(h_o, h_t, atol=1e-5)
    np.testing.assert_allclose(d_o, d_t, atol=1e-5)
    choice = choose_backend(net, img, prefer="auto", threads=1, repeats=1,
                            keypoints_of=lambda h: model.extract_keypoints(
                                h, nms_radius=4, border_px=4, threshold=0.0, top_k=50).points_px)
    rep = choice.report
    assert rep["backend"] in ("torch", "onnx", "openvino", "openvino_bf16", "torch_bf16")
    assert "onnx_ms" in rep and rep["keypoints_agree"] and rep["threads"] == 1
    assert rep["backend_candidates"]["onnx"]["keypoint_agreement"] >= 0.95


def test_detector_only_net_and_openvino_agree():
    from bench.inference import unavailable_reason
    from methods.superpoint.onnx_backend import make_dense_backend

    torch.manual_seed(0)
    net = model.SuperPointNet().eval()
    img = np.random.default_rng(1).random((48, 64), dtype=np.float32)
    h_ref, _ = make_dense_backend(net, "torch", height=48, width=64, threads=1)(img)
    names = ["onnx"] + ([] if unavailable_reason("openvino") else ["openvino"])
    for name in names:
        heat, desc = make_dense_backend(net, name, height=48, width=64, threads=1,
                                        descriptors=False)(img)
        assert desc is None and heat.shape == (48, 64)
        np.testing.assert_allclose(heat, h_ref, atol=1e-5)


def test_forced_backend_that_disagrees_is_refused(monkeypatch):
    from methods.superpoint import onnx_backend

    torch.manual_seed(0)
    net = model.SuperPointNet().eval()
    img = np.random.default_rng(0).random((48, 72), dtype=np.float32)
    calls = iter(range(1000))

    def keypoints_of(h):  # the reference's points, then points that never match
        k = next(calls)
        return np.array([[k, k]], np.float32)

    with pytest.raises(BenchError, match="disagrees"):
        onnx_backend.choose_backend(net, img, prefer="onnx", threads=1, repeats=1,
                                    keypoints_of=keypoints_of)
    with pytest.raises(BenchError, match="backend"):
        onnx_backend.choose_backend(net, img, prefer="tpu", threads=1,
                                    keypoints_of=keypoints_of)


def test_estimator_stage_times_and_threads(tmp_path):
    from bench.machine import run_threads

    est, ms, _ = _run({"backend": "onnx"}, tmp_path, n_frames=4)
    for m in ms[1:]:
        assert {"stage_network_ms", "stage_nms_ms", "stage_track_ms"} <= set(m.diagnostics)
        assert all(v >= 0 for v in m.diagnostics.values())
    ident = est.identity()
    assert ident["backend"] == "onnx" and ident["threads"] == run_threads()
    assert ident["descriptors"] is False  # LK: the detector path only


# --------------------------------------------------------------- estimator
def _run(conf, tmp_path, n_frames=6, width=160, height=104):
    from methods.superpoint import SuperPointEstimator

    path = make_tiny_log(tmp_path, n_frames=n_frames, width=width, height=height)
    log = open_log(path)
    est = SuperPointEstimator(conf)
    est.reset(log.calib.camera)
    ms = [est.process(f) for f in log.iter_frames()]
    return est, ms, log.calib.camera


def _expected_disp(cam):
    # level flight, v_world = (0.3, -0.1) m/s, h = 1 m, 30 Hz; v_cam = R_camera_body v
    v_cam = cam.R_body_camera.T @ np.array([0.3, -0.1, 0.0])
    return -np.array([cam.fx, cam.fy]) * v_cam[:2] / 1.0 / 30.0


needs_weights = pytest.mark.skipif(not weights.SHIPPED_PATH.exists(),
                                   reason="shipped weights not built yet")


@needs_weights
def test_estimator_lk_recovers_known_displacement(tmp_path):
    est, ms, cam = _run({"backend": "torch", "threads": 1, "input_scale": 1.0}, tmp_path)
    assert not ms[0].valid and all(m.valid for m in ms[1:])
    disp = np.array([m.disp_px for m in ms[1:]])
    np.testing.assert_allclose(disp, np.tile(_expected_disp(cam), (len(disp), 1)), atol=0.05)
    m = ms[-1]
    assert m.points_px.shape == m.flow_px.shape == (m.n_tracked, 2) and m.n_tracked >= 8
    ident = est.identity()
    assert ident["weights_layout"] == "ofbench" and len(ident["weights_sha256"]) == 64
    assert ident["backend"] == "torch"
    assert (ident["input_width"], ident["input_height"]) == (160, 104)


@needs_weights
def test_estimator_input_resolution(tmp_path):
    est, ms, cam = _run({"input_width": 320, "input_height": 208, "backend": "torch",
                         "threads": 1}, tmp_path)
    assert all(m.valid for m in ms[1:])
    disp = np.array([m.disp_px for m in ms[1:]])
    np.testing.assert_allclose(disp, np.tile(_expected_disp(cam), (len(disp), 1)), atol=0.05)
    assert est.identity()["input_width"] == 320
    # input_scale sizes the network input from the image (multiples of 8, rounded down);
    # the keypoints only seed the full-resolution LK, so the displacement is unchanged
    est, ms, cam = _run({"input_scale": 0.5, "backend": "torch", "threads": 1}, tmp_path / "s",
                        width=330, height=210)
    assert (est.identity()["input_width"], est.identity()["input_height"]) == (160, 104)
    assert all(m.valid for m in ms[1:])
    disp = np.array([m.disp_px for m in ms[1:]])
    np.testing.assert_allclose(disp, np.tile(_expected_disp(cam), (len(disp), 1)), atol=0.05)
    _, ms, _ = _run({"track": "match", "backend": "torch", "threads": 1, "input_scale": 1.0},
                    tmp_path / "m")
    assert all(m.valid for m in ms[1:])  # accuracy of matching: see docs/superpoint.md


@needs_weights
def test_mutual_nearest_neighbour_matching():
    from methods.superpoint import SuperPointEstimator

    est = SuperPointEstimator({"track": "match", "match_ratio": 0.8})
    rng = np.random.default_rng(0)
    d0 = rng.standard_normal((6, 256)).astype(np.float32)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    perm = np.array([3, 0, 5, 1, 4, 2])
    d1 = d0[perm] + 0.01 * rng.standard_normal((6, 256)).astype(np.float32)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d1[np.where(perm == 4)[0][0]] = d0[4]  # an exact duplicate pair for point 4 ...
    d1 = np.vstack([d1, d0[4:5]])  # ... so its ratio test fails
    p_cur = np.arange(7, dtype=np.float32)[:, None, None].repeat(2, axis=2)
    p1, ok = est._match(d0, p_cur, d1)
    np.testing.assert_array_equal(ok, [True, True, True, True, False, True])
    inv = np.argsort(perm)
    np.testing.assert_array_equal(p1[ok, 0, 0], inv[[0, 1, 2, 3, 5]])


def test_estimator_bad_parameters_and_frames(tmp_path):
    from methods.superpoint import SuperPointEstimator

    with pytest.raises(ParameterError):
        SuperPointEstimator({"input_width": 100})
    with pytest.raises(ParameterError, match="input_scale"):
        SuperPointEstimator({"input_scale": 0.0})
    with pytest.raises(ParameterError):
        SuperPointEstimator({"track": "sift"})
    with pytest.raises(BenchError, match="not found"):
        SuperPointEstimator({"weights": str(tmp_path / "nope.pt")})


def test_trainer_smoke_and_export_roundtrip(tmp_path):
    from methods.superpoint.estimator import SuperPointEstimator
    from methods.superpoint.train import main

    out = tmp_path / "w.pt"
    rc = main(["--work", str(tmp_path / "work"), "--phases", "magicpoint", "--mp-steps", "2",
               "--batch", "2",
               "--height", "64", "--width", "64", "--export", str(out)])
    assert rc == 0
    net, info = weights.load_weights(out)
    assert info.layout == "ofbench" and info.meta["phases"]["magicpoint"]["steps"] == 2
    est = SuperPointEstimator({"weights": str(out), "backend": "torch", "threads": 1,
                               "threshold": 0.0})
    path = make_tiny_log(tmp_path, n_frames=2, width=64, height=64)
    log = open_log(path)
    est.reset(log.calib.camera)
    for f in log.iter_frames():
        est.process(f)
    assert est.identity()["weights_sha256"] == info.sha256
    with pytest.raises(BenchError, match="multiples of 8"):
        main(["--work", str(tmp_path / "w2"), "--height", "60"])


def test_imu_free_frame_interface():
    # the estimator needs only images: an empty ImuBatch is fine
    assert len(ImuBatch.empty()) == 0 and Frame(0, 0, np.zeros((8, 8), np.uint8),
                                                 ImuBatch.empty()).dt_s is None


def test_shapes_labels():
    from methods.superpoint import shapes

    rng = np.random.default_rng(5)
    for kind in shapes.KINDS:
        img, pts = shapes.render(rng, 64, 80, kind)
        assert img.shape == (64, 80) and img.dtype == np.uint8
        assert np.all((pts >= 0) & (pts <= [79, 63]))
    lab = shapes.cell_labels(np.array([[9.0, 18.0], [79.0, 63.0]]), 64, 80)
    assert lab[2, 1] == 2 * 8 + 1 and lab[7, 9] == 7 * 8 + 7 and (lab == 64).sum() == 78


def test_trainer_all_phases_tiny(tmp_path):
    from methods.superpoint.train import main

    out = tmp_path / "w.pt"
    args = ["--work", str(tmp_path / "work"), "--phases", "magicpoint,adapt,joint",
            "--mp-steps", "1", "--batch", "2", "--height", "64", "--width", "64",
            "--texture-size", "200", "--adapt-images", "2", "--adapt-warps", "2",
            "--joint-steps", "2", "--joint-batch", "1", "--export", str(out)]
    assert main(args) == 0
    _, info = weights.load_weights(out)
    assert info.meta["phases"]["joint"]["steps"] == 2
    assert main(args) == 0  # resumes: every phase is complete, nothing is recomputed


def test_descriptor_loss_prefers_matching_descriptors():
    from methods.superpoint.adapt import descriptor_loss, warp_labels

    d = fn.normalize(torch.randn(1, 256, 4, 5), dim=1)
    H = torch.eye(3, dtype=torch.float64)[None]
    valid = torch.ones(1, 4, 5)
    assert descriptor_loss(d, d, H, valid) < descriptor_loss(d, d.flip(3), H, valid)
    lab = np.full((4, 5), 64)
    lab[1, 2] = 3 * 8 + 4
    shift = np.array([[1.0, 0, 8], [0, 1, 0], [0, 0, 1]])  # 8 px right: one cell over
    new, ok = warp_labels(lab, shift, 32, 40)
    assert new[1, 3] == 3 * 8 + 4 and (new < 64).sum() == 1 and ok[:, 0].sum() == 0


@needs_weights
def test_shipped_weights_are_the_recorded_file():
    _, info = weights.load_weights()
    assert info.known_as is not None and "shipped" in info.known_as, (
        "shipped weights changed: update weights.KNOWN_SHA256 and the model card")
    assert info.meta["phases"]["joint"]["steps"] > 0


def test_input_size_defaults_are_the_train_sweeps_choice():
    import json

    from methods.superpoint import SuperPointEstimator

    data = json.loads((Path(__file__).resolve().parent.parent / "docs" / "data"
                       / "superpoint_scale.json").read_text())
    chosen = data["rows"][data["chosen"]]
    conf = SuperPointEstimator().conf
    assert {a: conf[a] for a in data["axes"]} == {a: chosen[a] for a in data["axes"]}
