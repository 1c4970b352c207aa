"""Where a run's passes execute: in this process (``serial``) or on a Dask cluster (``dask``).

The serial executor is :func:`bench.runner.run`, unchanged. The Dask executor plans the
same (log, method, trial) results with the runner's own functions (so the result keys are
the serial run's keys), skips those already stored, and submits one task per remaining
result. A task opens the log on its worker, checks the log's content hash against the
client's, runs the runner's pass on that one method, fuses and evaluates it, and sends
``(key, result, series)`` back. Only the client writes the store, one result at a time as
the tasks finish, so no two processes ever write one file and an interrupted run resumes
like a serial one.

Timing: every pass is also the result's timing pass, so every pass task holds its host's
one timing slot while it runs: the ``timing`` worker resource (one per worker) for the
scheduler, and an exclusive ``flock`` on a file in the host's temporary folder for hosts
that run several workers. Passes therefore never share a host's cores with each other;
parallelism comes from hosts, not from cores of one host. Each result records the host,
CPU model and wall-clock window (``machine.timing_window``) of its pass.

Suite generation (:func:`dask_generator`) needs no timing slot: one task per flight,
written by the worker into the shared cache folder the client names.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import fcntl
import os
import platform
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.config import Overrides
from bench.errors import BenchError, LogError
from bench.registry import MethodInfo
from bench.results import ResultStore, log_fingerprint, stable_hash

EXECUTORS = ("serial", "dask")
#: The worker resource a pass task needs; a worker offers one (start workers with
#: ``--resources timing=1``, one worker per host for a cluster's timing figures).
TIMING_RESOURCE = "timing"
#: The host-wide lock file of the timing slot (in the host's temporary folder).
TIMING_LOCK_NAME = "ofbench-timing.lock"


@dataclass(frozen=True)
class ExecutorOptions:
    """How to reach the workers (``kind`` ``serial`` ignores the rest)."""

    kind: str = "serial"
    #: Address of a running scheduler (``tcp://host:8786``); None starts a LocalCluster.
    scheduler: str | None = None
    #: LocalCluster worker count (None: the machine's CPU count).
    workers: int | None = None
    #: LocalCluster workers as processes (True) or threads of this process (False).
    processes: bool = True
    #: Thread count each pass pins (OpenCV, torch, BLAS) on its worker.
    threads: int = 1


def check_options(ex: ExecutorOptions) -> None:
    """Refuse a nonsensical executor choice before any work (one line)."""
    from bench.errors import ParameterError

    if ex.kind not in EXECUTORS:
        raise ParameterError(f"--executor must be one of {', '.join(EXECUTORS)}, got {ex.kind!r}")
    if ex.kind == "serial" and (ex.scheduler or ex.workers):
        raise ParameterError("--scheduler and --workers need --executor dask")
    if ex.workers is not None and ex.workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {ex.workers}")
    if ex.scheduler and ex.workers:
        raise ParameterError("--workers sizes the local cluster; a running scheduler "
                             "(--scheduler) has the workers it has")


@contextlib.contextmanager
def dask_client(ex: ExecutorOptions) -> Iterator[Any]:
    """A ``distributed.Client``: to ``ex.scheduler``, or to a new LocalCluster.

    Raises:
        BenchError: dask is not installed, or the scheduler does not answer.
    """
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:
        raise BenchError("--executor dask needs dask.distributed: pip install "
                         "'ofbench[dask]'") from exc
    import logging

    if not logging.getLogger().isEnabledFor(logging.DEBUG):  # -v keeps Dask's INFO lines
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if ex.scheduler:
        try:
            client = Client(ex.scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise BenchError(f"scheduler {ex.scheduler} unreachable: "
                             f"{' '.join(str(exc).split()) or type(exc).__name__}") from exc
        with client:
            yield client
        return
    n = ex.workers or os.cpu_count() or 1
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=ex.processes,
                      resources={TIMING_RESOURCE: 1}, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def check_timing_workers(client: Any) -> None:
    """Refuse a cluster where no worker offers the ``timing`` resource (tasks would wait
    forever)."""
    workers = client.scheduler_info().get("workers", {})
    if not workers:
        raise BenchError(f"scheduler {client.scheduler.address}: no workers connected")
    if not any((w.get("resources") or {}).get(TIMING_RESOURCE) for w in workers.values()):
        raise BenchError(f"no worker of {client.scheduler.address} offers the "
                         f"'{TIMING_RESOURCE}' resource: start workers with "
                         f"--resources {TIMING_RESOURCE}=1 (one per host)")


# -- on the worker -------------------------------------------------------------------------

def worker_name() -> str:
    """``host (worker address)`` on a Dask worker, else the host name."""
    host = platform.node()
    try:
        from distributed import get_worker

        return f"{host} ({get_worker().address})"
    except (ImportError, ValueError):
        return host


@contextlib.contextmanager
def timing_slot() -> Iterator[None]:
    """Hold this host's one timing slot (an exclusive ``flock``; the kernel frees it when
    the holder dies, so a killed worker never keeps it)."""
    path = Path(tempfile.gettempdir()) / TIMING_LOCK_NAME
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@dataclass(frozen=True)
class PassTask:
    """One (log, method, trial) result to compute on a worker; everything it needs."""

    log_path: str
    fingerprint: str
    n_frames: int
    info: MethodInfo
    trial: int
    key: str
    params: dict[str, Any]
    #: The result's fields known on the client (log record, method, fusion, align, trial).
    base: dict[str, Any]
    fconf: dict[str, Any]
    opts: Any  # bench.runner.RunOptions, progress off
    threads: int
    count_source: tuple[str, str, str] | None = None
    schedule: dict[int, int] | None = None
    #: A setup error found on the client (e.g. a count source that is not stored).
    error: str | None = None
    #: key of the front-end's measurements (recorded in the result; not stored by workers)
    mkey: str = ""


Emitted = tuple[str, dict[str, Any], "dict[str, Any] | None"]


def _failed(task: PassTask, error: str) -> Emitted:
    return (task.key, {**copy.deepcopy(task.base), "status": "failed", "error": error}, None)


def run_pass(task: PassTask, source: list[Emitted] | None = None) -> list[Emitted]:
    """Compute one result on this worker (see the module docstring). Never raises for a
    bad log or a failing method: those become failed results."""
    from bench import runner
    from bench.logio import open_log
    from bench.machine import machine_info, pin_threads

    where = worker_name()
    path = Path(task.log_path)
    if not (path / "meta.json").is_file():
        return [_failed(task, f"log: worker {where}: {path} not found; workers read logs "
                              "from a path shared with the client (see docs/scaling.md)")]
    try:
        fp = log_fingerprint(path)
        log = open_log(path)
    except Exception as exc:  # any failure is this log's own (as in the serial runner)
        msg = exc if isinstance(exc, LogError | OSError) else runner._describe(exc, "open")
        return [_failed(task, f"log: worker {where}: {msg}")]
    if fp != task.fingerprint:
        return [_failed(task, f"log: worker {where}: {path} differs from the client's copy "
                              f"(content hash {fp} != {task.fingerprint})")]
    job = runner._Job(task.info, task.trial, task.key, task.params,
                      count_source=task.count_source, schedule=task.schedule, error=task.error,
                      mkey=task.mkey)
    if source is not None:  # the count source computed in this run
        name = task.count_source[0]
        param = f"{task.info.name}.{task.info.load().count_source_key}"
        src = [(r, s) for k, r, s in source if k == task.count_source[1]]
        if not src or src[0][0].get("status") != "ok" or src[0][1] is None:
            job.error = (f"setup: {param}={name}: {name}'s result on this log is failed; run "
                         f"{name} first (add it to --methods), or set {param}=\"\" for the "
                         "fixed budget")
        else:
            job.schedule = runner.count_schedule(src[0][1])
    pinned = pin_threads(task.threads)
    out: list[Emitted] = []

    def emit(key: str, result: dict[str, Any], series: dict | None = None) -> None:
        out.append((key, result, series))

    def res_of(_job: Any) -> dict[str, Any]:
        return {**copy.deepcopy(task.base), "machine": machine}

    summary = runner.RunSummary()
    with timing_slot():
        machine = {**machine_info(pinned), "executor": "dask"}
        window = {"host": platform.node(), "worker": where, "start_unix_ns": time.time_ns()}
        machine["timing_window"] = window
        runner._log_pass(log, task.n_frames, [job], task.opts, task.trial)
        runner._finish_jobs([job], log, task.fconf, task.opts, emit, res_of, summary)
        window["end_unix_ns"] = time.time_ns()
    return out


# -- on the client ---------------------------------------------------------------------------

@dataclass
class _Plan:
    """A run's work: tasks to submit, and results decided on the client."""

    tasks: list[PassTask] = dataclasses.field(default_factory=list)
    #: index into ``tasks`` of the count source a task waits for (by task index)
    depends: dict[int, int] = dataclasses.field(default_factory=dict)
    emitted: list[Emitted] = dataclasses.field(default_factory=list)
    reused: int = 0
    #: every result key of the run, computed or reused, in plan order
    keys: list[str] = dataclasses.field(default_factory=list)
    #: task index of every key planned as a task (a sweep's settings may share one)
    planned: dict[str, int] = dataclasses.field(default_factory=dict)


def plan(logs: Sequence[Path], methods: Sequence[MethodInfo], overrides: Overrides, opts: Any,
         store: ResultStore, *, threads: int = 1, plan_: _Plan | None = None) -> _Plan:
    """The run's results as the serial runner would compute them (same keys, same reuse
    and ``--force`` rule, same failures for an unreadable log or unavailable method)."""
    from bench import runner
    from bench.logio import open_log

    p = plan_ or _Plan()
    fconf = runner.fusion_conf(overrides)
    fusion_v = runner.fusion_version()
    params = {m.name: runner.method_conf(m, overrides) for m in methods if m.available}
    worker_opts = dataclasses.replace(opts, progress=False)

    def base(info: MethodInfo, trial: int, logrec: dict[str, Any]) -> dict[str, Any]:
        return {"log": logrec, "trial": trial, "fusion": fconf, "align": opts.align,
                "method": {"name": info.name, "origin": info.origin, "target": info.target,
                           "params": params.get(info.name, {})},
                "machine": opts.machine}

    def decided(key: str, result: dict[str, Any]) -> None:
        p.emitted.append((key, result, None))
        p.keys.append(key)

    for log_path in logs:
        log_path = Path(log_path)
        try:
            log = open_log(log_path)
            fp = log_fingerprint(log_path)
        except Exception as exc:  # any failure is this log's own: the others go on
            if not isinstance(exc, LogError | OSError):
                exc = f"{log_path}: cannot be opened ({runner._describe(exc, 'open')})"
            for info in methods:
                for trial in range(opts.trials):
                    key = stable_hash(["log-error", str(log_path), info.name, trial])
                    decided(key, {**base(info, trial, runner._log_record(log_path, None, None)),
                                  "status": "failed", "error": f"log: {exc}"})
            continue
        n_frames = len(log) if opts.max_frames is None else min(len(log), opts.max_frames)
        logrec = runner._log_record(log_path, log, n_frames, fp)

        def key_of(info: MethodInfo, conf: Mapping[str, Any], trial: int,
                   *extra: Any) -> tuple[str, str]:
            return runner.job_keys(fp, n_frames, info, conf, trial, fconf,  # noqa: B023
                                   opts.align, *extra, fusion_v=fusion_v)

        for trial in range(opts.trials):
            matched: list[PassTask] = []
            for info in methods:
                if not info.available:
                    key = stable_hash(["unavailable", fp, info.name, trial])
                    decided(key, {**base(info, trial, logrec), "status": "failed",
                                  "error": f"unavailable: {info.error}"})
                    continue
                source = runner._count_source(info, params[info.name], methods, overrides,
                                              key_of)
                mkey, key = key_of(info, params[info.name], trial,
                                   *(("counts", source[2]) if source else ()))
                p.keys.append(key)
                prev = store.get(key)
                if prev is not None and prev.get("status") == "ok" and not opts.force:
                    p.reused += 1
                    continue
                if key in p.planned:
                    continue
                task = PassTask(str(log_path), fp, n_frames, info, trial, key,
                                params[info.name], base(info, trial, logrec), fconf,
                                worker_opts, threads, count_source=source, mkey=mkey)
                if source:
                    matched.append(task)
                else:
                    p.planned[key] = len(p.tasks)
                    p.tasks.append(task)
            for task in matched:  # after every source of this trial is planned
                src_key = task.count_source[1]
                p.planned[task.key] = len(p.tasks)
                if src_key in p.planned:
                    p.depends[len(p.tasks)] = p.planned[src_key]
                else:  # the source is stored (or missing): as the serial runner reads it
                    job = runner._Job(task.info, task.trial, task.key, task.params,
                                      count_source=task.count_source)
                    runner._load_count_schedule(job, store)
                    task = dataclasses.replace(task, schedule=job.schedule, error=job.error)
                p.tasks.append(task)
    return p


def run_dask(logs: Sequence[Path], methods: Sequence[MethodInfo],
             overrides: Overrides | Sequence[Overrides], opts: Any, client: Any, *,
             threads: int = 1, on_result: Callable[[dict[str, Any]], None] | None = None,
             ) -> Any:
    """:func:`bench.runner.run` on a Dask cluster (see the module docstring); a list of
    overrides runs each setting (a sweep) in one submission. Returns a RunSummary;
    ``results.csv`` is rebuilt at the end, even when interrupted."""
    try:
        return _run_dask(logs, methods, overrides, opts, client, threads=threads,
                         on_result=on_result)
    finally:
        ResultStore(opts.out_dir).write_table()


def _run_dask(logs: Sequence[Path], methods: Sequence[MethodInfo],
              overrides: Overrides | Sequence[Overrides], opts: Any, client: Any, *,
              threads: int, on_result: Callable[[dict[str, Any]], None] | None) -> Any:
    from bench.runner import RunSummary

    store = ResultStore(opts.out_dir)
    summary = RunSummary(run_dir=opts.out_dir)
    settings = [overrides] if isinstance(overrides, Mapping) else list(overrides)
    p = _Plan()
    for ov in settings:
        plan(logs, methods, ov, opts, store, threads=threads, plan_=p)
    summary.reused = p.reused

    def emit(key: str, result: dict[str, Any], series: dict | None = None) -> None:
        store.put(key, result, series)
        if result["status"] == "ok":
            summary.computed += 1
        else:
            summary.failed.append(f"{result['log']['name']} / {result['method']['name']}: "
                                  f"{result.get('error')}")
        for flag in result.get("flags", []):
            summary.flagged.append(f"{result['log']['name']} / {result['method']['name']}: "
                                   f"{flag}")
        if on_result is not None:
            on_result({**result, "key": key})

    for item in p.emitted:
        emit(*item)
    if not p.tasks:
        return summary
    check_timing_workers(client)
    from distributed import as_completed

    futures: list[Any] = []
    for i, task in enumerate(p.tasks):
        dep = futures[p.depends[i]] if i in p.depends else None
        futures.append(client.submit(run_pass, task, dep,
                                     key=f"ofbench-pass-{task.key}-{uuid.uuid4().hex[:8]}",
                                     resources={TIMING_RESOURCE: 1}, pure=False))
    task_of = {f.key: t for f, t in zip(futures, p.tasks, strict=True)}
    bar = None
    if opts.progress:
        from tqdm import tqdm

        from bench.progress import bar_kwargs

        bar = tqdm(total=len(futures), unit="pass", desc="dask passes", leave=False,
                   **bar_kwargs())
    seen: set[str] = set()
    try:
        for fut in as_completed(futures):
            task = task_of[fut.key]
            try:
                out = fut.result()
            except Exception as exc:  # a worker lost too often, or an unexpected error
                out = [_failed(task, f"worker: {type(exc).__name__}: "
                                     f"{' '.join(str(exc).split())}")]
            for key, result, series in out:
                if key not in seen:  # each result once, whatever the retries
                    seen.add(key)
                    emit(key, result, series)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        for fut in futures:
            fut.release()
    return summary


def result_keys(logs: Sequence[Path], methods: Sequence[MethodInfo], overrides: Overrides,
                opts: Any) -> list[str]:
    """Every result key a run of these logs, methods and overrides has (computed or not)."""
    return plan(logs, methods, overrides, dataclasses.replace(opts, force=False),
                ResultStore(opts.out_dir)).keys


# -- suite generation -------------------------------------------------------------------------

def generate_flight(spec: Any, path: str) -> dict[str, str]:
    """Write one synthetic flight to ``path`` on this worker; returns where and its key."""
    from bench.synth.generate import generate_log

    generate_log(spec, Path(path))
    return {"worker": worker_name(), "path": path}


def dask_generator(client: Any, *, progress: bool = True
                   ) -> Callable[[Sequence[tuple[Any, Path]]], None]:
    """A ``generate_many(todo)`` for :func:`bench.suites.build_suite`: one task per flight.

    Every flight is seeded by its spec alone, so the bytes do not depend on which worker
    writes it or how many there are. After each task the client checks that it sees the
    log the worker wrote (a cache folder that is not shared is an error, never a silent
    local re-generation).
    """
    from bench.errors import DatasetError

    def generate_many(todo: Sequence[tuple[Any, Path]]) -> None:
        if not todo:
            return
        from distributed import as_completed

        from bench.suites import cached_key

        futs = {client.submit(generate_flight, spec, str(path.resolve()),
                              key=f"ofbench-gen-{spec.name}-{uuid.uuid4().hex[:8]}",
                              pure=False):
                (spec, path) for spec, path in todo}
        bar = None
        if progress:
            from tqdm import tqdm

            from bench.progress import bar_kwargs

            bar = tqdm(total=len(futs), unit="log", desc="generating (dask)", **bar_kwargs())
        try:
            for fut in as_completed(futs):
                spec, path = futs[fut]
                info = fut.result()
                if cached_key(path) != spec.key():
                    raise DatasetError(f"worker {info['worker']} wrote {info['path']}, but "
                                       "this client does not see it there: the cache folder "
                                       "must be on a path shared by the client and every "
                                       "worker (OFBENCH_CACHE; see docs/scaling.md)")
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(spec.name)
        finally:
            if bar is not None:
                bar.close()
            for fut in futs:
                fut.cancel()

    return generate_many
