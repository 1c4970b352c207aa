"""Noise-robust performance regression guard over pytest-benchmark JSON.

Absolute times on a shared machine move by 10-30 % between runs, so nothing here compares
them. Every benchmark's median is divided by the median of a fixed **reference
operation** (:func:`make_reference_op`: OpenCV Gaussian blur + pyramidal LK on a fixed
640x400 image) timed *in the same rounds* (:func:`benchmark_with_reference`: best of
three before every timed round, so both see the same load), and only these normalised
ratios are compared with a committed baseline. A benchmark regresses when its
normalised ratio grew by more than ``threshold`` (default x1.5); a benchmark missing from
the baseline or from the run is reported, never failed.

Recording side: :func:`make_reference_op`, :func:`benchmark_with_reference`.
Reading side: :func:`load_run`, :func:`combine`, :func:`make_baseline`,
:func:`load_baseline`, :func:`compare` (tables: :mod:`bench.cli.perf_cmd`).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import BenchError

BASELINE_FORMAT = "ofbench-perf-baseline/1"
#: Names the reference operation; a baseline made with another one is not comparable.
REFERENCE_ID = "gaussblur5+pyrlk300w21l3@640x400/v1"
DEFAULT_THRESHOLD = 1.5
DEFAULT_BASELINE = Path("benchmarks") / "baseline.json"
#: ``extra_info`` keys written by :func:`benchmark_with_reference`.
REF_MEDIAN_KEY = "ref_median_s"
REF_IQR_KEY = "ref_iqr_s"
REF_ID_KEY = "reference_id"
IS_REF_KEY = "is_reference"
#: A benchmark noisier than the reference op can absorb may declare a looser threshold.
THRESHOLD_KEY = "guard_threshold"


class PerfError(BenchError):
    """A benchmark JSON or baseline is missing, malformed or not comparable."""


# --------------------------------------------------------------------------- recording


def make_reference_op(width: int = 640, height: int = 400, n_points: int = 300,
                      seed: int = 0) -> Callable[[], None]:
    """The fixed reference workload (same inputs every call, single call ~ a few ms).

    Two ``(height, width)`` uint8 images (blurred noise and a copy shifted by (3, 2) px)
    are blurred with a 5x5 Gaussian and ``n_points`` grid points are tracked between
    them with 21x21, 3-level pyramidal LK: the same kind of work the methods do, so a
    loaded or throttled machine slows both alike.
    """
    import cv2

    rng = np.random.default_rng(seed)
    img0 = cv2.GaussianBlur(rng.integers(0, 256, (height, width), dtype=np.uint8), (0, 0), 2.0)
    img1 = np.roll(img0, (2, 3), axis=(0, 1))
    side = int(math.ceil(math.sqrt(n_points)))
    gu, gv = np.meshgrid(np.linspace(24, width - 25, side), np.linspace(24, height - 25, side))
    pts = np.column_stack([gu.ravel(), gv.ravel()])[:n_points].astype(np.float32)
    pts = pts.reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)

    def reference_op() -> None:
        a = cv2.GaussianBlur(img0, (5, 5), 1.2)
        b = cv2.GaussianBlur(img1, (5, 5), 1.2)
        cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(21, 21), maxLevel=3, criteria=crit)

    return reference_op


def benchmark_with_reference(benchmark: Any, target: Callable[..., Any], *,
                             args_fn: Callable[[], tuple] | None = None, rounds: int,
                             warmup_rounds: int = 3,
                             reference: Callable[[], None] | None = None,
                             reference_id: str = REFERENCE_ID, ref_repeats: int = 3) -> Any:
    """Time ``target`` with pytest-benchmark, interleaving the reference op per round.

    Runs ``benchmark.pedantic`` with one call per round (``iterations=1``); the untimed
    setup of each round first times ``reference()`` ``ref_repeats`` times and keeps the
    fastest (the first call after a heavy target pays for the caches and memory it left
    behind, and a lone spike is dropped), then builds the round's arguments with
    ``args_fn()`` (if given). The reference's median and IQR over the timed rounds
    (seconds) go into ``benchmark.extra_info``. Returns ``target``'s last result.
    """
    ref = reference or _default_reference()
    ref_s: list[float] = []
    # The same clock as pytest-benchmark's (--benchmark-timer), so the ratio is unitless.
    clock = getattr(benchmark, "_timer", None) or time.perf_counter

    def setup() -> tuple[tuple, dict] | None:
        best = math.inf
        for _ in range(max(1, ref_repeats)):
            t0 = clock()
            ref()
            best = min(best, clock() - t0)
        ref_s.append(best)
        return (tuple(args_fn()), {}) if args_fn is not None else None

    result = benchmark.pedantic(target, setup=setup, rounds=rounds,
                                warmup_rounds=warmup_rounds, iterations=1)
    timed = np.asarray(ref_s[warmup_rounds:] or ref_s)
    q1, q2, q3 = np.percentile(timed, [25, 50, 75])
    benchmark.extra_info.update({REF_MEDIAN_KEY: float(q2), REF_IQR_KEY: float(q3 - q1),
                                 REF_ID_KEY: reference_id})
    return result


_REF_CACHE: list[Callable[[], None]] = []


def _default_reference() -> Callable[[], None]:
    if not _REF_CACHE:
        _REF_CACHE.append(make_reference_op())
    return _REF_CACHE[0]


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class BenchStat:
    """One benchmark of one run. Times in seconds; ``norm = median_s / ref_median_s``."""

    key: str
    group: str | None
    median_s: float
    iqr_s: float
    rounds: int
    ref_median_s: float
    ref_source: str  # "interleaved" | "reference benchmark"
    extra_info: dict[str, Any] = field(default_factory=dict)
    timer: str | None = None  # pytest-benchmark's --benchmark-timer

    @property
    def norm(self) -> float:
        return self.median_s / self.ref_median_s


@dataclass
class Run:
    """A pytest-benchmark JSON file, parsed."""

    path: Path
    machine_info: dict[str, Any]
    commit_info: dict[str, Any]
    datetime: str | None
    stats: dict[str, BenchStat]
    reference_id: str | None


def bench_key(fullname: str) -> str:
    """``path/to/test_x.py::test_y[p]`` -> ``test_x.py::test_y[p]`` (independent of cwd)."""
    head, sep, tail = fullname.partition("::")
    return f"{Path(head).name}{sep}{tail}" if sep else fullname


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise PerfError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PerfError(f"{path}: cannot read {what} ({exc})") from exc


def load_run(path: str | Path) -> Run:
    """Parse a ``--benchmark-json`` file.

    Raises:
        PerfError: unreadable file, not the pytest-benchmark format, or a benchmark with
            neither an interleaved reference timing nor a reference benchmark in the run.
    """
    path = Path(path)
    data = _read_json(path, "benchmark JSON")
    if not isinstance(data, dict) or not isinstance(data.get("benchmarks"), list):
        raise PerfError(f"{path}: not a pytest-benchmark JSON (no 'benchmarks' list)")
    raw: list[tuple[str, dict[str, Any], dict[str, Any], str | None, str | None]] = []
    if not data["benchmarks"]:  # nothing to compare must not pass as "no regression"
        raise PerfError(f"{path}: holds no benchmarks (did the benchmark run select any? "
                        "pytest benchmarks --benchmark-enable)")
    for i, b in enumerate(data["benchmarks"]):
        try:
            name = str(b.get("fullname") or b["name"])
            st = b["stats"]
            st = {k: float(st[k]) for k in ("median", "iqr", "rounds")}
        except (KeyError, TypeError, ValueError, AttributeError):
            raise PerfError(f"{path}: benchmark #{i} lacks name or stats "
                            "(median, iqr, rounds)") from None
        timer = (b.get("options") or {}).get("timer")
        raw.append((bench_key(name), st, dict(b.get("extra_info") or {}), b.get("group"),
                    str(timer) if timer else None))
    refs = [st["median"] for _, st, ex, _, _ in raw if ex.get(IS_REF_KEY)]
    ids = {ex.get(REF_ID_KEY) for _, _, ex, _, _ in raw if ex.get(REF_ID_KEY)}
    if len(ids) > 1:
        raise PerfError(f"{path}: benchmarks use different reference ops: {sorted(ids)}")
    stats: dict[str, BenchStat] = {}
    for key, st, ex, group, timer in raw:
        if ex.get(REF_MEDIAN_KEY):
            ref, source = float(ex[REF_MEDIAN_KEY]), "interleaved"
        elif refs:
            ref, source = float(np.median(refs)), "reference benchmark"
        else:
            raise PerfError(f"{path}: {key} has no interleaved reference timing and the run "
                            "has no reference benchmark (extra_info is_reference)")
        if not (st["median"] > 0 and ref > 0):
            raise PerfError(f"{path}: {key} has a non-positive median time")
        stats[key] = BenchStat(key, group, st["median"], st["iqr"], int(st["rounds"]), ref,
                               source, ex, timer)
    return Run(path, dict(data.get("machine_info") or {}), dict(data.get("commit_info") or {}),
               data.get("datetime"), stats, ids.pop() if ids else None)


@dataclass(frozen=True)
class Combined:
    """One benchmark over one or more runs: medians across runs of each quantity."""

    key: str
    group: str | None
    norm: float
    norms: tuple[float, ...]
    median_s: float
    iqr_s: float
    ref_median_s: float
    extra_info: dict[str, Any]
    timer: str | None


def combine(runs: Sequence[Run]) -> dict[str, Combined]:
    """Merge runs (e.g. A1, A2, A3 of an interleaved comparison) benchmark by benchmark.

    Raises:
        PerfError: no runs, or runs made with different reference ops.
    """
    if not runs:
        raise PerfError("no benchmark JSON given")
    ids = {r.reference_id for r in runs if r.reference_id}
    if len(ids) > 1:
        raise PerfError(f"runs use different reference ops: {sorted(ids)}")
    keys = list(dict.fromkeys(k for r in runs for k in r.stats))
    out = {}
    for key in keys:
        sts = [r.stats[key] for r in runs if key in r.stats]
        out[key] = Combined(
            key, sts[0].group, float(np.median([s.norm for s in sts])),
            tuple(s.norm for s in sts), float(np.median([s.median_s for s in sts])),
            float(np.median([s.iqr_s for s in sts])),
            float(np.median([s.ref_median_s for s in sts])), sts[-1].extra_info,
            sts[-1].timer)
    return out


def make_baseline(runs: Sequence[Run]) -> dict[str, Any]:
    """The baseline document: normalised ratios per benchmark plus where they came from."""
    merged = combine(runs)
    ids = {r.reference_id for r in runs if r.reference_id}
    return {
        "format": BASELINE_FORMAT,
        "reference_id": ids.pop() if ids else None,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "note": "norm = benchmark median / reference-op median timed in the same rounds; "
                "median_ms etc. are informational only (machine-dependent).",
        "runs": [{"file": r.path.name, "datetime": r.datetime,
                  "machine_info": _without_flags(r.machine_info),
                  "commit_info": r.commit_info} for r in runs],
        "benchmarks": {
            c.key: {"group": c.group, "norm": c.norm, "norm_runs": list(c.norms),
                    "median_ms": c.median_s * 1e3, "iqr_ms": c.iqr_s * 1e3,
                    "ref_median_ms": c.ref_median_s * 1e3, "timer": c.timer,
                    "extra_info": c.extra_info}
            for c in merged.values()},
    }


def _without_flags(machine_info: dict[str, Any]) -> dict[str, Any]:
    """pytest-benchmark's machine info minus the CPU feature flags (100+ lines of noise)."""
    cpu = {k: v for k, v in (machine_info.get("cpu") or {}).items() if k != "flags"}
    return {**machine_info, "cpu": cpu} if "cpu" in machine_info else dict(machine_info)


def load_baseline(path: str | Path) -> dict[str, Any]:
    """Read and check a baseline written by ``bench perf update-baseline``."""
    data = _read_json(Path(path), "baseline")
    if not isinstance(data, dict) or data.get("format") != BASELINE_FORMAT:
        raise PerfError(f"{path}: not an ofbench baseline (format {BASELINE_FORMAT})")
    benches = data.get("benchmarks")
    if not isinstance(benches, dict) or not all(
            isinstance(v, dict) and isinstance(v.get("norm"), int | float) and v["norm"] > 0
            for v in benches.values()):
        raise PerfError(f"{path}: 'benchmarks' must map names to entries with a positive norm")
    return data


def write_baseline(path: str | Path, baseline: dict[str, Any]) -> None:
    """Write atomically (a crash never leaves half a baseline)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(baseline, indent=1, sort_keys=False, default=str) + "\n")
    tmp.replace(path)


# --------------------------------------------------------------------------- comparing


@dataclass(frozen=True)
class Row:
    """One line of the comparison. ``change = norm / base_norm`` (> 1: slower)."""

    key: str
    group: str | None
    status: str  # ok | REGRESSION | faster | new | missing | not compared
    median_ms: float | None = None
    iqr_ms: float | None = None
    ref_ms: float | None = None
    norm: float | None = None
    base_norm: float | None = None
    change: float | None = None
    note: str = ""


def compare(current: dict[str, Combined], baseline: dict[str, Any], *,
            threshold: float = DEFAULT_THRESHOLD, cpu: str = "", same_class: bool = False
            ) -> list[Row]:
    """Rows for every benchmark in the run or the baseline, run order first. With the
    run's ``cpu`` model given and the baseline's recorded and different, nothing is
    compared (norms do not carry across CPU models: :func:`select_baseline`), unless the
    baseline is of the run's CPU class (``same_class``, :func:`choose_baseline`).

    Raises:
        PerfError: threshold not > 1, or run and baseline use different reference ops.
    """
    if not threshold > 1.0:
        raise PerfError(f"threshold must be > 1 (a slowdown factor), got {threshold}")
    base_id = baseline.get("reference_id")
    run_ids = {c.extra_info.get(REF_ID_KEY) for c in current.values()} - {None}
    if base_id and run_ids and run_ids != {base_id}:
        raise PerfError(f"reference op of the run ({', '.join(sorted(run_ids))}) differs from "
                        f"the baseline's ({base_id}); regenerate the baseline")
    base: dict[str, dict[str, Any]] = baseline["benchmarks"]
    base_cpu = baseline_cpu(baseline)
    other_cpu = (f"baseline measured on {base_cpu}, this run on {cpu}"
                 if cpu and base_cpu and cpu != base_cpu and not same_class else "")
    rows = []
    for c in current.values():
        common = {"median_ms": c.median_s * 1e3, "iqr_ms": c.iqr_s * 1e3,
                  "ref_ms": c.ref_median_s * 1e3, "norm": c.norm}
        b = base.get(c.key)
        if b is None:
            rows.append(Row(c.key, c.group, "new", **common, note="not in baseline"))
            continue
        change = c.norm / float(b["norm"])
        why = other_cpu or _incomparable(c, b)
        if why:
            rows.append(Row(c.key, c.group, "not compared", **common,
                            base_norm=float(b["norm"]), change=change, note=why))
            continue
        limit = max(threshold, float(c.extra_info.get(THRESHOLD_KEY) or 0.0))
        status = ("REGRESSION" if change > limit
                  else "faster" if change < 1.0 / limit else "ok")
        rows.append(Row(c.key, c.group, status, **common, base_norm=float(b["norm"]),
                        change=change, note=f"own limit x{limit:.2f}" if limit > threshold
                        else ""))
    for key, b in base.items():
        if key not in current:
            rows.append(Row(key, b.get("group"), "missing", base_norm=float(b["norm"]),
                            note="in baseline, not in this run"))
    return rows


def cpu_of(machine_info: dict[str, Any]) -> str:
    """The CPU model a run or baseline run was measured on ('' if unrecorded)."""
    ofb = machine_info.get("ofbench") or {}
    return str(ofb.get("cpu") or (machine_info.get("cpu") or {}).get("brand_raw") or "")


def baseline_cpu(baseline: dict[str, Any]) -> str:
    runs = baseline.get("runs") or [{}]
    return cpu_of(runs[0].get("machine_info") or {})


def cpu_class_of(machine_info: dict[str, Any]) -> str:
    """The CPU class (:func:`bench.inference.hardware_class`) a run was measured on, as
    ``benchmarks/conftest.py`` records it ('' if unrecorded)."""
    return str((machine_info.get("ofbench") or {}).get("cpu_class") or "")


def baseline_class(baseline: dict[str, Any], path: str | Path | None = None) -> str:
    """A baseline's CPU class: recorded in its runs, else named by its file,
    ``baseline-<class>.json`` ('' if neither)."""
    runs = baseline.get("runs") or [{}]
    cls = cpu_class_of(runs[0].get("machine_info") or {})
    if cls or path is None:
        return cls
    stem = Path(path).stem
    return stem.split("-", 1)[1] if stem.startswith("baseline-") and "_" in stem else ""


def choose_baseline(path: str | Path, runs: Sequence[Run]) -> tuple[Path, str, str]:
    """``(file, how, run class)``: the baseline for the runs' CPU class, ``how`` saying
    which rule chose it.

    First a file whose class is the runs' (``path`` or a sibling ``<stem>-*.json``), then
    one measured on the runs' CPU model (:func:`select_baseline`), else ``path`` as the
    fallback, whose rows :func:`compare` then marks "not compared" (norms do not carry
    across CPU classes) so that a class without its own baseline never fails.
    """
    path = Path(path)
    cls = cpu_class_of(runs[0].machine_info) if runs else ""
    if cls:
        for cand in [path, *sorted(path.parent.glob(f"{path.stem}-*.json"))]:
            try:
                if cand.is_file() and baseline_class(load_baseline(cand), cand) == cls:
                    return cand, f"chosen by CPU class {cls}", cls
            except PerfError:
                continue
    chosen = select_baseline(path, runs)
    cpu = cpu_of(runs[0].machine_info) if runs else ""
    if chosen.is_file() and cpu and baseline_cpu(load_baseline(chosen)) == cpu:
        return chosen, f"chosen by CPU model {cpu}", cls
    what = f"CPU class {cls or 'unrecorded'}"
    return chosen, (f"fallback: no baseline for {what} beside {path.name}; its rows are "
                    "not compared"), cls


def select_baseline(path: str | Path, runs: Sequence[Run]) -> Path:
    """The baseline measured on the runs' CPU model.

    Norms (ratios to the reference op) are stable on one CPU model but not across
    models: a convolution and the reference op's blur + LK scale differently from one
    micro-architecture to another. So ``path`` is used if its CPU matches the runs' (or
    either is unrecorded); else a sibling ``<stem>-*.json`` whose CPU matches; else
    ``path``, and :func:`compare` marks every row "not compared".
    """
    path = Path(path)
    cpu = cpu_of(runs[0].machine_info) if runs else ""
    if not cpu or not path.is_file() or baseline_cpu(load_baseline(path)) in ("", cpu):
        return path
    for other in sorted(path.parent.glob(f"{path.stem}-*.json")):
        try:
            if baseline_cpu(load_baseline(other)) == cpu:
                return other
        except PerfError:
            continue
    return path


def _incomparable(c: Combined, b: dict[str, Any]) -> str:
    """Why a run's benchmark cannot be compared with its baseline entry ('' if it can)."""
    t_run, t_base = c.extra_info.get("threads"), (b.get("extra_info") or {}).get("threads")
    if t_run is not None and t_base is not None and t_run != t_base:
        return f"threads {t_run} vs baseline {t_base}"
    if c.timer and b.get("timer") and c.timer != b["timer"]:
        return f"timer {c.timer} vs baseline {b['timer']}"
    return ""


def regressions(rows: Sequence[Row]) -> list[Row]:
    return [r for r in rows if r.status == "REGRESSION"]
