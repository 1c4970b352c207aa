"""Per-frame cost of every built-in method, and the reference op every ratio divides by.

What a method's time includes: ``process(frame)`` on an image already in memory ->
``Measurement`` out (detection, scoring, tracking, mean displacement). Decoding
(test_bench_io) and the EKF (test_bench_backend) are excluded and benchmarked apart.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.perfguard import IS_REF_KEY, REFERENCE_ID, benchmark_with_reference, make_reference_op
from bench.registry import discover, optional_modules

BUILTINS = sorted(name for name, info in discover().items() if info.origin == "built-in")


def _skip_only_for_optional_dependency(name: str, info) -> None:
    """Skip an unavailable method only when what it lacks is a declared optional
    dependency (an extra of ofbench); any other import failure is a broken method."""
    if info.available:
        return
    if info.missing_module in optional_modules():
        pytest.skip(f"{name} needs the optional {info.missing_module}: {info.error}")
    pytest.fail(f"{name} unavailable: {info.error}")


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
    _skip_only_for_optional_dependency(name, info)
    benchmark.group = f"method:{name}"
    # A method with its own thread knob (e.g. ONNX Runtime's) gets the pinned count.
    conf = {"threads": perf.threads} if isinstance(info.default_conf.get("threads"),
                                                   int) else None
    est = info.load()(conf)  # a set-up failure (e.g. missing weights) fails the benchmark
    if est.uses_exact_flow:  # a reference method: any exact flow times the same work
        from bench.conformance import ShiftExactFlow

        est.set_exact_flow(ShiftExactFlow())
    est.reset(calib)
    identity = est.identity()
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
    for name in ("ours", "orb_lk"):
        _skip_only_for_optional_dependency(name, found[name])
    ours = found["ours"].load()({"threads": perf.threads})
    base = found["orb_lk"].load()(None)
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
