"""The core inference layer (bench/inference.py): export cache, backends, choice, threads."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import bench.inference as inf  # noqa: E402
import bench.machine  # noqa: E402
from bench.inference import NetSpec  # noqa: E402


class _Tiny(torch.nn.Module):
    """``(N, 1, 8, 8)`` -> ``(N,)``: conv + mean, enough to exercise every runtime."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(1, 4, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.conv(x).mean(dim=(1, 2, 3)))


def _spec(seed: int = 0) -> NetSpec:
    torch.manual_seed(seed)
    return NetSpec(name=f"tiny{seed}", module=_Tiny().eval(), example=torch.zeros(2, 1, 8, 8),
                   input_name="x", output_names=("y",), dynamic_axes={"x": {0: "n"}, "y": {0: "n"}})


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setattr(inf, "CACHE_DIR", tmp_path / "cache")


def _x(n: int = 16) -> np.ndarray:
    return np.random.default_rng(0).standard_normal((n, 1, 8, 8)).astype(np.float32)


def _close(ref: list, got: list) -> dict:
    d = max(float(np.max(np.abs(r[0] - g[0]))) for r, g in zip(ref, got, strict=True))
    return {"ok": d < 1e-5, "max_diff": d}


def test_run_threads_follows_pin_threads(monkeypatch):
    monkeypatch.setattr(bench.machine, "_PINNED", None)
    assert bench.machine.run_threads() == max(1, min(2, __import__("os").cpu_count()))
    monkeypatch.setattr(bench.machine, "_PINNED", 1)
    assert bench.machine.run_threads() == 1
    assert bench.machine.resolve_threads(0) == 1 and bench.machine.resolve_threads(3) == 3
    b = inf.make_backend(_spec(), "onnx", threads=0)
    assert b.threads == 1


def test_stale_onnx_beside_the_weights_is_not_used(tmp_path):
    old, new = _spec(0), _spec(1)
    beside = tmp_path / "net.onnx"
    inf.export_onnx(old, beside)
    assert inf.onnx_model(old, beside)[0] == beside  # matching hash: used
    path, _ = inf.onnx_model(new, beside)  # retrained weights: exported afresh
    assert path != beside and path.parent == inf.CACHE_DIR
    got = inf.make_backend(new, "onnx", threads=1, onnx_beside=beside)(_x())[0]
    ref = inf.make_backend(new, "torch", threads=1)(_x())[0]
    np.testing.assert_allclose(got, ref, atol=1e-5)
    # an untagged file (exported elsewhere) counts as stale too
    torch.onnx.export(new.module, (new.example,), str(tmp_path / "plain.onnx"), dynamo=False,
                      input_names=["x"], output_names=["y"], dynamic_axes={"x": {0: "n"}})
    assert inf.onnx_model(new, tmp_path / "plain.onnx")[0] != tmp_path / "plain.onnx"


@pytest.mark.parametrize("name", ["torch_cl", "onnx", "openvino"])
def test_f32_backends_match_torch(name):
    why = inf.unavailable_reason(name)
    if why:
        pytest.skip(why)
    spec = _spec()
    ref = inf.make_backend(spec, "torch", threads=1)(_x())[0].copy()
    b = inf.make_backend(spec, name, threads=1)
    assert b.precision == "f32" and b.threads == 1
    np.testing.assert_allclose(b(_x())[0], ref, atol=1e-5)
    np.testing.assert_allclose(b(_x(3))[0], ref[:3], atol=1e-5)  # dynamic batch


def test_unknown_and_unavailable_backends(monkeypatch, no_bf16):
    with pytest.raises(inf.InferenceError, match="unknown"):
        inf.make_backend(_spec(), "tpu")
    assert "bf16" in inf.unavailable_reason("torch_bf16")
    monkeypatch.setattr(inf, "openvino_available", lambda: False)
    assert "openvino" in inf.unavailable_reason("openvino")
    with pytest.raises(inf.InferenceError, match="unavailable"):
        inf.make_backend(_spec(), "openvino_bf16")


@pytest.mark.parametrize("cls", sorted(inf.CPU_CLASSES))
def test_every_cpu_class_gets_only_what_it_offers(cpu_class, cls):
    caps = cpu_class(cls)
    offered = inf.CPU_CLASSES[cls]
    have = {f for f in ("bf16", "vnni", "amx") if getattr(caps, f)}
    assert offered is None or have <= offered
    assert caps.torch_bf16 <= caps.bf16 and ("BF16" in caps.openvino) <= caps.bf16
    bf16_runs = [n for n in ("torch_bf16", "openvino_bf16") if inf.unavailable_reason(n) is None]
    assert caps.bf16 or not bf16_runs
    spec, x = _spec(), _x()
    ch = inf.choose_backend(spec, "auto", candidates=("openvino_bf16", "torch_bf16", "onnx"),
                            probes=[x], agreement=lambda r, g: {"ok": True},
                            timing_input=x, threads=1, repeats=1)
    assert ch.report["precision"] == "f32" or caps.bf16


@pytest.mark.parametrize(("cls", "want"), [
    ("native", {"bf16", "vnni", "amx"}), ("intel_amx", {"bf16", "vnni", "amx"}),
    ("amd_avx512_bf16", {"bf16", "vnni"}), ("intel_avx512_vnni", {"vnni"}),
    ("intel_avx2", set())])
def test_cpu_class_masks_an_amx_machine(monkeypatch, cpu_class, cls, want):
    # the decision logic on a faked Sapphire Rapids, whatever this machine is
    amx = frozenset({"avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16",
                     "amx_int8"})
    monkeypatch.setattr(inf, "cpu_flags", lambda: amx)
    caps = cpu_class(cls)
    assert {f for f in ("bf16", "vnni", "amx") if getattr(caps, f)} == want
    if inf.openvino_available():
        assert ("BF16" in caps.openvino) <= ("bf16" in want)
        assert ("INT8" in caps.openvino) <= bool(want)
    if "bf16" not in want:
        assert "bf16" in inf.unavailable_reason("torch_bf16")


def test_unknown_cpu_class_is_one_clear_error(cpu_class):
    with pytest.raises(inf.InferenceError, match="not a CPU class"):
        cpu_class("pentium")


def test_choice_keeps_only_agreeing_backends_and_reports_why(no_bf16):
    spec, x = _spec(), _x()
    ch = inf.choose_backend(spec, "auto", candidates=("torch_bf16", "onnx", "torch_cl"),
                            probes=[x], agreement=_close, timing_input=x, threads=1, repeats=1)
    rep = ch.report
    assert rep["backend"] in ("onnx", "torch_cl") and rep["threads"] == 1
    assert rep["backend_candidates"]["torch_bf16"]["available"] is False
    assert all(rep["backend_candidates"][n]["ok"] for n in ("onnx", "torch_cl"))
    assert all(rep["backend_candidates"][n]["ms"] > 0 for n in ("onnx", "torch_cl"))

    def never(ref, got):
        return {"ok": False}

    ch = inf.choose_backend(spec, "auto", candidates=("onnx",), probes=[x], agreement=never,
                            timing_input=x, threads=1, repeats=1)
    assert ch.backend.name == "torch" and ch.report["backend_reason"].startswith("fallback")
    with pytest.raises(inf.InferenceError, match="disagrees"):
        inf.choose_backend(spec, "onnx", candidates=(), probes=[x], agreement=never,
                           timing_input=x, threads=1, repeats=1)
