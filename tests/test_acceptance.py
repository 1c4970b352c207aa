"""Reduced precision under the acceptance rule: int8 backends, stored pipeline verdicts,
SuperPoint's 1 px keypoint agreement, the CPU class verdicts are keyed by."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import bench.inference as inf  # noqa: E402


class _Tiny(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(1, 8, 3, padding=1)
        self.fc = torch.nn.Linear(8, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.fc(torch.relu(self.conv(x)).mean(dim=(2, 3))).squeeze(1))


def _x(n: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, 1, 8, 8)).astype(np.float32)


def _spec(calibrated: bool = True) -> inf.NetSpec:
    torch.manual_seed(0)
    return inf.NetSpec(name="tiny-acc", module=_Tiny().eval(), example=torch.zeros(2, 1, 8, 8),
                       input_name="x", output_names=("y",),
                       dynamic_axes={"x": {0: "n"}, "y": {0: "n"}},
                       calibration=(lambda: [_x(32, s) for s in range(4)]) if calibrated
                       else None, calibration_id="test")


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    monkeypatch.setattr(inf, "CACHE_DIR", tmp_path / "cache")
    monkeypatch.setattr(inf, "ACCEPTANCE_FILE", tmp_path / "acceptance.json")


def _write_verdict(path, spec, backend, *, accepted=True, sha=None):
    key = inf.verdict_key(spec.name, backend, inf.hardware_class())
    path.write_text(json.dumps({"format": inf.ACCEPTANCE_FORMAT, "verdicts": {key: {
        "accepted": accepted, "reason": "test",
        "net_sha256": [sha or inf.state_sha256(spec.module)[:16]]}}}))


def test_int8_backends_are_quantised_close_and_cached(cpu_class):
    if not cpu_class("native").vnni:
        pytest.skip("this CPU has no VNNI/AMX: int8 is not offered")
    spec = _spec()
    ref = inf.make_backend(spec, "torch", threads=1)(_x())[0].copy()
    for name in ("onnx_int8", "openvino_int8"):
        if inf.unavailable_reason(name):
            continue
        b = inf.make_backend(spec, name, threads=1)
        assert b.name == name and b.precision == "int8"
        got = np.asarray(b(_x())[0])
        assert np.max(np.abs(got - ref)) < 0.05  # quantised, not the f32 function exactly
        assert not np.array_equal(got, ref)
    assert list(inf.CACHE_DIR.glob("tiny-acc-*-int8-*.onnx"))  # quantised once, cached


def test_int8_needs_vnni_and_calibration(cpu_class):
    cpu_class("intel_avx2")
    assert "VNNI" in inf.unavailable_reason("onnx_int8")
    with pytest.raises(inf.InferenceError, match="VNNI"):
        inf.make_backend(_spec(), "openvino_int8")
    if cpu_class("native").vnni:
        with pytest.raises(inf.InferenceError, match="calibration"):
            inf.make_backend(_spec(calibrated=False), "onnx_int8")


def test_auto_takes_reduced_precision_only_with_an_accepted_verdict(cpu_class, tmp_path):
    if not cpu_class("native").bf16 or inf.unavailable_reason("openvino_bf16"):
        pytest.skip("no bf16 backend on this machine")
    spec, x = _spec(), _x()

    def choose():
        return inf.choose_backend(spec, "auto", candidates=("openvino_bf16", "onnx"),
                                  probes=[x], agreement=lambda r, g: {"ok": True},
                                  timing_input=x, threads=1, repeats=1, require_pipeline=True)

    rep = choose().report  # no verdict file: bf16 is not even built
    assert rep["precision"] == "f32" and "no pipeline-check verdict" in \
        rep["backend_candidates"]["openvino_bf16"]["why"]
    assert rep["cpu_class"] == inf.hardware_class() and rep["net"] == "tiny-acc"
    _write_verdict(inf.ACCEPTANCE_FILE, spec, "openvino_bf16", sha="0" * 16)
    assert "other weights" in choose().report["backend_candidates"]["openvino_bf16"]["why"]
    _write_verdict(inf.ACCEPTANCE_FILE, spec, "openvino_bf16", accepted=False)
    assert "refused" in choose().report["backend_candidates"]["openvino_bf16"]["why"]
    _write_verdict(inf.ACCEPTANCE_FILE, spec, "openvino_bf16")
    cand = choose().report["backend_candidates"]["openvino_bf16"]
    assert cand["available"] and cand["pipeline"] == "accepted" and "ms" in cand
    # another CPU class has no verdict of its own: f32 there
    cpu_class("intel_avx512_vnni")
    assert choose().report["precision"] == "f32"


def test_forced_backend_runs_without_a_verdict_and_reports_it(cpu_class):
    if not cpu_class("native").bf16 or inf.unavailable_reason("openvino_bf16"):
        pytest.skip("no bf16 backend on this machine")
    x = _x()
    rep = inf.choose_backend(_spec(), "openvino_bf16", candidates=(), probes=[x],
                             agreement=lambda r, g: {"ok": True}, timing_input=x, threads=1,
                             repeats=1, require_pipeline=True).report
    assert rep["backend"] == "openvino_bf16"
    assert "no pipeline-check verdict" in rep["backend_candidates"]["openvino_bf16"]["pipeline"]


def test_malformed_verdict_file_is_an_error_never_accepted(tmp_path):
    inf.ACCEPTANCE_FILE.write_text("{not json")
    with pytest.raises(inf.InferenceError, match="unreadable"):
        inf.load_verdicts()
    inf.ACCEPTANCE_FILE.write_text(json.dumps({"format": "other", "verdicts": {}}))
    with pytest.raises(inf.InferenceError, match="not a backend verdict file"):
        inf.load_verdicts()


def test_hardware_class_names_the_simulated_class(cpu_class):
    cpu_class("intel_avx2")
    assert inf.hardware_class() == "intel_avx2"
    cpu_class("native")
    assert inf.hardware_class()  # this CPU's class (or vendor + features)


def test_shipped_verdicts_are_readable_and_name_their_figures():
    from pathlib import Path

    shipped = Path(inf.__file__).with_name("acceptance.json")  # not the fixture's
    for key, v in inf.load_verdicts(shipped).items():
        net, backend, cls = key.split("/")
        assert inf.PRECISION[backend] != "f32" and cls
        assert isinstance(v["accepted"], bool) and v["net_sha256"] and v["reason"]
        p = v["pipeline"] or {"delta_mps": float("inf"), "tolerance_mps": 0.0}
        assert v["accepted"] <= (abs(p["delta_mps"]) <= p["tolerance_mps"])
        assert v["accepted"] <= v["agreement"]["ok"]


def test_keypoint_agreement_counts_a_match_within_one_pixel():
    from methods.superpoint.onnx_backend import keypoint_agreement

    a = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0]])
    assert keypoint_agreement(a, a) == 1.0
    moved = a + [[1.0, 0.0], [0.0, 0.0], [0.7, 0.7], [1.5, 0.0]]  # 1, 0, 0.99, 1.5 px
    assert keypoint_agreement(a, moved) == pytest.approx(0.75)
    assert keypoint_agreement(a, moved, tol_px=0.0) == pytest.approx(0.25)  # exact only
    assert keypoint_agreement(a, a[:2]) == pytest.approx(4 / 6)  # both sets count
    assert keypoint_agreement(a[:0], a[:0]) == 1.0 and keypoint_agreement(a, a[:0]) == 0.0


def test_choice_with_a_cache_key_is_made_once_per_process(cpu_class):
    spec, x = _spec(), _x()
    calls = []

    def agree(r, g):
        calls.append(1)
        return {"ok": True}

    def choose(**kw):
        return inf.choose_backend(spec, "auto", candidates=("onnx",), probes=[x],
                                  agreement=agree, timing_input=x, threads=1, repeats=1, **kw)

    inf.clear_choices()
    try:
        first = choose(cache_key="k")
        again = choose(cache_key="k")  # the next log's estimator: the same runtime
        assert again.backend is first.backend and again.report["backend_reused"]
        assert len(calls) == 1
        assert choose(cache_key="other").backend is not first.backend  # another agreement
        assert choose().backend is not first.backend  # no key: never reused
        # another class decides afresh (whichever class this process already runs as)
        cpu_class("intel_amx" if inf.cpu_class() == "intel_avx2" else "intel_avx2")
        assert choose(cache_key="k").backend is not first.backend
    finally:
        inf.clear_choices()


def test_runner_keeps_candidate_extras_on_one_frame_only():
    from bench.estimator import Measurement
    from bench.runner import _candidate_frame, _Job, _time_frames

    class _Est:
        def process(self, frame):
            return Measurement(t_ns=frame.t_ns, valid=False,
                               extras={"candidates_px": np.zeros((1000, 2), np.float32)})

    class _Frame:
        def __init__(self, i):
            self.index, self.t_ns = i, i * 1000

    job = _Job(info=None, trial=0, key="k", params={}, est=_Est())
    _time_frames([_Frame(i) for i in range(10)], [job], lambda: 0, extras_from=5)
    kept = [i for i, m in enumerate(job.measurements) if m.extras]
    assert kept == [5] == [_candidate_frame(job.measurements)]
