"""pytest-benchmark suite set-up: modes, pinned threads, fixed inputs, machine metadata.

Run (benchmarks are disabled by the project's addopts, so enable them)::

    pytest benchmarks --benchmark-enable --perf-mode short --benchmark-json perf.json
    bench perf compare perf.json

Every benchmark goes through :func:`bench.perfguard.benchmark_with_reference`, which
times the fixed reference op before each round (see docs/benchmarks.md).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.calib import CameraCalib
from bench.estimator import Frame, ImuBatch
from bench.frames import R_BODY_CAMERA_THESIS
from bench.perfguard import benchmark_with_reference

THREADS_KEY = pytest.StashKey[dict]()
ROOT = Path(__file__).resolve().parent.parent
#: Default camera of the suite: 640x400 binned, fx = fy = 525 px.
WIDTH, HEIGHT, FOCAL_PX = 640, 400, 525.0
RATE_HZ = 30.0
H_M = 1.0
V_WORLD_MPS = np.array([0.5, 0.2, 0.0])

#: (rounds, warmup rounds) per kind of benchmark and mode. Short keeps the CI job, with
#: imports and set-up, under ~3 minutes on 2 shared cores.
ROUNDS: dict[str, dict[str, tuple[int, int]]] = {
    "short": {"reference": (30, 3), "frame": (25, 5), "heavy": (5, 2), "cnn": (30, 5),
              "micro": (100, 10), "fusion": (10, 2), "io": (8, 1), "synth": (5, 1)},
    "full": {"reference": (200, 10), "frame": (200, 20), "heavy": (30, 5), "cnn": (200, 20),
             "micro": (1000, 50), "fusion": (50, 5), "io": (40, 3), "synth": (10, 2)},
}


def _load_test_helpers() -> Any:
    """tests/conftest.py (render_plane, tiny_texture, make_tiny_log) without a package."""
    spec = importlib.util.spec_from_file_location("ofbench_test_helpers",
                                                  ROOT / "tests" / "conftest.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


helpers = _load_test_helpers()


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("ofbench perf")
    g.addoption("--perf-mode", choices=tuple(ROUNDS), default="short",
                help="short (CI, ~3 min) or full (more rounds and backends)")
    g.addoption("--perf-threads", type=int, default=1,
                help="thread count pinned for OpenCV, torch, ONNX Runtime, BLAS (default 1)")


def pytest_configure(config: pytest.Config) -> None:
    from bench.machine import pin_threads

    n = config.getoption("--perf-threads")
    if n < 1:
        raise pytest.UsageError("--perf-threads must be >= 1")
    config.stash[THREADS_KEY] = pin_threads(n)  # before any method imports torch / ORT


def pytest_benchmark_update_machine_info(config: pytest.Config,
                                         machine_info: dict[str, Any]) -> None:
    from bench.inference import hardware_class
    from bench.machine import machine_info as ofbench_machine

    machine_info["ofbench"] = {**ofbench_machine(config.stash.get(THREADS_KEY, None)),
                               "perf_mode": config.getoption("--perf-mode"),
                               # the baseline is chosen by it (bench perf compare)
                               "cpu_class": hardware_class()}


@dataclass(frozen=True)
class Perf:
    """The session's settings; :meth:`run` is how every benchmark here is timed."""

    mode: str
    threads: int

    def rounds(self, kind: str) -> tuple[int, int]:
        return ROUNDS[self.mode][kind]

    def run(self, benchmark: Any, target: Callable[..., Any], kind: str, *,
            args_fn: Callable[[], tuple] | None = None, **extra: Any) -> Any:
        """Time ``target`` (reference op interleaved), recording ``extra`` and the threads."""
        rounds, warmup = self.rounds(kind)
        benchmark.extra_info.update({"threads": self.threads, "mode": self.mode, **extra})
        return benchmark_with_reference(benchmark, target, args_fn=args_fn, rounds=rounds,
                                        warmup_rounds=warmup)


@pytest.fixture(scope="session")
def perf(pytestconfig: pytest.Config) -> Perf:
    return Perf(pytestconfig.getoption("--perf-mode"), pytestconfig.stash[THREADS_KEY]["threads"])


@pytest.fixture(scope="session")
def calib() -> CameraCalib:
    return CameraCalib(width=WIDTH, height=HEIGHT, fx=FOCAL_PX, fy=FOCAL_PX,
                       cx=(WIDTH - 1) / 2, cy=(HEIGHT - 1) / 2)


@pytest.fixture(scope="session")
def image_pair(calib: CameraCalib) -> tuple[np.ndarray, np.ndarray]:
    """Two ``(400, 640)`` uint8 views of a textured floor 1 m below a level camera, one
    frame period apart at 0.54 m/s (about 9 px of flow)."""
    tex = helpers.tiny_texture(0)
    texel_m = H_M / FOCAL_PX / 1.5
    c0 = np.array([0.0, 0.0, H_M])
    c1 = c0 + V_WORLD_MPS / RATE_HZ
    return tuple(helpers.render_plane(tex, texel_m, calib, R_BODY_CAMERA_THESIS, c)
                 for c in (c0, c1))


@pytest.fixture(scope="session")
def frame_stream(image_pair: tuple[np.ndarray, np.ndarray]) -> Callable[[], Iterator[Frame]]:
    """A factory of endless frame streams alternating the two images (flow +d, -d, ...),
    with increasing index and time, 1 kHz level-hover IMU batches and a 1 m range."""
    n_imu = int(round(1000 / RATE_HZ))
    gyro = np.zeros((n_imu, 3))
    accel = np.tile([0.0, 0.0, 9.81], (n_imu, 1))
    dt_ns = int(round(1e9 / RATE_HZ))

    def stream() -> Iterator[Frame]:
        k = 0
        while True:
            t_ns = 1_000_000_000 + k * dt_ns
            imu = (ImuBatch(t_ns - dt_ns + np.arange(1, n_imu + 1, dtype=np.int64) * 1_000_000,
                            gyro, accel) if k else ImuBatch.empty())
            yield Frame(index=k, t_ns=t_ns, image=image_pair[k % 2], imu=imu, range_m=H_M,
                        range_t_ns=t_ns, dt_s=1.0 / RATE_HZ if k else None)
            k += 1

    return stream


@pytest.fixture(scope="session")
def tiny_log_640(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12-frame 640x400 log (tests/conftest.make_tiny_log), written once per session."""
    return helpers.make_tiny_log(tmp_path_factory.mktemp("perf_log"), name="perf640",
                                 n_frames=12, width=WIDTH, height=HEIGHT)
