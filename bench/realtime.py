"""Real-time replay (thesis 2.11): a capture thread at the camera rate, a processing thread.

The capture thread publishes each frame at its scheduled time into a one-slot buffer
that keeps only the latest frame (an unconsumed frame that gets overwritten counts as
dropped). The processing thread takes the latest frame, builds its sensor context since
the previously *processed* frame and runs the method. Reported per method: frames
offered / processed / dropped, achieved rate, and capture-to-estimate latency.

Frames are decoded before the replay starts (a camera hands over decoded images), so
decoding never competes with the method for the CPU.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.config import Overrides
from bench.errors import BenchError, LogError
from bench.estimator import Frame, ImuBatch
from bench.logio import FlightLog, open_log
from bench.registry import MethodInfo
from bench.results import ResultStore, log_fingerprint, stable_hash
from bench.runner import (
    RunOptions,
    RunSummary,
    _describe,
    _log_record,
    code_version,
    method_conf,
    safe_identity,
)

#: Refuse to pre-decode more than this many bytes of frames.
MAX_DECODED_BYTES = 2 * 1024**3


class LatestFrameSlot:
    """One-slot buffer: ``put`` overwrites, ``take`` blocks until a new item or close."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._item: tuple[int, int] | None = None  # (frame index, capture time ns)
        self._closed = False
        self.dropped = 0

    def put(self, index: int, t_capture_ns: int) -> None:
        with self._cv:
            if self._item is not None:
                self.dropped += 1
            self._item = (index, t_capture_ns)
            self._cv.notify()

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()

    def take(self) -> tuple[int, int] | None:
        with self._cv:
            while self._item is None and not self._closed:
                self._cv.wait()
            item, self._item = self._item, None
            return item


def _frame_since(log: FlightLog, images: list[np.ndarray], k: int, prev: int | None) -> Frame:
    """Frame ``k`` with the IMU samples since the previously processed frame ``prev``."""
    t = int(log.frame_t_ns[k])
    it = log.imu.t_ns
    hi = int(np.searchsorted(it, t, side="right"))
    lo = hi if prev is None else int(np.searchsorted(it, int(log.frame_t_ns[prev]),
                                                     side="right"))
    j = int(np.searchsorted(log.range.t_ns, t, side="right")) - 1
    return Frame(index=k, t_ns=t, image=images[k],
                 imu=ImuBatch(it[lo:hi], log.imu.values[lo:hi, :3], log.imu.values[lo:hi, 3:]),
                 range_m=float(log.range.values[j, 0]) if j >= 0 else None,
                 range_t_ns=int(log.range.t_ns[j]) if j >= 0 else None,
                 dt_s=None if prev is None else (t - int(log.frame_t_ns[prev])) * 1e-9)


def replay(log: FlightLog, images: list[np.ndarray], est, rate_hz: float) -> dict[str, Any]:
    """Replay ``images`` at ``rate_hz`` through ``est``; return the real-time statistics."""
    n = len(images)
    slot = LatestFrameSlot()
    period_ns = int(round(1e9 / rate_hz))
    start_ns = time.perf_counter_ns() + 20_000_000

    def capture() -> None:
        for k in range(n):
            due = start_ns + k * period_ns
            while (now := time.perf_counter_ns()) < due:
                time.sleep(min((due - now) * 1e-9, 0.002))
            slot.put(k, time.perf_counter_ns())
        slot.close()

    thread = threading.Thread(target=capture, name="capture", daemon=True)
    thread.start()
    latencies, proc, processed = [], [], []
    prev: int | None = None
    error: str | None = None
    while (item := slot.take()) is not None:
        k, t_cap = item
        frame = _frame_since(log, images, k, prev)
        t0 = time.perf_counter_ns()
        try:
            est.process(frame)
        except Exception as exc:
            error = _describe(exc, f"frame {k}")
            break
        t1 = time.perf_counter_ns()
        latencies.append(t1 - t_cap)
        proc.append(t1 - t0)
        processed.append(k)
        prev = k
    slot.close()
    thread.join()
    if error is not None:
        raise BenchError(error)
    span_s = (n - 1) * period_ns * 1e-9 if n > 1 else float("nan")
    lat_ms = np.asarray(latencies) * 1e-6
    return {
        "rt_rate_hz": rate_hz,
        "rt_frames_offered": n,
        "rt_frames_processed": len(processed),
        "rt_frames_dropped": n - len(processed),
        "rt_drop_frac": (n - len(processed)) / n if n else float("nan"),
        "rt_achieved_hz": (len(processed) - 1) / span_s if len(processed) > 1 else 0.0,
        "rt_latency_median_ms": float(np.median(lat_ms)) if len(lat_ms) else float("nan"),
        "rt_latency_p99_ms": float(np.percentile(lat_ms, 99)) if len(lat_ms) else float("nan"),
        "rt_process_mean_ms": float(np.mean(proc) * 1e-6) if proc else float("nan"),
        "rt_keeps_up": bool(n - len(processed) == 0),
    }


def run_realtime(logs: Sequence[Path], methods: Sequence[MethodInfo], overrides: Overrides,
                 opts: RunOptions, *, rate_hz: float | None = None) -> RunSummary:
    """Real-time replay of every log for every method, one method at a time."""
    store = ResultStore(opts.out_dir)
    summary = RunSummary(run_dir=opts.out_dir)
    params = {m.name: method_conf(m, overrides) for m in methods if m.available}
    for log_path in map(Path, logs):
        try:
            log = open_log(log_path)
            fp = log_fingerprint(log_path)
            n = len(log) if opts.max_frames is None else min(len(log), opts.max_frames)
            cam = log.calib.camera
            if n * cam.width * cam.height > MAX_DECODED_BYTES:
                raise LogError(f"{log_path}: {n} frames do not fit the replay buffer; "
                               "use --max-frames")
            images = [log.read_image(i) for i in range(n)]
        except Exception as exc:  # any failure is this log's own: the others go on
            summary.failed.append(f"{log_path.name}: {exc}" if isinstance(exc, LogError | OSError)
                                  else f"{log_path}: cannot be opened ({_describe(exc, 'open')})")
            continue
        rate = rate_hz or float(log.meta.get("rates_hz", {}).get("camera") or
                                1e9 / np.median(np.diff(log.frame_t_ns)))
        for info in methods:
            rec = {"log": _log_record(log_path, log, n), "trial": 0, "mode": "realtime",
                   "method": {"name": info.name, "origin": info.origin, "target": info.target,
                              "params": params.get(info.name, {})}, "machine": opts.machine}
            key = stable_hash(["realtime", fp, n, info.name, params.get(info.name),
                               code_version(info) if info.available else None, rate])
            prev = store.get(key)
            if prev is not None and prev.get("status") == "ok" and not opts.force:
                summary.reused += 1
                continue
            try:
                est = info.load()(params[info.name])
                est.reset(cam)
                for k in range(min(opts.warmup_frames, n)):
                    est.process(_frame_since(log, images, k, k - 1 if k else None))
                est.reset(cam)
                rec["method"]["identity"] = safe_identity(est)
                stats = replay(log, images, est, rate)
                est.close()
            except Exception as exc:
                msg = str(exc) if isinstance(exc, BenchError) else _describe(exc, "replay")
                store.put(key, {**rec, "status": "failed", "error": msg})
                summary.failed.append(f"{log.name} / {info.name}: {msg}")
                continue
            store.put(key, {**rec, "status": "ok", "realtime": stats})
            summary.computed += 1
    return summary


def realtime_table(run_dir: Path) -> str:
    """Markdown table of the real-time results stored in ``run_dir``."""
    rows = [r for r in ResultStore(run_dir).all() if r.get("mode") == "realtime"]
    lines = ["| Log | Method | Rate (Hz) | Processed | Dropped | Achieved (Hz) | "
             "Latency median (ms) | Latency p99 (ms) |", "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["log"]["name"], r["method"]["name"])):
        s = r.get("realtime") or {}
        if r.get("status") != "ok":
            lines.append(f"| {r['log']['name']} | {r['method']['name']} | FAILED: "
                         f"{r.get('error')} | | | | | |")
            continue
        lines.append(f"| {r['log']['name']} | {r['method']['name']} | {s['rt_rate_hz']:.0f} | "
                     f"{s['rt_frames_processed']} | {s['rt_frames_dropped']} | "
                     f"{s['rt_achieved_hz']:.1f} | {s['rt_latency_median_ms']:.2f} | "
                     f"{s['rt_latency_p99_ms']:.2f} |")
    return "\n".join(lines)
