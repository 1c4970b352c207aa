"""Input costs excluded from the methods' ms/frame: the log reader and the flight generator."""

from __future__ import annotations

import pytest

from bench.logio import open_log


def test_log_open_iterate(benchmark, perf, tiny_log_640) -> None:
    """``open_log`` (validation, CSVs) + decode all 12 PNG frames of a 640x400 log."""
    def read() -> int:
        return sum(1 for _ in open_log(tiny_log_640).iter_frames())

    benchmark.group = "io:logio"
    n = perf.run(benchmark, read, "io", n_frames=12, resolution="640x400", backend="opencv")
    assert n == 12


def test_log_decode_frame(benchmark, perf, tiny_log_640) -> None:
    """Decode one 640x400 PNG frame (``FlightLog.read_image``): the per-frame I/O cost."""
    log = open_log(tiny_log_640)
    benchmark.group = "io:logio"
    perf.run(benchmark, log.read_image, "cnn", args_fn=lambda: (5,), resolution="640x400",
             backend="opencv")


# Allocation- and write-heavy: its CPU time (system time of page faults and writes) swung
# 1.7x between identical runs on the shared 2-core machine while the reference op's did not.
SYNTH_GUARD_THRESHOLD = 2.0


def test_synth_flight(benchmark, perf, tmp_path) -> None:
    """``generate_log`` of a 0.3 s line2d flight over 'gravel': scene set-up, 4 rendered
    640x400 frames (blur, noise, AE), sensors and writing the log."""
    generate = pytest.importorskip("bench.synth.generate")
    motion = pytest.importorskip("bench.synth.motion")
    spec = generate.FlightSpec(name="perf", motion=motion.MotionParams(
        kind="line2d", speed_mps=0.5, duration_s=0.3, hover_s=0.1, ramp_s=0.1))
    paths = (tmp_path / f"log{k}" for k in range(10_000))
    benchmark.group = "io:synth"
    out = perf.run(benchmark, generate.generate_log, "synth", args_fn=lambda: (spec, next(paths)),
                   scene=spec.scene, resolution=f"{spec.camera.width}x{spec.camera.height}",
                   backend="opencv+numpy", guard_threshold=SYNTH_GUARD_THRESHOLD)
    n = len(open_log(out))
    benchmark.extra_info["n_frames"] = n
    assert n >= 2
