"""The suite run: every log x method x trial -> timed front-end -> fusion -> metrics -> store.

One pass per (log, trial) decodes each frame once and feeds it to every method that
still needs that trial, timing each ``process`` call alone (decode is outside the timed
region). Methods are interleaved frame by frame, so machine noise spreads evenly over
them. Each result is written atomically as soon as it exists.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import logging
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.config import Overrides
from bench.errors import BenchError, LogError
from bench.estimator import Measurement, VelocityEstimator, measurement_problem
from bench.logio import FlightLog, open_log
from bench.measurements_io import MeasurementsError, PickledMeasurementsError, pickle_refusal
from bench.names import safe_component
from bench.registry import MethodInfo
from bench.results import (
    MEASUREMENTS_FORMAT,
    ResultStore,
    log_fingerprint,
    plain_copy,
    stable_hash,
)

log_ = logging.getLogger(__name__)

#: Core modules whose source determines a front-end's measurements (with the method's
#: own package): the key of the stored measurements. The shared tracker forms the eq. 15
#: measurement and its covariance (``bench.fusion.noise``), so both are in.
_FRONTEND_MODULES = ("bench.estimator", "bench.logio", "bench.calib", "bench.frames",
                     "bench.geometry", "bench.tracking", "bench.selection", "bench.inference",
                     "bench.exactflow", "bench.fusion.noise", "bench.trajectory")
#: Core modules that turn stored measurements into a result (fusion, metrics, the record).
_FUSION_MODULES = ("bench.backend", "bench.fusion", "bench.geometry", "bench.metrics",
                   "bench.align", "bench.trajectory", "bench.runner")
TAG_KEYS = ("trajectory", "speed_mps", "lighting", "scene", "split")


def _log_tags(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The log's tags for tables: meta's :data:`TAG_KEYS`, phenomena and camera rate."""
    tags = {k: meta.get(k) for k in TAG_KEYS if k in meta}
    if "phenomena" in meta:
        tags["phenomena"] = "+".join(sorted(meta["phenomena"])) or "clean"
    rate = (meta.get("rates_hz") or {}).get("camera")
    if rate is not None:
        tags["camera_hz"] = float(rate)
    tags["imu"] = _imu_tag(meta)
    return tags


def _imu_tag(meta: Mapping[str, Any]) -> str:
    """Where the log's IMU comes from: a synthetic profile, recorded, or derived from mocap
    (tables name it: a fused comparison depends on how noisy the IMU is)."""
    model = meta.get("imu_model") or {}
    if model.get("source") == "recorded":
        return "recorded"
    if model.get("profile"):
        return str(model["profile"])
    prov = meta.get("provenance") or {}
    derived = prov.get("derived") or {}
    if {"gyro", "accel"} & set(derived):
        return "derived from mocap"
    # the generator before IMU profiles had only the datasheet model
    return "datasheet" if prov.get("generator") == "bench.synth" else "recorded"


@dataclass
class RunOptions:
    """How a run is carried out (not what it computes, except ``align`` and ``trials``)."""

    out_dir: Path
    trials: int = 1
    force: bool = False
    warmup_frames: int = 10
    max_frames: int | None = None
    align: str = "none"
    progress: bool = True
    #: store each front-end pass's measurements (``measurements/``), so that a change of
    #: back-end settings or code re-fuses them instead of running the front-end again
    keep_measurements: bool = True
    machine: dict[str, Any] = field(default_factory=dict)
    #: load an older version's pickled measurements (they can run code: only a run
    #: folder the user trusts, ``--trust-pickles``); without, they are measured again
    trust_pickles: bool = False


@dataclass
class RunSummary:
    computed: int = 0
    reused: int = 0
    failed: list[str] = field(default_factory=list)
    run_dir: Path | None = None
    #: ``ok`` results that carry a warning flag (e.g. IMU-only: no camera update fused).
    flagged: list[str] = field(default_factory=list)
    #: results fused again from stored measurements (the front-end did not run)
    refused: int = 0


def _source_hash(module_name: str) -> str:
    """Hash of a module's source (a package: every .py file under it)."""
    spec = importlib.util.find_spec(module_name)
    if spec is None or spec.origin is None:
        return "missing"
    origin = Path(spec.origin)
    files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
    h = hashlib.sha256()
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def code_version(info: MethodInfo) -> dict[str, str]:
    """Source hashes of the core's front-end modules and of the method's package."""
    method_mod = info.target.partition(":")[0]
    top = method_mod.rsplit(".", 1)[0] if method_mod.count(".") >= 2 else method_mod
    return {"core": stable_hash([_source_hash(m) for m in _FRONTEND_MODULES]),
            "method": _source_hash(top)}


def fusion_version() -> str:
    """Source hash of the core modules that fuse and score stored measurements."""
    return stable_hash([_source_hash(m) for m in _FUSION_MODULES])


def result_key(mkey: str, fconf: Mapping[str, Any], align: str,
               fusion_v: str | None = None) -> str:
    """The key of the result fused from measurements ``mkey`` with back-end settings
    ``fconf`` (``fusion_v``: :func:`fusion_version`, computed if not given)."""
    return stable_hash([mkey, fusion_v or fusion_version(), fconf, align])


def job_keys(fp: str, n_frames: int, info: MethodInfo, conf: Mapping[str, Any], trial: int,
             fconf: Mapping[str, Any], align: str, *extra: Any,
             fusion_v: str | None = None) -> tuple[str, str]:
    """``(measurements key, result key)`` of one (log, method, trial).

    The first names the front-end's stored measurements: the log's content, the frames,
    the method, its parameters, the front-end code and the trial (``extra``: a count
    source's measurements key). The result key adds what fusion and scoring depend on,
    so a change of back-end settings or code re-fuses stored measurements without
    running the front-end again.
    """
    mkey = stable_hash([fp, n_frames, info.name, info.target, conf, code_version(info),
                        trial, *extra])
    return mkey, result_key(mkey, fconf, align, fusion_v)


def method_conf(info: MethodInfo, overrides: Overrides) -> dict[str, Any]:
    """Effective parameters of a method, type-checked against its defaults.

    Only the parameters are checked here (a user mistake aborts the run); constructing
    the estimator (weights, sessions) happens per log, where a failure is recorded.
    """
    from bench.estimator import merge_conf

    cls = info.load()
    return dict(merge_conf(cls.default_conf, overrides.get(info.name), owner=info.name))


def fusion_conf(overrides: Overrides) -> dict[str, Any]:
    """Effective back-end parameters, type-checked and with their choices checked."""
    from bench.backend import _CHOICES, DEFAULT_BACKEND_CONF
    from bench.errors import ParameterError
    from bench.estimator import merge_conf

    conf = dict(merge_conf(DEFAULT_BACKEND_CONF, overrides.get("fusion"), owner="fusion"))
    for key, choices in _CHOICES.items():  # a wrong choice would fail every result
        if conf[key] not in choices:
            raise ParameterError(f"fusion.{key} must be one of {', '.join(choices)}, "
                                 f"got {conf[key]!r}")
    return conf


def check_overrides(overrides: Overrides, methods: Sequence[MethodInfo]) -> None:
    """Refuse, before any work, overrides of an unknown section or with a bad value.

    Sections are ``fusion`` and method names (registered or selected); the selected
    methods' and the back-end's parameters are type-checked.

    Raises:
        ParameterError: with the list of known sections, or the parameter at fault.
    """
    from bench.errors import ParameterError
    from bench.registry import discover

    fusion_conf(overrides)
    known = {"fusion", *discover(), *(m.name for m in methods)}
    bad = sorted(set(overrides) - known)
    if bad:
        raise ParameterError(f"unknown parameter section '{bad[0]}' (known: fusion, "
                             f"{', '.join(sorted(known - {'fusion'}))})")
    for m in methods:
        if m.available:
            conf = method_conf(m, overrides)
            if overrides.get(m.name):
                _check_constructs(m, conf)


def _check_constructs(info: MethodInfo, conf: Mapping[str, Any]) -> None:
    """Construct a method with overridden parameters once, so a value its constructor
    refuses (``fpc.crop=-5``) is a user mistake before anything runs, not a failed
    result per log. Other construction failures (weights, sessions) stay per log."""
    from bench.errors import ParameterError

    try:
        info.load()(conf)
    except ParameterError:
        raise
    except Exception:  # noqa: BLE001 - recorded per log, where it happens again
        pass


@dataclass
class _Job:
    """One (method, trial) within a log pass."""

    info: MethodInfo
    trial: int
    key: str
    params: dict[str, Any]
    est: VelocityEstimator | None = None
    measurements: list[Measurement] = field(default_factory=list)
    times_ns: list[int] = field(default_factory=list)
    error: str | None = None
    #: count-matched control: (source method, key of the source's result on the log, key
    #: of the source's measurements)
    count_source: tuple[str, str, str] | None = None
    schedule: dict[int, int] | None = None
    #: key of this job's stored measurements (:func:`job_keys`)
    mkey: str = ""
    #: the stored front-end pass this job re-fuses (None: the front-end runs)
    stored: dict[str, Any] | None = None


def _timing_summary(times_ns: np.ndarray) -> dict[str, float]:
    """Statistics over per-frame process times (first frame excluded: it has no pair)."""
    ms = times_ns[1:] * 1e-6 if len(times_ns) > 1 else times_ns * 1e-6
    if len(ms) == 0:
        return {}
    q25, q50, q75, q95 = np.percentile(ms, [25, 50, 75, 95])
    mean = float(ms.mean())
    return {"time_mean_ms": mean, "time_median_ms": float(q50), "time_p95_ms": float(q95),
            "time_iqr_ms": float(q75 - q25), "time_std_ms": float(ms.std()),
            "hz": 1000.0 / mean if mean > 0 else float("inf"), "n_timed": int(len(ms))}


def _series(job: _Job, backend: Any, log: FlightLog) -> dict[str, np.ndarray]:
    """Per-frame arrays for figures (velocities, features, timing, diagnostics)."""
    ms = job.measurements
    nan2 = np.full(2, np.nan)
    out: dict[str, np.ndarray] = {
        "t_ns": np.array([m.t_ns for m in ms], np.int64),
        "valid": np.array([m.valid for m in ms], bool),
        "disp_px": np.array([m.disp_px if m.disp_px is not None else nan2 for m in ms], float),
        "time_ns": np.array(job.times_ns, np.int64),
        "n_detected": np.array([m.n_detected for m in ms], np.int32),
        "n_selected": np.array([m.n_selected for m in ms], np.int32),
        "n_tracked": np.array([m.n_tracked for m in ms], np.int32),
    }
    diag_keys = sorted({k for m in ms for k in m.diagnostics})
    for k in diag_keys:
        out[f"diag_{k}"] = np.array([float(m.diagnostics.get(k, np.nan)) for m in ms])
    pts = [(i, m.points_px, m.scores) for i, m in enumerate(ms) if m.points_px is not None]
    if pts:
        out["feat_frame"] = np.concatenate([np.full(len(p), i, np.int32) for i, p, _ in pts])
        out["feat_px"] = np.concatenate([p for _, p, _ in pts]).astype(np.float32)
        out["feat_score"] = np.concatenate(
            [s if s is not None else np.full(len(p), np.nan) for _, p, s in pts]
        ).astype(np.float32)
    cand_i = _candidate_frame(ms)
    if cand_i is not None:  # all candidates of one frame (thesis fig. 24)
        out["cand_px"] = np.asarray(ms[cand_i].extras["candidates_px"], np.float32)
        out["cand_frame"] = np.int32(cand_i)
    if backend is not None:
        est = backend.estimate
        out.update({"v_camera_meas_mps": backend.v_camera_mps,
                    "v_world_meas_mps": backend.v_world_meas_mps,
                    "est_p_world_m": est.p_world_m, "est_q_world_body": est.q_world_body,
                    "est_v_world_mps": est.v_world_mps,
                    "P_diag": np.diagonal(backend.P, axis1=1, axis2=2).copy()})
        gt = log.groundtruth
        t = out["t_ns"].astype(float)
        out["gt_p_world_m"] = np.column_stack(
            [np.interp(t, gt.t_ns.astype(float), gt.p_world_m[:, i]) for i in range(3)])
        out["gt_v_world_mps"] = np.column_stack(
            [np.interp(t, gt.t_ns.astype(float), gt.v_world_mps[:, i]) for i in range(3)])
        from bench.metrics import nees_per_sample

        out["nees"] = nees_per_sample(est, gt, backend.P)  # 9 dof, NaN without GT
        if backend.cov_camera_mps2 is not None:  # the camera update's noise (m/s)^2
            out["cov_camera_mps2"] = backend.cov_camera_mps2
    return out


def _candidate_frame(ms: Sequence[Measurement]) -> int | None:
    """The frame whose candidates the series keeps: the first with any from mid-log."""
    return next((i for i in range(len(ms) // 2, len(ms)) if "candidates_px" in ms[i].extras),
                None)


def measurements_record(job: _Job, res: Mapping[str, Any]) -> dict[str, Any]:
    """What a fresh front-end pass stores for fusing again (``measurements/<mkey>.pkl``):
    the measurements (figure extras kept on the series' candidate frame only), the
    per-frame times, and the pass's identity and machine."""
    import dataclasses

    ms = job.measurements
    cand_i = _candidate_frame(ms)
    slim = [m if i == cand_i or not m.extras else dataclasses.replace(m, extras={})
            for i, m in enumerate(ms)]
    # identity and machine as the result JSON holds them (plain values only)
    plain = plain_copy({"identity": res["method"]["identity"],
                        "machine": res.get("machine", {})})
    return {"format": MEASUREMENTS_FORMAT, "mkey": job.mkey, "method": job.info.name,
            "trial": job.trial, "measurements": slim, "times_ns": list(job.times_ns),
            **plain}


def _features_summary(ms: Sequence[Measurement]) -> dict[str, float]:
    if not ms:
        return {}
    return {"n_detected_mean": float(np.mean([m.n_detected for m in ms])),
            "n_selected_mean": float(np.mean([m.n_selected for m in ms])),
            "n_tracked_mean": float(np.mean([m.n_tracked for m in ms])),
            "valid_frac": float(np.mean([m.valid for m in ms]))}


def _log_record(path: Path, log: FlightLog | None, n_frames: int | None,
                fingerprint: str | None = None) -> dict[str, Any]:
    meta = log.meta if log is not None else {}
    rec = {"name": meta.get("name", path.name), "path": str(path),
           "tags": _log_tags(meta),
           "n_frames": n_frames}
    if fingerprint is not None:  # the log's content hash (merging, re-fusing elsewhere)
        rec["fingerprint"] = fingerprint
    return rec


def run(logs: Sequence[Path], methods: Sequence[MethodInfo], overrides: Overrides,
        opts: RunOptions, *, on_result: Callable[[dict[str, Any]], None] | None = None,
        ) -> RunSummary:
    """Run every method on every log; see the module docstring. Never raises for a bad
    log, a corrupt frame or a failing method: those become failed results. ``results.csv``
    is rebuilt at the end, even when the run is interrupted."""
    try:
        return _run(logs, methods, overrides, opts, on_result=on_result)
    finally:
        ResultStore(opts.out_dir).write_table()


def _run(logs: Sequence[Path], methods: Sequence[MethodInfo], overrides: Overrides,
         opts: RunOptions, *, on_result: Callable[[dict[str, Any]], None] | None = None,
         ) -> RunSummary:
    store = ResultStore(opts.out_dir)
    summary = RunSummary(run_dir=opts.out_dir)
    fconf = fusion_conf(overrides)
    fusion_v = fusion_version()  # the loaded back-end's code: once per run
    # Validate every available method's parameters before any work (a user mistake).
    params = {m.name: method_conf(m, overrides) for m in methods if m.available}
    emit = _emitter(store, summary, on_result)

    def base(info: MethodInfo, trial: int, logrec: dict[str, Any]) -> dict[str, Any]:
        return {"log": logrec, "trial": trial, "fusion": fconf, "align": opts.align,
                "method": {"name": info.name, "origin": info.origin, "target": info.target,
                           "params": params.get(info.name, {})},
                "machine": opts.machine}

    def keep(job: _Job, res: Mapping[str, Any]) -> None:
        store.put_measurements(job.mkey, measurements_record(job, res))

    def finish(jobs: list[_Job], log: FlightLog, trial: int, logrec: dict[str, Any]) -> None:
        _finish_jobs(jobs, log, fconf, opts, emit,
                     lambda job: base(job.info, trial, logrec), summary,
                     keep=keep if opts.keep_measurements else None)

    warned: set[str] = set()  # one warning per kind of unusable stored measurements
    for log_path in logs:
        log_path = Path(log_path)
        try:
            log = open_log(log_path)
            fp = log_fingerprint(log_path)
        except Exception as exc:  # any failure is this log's own: the suite goes on
            if not isinstance(exc, LogError | OSError):
                log_.debug("opening %s failed", log_path, exc_info=True)
                exc = f"{log_path}: cannot be opened ({type(exc).__name__}: {exc})"
            for info in methods:
                for trial in range(opts.trials):
                    key = stable_hash(["log-error", str(log_path), info.name, trial])
                    emit(key, {**base(info, trial, _log_record(log_path, None, None)),
                               "status": "failed", "error": f"log: {exc}"})
            continue
        n_frames = len(log) if opts.max_frames is None else min(len(log), opts.max_frames)
        logrec = _log_record(log_path, log, n_frames, fp)

        def key_of(info: MethodInfo, conf: Mapping[str, Any], trial: int,
                   *extra: Any) -> tuple[str, str]:
            return job_keys(fp, n_frames, info, conf, trial, fconf, opts.align,  # noqa: B023
                            *extra, fusion_v=fusion_v)

        for trial in range(opts.trials):
            jobs: list[_Job] = []
            matched: list[_Job] = []  # controls that keep another method's per-frame count
            refuse: list[_Job] = []  # stored measurements, fused again
            for info in methods:
                if not info.available:
                    key = stable_hash(["unavailable", fp, info.name, trial])
                    emit(key, {**base(info, trial, logrec), "status": "failed",
                               "error": f"unavailable: {info.error}"})
                    continue
                source = _count_source(info, params[info.name], methods, overrides, key_of)
                mkey, key = key_of(info, params[info.name], trial,
                                   *(("counts", source[2]) if source else ()))
                prev = store.get(key)
                if prev is not None and prev.get("status") == "ok" and not opts.force:
                    summary.reused += 1
                    continue
                job = _Job(info, trial, key, params[info.name], count_source=source,
                           mkey=mkey)
                if not opts.force and opts.keep_measurements:
                    job.stored = _stored_pass(store, mkey, opts, warned)
                if job.stored is not None:
                    refuse.append(job)
                else:
                    (matched if source else jobs).append(job)
            if refuse:  # first: a count source re-fused here writes the series its
                finish(refuse, log, trial, logrec)  # controls read below
            if jobs:
                _log_pass(log, n_frames, jobs, opts, trial)
            finish(jobs, log, trial, logrec)
            if matched:  # after their source has run and been stored (trial 0 of it)
                for job in matched:
                    _load_count_schedule(job, store)
                _log_pass(log, n_frames, matched, opts, trial)
                finish(matched, log, trial, logrec)
    return summary


def _stored_pass(store: ResultStore, mkey: str, opts: RunOptions,
                 warned: set[str]) -> dict[str, Any] | None:
    """The stored front-end pass ``mkey`` to re-fuse, or None: the front-end runs again
    (and stores it anew) when none is stored or the stored one cannot be used (an
    untrusted older pickle, a corrupt file, another format version)."""
    try:
        return store.get_measurements(mkey, trust_pickles=opts.trust_pickles)
    except PickledMeasurementsError as exc:
        if "pickle" not in warned:
            warned.add("pickle")
            log_.warning("%s; measuring again instead", exc)
    except MeasurementsError as exc:
        log_.warning("%s; measuring again", exc)
    return None


def _emitter(store: ResultStore, summary: RunSummary,
             on_result: Callable[[dict[str, Any]], None] | None
             ) -> Callable[..., None]:
    """``emit(key, result, series=None)``: store a result, note its failure or flags in
    ``summary``, and tell ``on_result``."""
    def emit(key: str, result: dict[str, Any], series: dict | None = None) -> None:
        store.put(key, result, series)
        where = f"{result['log']['name']} / {result['method']['name']}"
        if result["status"] != "ok":
            summary.failed.append(f"{where}: {result.get('error')}")
        for flag in result.get("flags", []):
            summary.flagged.append(f"{where}: {flag}")
        if on_result is not None:
            on_result({**result, "key": key})
    return emit


def _count_source(info: MethodInfo, conf: Mapping[str, Any], methods: Sequence[MethodInfo],
                  overrides: Overrides, key_of: Callable[..., tuple[str, str]]
                  ) -> tuple[str, str, str] | None:
    """``(source method, key of its trial-0 result, key of its trial-0 measurements)`` on
    this log for a count-matched control, else None. The source's parameters are this
    run's, or its defaults."""
    conf_key = info.load().count_source_key
    name = conf.get(conf_key) if conf_key else None
    if not name:
        return None
    from bench.registry import resolve

    by_name = {m.name: m for m in methods}
    try:
        src = by_name.get(name) or resolve([name])[0]
    except BenchError:
        return (name, "!unknown", "!unknown")  # the job fails clearly before its pass
    if not src.available:
        return (name, "!unavailable", "!unavailable")
    mkey, key = key_of(src, method_conf(src, overrides), 0)
    return (name, key, mkey)


def _load_count_schedule(job: _Job, store: ResultStore) -> None:
    """The source's kept count per frame time, from its stored series (or a job error)."""
    name, key, _ = job.count_source
    param = f"{job.info.name}.{job.info.load().count_source_key}"
    if key.startswith("!"):
        job.error = f"setup: {param}={name}: {key[1:]} method"
        return
    res = store.get(key)
    if res is None or res.get("status") != "ok" or not store.series_path(key).is_file():
        why = "failed" if res is not None else "not in this run directory"
        job.error = (f"setup: {param}={name}: {name}'s result on this log is {why}; run "
                     f"{name} first (add it to --methods), or set {param}=\"\" for the "
                     "fixed budget")
        return
    job.schedule = count_schedule(store.load_series(key))


def count_schedule(series: Mapping[str, Any]) -> dict[int, int]:
    """A source's kept count per frame time (``t_ns`` -> count) from its stored series."""
    t_ns, n_sel = series["t_ns"], series["n_selected"]
    # n_selected of frame i+1 is what the source kept in frame i (and tracked into i+1)
    return {int(t): int(n) for t, n in zip(t_ns[:-1], n_sel[1:], strict=True)}


def _finish_jobs(jobs: list[_Job], log: FlightLog, fconf: Mapping[str, Any], opts: RunOptions,
                 emit: Callable[..., None], res_of: Callable[[_Job], dict[str, Any]],
                 summary: RunSummary, *,
                 keep: Callable[[_Job, Mapping[str, Any]], None] | None = None) -> None:
    """Fuse, evaluate and store every job of a pass (``keep``: store each fresh pass's
    measurements first); close each estimator and drop each job's measurements once its
    result is stored, then hand the freed heap back to the OS (:func:`release_memory`).

    A job with ``stored`` measurements is fused again from them: its result keeps the
    front-end pass's identity, machine and timing, and names the run that fused it in
    ``fused_by``.
    """
    for job in jobs:
        try:
            res = res_of(job)
            if job.stored is not None:
                job.measurements = job.stored["measurements"]
                job.times_ns = job.stored["times_ns"]
                res["method"]["identity"] = job.stored["identity"]
                res["machine"] = job.stored["machine"]
            else:
                res["method"]["identity"] = safe_identity(job.est)
                if keep is not None and job.error is None and job.measurements:
                    try:
                        keep(job, res)
                    except (OSError, MeasurementsError) as exc:  # a cache; the result is kept
                        log_.warning("measurements of %s not stored: %s", job.info.name, exc)
            res["fused_by"] = {k: opts.machine.get(k) for k in ("git_commit", "date", "host")}
            if job.mkey:
                res["mkey"] = job.mkey  # the stored measurements it was fused from
            if job.count_source is not None:
                res["method"]["count_source"] = {"method": job.count_source[0],
                                                 "key": job.count_source[1]}
            if job.error is not None:
                emit(job.key, {**res, "status": "failed", "error": job.error})
                continue
            try:
                result, series = _evaluate(job, log, fconf, opts)
            except Exception as exc:  # a back-end failure on one method is recorded
                log_.debug("back-end failed", exc_info=True)
                emit(job.key, {**res, "status": "failed",
                               "error": f"back-end: {type(exc).__name__}: {exc}"})
                continue
            emit(job.key, {**res, **result, "status": "ok"}, series)
            if job.stored is not None:
                summary.refused += 1
            else:
                summary.computed += 1
        finally:  # what a finished job no longer needs: its estimator (runtimes),
            _release(job)  # its measurements (stored already)

    release_memory()


def _release(job: _Job) -> None:
    if job.est is not None:
        job.est.close()
        job.est = None
    job.measurements, job.times_ns, job.stored = [], [], None


def release_memory() -> None:
    """Collect garbage and return the freed heap to the OS (glibc ``malloc_trim``): the
    runtimes and per-frame arrays of a finished pass leave holes in the heap that the next
    log's pass would otherwise add to, not reuse."""
    import contextlib
    import ctypes
    import gc

    gc.collect()
    with contextlib.suppress(OSError, AttributeError):  # not glibc: the collector's work only
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def _log_pass(log: FlightLog, n_frames: int, jobs: list[_Job], opts: RunOptions,
              trial: int) -> None:
    """Decode each frame once; time every job's ``process`` on it, interleaved."""
    cam = log.calib.camera
    try:  # warm-up frames decoded once for every job
        warmup = list(log.iter_frames(stop=min(opts.warmup_frames, n_frames)))
    except LogError as exc:
        for job in jobs:
            job.error = _describe(exc, "setup")
        return
    exact = None
    jobs = [j for j in jobs if j.error is None]  # (a count source that was not found)
    for job in jobs:
        try:
            job.est = job.info.load()(job.params)
            job.est.trial = trial  # seeds of stochastic methods (a spread over trials)
            if job.count_source is not None:
                job.est.set_count_schedule(job.schedule)
            if job.est.uses_exact_flow:
                if exact is None:
                    exact = _exact_flow(log)
                job.est.set_exact_flow(exact or None)
            job.est.reset(cam)
            # Warm-up on the first frames (caches, lazy init, JIT), then start afresh.
            for fr in warmup:
                job.est.process(fr)
            job.est.reset(cam)
        except Exception as exc:
            job.error = _describe(exc, "setup")
    active = [j for j in jobs if j.error is None]
    frames = log.iter_frames(stop=n_frames)
    if opts.progress:
        from tqdm import tqdm

        from bench.progress import bar_kwargs

        names = ",".join(j.info.name for j in active)
        frames = tqdm(frames, total=n_frames, leave=False, unit="fr", **bar_kwargs(),
                      desc=f"{log.name} [{names}] trial {trial}")
    clock = time.perf_counter_ns
    try:
        _time_frames(frames, active, clock, extras_from=n_frames // 2)
    except LogError as exc:  # a frame that does not decode: every job still running fails
        for job in active:
            if job.error is None:
                job.error = f"decode: {exc}"


def _time_frames(frames: Any, active: list[_Job], clock: Callable[[], int], *,
                 extras_from: int = 0) -> None:
    """Feed each frame to every active job, timing ``process`` alone.

    A measurement's ``extras`` (all candidates: figures) are kept on one frame only, the
    first from ``extras_from`` on that has candidates (:func:`_candidate_frame`, what the
    series and the stored measurements keep), and dropped on the others as they come:
    held for every frame they grew with the log's length.
    """
    kept: set[int] = set()  # jobs whose candidate frame is kept
    for frame in frames:
        for job in active:
            if job.error is not None:
                continue
            try:
                t0 = clock()
                m = job.est.process(frame)
                t1 = clock()
            except Exception as exc:
                job.error = _describe(exc, f"frame {frame.index}")
                continue
            if not isinstance(m, Measurement):
                job.error = f"frame {frame.index}: process() returned {type(m).__name__}"
                continue
            bad = measurement_problem(m)
            if bad is not None:  # the plug-in and the field, not a back-end error later
                job.error = (f"frame {frame.index}: {job.info.target or job.info.name} broke "
                             f"the Measurement contract: {bad}")
                continue
            if m.extras:
                if (id(job) not in kept and len(job.measurements) >= extras_from
                        and "candidates_px" in m.extras):
                    kept.add(id(job))
                else:
                    m = dataclasses.replace(m, extras={})
            job.measurements.append(m)
            job.times_ns.append(t1 - t0)


def _exact_flow(log: FlightLog) -> Any:
    """The log's exact flow, or False where it has none (imported logs)."""
    from bench.exactflow import ExactFlow

    return ExactFlow.from_log(log) or False


def safe_identity(est: VelocityEstimator | None) -> dict[str, Any]:
    """``est.identity()``, or the error it raised (a broken plug-in must not stop the run)."""
    if est is None:
        return {}
    try:
        return dict(est.identity())
    except Exception as exc:
        return {"identity_error": _describe(exc, "identity")}


def _describe(exc: BaseException, where: str) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    loc = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
    return f"{where}: {type(exc).__name__}: {exc}{loc}"


def _evaluate(job: _Job, log: FlightLog, fconf: Mapping[str, Any],
              opts: RunOptions) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    from bench.backend import run_backend
    from bench.metrics import evaluate

    backend = run_backend(log, job.measurements, fconf)
    metrics = evaluate(backend, log.groundtruth, align=opts.align)
    times = np.asarray(job.times_ns, np.int64)
    timing = _timing_summary(times)
    n = max(len(job.measurements), 1)
    timing["ekf_ms_per_frame"] = backend.ekf_time_s * 1e3 / n
    from bench.tracking import stage_summary

    stages = stage_summary(job.measurements, job.times_ns)
    if stages:
        timing["stages_ms"] = stages
    result = {"metrics": {k: _num(v) for k, v in metrics.items()}, "timing": timing,
              "features": _features_summary(job.measurements), "fusion": dict(backend.conf),
              "fusion_stats": dict(backend.stats)}
    flags = result_flags(backend.stats)
    if flags:
        result["flags"] = flags
    return result, _series(job, backend, log)


def result_flags(stats: Mapping[str, Any]) -> list[str]:
    """Warnings a result carries into the tables (it is ``ok`` but not what it seems):
    IMU-only dead reckoning, and the back-end's own (e.g. a height from ground truth)."""
    from bench.backend import backend_flags

    flags = list(backend_flags(stats))
    if stats.get("n_cam_updates", 0) == 0:
        why = (" (no range readings to scale the flow)" if stats.get("n_no_range", 0) else "")
        flags.insert(0, f"imu_only: no camera update was fused{why}: IMU-only dead reckoning")
    return flags


def _num(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return v


def check_methods(methods: Sequence[MethodInfo]) -> None:
    """Refuse an empty method list (a user mistake)."""
    if not methods:
        raise BenchError("no methods selected")


def refuse(src_dir: Path, overrides: Overrides, opts: RunOptions, *,
           methods: Sequence[str] | None = None,
           on_result: Callable[[dict[str, Any]], None] | None = None) -> RunSummary:
    """Fuse a run's stored front-end measurements again, with this back-end's code and
    ``overrides["fusion"]``, into ``opts.out_dir``; no front-end runs.

    Every ok result of ``src_dir`` (of ``methods``, if given) whose measurements are
    stored becomes a result fused and scored anew. It keeps the front-end pass's
    identity, machine and timing, and names this run in ``fused_by``; so the same
    measurements can be compared under two back-ends, or a front-end run made at one
    commit fused with the back-end of another. A result with no stored measurements, or
    whose log changed since it was measured (content hash), becomes a failed result.
    """
    import copy

    from bench.errors import ParameterError
    from bench.registry import MethodInfo

    extra = sorted(set(overrides) - {"fusion"})
    if extra:
        raise ParameterError(f"re-fusing takes fusion.* settings only, not {extra[0]}.*: a "
                             "front-end setting needs `bench run`")
    src = ResultStore(src_dir)
    if not (Path(src_dir) / "results").is_dir():
        raise BenchError(f"{src_dir}: no results to re-fuse (not a run directory)")
    store = ResultStore(opts.out_dir)
    fconf = fusion_conf(overrides)
    summary = RunSummary(run_dir=opts.out_dir)
    wanted = None if methods is None else set(methods)
    todo = [r for r in src.all() if r.get("status") == "ok" and r.get("mode") != "realtime"
            and (wanted is None or r["method"]["name"] in wanted)]
    if wanted is not None:
        have = sorted({r["method"]["name"] for r in src.all()})
        unknown = sorted(wanted - set(have))
        if unknown:
            raise BenchError(f"{src_dir}: no results of method(s) {', '.join(unknown)} (it "
                             f"has: {', '.join(have) or 'none'})")
    if not todo:
        raise BenchError(f"{src_dir}: no ok results to re-fuse")
    for r in todo:  # keys name files: a foreign result's must be one file name
        safe_component(r.get("key"), f"{src_dir}: result key")
        if r.get("mkey"):
            safe_component(r["mkey"], f"{src_dir}: measurements key of result {r['key']}")
    if not opts.trust_pickles:  # an older run's pickles: refused before anything runs
        pickled = [src.legacy_measurements_path(r["mkey"]) for r in todo if r.get("mkey")
                   and not src.measurements_path(r["mkey"]).is_file()
                   and src.legacy_measurements_path(r["mkey"]).is_file()]
        if pickled:
            raise PickledMeasurementsError(pickle_refusal(pickled[0], len(pickled) - 1))
    # new key of each source result, so a control's count source points into the new run
    fusion_v = fusion_version()
    new_key = {r["key"]: result_key(r["mkey"], fconf, opts.align, fusion_v)
               for r in todo if r.get("mkey")}
    emit = _emitter(store, summary, on_result)

    by_log: dict[str, list[dict[str, Any]]] = {}
    for r in todo:
        by_log.setdefault(r["log"]["path"], []).append(r)
    for path, rs in by_log.items():
        log, fp, log_error = None, None, None
        try:
            log = open_log(Path(path))
            fp = log_fingerprint(Path(path))
        except Exception as exc:  # any failure is this log's own: the others go on
            log_error = (f"log: {exc}" if isinstance(exc, LogError | OSError) else
                         f"log: {path}: cannot be opened ({type(exc).__name__}: {exc})")
        for r in rs:
            old_fp = r["log"].get("fingerprint")
            key = new_key.get(r["key"]) or stable_hash(["refuse-missing", r["key"], fconf])
            prev = store.get(key)
            if prev is not None and prev.get("status") == "ok" and not opts.force:
                summary.reused += 1
                continue
            m = r["method"]
            base = {"log": r["log"], "trial": r.get("trial", 0), "fusion": fconf,
                    "align": opts.align, "refused_from": {"run": str(src_dir), "key": r["key"]},
                    "method": {k: m[k] for k in ("name", "origin", "target", "params")
                               if k in m}}
            rec, error = None, log_error
            if r.get("mkey"):
                try:
                    rec = src.get_measurements(r["mkey"], trust_pickles=opts.trust_pickles)
                except MeasurementsError as exc:  # corrupt, another version, or not ours
                    error = error or str(exc)
            if error is None and old_fp is not None and old_fp != fp:
                error = (f"log: {path} changed since it was measured (content hash {fp} != "
                         f"{old_fp})")
            if error is None and rec is None:
                error = (f"no stored measurements for {r['key']} in {src_dir} (measured "
                         "before they were stored, or with --executor dask): run it again "
                         "with `bench run`")
            if error is not None:
                emit(key, {**base, "machine": r.get("machine", {}), "status": "failed",
                           "error": error})
                continue
            info = MethodInfo(name=m["name"], target=m.get("target", ""),
                              origin=m.get("origin", ""))
            cs = m.get("count_source")
            job = _Job(info, base["trial"], key, m.get("params", {}), mkey=r["mkey"],
                       stored=rec,
                       count_source=None if cs is None else
                       (cs["method"], new_key.get(cs["key"], cs["key"]), ""))
            _finish_jobs([job], log, fconf, opts, emit,
                         lambda _j, base=base: copy.deepcopy(base), summary)
    return summary
