"""Per-frame cost of every built-in method, and the reference op every ratio divides by.

What a method's time includes: ``process(frame)`` on an image already in memory ->
``Measurement`` out (detection, scoring, tracking, mean displacement). Decoding
(test_bench_io) and the EKF (test_bench_backend) are excluded and benchmarked apart.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.perfguard import IS_REF_KEY, REFERENCE_ID, benchmark_with_reference, make_reference_op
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


def test_ours_over_orb_lk(benchmark, perf, calib, frame_stream) -> None:
    """The ratio that matters: ours' ``process`` over orb_lk's at equal ORB candidates and
    equal LK settings (both take the shared tracker's defaults by reference), timed
    interleaved: each round calls orb_lk then ours on the same frame. orb_lk's call is
    this benchmark's interleaved reference, so its ``norm`` *is* the ratio ours / orb_lk
    and the guard watches it (the reference id stays the suite's: the guard needs one)."""
    from bench.tracking import tracker_conf

    found = discover()
    if not (found["ours"].available and found["orb_lk"].available):
        pytest.skip("ours or orb_lk unavailable")
    try:
        ours = found["ours"].load()({"threads": perf.threads})
        base = found["orb_lk"].load()(None)
    except Exception as exc:
        pytest.skip(f"set-up failed: {type(exc).__name__}: {exc}")
    assert tracker_conf(ours.conf) == tracker_conf(base.conf)  # equal candidates and LK
    for est in (ours, base):
        est.reset(calib)
    frames = frame_stream()
    first = next(frames)
    ours.process(first)
    base.process(first)
    current: list = [first]

    def reference() -> None:  # orb_lk on the round's frame, right before ours on it
        current[0] = next(frames)
        base.process(current[0])

    identity = ours.identity()
    benchmark.group = "ratio:ours/orb_lk"
    rounds, warmup = perf.rounds("frame")
    benchmark.extra_info.update({"threads": perf.threads, "mode": perf.mode,
                                 "norm_is": "ours / orb_lk process, interleaved",
                                 "features": ours.conf["n_features"],
                                 "backend": identity.get("backend")})
    benchmark_with_reference(benchmark, lambda: ours.process(current[0]), rounds=rounds,
                             warmup_rounds=warmup, reference=reference, ref_repeats=1)
