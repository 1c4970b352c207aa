"""Per-frame cost of every built-in method, and the reference op every ratio divides by.

What a method's time includes: ``process(frame)`` on an image already in memory ->
``Measurement`` out (detection, scoring, tracking, mean displacement). Decoding
(test_bench_io) and the EKF (test_bench_backend) are excluded and benchmarked apart.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.perfguard import IS_REF_KEY, REFERENCE_ID, make_reference_op
from bench.registry import discover

BUILTINS = sorted(name for name, info in discover().items() if info.origin == "built-in")


@pytest.mark.benchmark(group="reference")
def test_reference_op(benchmark, perf) -> None:
    """The fixed OpenCV op (blur + LK, 640x400) itself: its norm is ~1 by construction;
    a row far from 1 means the run's timing is unreliable."""
    op = make_reference_op()
    perf.run(benchmark, op, "reference", **{IS_REF_KEY: True, "op": REFERENCE_ID})


@pytest.mark.parametrize("name", BUILTINS)
def test_method_frame(benchmark, perf, calib, frame_stream, name: str) -> None:
    """``process`` of one 640x400 frame (previous frame already seen), steady state."""
    info = discover()[name]
    if not info.available:
        pytest.skip(f"{name} unavailable: {info.error}")
    benchmark.group = f"method:{name}"
    try:
        # A method with its own thread knob (e.g. ONNX Runtime's) gets the pinned count.
        conf = {"threads": perf.threads} if isinstance(info.default_conf.get("threads"),
                                                       int) else None
        est = info.load()(conf)
        est.reset(calib)
        identity = est.identity()
    except Exception as exc:  # e.g. weights not trained yet: reported, not a failure here
        pytest.skip(f"{name} set-up failed: {type(exc).__name__}: {exc}")
    frames = frame_stream()
    est.process(next(frames))  # the first frame has no pair
    seen = [est.process(next(frames)) for _ in range(4)]
    conf = dict(est.conf)
    perf.run(benchmark, est.process, "frame", args_fn=lambda: (next(frames),),
             method=name, resolution=f"{calib.width}x{calib.height}", fx_px=calib.fx,
             features=conf.get("n_features"), backend=identity.get("backend", "opencv"),
             n_tracked=float(np.mean([m.n_tracked for m in seen])),
             valid_frac=float(np.mean([m.valid for m in seen])))
    est.close()
