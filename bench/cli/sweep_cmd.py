"""``bench sweep``: a parameter grid over suites -> a sweep table and heat maps per metric."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from bench.cli.executor_args import add_executor_args, executor_options

EXIT_SOME_FAILED = 3


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep", help="run a parameter grid over suites; table and heat map per metric",
        description="Run every setting of a parameter grid (the Cartesian product of the "
        "--grid axes) over the logs of the selected suites, on the same executor and "
        "results store as `bench run`, then write a sweep table and one heat map per "
        "metric with the best setting marked. Refuses logs that are not split=train "
        f"unless --allow-eval. Exit code {EXIT_SOME_FAILED} if some results failed.",
    )
    p.add_argument("--grid", action="append", default=[], metavar="METHOD.PARAM=V1,V2",
                   help="one grid axis, e.g. orb_lk.n_features=500,1000,2000 (repeatable; "
                   "the swept methods are the METHODs named)")
    p.add_argument("--suite", action="append", default=None, metavar="NAME|PATH",
                   help="suite name or log folder (repeatable; default: train)")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory (default: reports/sweeps/<suite>)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a fixed override under every setting")
    p.add_argument("--config", type=Path, default=None, help="YAML/JSON file of overrides")
    p.add_argument("--trials", type=int, default=1, help="repeat each pass N times")
    p.add_argument("--force", action="store_true", help="recompute results already stored")
    p.add_argument("--threads", type=int, default=None,
                   help="thread count for OpenCV, torch and BLAS (default: min(2, cpus))")
    p.add_argument("--warmup", type=int, default=10, help="untimed warm-up frames per method")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--align", default="none",
                   choices=("none", "origin", "posyaw", "se3", "sim3"),
                   help="trajectory alignment before the metrics (default: none)")
    p.add_argument("--allow-eval", action="store_true",
                   help="also sweep on logs that are not split=train (tuning on evaluation "
                   "data: say so when reporting)")
    p.add_argument("--allow-mixed-machines", action="store_true",
                   help="accept timings from different CPU models in the table (flagged)")
    p.add_argument("--no-figures", action="store_true", help="no heat maps")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_executor_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.cli.run_cmd import _check_args, _slug

    args.realtime, args.rate = False, None
    _check_args(args)
    threads = args.threads or min(2, os.cpu_count() or 1)
    ex = executor_options(args, threads=threads)
    from bench.machine import machine_info, pin_threads

    pinned = pin_threads(threads)

    from bench import config, sweep
    from bench.errors import ParameterError
    from bench.registry import resolve
    from bench.report.machines import check_mixed_machines
    from bench.results import ResultStore
    from bench.runner import RunOptions, check_overrides
    from bench.suites import suite_logs

    axes = sweep.parse_grid(args.grid)
    base = config.merge(config.load_file(args.config) if args.config else {},
                        config.parse_set(args.set))
    names = list(dict.fromkeys(a.section for a in axes))
    if "fusion" in names:
        raise ParameterError("--grid sweeps method parameters (METHOD.PARAM); sweep fusion.* "
                             "with separate runs")
    methods = resolve(names)
    grid = sweep.settings(axes)
    overrides = [sweep.setting_overrides(base, s) for s in grid]
    for ov in overrides:  # every value type-checked before any work
        check_overrides(ov, methods)
    suites = args.suite or ["train"]
    logs: list[Path] = []
    for spec in suites:
        logs.extend(suite_logs(spec, generate=True, progress=not args.no_progress))
    sweep.check_train_split(logs, allow_eval=args.allow_eval)
    out = args.out or Path("reports") / "sweeps" / _slug(suites)
    opts = RunOptions(out_dir=out, trials=args.trials, force=args.force,
                      warmup_frames=args.warmup, max_frames=args.max_frames, align=args.align,
                      progress=not args.no_progress, machine=machine_info(pinned))
    store = ResultStore(out)
    failed: list[str] = []
    # This sweep's results: those it computes, and those it reuses (planned before the
    # run: a source edited meanwhile changes the keys of what is computed after it).
    collected: dict[str, dict] = {}

    def on_result(r: dict) -> None:
        collected[r["key"]] = r

    with store.lock(on_wait=lambda msg: print(msg, file=sys.stderr, flush=True)):
        from bench.executor import result_keys

        planned = [k for ov in overrides for k in result_keys(logs, methods, ov, opts)]
        if ex.kind == "dask":
            from bench.executor import dask_client, run_dask

            with dask_client(ex) as client:
                s = run_dask(logs, methods, overrides, opts, client, threads=threads,
                             on_result=on_result)
            computed, reused, refused, failed = s.computed, s.reused, 0, s.failed
        else:
            from bench.runner import run as run_suite

            computed = reused = refused = 0
            for ov in overrides:
                s = run_suite(logs, methods, ov, opts, on_result=on_result)
                computed, reused, refused, failed = (
                    computed + s.computed, reused + s.reused, refused + s.refused,
                    failed + s.failed)
    again = f", {refused} re-fused from stored measurements" if refused else ""
    print(f"{len(grid)} settings x {len(logs)} logs: {computed} computed, {reused} reused"
          f"{again}, {len(failed)} failed -> {out}", file=sys.stderr)
    reused_results = [r for r in (store.get(k) for k in planned if k not in collected)
                      if r is not None]
    results = sweep.group_by_setting(reused_results + list(collected.values()), methods,
                                     overrides)  # a result computed now beats a stored one
    notes = check_mixed_machines([r for res in results for r in res],
                                 args.allow_mixed_machines)
    if args.allow_eval:
        notes.append("--allow-eval: logs that are not split=train may be among these.")
    table = sweep.sweep_table(results, grid)
    text = sweep.table_markdown(table, axes, notes=notes)
    table.to_csv(out / "sweep.csv", index=False)
    (out / "sweep.md").write_text(f"# Sweep of {', '.join(names)} on {', '.join(suites)} "
                                  f"({len(logs)} logs, max frames {args.max_frames or 'all'})"
                                  f"\n\n{text}")
    print(text)
    if not args.no_figures:
        paths = sweep.heatmaps(table, axes, out)
        print(f"wrote {out / 'sweep.md'}, {out / 'sweep.csv'} and {len(paths)} heat maps",
              file=sys.stderr)
    for line in failed:
        print(f"  FAILED {line}", file=sys.stderr)
    return EXIT_SOME_FAILED if failed else 0
