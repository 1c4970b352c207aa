"""Input costs excluded from the methods' ms/frame: the log reader and the flight generator."""

from __future__ import annotations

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
