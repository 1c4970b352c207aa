"""One inference layer for every network of the suite: a PyTorch module behind
interchangeable CPU runtimes, an agreement check against the f32 reference, thread
pinning, ONNX export, and the choice of the fastest runtime that passes.

Backends (:data:`BACKENDS`), each computing the same function as the eager f32 module:

=================  =========  ====================================================
name               precision  runtime
=================  =========  ====================================================
``torch``          f32        eager PyTorch (the reference)
``torch_cl``       f32        PyTorch, channels-last memory format
``torch_bf16``     bf16       PyTorch ``autocast("cpu", bfloat16)`` (oneDNN / AMX)
``onnx``           f32        ONNX Runtime, CPU execution provider
``openvino``       f32        OpenVINO CPU plugin (``pip install ofbench[openvino]``)
``openvino_bf16``  bf16       OpenVINO with ``INFERENCE_PRECISION_HINT=bf16``
``onnx_int8``      int8       ONNX Runtime on the statically quantised model
``openvino_int8``  int8       OpenVINO on the same quantised (QDQ) model
=================  =========  ====================================================

A reduced-precision backend is offered only where :func:`capabilities` allows it: the one
decision that reads the CPU's flags (``avx512_bf16`` / ``amx_bf16``, VNNI, AMX), torch's
oneDNN and OpenVINO's ``OPTIMIZATION_CAPABILITIES``, masked by a simulated CPU class
(``OFBENCH_CPU_CLASS``, :data:`CPU_CLASSES`) so that tests and CI can run any machine as a
smaller class. Elsewhere it is reported unavailable and skipped, never silently run in f32
under a bf16 name. A missing optional runtime (openvino) is skipped the same way. int8
is offered where the CPU has VNNI or AMX and the network's spec names calibration data
(:func:`quantized_onnx`: ONNX Runtime static quantisation, cached per weights).

The agreement check is the caller's (:class:`Agreement`): the patch CNN compares kept
sets at its operating thresholds, SuperPoint its top-k keypoints. Reduced precision is
accepted only when it passes and, under ``auto`` with ``require_pipeline``, when the
stored pipeline check (:data:`ACCEPTANCE_FILE`, ``scripts/accept_backends.py``) accepted
it for these weights on this CPU class. :func:`choose_backend` times the candidates interleaved,
round by round, on the caller's input and keeps the fastest that passes; its report
(backend, precision, threads, agreement figures, every candidate's time, the reason)
goes into the estimator's ``identity()`` and so into every result.

Outputs are float32 arrays; those of ``onnx`` / ``openvino`` are the runtime's own
buffers (no copy), valid until the next call of the same backend.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import BenchError
from bench.machine import resolve_threads

log = logging.getLogger(__name__)

BACKENDS = ("torch", "torch_cl", "torch_bf16", "onnx", "openvino", "openvino_bf16",
            "onnx_int8", "openvino_int8")
PRECISION = {"torch": "f32", "torch_cl": "f32", "torch_bf16": "bf16", "onnx": "f32",
             "openvino": "f32", "openvino_bf16": "bf16", "onnx_int8": "int8",
             "openvino_int8": "int8"}
#: Stored pipeline-check verdicts per (net, backend, CPU class), written by
#: ``scripts/accept_backends.py`` (docs/benchmarks.md, "Reduced precision").
ACCEPTANCE_FILE = Path(__file__).with_name("acceptance.json")
ACCEPTANCE_FORMAT = "ofbench-backend-acceptance/1"
#: ONNX files exported here when the one beside the weights is missing or stale.
CACHE_DIR = Path(os.environ.get("OFBENCH_CACHE", Path.home() / ".cache" / "ofbench")) / "onnx"
_META_KEY = "ofbench_state_sha256"


class InferenceError(BenchError):
    """A backend is unavailable, or disagrees with the f32 reference."""


@dataclass(frozen=True)
class NetSpec:
    """A network and how to export it.

    Attributes:
        name: short name (cache file names, messages).
        module: the PyTorch module (eval mode; its ``forward`` is the function served).
        example: an example input (export only; its values do not matter).
        input_name: the ONNX input name.
        output_names: the ONNX output names, in ``forward``'s order.
        dynamic_axes: ONNX dynamic axes per input/output name.
        static_shape: input shape to compile OpenVINO for (None: dynamic).
        calibration: int8 only: ``() -> batches`` of training inputs (float32, the
            network's input layout), called once per weights when the quantised model is
            not cached; None = no int8 backend.
        calibration_id: names the calibration data in the quantised model's cache key.
    """

    name: str
    module: Any
    example: Any
    input_name: str
    output_names: tuple[str, ...]
    dynamic_axes: dict[str, dict[int, str]] = field(default_factory=dict)
    static_shape: tuple[int, ...] | None = None
    calibration: Callable[[], Sequence[np.ndarray]] | None = None
    calibration_id: str = ""


# --------------------------------------------------------------------------- export
def state_sha256(module: Any) -> str:
    """Hex SHA-256 of a module's state dict (names, shapes, values): the ONNX cache key."""
    h = hashlib.sha256()
    for k, v in module.state_dict().items():
        h.update(k.encode())
        t = v.detach().cpu().contiguous()
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def export_onnx(spec: NetSpec, path: str | Path | io.BytesIO | None = None) -> bytes:
    """ONNX (opset 17, TorchScript exporter) of ``spec.module``, tagged with its state hash.

    Written to ``path`` too when given. Returns the model bytes.
    """
    import onnx
    import torch

    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter is deprecated, still exact
        torch.onnx.export(spec.module.eval(), (spec.example,), buf,
                          input_names=[spec.input_name], output_names=list(spec.output_names),
                          opset_version=17, dynamic_axes=spec.dynamic_axes or None,
                          dynamo=False)
    model = onnx.load_from_string(buf.getvalue())
    entry = model.metadata_props.add()
    entry.key, entry.value = _META_KEY, state_sha256(spec.module)
    data = model.SerializeToString()
    if isinstance(path, io.BytesIO):
        path.write(data)
    elif path is not None:
        _atomic_write(Path(path), data)
    return data


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _onnx_state_hash(path: Path) -> str | None:
    try:
        import onnx

        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # unreadable file: treated as stale
        return None
    return next((p.value for p in model.metadata_props if p.key == _META_KEY), None)


def onnx_model(spec: NetSpec, beside: str | Path | None = None) -> tuple[Path | None, bytes]:
    """The ONNX model of ``spec``: ``(file or None, bytes)``, exported once.

    Uses ``beside`` (the ``.onnx`` next to the weights) only if it carries the module's
    state hash; else the per-user cache ``CACHE_DIR/<name>-<hash>.onnx``, written on first
    use (in memory only if the cache is not writable). So a retrained ``.pt`` never runs
    with a stale ``.onnx``.
    """
    sha = state_sha256(spec.module)
    if beside is not None and Path(beside).is_file() and _onnx_state_hash(Path(beside)) == sha:
        return Path(beside), Path(beside).read_bytes()
    cached = CACHE_DIR / f"{spec.name}-{sha[:16]}.onnx"
    if cached.is_file() and _onnx_state_hash(cached) == sha:
        return cached, cached.read_bytes()
    data = export_onnx(spec)
    try:
        _atomic_write(cached, data)
        return cached, data
    except OSError:
        return None, data


def _output_tail(model: Any) -> list[str]:
    """Names of the nodes from the last Conv/Gemm/MatMul to the graph's outputs.

    They stay f32 in the int8 model: a quantised last layer, logit or sigmoid puts every
    output on a 1/255 grid and moves candidates across an operating threshold (on the
    patch CNN: 0.987 kept-set agreement quantised, 0.993 with the tail in f32).
    """
    nodes = list(model.graph.node)
    last = max((i for i, n in enumerate(nodes) if n.op_type in ("Conv", "Gemm", "MatMul")),
               default=len(nodes))
    return [n.name for n in nodes[last:]]


def quantized_onnx(spec: NetSpec, beside: str | Path | None = None) -> tuple[Path | None, bytes]:
    """The statically quantised int8 ONNX model of ``spec`` (QDQ, weights int8 per
    channel, activations uint8, MinMax ranges calibrated on ``spec.calibration()``), the
    output tail in f32 (:func:`_output_tail`). Cached like :func:`onnx_model`, keyed by the
    weights' hash and ``spec.calibration_id``.

    Raises:
        InferenceError: the spec has no calibration data.
    """
    if spec.calibration is None:
        raise InferenceError(f"{spec.name}: no calibration data: no int8 model")
    sha = state_sha256(spec.module)
    tag = hashlib.sha256(spec.calibration_id.encode()).hexdigest()[:8]
    cached = CACHE_DIR / f"{spec.name}-{sha[:16]}-int8-{tag}.onnx"
    if cached.is_file() and _onnx_state_hash(cached) == sha:
        return cached, cached.read_bytes()
    import tempfile

    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    batches = list(spec.calibration())
    if not batches:
        raise InferenceError(f"{spec.name}: calibration data is empty: no int8 model")

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(batches)

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._it, None)
            return None if x is None else {spec.input_name: np.asarray(x, np.float32)}

    _, f32 = onnx_model(spec, beside)
    with tempfile.TemporaryDirectory(prefix="ofb-int8-") as tmp:
        src, pre, out = (Path(tmp) / n for n in ("f32.onnx", "pre.onnx", "int8.onnx"))
        src.write_bytes(f32)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quant_pre_process(str(src), str(pre))
            quantize_static(str(pre), str(out), _Reader(), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
                            nodes_to_exclude=_output_tail(onnx.load(str(pre))))
        model = onnx.load(str(out))
    if not any(p.key == _META_KEY for p in model.metadata_props):  # kept through ORT's passes?
        entry = model.metadata_props.add()
        entry.key, entry.value = _META_KEY, sha
    data = model.SerializeToString()
    try:
        _atomic_write(cached, data)
        return cached, data
    except OSError:
        return None, data


# --------------------------------------------------------------------------- capabilities
#: Simulated CPU classes (``OFBENCH_CPU_CLASS``): the reduced-precision features each class
#: offers. The usable set is the class's set intersected with what this machine has, so a
#: test or a CI step can take any machine down to a smaller class, never up.
CPU_CLASSES: dict[str, frozenset[str] | None] = {
    "native": None,                                         # this machine as it is
    "intel_avx2": frozenset(),                              # no bf16, no VNNI (e.g. Skylake)
    "intel_avx512_vnni": frozenset({"vnni"}),               # VNNI, no bf16 (Cascade Lake)
    "intel_amx": frozenset({"bf16", "vnni", "amx"}),        # Sapphire Rapids and later
    "amd_avx512_bf16": frozenset({"bf16", "vnni"}),         # Zen 4 / Zen 5, no AMX
}
CPU_CLASS_ENV = "OFBENCH_CPU_CLASS"


@lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (``/proc/cpuinfo``; empty where unreadable)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


@dataclass(frozen=True)
class Capabilities:
    """What reduced precision this process may use, by every layer that can refuse it.

    ``bf16`` / ``vnni`` / ``amx``: the CPU has the instructions (flags) and the simulated
    class allows them. ``torch_bf16``: also torch's oneDNN says bf16 is supported.
    ``openvino``: OpenVINO's ``OPTIMIZATION_CAPABILITIES`` for the CPU, less what the
    class lacks (``BF16`` without bf16, ``INT8`` without VNNI/AMX); empty if not installed.
    """

    cpu_class: str
    bf16: bool
    vnni: bool
    amx: bool
    torch_bf16: bool
    openvino: frozenset[str]

    def as_dict(self) -> dict[str, Any]:
        return {"cpu_class": self.cpu_class, "bf16": self.bf16, "vnni": self.vnni,
                "amx": self.amx, "torch_bf16": self.torch_bf16,
                "openvino": sorted(self.openvino)}


def cpu_class() -> str:
    """The simulated CPU class in force (``native`` unless ``OFBENCH_CPU_CLASS`` says)."""
    name = os.environ.get(CPU_CLASS_ENV, "").strip() or "native"
    if name not in CPU_CLASSES:
        raise InferenceError(f"{CPU_CLASS_ENV}={name!r} is not a CPU class "
                             f"(one of {', '.join(CPU_CLASSES)})")
    return name


def capabilities() -> Capabilities:
    """The one decision on bf16, VNNI and AMX (CPU flags, torch, OpenVINO, simulated class)."""
    return _capabilities(cpu_class())


@lru_cache(maxsize=8)
def _capabilities(cls: str) -> Capabilities:
    flags = cpu_flags()
    have = set()
    if {"avx512_bf16", "amx_bf16"} & flags:
        have.add("bf16")
    if {"avx512_vnni", "avx_vnni", "amx_int8"} & flags:
        have.add("vnni")
    if "amx_tile" in flags:
        have.add("amx")
    allowed = CPU_CLASSES[cls]
    if allowed is not None:
        have &= allowed
    torch_bf16 = False
    if "bf16" in have:
        try:
            import torch

            torch_bf16 = bool(torch.backends.mkldnn.is_available()
                              and torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except Exception:  # an old or odd torch build: no bf16 through torch
            torch_bf16 = False
    ov_caps: set[str] = set()
    if openvino_available():
        ov_caps = set(_ov_core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
        if "bf16" not in have:
            ov_caps.discard("BF16")
        if not {"vnni", "amx"} & have:
            ov_caps.discard("INT8")
    return Capabilities(cls, "bf16" in have, "vnni" in have, "amx" in have, torch_bf16,
                        frozenset(ov_caps))


def hardware_class() -> str:
    """The CPU class whose verdicts and baselines apply here: the simulated class if one is
    in force, else the class of :data:`CPU_CLASSES` with this CPU's feature set (vendor
    first; a combination no class has is named by vendor and features, e.g.
    ``intel_bf16_vnni``, and so has no verdicts or baseline of its own)."""
    caps = capabilities()
    if caps.cpu_class != "native":
        return caps.cpu_class
    have = frozenset(f for f in ("bf16", "vnni", "amx") if getattr(caps, f))
    vendor = "amd" if "AuthenticAMD" in _cpu_vendor() else "intel"
    mine = [n for n, f in CPU_CLASSES.items() if f == have and n.startswith(vendor)]
    return mine[0] if mine else f"{vendor}_{'_'.join(sorted(have)) or 'avx2'}"


@lru_cache(maxsize=1)
def _cpu_vendor() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("vendor_id"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def cpu_has_bf16() -> bool:
    """bf16 arithmetic usable here (hardware bf16, allowed by the CPU class)."""
    return capabilities().bf16


@lru_cache(maxsize=1)
def _ov_core() -> Any:
    import openvino as ov

    return ov.Core()


def openvino_available() -> bool:
    try:
        _ov_core()
    except Exception:
        return False
    return True


def unavailable_reason(name: str) -> str | None:
    """Why backend ``name`` cannot run here, or None (from :func:`capabilities`)."""
    if name not in BACKENDS:
        return f"unknown backend {name!r} (one of {', '.join(BACKENDS)})"
    caps = capabilities()
    where = "" if caps.cpu_class == "native" else f", CPU class {caps.cpu_class}"
    if name == "torch_bf16" and not caps.torch_bf16:
        return ("CPU has no bf16 instructions" if not caps.bf16
                else "torch's oneDNN has no bf16 here") + where
    if name.startswith("openvino"):
        if not openvino_available():
            return "openvino not installed (pip install ofbench[openvino])"
        if name == "openvino_bf16" and "BF16" not in caps.openvino:
            return ("CPU has no bf16 instructions (OpenVINO capabilities: "
                    + ",".join(sorted(caps.openvino)) + ")" + where)
    if name.endswith("_int8"):
        if not (caps.vnni or caps.amx):  # without int8 dot products int8 is no faster
            return "CPU has no VNNI or AMX int8 instructions" + where
        if name == "openvino_int8" and "INT8" not in caps.openvino:
            return "OpenVINO offers no INT8 on this CPU" + where
    if name.startswith("onnx") or name.endswith("_int8"):  # int8 is quantised by ORT
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            return "onnxruntime not installed"
    return None


# --------------------------------------------------------------------------- backends
class Backend:
    """``__call__(x (float32 array)) -> tuple of float32 arrays`` (the module's outputs)."""

    name: str
    precision: str
    threads: int

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, ...]:  # pragma: no cover
        raise NotImplementedError


class TorchBackend(Backend):
    """PyTorch on the CPU: eager f32, channels-last f32 or bf16 autocast."""

    def __init__(self, spec: NetSpec, *, threads: int, variant: str = "torch") -> None:
        import torch

        self.name, self.precision, self.threads = variant, PRECISION[variant], threads
        self._torch = torch
        module = spec.module.eval()
        if variant == "torch_cl":
            import copy

            module = copy.deepcopy(module).to(memory_format=torch.channels_last)
        self._module = module

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        torch = self._torch
        if torch.get_num_threads() != self.threads:  # torch's count is process-wide
            torch.set_num_threads(self.threads)
        t = torch.from_numpy(x)
        if self.name == "torch_cl" and t.ndim == 4:
            t = t.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            if self.name == "torch_bf16":
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    out = self._module(t)
            else:
                out = self._module(t)
        outs = out if isinstance(out, tuple) else (out,)
        return tuple(o.float().numpy() for o in outs)


class OnnxRuntimeBackend(Backend):
    """ONNX Runtime CPU session: ``threads`` intra-op, sequential, no spinning."""

    def __init__(self, spec: NetSpec, *, threads: int, onnx_beside: str | Path | None = None,
                 precision: str = "f32") -> None:
        import onnxruntime as ort

        self.name = "onnx" if precision == "f32" else f"onnx_{precision}"
        self.precision, self.threads = precision, threads
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # no busy-waiting between calls: the other stages of a frame need the cores
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        _, data = (quantized_onnx if precision == "int8" else onnx_model)(spec, onnx_beside)
        self._sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        self._input = spec.input_name

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(self._sess.run(None, {self._input: x}))


class OpenVinoBackend(Backend):
    """OpenVINO CPU plugin, latency hint, one stream, ``threads`` inference threads."""

    def __init__(self, spec: NetSpec, *, threads: int, precision: str = "f32",
                 onnx_beside: str | Path | None = None) -> None:
        self.name = "openvino" if precision == "f32" else f"openvino_{precision}"
        self.precision, self.threads = precision, threads
        core = _ov_core()
        # int8: the quantised QDQ model, its f32 tail kept f32 (hint f32, not bf16)
        path, data = (quantized_onnx if precision == "int8" else onnx_model)(spec, onnx_beside)
        if path is not None:
            model = core.read_model(str(path))
        else:  # in-memory ONNX (cache not writable)
            model = core.read_model(io.BytesIO(data))
        if spec.static_shape is not None:
            model.reshape({spec.input_name: list(spec.static_shape)})
        config = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": "1",
                  "INFERENCE_NUM_THREADS": str(threads),
                  "INFERENCE_PRECISION_HINT": "f32" if precision == "int8" else precision,
                  "ENABLE_CPU_PINNING": "NO"}  # the cores are shared with the other stages
        self._compiled = core.compile_model(model, "CPU", config)
        self._req = self._compiled.create_infer_request()
        self._n_out = len(self._compiled.outputs)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        self._req.infer({0: x}, share_inputs=True)
        return tuple(self._req.get_output_tensor(i).data for i in range(self._n_out))


def make_backend(spec: NetSpec, name: str, *, threads: int = 0,
                 onnx_beside: str | Path | None = None) -> Backend:
    """Backend ``name`` for ``spec`` with ``threads`` (0: the run's pinned count).

    Raises:
        InferenceError: unknown name, or the backend cannot run on this machine.
    """
    why = unavailable_reason(name)
    if why is None and PRECISION.get(name) == "int8" and spec.calibration is None:
        why = "no calibration data for an int8 model of this network"
    if why is not None:
        raise InferenceError(f"{spec.name}: backend {name} unavailable: {why}")
    n = resolve_threads(threads)
    try:
        if name.startswith("torch"):
            return TorchBackend(spec, threads=n, variant=name)
        if name.startswith("onnx"):
            return OnnxRuntimeBackend(spec, threads=n, onnx_beside=onnx_beside,
                                      precision=PRECISION[name])
        return OpenVinoBackend(spec, threads=n, precision=PRECISION[name],
                               onnx_beside=onnx_beside)
    except InferenceError:
        raise
    except Exception as exc:  # a broken optional runtime: reported, not a crash
        raise InferenceError(f"{spec.name}: backend {name} failed to build: "
                             f"{type(exc).__name__}: {exc}") from exc


# --------------------------------------------------------------------------- choice
#: ``(reference outputs, candidate outputs) -> {"ok": bool, <figures>...}``, per probe.
Agreement = Callable[[Sequence[tuple[np.ndarray, ...]], Sequence[tuple[np.ndarray, ...]]],
                     dict[str, Any]]


@dataclass(frozen=True)
class Choice:
    """The chosen backend and the report that goes into ``identity()``."""

    backend: Backend
    report: dict[str, Any]


#: Choices reused within a process (:func:`choose_backend`'s ``cache_key``), oldest first.
_CHOICES: OrderedDict[Hashable, Choice] = OrderedDict()
MAX_CHOICES = 4


def clear_choices() -> None:
    """Forget the reused choices (their runtimes are freed once no estimator holds them)."""
    _CHOICES.clear()


def _copy(outs: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    return tuple(np.array(o, np.float32, copy=True) for o in outs)


def time_backends(backends: Sequence[Backend], x: np.ndarray, *, repeats: int = 5
                  ) -> list[float]:
    """Median ms of one call of each backend on ``x``, timed round-robin (one warm-up)."""
    for b in backends:
        b(x)
    times: list[list[float]] = [[] for _ in backends]
    for _ in range(repeats):
        for i, b in enumerate(backends):
            t0 = time.perf_counter()
            b(x)
            times[i].append((time.perf_counter() - t0) * 1e3)
    return [float(np.median(t)) for t in times]


def load_verdicts(path: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """The stored pipeline-check verdicts, ``{"<net>/<backend>/<cpu class>": verdict}``
    (empty if the file is missing; a malformed file is an error, never "accepted")."""
    import json

    p = Path(path) if path is not None else ACCEPTANCE_FILE
    if not p.is_file():
        return {}
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InferenceError(f"{p}: unreadable backend verdicts: {exc}") from exc
    if not isinstance(data, dict) or data.get("format") != ACCEPTANCE_FORMAT:
        raise InferenceError(f"{p}: not a backend verdict file ({ACCEPTANCE_FORMAT})")
    return dict(data.get("verdicts") or {})


def verdict_key(net: str, backend: str, cls: str) -> str:
    return f"{net}/{backend}/{cls}"


def pipeline_verdict(spec: NetSpec, backend: str) -> tuple[bool, str]:
    """``(accepted, why)``: whether the stored pipeline check (:data:`ACCEPTANCE_FILE`)
    accepted reduced-precision ``backend`` for these weights, at this input shape, on this
    CPU class (:func:`hardware_class`)."""
    cls = hardware_class()
    v = load_verdicts().get(verdict_key(spec.name, backend, cls))
    if v is None:
        return False, (f"no pipeline-check verdict for {spec.name} / {backend} on CPU class "
                       f"{cls} (python scripts/accept_backends.py)")
    if state_sha256(spec.module)[:16] not in v.get("net_sha256", []):
        return False, f"the pipeline check of {backend} on {cls} was made on other weights"
    shape = list(spec.static_shape) if spec.static_shape is not None else None
    if v.get("input_shape") is not None and shape is not None and shape != v["input_shape"]:
        return False, (f"the pipeline check of {backend} on {cls} was made at input "
                       f"{v['input_shape']}, not {shape}")
    if not v.get("accepted"):
        return False, f"refused by the pipeline check on {cls}: {v.get('reason', '?')}"
    return True, f"accepted by the pipeline check on {cls}"


def choose_backend(spec: NetSpec, prefer: str, *, candidates: Sequence[str],
                   probes: Sequence[np.ndarray], agreement: Agreement, timing_input: np.ndarray,
                   threads: int = 0, repeats: int = 5, onnx_beside: str | Path | None = None,
                   fallback: str = "torch",
                   reference: Sequence[tuple[np.ndarray, ...]] | None = None,
                   require_pipeline: bool = False, cache_key: Hashable | None = None
                   ) -> Choice:
    """The backend to run ``spec`` with, and why.

    Args:
        prefer: ``"auto"`` (the fastest of ``candidates`` that is available and agrees
            with the eager f32 reference on ``probes``; ``fallback`` if none does) or one
            backend name (forced: still checked, refused if it disagrees).
        candidates: backends ``auto`` considers, e.g. :data:`BACKENDS` minus ``torch``.
        probes: inputs of the agreement check (real-looking data, not noise).
        agreement: the caller's test of reference vs. candidate outputs on ``probes``.
        timing_input: the input the candidates are timed on (the run's size).
        threads: 0 = the run's pinned count (:func:`bench.machine.run_threads`).
        reference: eager f32 outputs on ``probes`` if the caller has them (cached).
        require_pipeline: ``auto`` takes a reduced-precision candidate only if the stored
            pipeline check accepted it too (:func:`pipeline_verdict`); it is not even
            built otherwise. A forced backend runs either way, its verdict reported.
        cache_key: what else determines the caller's ``agreement`` (None: no reuse). With
            it, a choice with the same weights, arguments, CPU class and verdicts is made
            once per process and its backend shared (:data:`MAX_CHOICES` kept): a run's
            next log reuses the compiled runtime instead of building every candidate again.

    Raises:
        InferenceError: a forced backend is unavailable or disagrees.
    """
    n = resolve_threads(threads)
    key = None
    if cache_key is not None:
        stamp = ACCEPTANCE_FILE.stat().st_mtime_ns if ACCEPTANCE_FILE.is_file() else 0
        key = (cache_key, spec.name, state_sha256(spec.module), spec.static_shape, prefer,
               tuple(candidates), n, fallback, require_pipeline, str(onnx_beside),
               cpu_class(), str(CACHE_DIR), str(ACCEPTANCE_FILE), stamp)
        hit = _CHOICES.get(key)
        if hit is not None:
            _CHOICES.move_to_end(key)
            return Choice(hit.backend, {**hit.report, "backend_reused": True})
    ref = make_backend(spec, "torch", threads=n)
    ref_out = list(reference) if reference is not None else [_copy(ref(p)) for p in probes]
    names = list(candidates) if prefer == "auto" else [prefer]
    built: list[Backend] = []
    report: dict[str, dict[str, Any]] = {}
    for name in names:
        verdict: dict[str, Any] = {}
        if require_pipeline and PRECISION.get(name, "f32") != "f32":
            accepted, why = pipeline_verdict(spec, name)
            verdict = {"pipeline": "accepted" if accepted else why}
            if not accepted and prefer == "auto":
                report[name] = {"available": False, "precision": PRECISION[name], "why": why}
                continue
        try:
            b = ref if name == "torch" else make_backend(spec, name, threads=n,
                                                           onnx_beside=onnx_beside)
            got = [_copy(b(p)) for p in probes]
        except InferenceError as exc:
            if prefer != "auto":
                raise
            report[name] = {"available": False, "why": str(exc).split(": ", 2)[-1]}
            continue
        agree = agreement(ref_out, got)
        report[name] = {"available": True, "precision": b.precision, **agree, **verdict}
        if agree["ok"]:
            built.append(b)
        elif prefer != "auto":
            raise InferenceError(f"{spec.name}: backend {name} disagrees with f32 torch: "
                                 f"{ {k: v for k, v in agree.items() if k != 'ok'} }")
        else:
            log.warning("%s: backend %s disagrees with f32 torch (%s); skipped",
                        spec.name, name, agree)
    if not built:
        built = [ref if fallback == "torch" else make_backend(spec, fallback, threads=n)]
        reason = "fallback: no candidate available and agreeing"
    ms = time_backends(built, timing_input, repeats=repeats)
    for b, t in zip(built, ms, strict=True):
        report.setdefault(b.name, {"available": True, "precision": b.precision})["ms"] = \
            round(t, 3)
    best = int(np.argmin(ms))
    chosen = built[best]
    if prefer != "auto":
        reason = "forced, agrees with f32"
    elif len(built) > 1 or report.get(chosen.name, {}).get("ok"):
        reason = "fastest agreeing" + ("" if len(built) > 1 else " (only one)")
    out = {"backend": chosen.name, "precision": chosen.precision, "threads": chosen.threads,
           "backend_reason": reason, "backend_candidates": report,
           # the class (simulated or this CPU's) and weights the verdicts are looked up for
           "cpu_class": hardware_class(), "net": spec.name,
           "net_sha256": state_sha256(spec.module)[:16]}
    if key is not None:
        _CHOICES[key] = Choice(chosen, out)
        while len(_CHOICES) > MAX_CHOICES:  # the oldest runtime is released
            _CHOICES.popitem(last=False)
    return Choice(chosen, out)
