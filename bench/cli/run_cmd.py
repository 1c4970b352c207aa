"""``bench run``: methods x logs -> timed front-end -> EKF -> metrics -> results store."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

from bench.cli.executor_args import add_executor_args, executor_options

EXIT_SOME_FAILED = 3
#: Beyond any camera's rate: a replay this fast only drops frames.
MAX_RATE_HZ = 1.0e4


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run", help="run methods over logs and store results",
        description="Run every selected method on every log of the selected suites, time "
        "each frame, fuse with the EKF, evaluate against ground truth, and write the "
        f"results store. Exit code {EXIT_SOME_FAILED} if some (log, method) results failed.",
    )
    p.add_argument("--methods", action="append", default=None, metavar="SPEC",
                   help="method names, 'all', or package.module:Class (comma-separated or "
                   "repeated; default: all)")
    p.add_argument("--suite", action="append", default=None, metavar="NAME|PATH",
                   help="suite name (default, thesis, train) or a log folder / folder of logs "
                   "(repeatable; default: default)")
    p.add_argument("--logs", default=None, metavar="A,B",
                   help="only these logs of the suite (by name; only they are generated): "
                   "a short run, e.g. --logs line1d_0.5mps_normal --max-frames 30")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory (default: reports/<suite>)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a parameter, e.g. orb_lk.n_features=800 or fusion.x=...")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML/JSON file of {section: {key: value}} overrides")
    p.add_argument("--trials", type=int, default=1, help="repeat each timing pass N times")
    p.add_argument("--force", action="store_true", help="recompute results already stored")
    p.add_argument("--trust-pickles", action="store_true",
                   help="load measurements an older version stored as pickles in --out "
                   "(a pickle can run code: only a run folder you trust); without, they "
                   "are measured again")
    p.add_argument("--no-measurements", action="store_true",
                   help="do not store the front-end passes' measurements (RUN/measurements: "
                   "about 10 MB per result with per-feature flows); a back-end change then "
                   "runs the front-ends again instead of re-fusing them")
    p.add_argument("--threads", type=int, default=None,
                   help="thread count for OpenCV, torch and BLAS (default: min(2, cpus))")
    p.add_argument("--warmup", type=int, default=10, help="untimed warm-up frames per method")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--align", default="none",
                   choices=("none", "origin", "posyaw", "se3", "sim3"),
                   help="trajectory alignment before the metrics (default: none, the "
                   "thesis's known initial pose)")
    p.add_argument("--realtime", action="store_true",
                   help="replay at the camera rate through a capture thread (thesis 2.11)")
    p.add_argument("--rate", type=float, default=None,
                   help="with --realtime: replay rate in Hz (default: the log's camera rate)")
    p.add_argument("--no-report", action="store_true", help="do not print the summary table")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--allow-mixed-machines", action="store_true",
                   help="let the summary put timings from different CPU models in one column "
                   "(it then says so)")
    add_executor_args(p)
    p.set_defaults(func=run)


def _check_args(args) -> None:
    """Refuse nonsensical numbers before anything is imported or run (one line, exit 1)."""
    from bench.errors import ParameterError

    if args.trials < 1:
        raise ParameterError(f"--trials must be >= 1, got {args.trials}")
    if args.threads is not None and args.threads < 1:
        raise ParameterError(f"--threads must be >= 1, got {args.threads}")
    if args.warmup < 0:
        raise ParameterError(f"--warmup must be >= 0, got {args.warmup}")
    if args.max_frames is not None and args.max_frames < 2:
        raise ParameterError(f"--max-frames must be >= 2 (a velocity needs a frame pair), "
                             f"got {args.max_frames}")
    if args.rate is not None:
        if not args.realtime:
            raise ParameterError("--rate needs --realtime")
        if not (math.isfinite(args.rate) and args.rate > 0):
            raise ParameterError(f"--rate must be a positive number of Hz, got {args.rate:g}")
        if args.rate > MAX_RATE_HZ:
            raise ParameterError(f"--rate must be at most {MAX_RATE_HZ:g} Hz, got "
                                 f"{args.rate:g}")


def _check_log_names(logs: list[Path]) -> None:
    """Two logs with one name would share rows of every table: refused before any run."""
    import json

    from bench.errors import DatasetError

    seen: dict[str, Path] = {}
    for p in logs:
        try:
            name = json.loads((Path(p) / "meta.json").read_text()).get("name", Path(p).name)
        except (OSError, ValueError, AttributeError):
            continue  # an unreadable meta.json is that log's recorded failure
        name = str(name)
        if name in seen:
            raise DatasetError(f"two logs are named {name!r} in their meta.json: {seen[name]} "
                               f"and {p} (tables key results by log name)")
        seen[name] = Path(p)


def run(args) -> int:
    _check_args(args)
    threads = args.threads or min(2, os.cpu_count() or 1)
    ex = executor_options(args, threads=threads)
    if ex.kind == "dask" and args.realtime:
        from bench.errors import ParameterError

        raise ParameterError("--realtime replays on this machine: it runs with --executor "
                             "serial only")
    from bench.machine import machine_info, pin_threads

    pinned = pin_threads(threads)  # before any method imports torch / onnxruntime

    from bench import config
    from bench.errors import DatasetError
    from bench.registry import resolve
    from bench.results import ResultStore
    from bench.runner import RunOptions, check_methods, check_overrides
    from bench.runner import run as run_suite
    from bench.suites import suite_logs

    overrides = config.merge(config.load_file(args.config) if args.config else {},
                             config.parse_set(args.set))
    methods = resolve(args.methods or ["all"])
    check_methods(methods)
    check_overrides(overrides, methods)  # before a suite is generated or a frame is run
    suites = args.suite or ["default"]
    only = None if args.logs is None else [n.strip() for n in args.logs.split(",") if n.strip()]
    if only is not None and not only:
        raise DatasetError("--logs is empty")
    logs: list[Path] = []
    for spec in suites:
        found = suite_logs(spec, generate=True, progress=not args.no_progress, only=only)
        _check_log_names(found)
        logs.extend(found)
    out = args.out or Path("reports") / (_slug(suites) + ("-realtime" if args.realtime else ""))
    opts = RunOptions(out_dir=out, trials=args.trials, force=args.force,
                      warmup_frames=args.warmup, max_frames=args.max_frames, align=args.align,
                      progress=not args.no_progress, machine=machine_info(pinned),
                      keep_measurements=not args.no_measurements,
                      trust_pickles=args.trust_pickles)
    with ResultStore(out).lock(on_wait=lambda msg: print(msg, file=sys.stderr, flush=True)):
        if args.realtime:
            from bench.realtime import run_realtime

            summary = run_realtime(logs, methods, overrides, opts, rate_hz=args.rate)
        elif ex.kind == "dask":
            from bench.executor import dask_client, run_dask

            with dask_client(ex) as client:
                summary = run_dask(logs, methods, overrides, opts, client, threads=threads)
        else:
            summary = run_suite(logs, methods, overrides, opts)
    refused = (f", {summary.refused} re-fused from stored measurements"
               if getattr(summary, "refused", 0) else "")
    print(f"{summary.computed} computed, {summary.reused} reused{refused}, "
          f"{len(summary.failed)} failed -> {out}", file=sys.stderr)
    for line in _failure_lines(summary.failed, len(methods) * args.trials):
        print(f"  FAILED {line}", file=sys.stderr)
    for line in summary.flagged:
        print(f"  FLAGGED {line}", file=sys.stderr)
    if args.no_report:
        pass
    elif args.realtime:
        from bench.realtime import realtime_table

        print(realtime_table(out))
    else:
        from bench.errors import BenchError
        from bench.report import print_summary
        from bench.report.machines import check_mixed_machines

        names = {m.name for m in methods}
        shown = [r for r in ResultStore(out).all() if r.get("method", {}).get("name") in names]
        try:
            notes = check_mixed_machines(shown, args.allow_mixed_machines)
        except BenchError as exc:  # the results are stored; only the table is refused
            print(f"bench: summary not shown: {exc}", file=sys.stderr)
        else:
            print_summary(out, methods=[m.name for m in methods])
            for note in notes:
                print(f"note: {note}")
    return EXIT_SOME_FAILED if summary.failed else 0


def _failure_lines(failed: list[str], per_log: int) -> list[str]:
    """One line per failure, but one per log where every (method, trial) failed alike
    (an invalid log would otherwise print the same error once per method)."""
    by_log: dict[str, list[tuple[str, str]]] = {}
    for line in failed:
        head, _, err = line.partition(": ")
        log, _, method = head.partition(" / ")
        by_log.setdefault(log, []).append((method, err))
    out = []
    for log, items in by_log.items():
        errors = {e for _, e in items}
        if len(items) >= per_log > 1 and len(errors) == 1:
            out.append(f"{log} / all {len(items)} (method, trial) results: {errors.pop()}")
        else:
            out += [f"{log} / {m}: {e}" for m, e in items]
    return out


def _slug(suites: list[str]) -> str:
    parts = [Path(s).stem if s.endswith((".yaml", ".yml"))
             else Path(s).name if os.sep in s or Path(s).exists() else s for s in suites]
    return "+".join(p or "run" for p in parts)
