"""``bench refuse RUN_DIR --out DIR [--set fusion.KEY=VALUE]``: a run's stored front-end
measurements fused again with this back-end, without running any method.

The same measurements under two back-ends (a before / after of a fusion change), or a
front-end run made at one commit fused with the back-end of another::

    bench refuse reports/default --out reports/default-floor09 --set fusion.cam_floor_px=0.9
"""

from __future__ import annotations

import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "refuse", help="fuse a run's stored measurements again (new back-end settings or code)",
        description="Fuse and score every ok result of RUN_DIR again from its stored "
        "front-end measurements (RUN_DIR/measurements), with this back-end's code and the "
        "fusion.* settings given; no method runs. Results keep the front-end pass's timing "
        "and identity and name this run in `fused_by`.")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run directory of `bench run`")
    p.add_argument("--out", type=Path, required=True, help="run directory to write")
    p.add_argument("--set", action="append", default=[], metavar="fusion.KEY=VALUE",
                   help="back-end parameter override (repeatable)")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML/JSON file of {fusion: {key: value}} overrides")
    p.add_argument("--align", default="none",
                   choices=("none", "origin", "posyaw", "se3", "sim3"),
                   help="trajectory alignment before the metrics (as `bench run`)")
    p.add_argument("--methods", default=None, metavar="A,B", help="only these methods")
    p.add_argument("--force", action="store_true", help="fuse again results already in --out")
    p.add_argument("--trust-pickles", action="store_true",
                   help="load measurements an older version stored as pickles in RUN_DIR "
                   "(a pickle can run code: only a run folder you trust); without, they are "
                   "refused")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench import config
    from bench.errors import BenchError
    from bench.machine import machine_info
    from bench.results import ResultStore
    from bench.runner import RunOptions, refuse

    if args.out.resolve() == args.run_dir.resolve():
        raise BenchError(f"{args.out}: --out must be another folder than RUN_DIR (re-fused "
                         "results beside the originals would mix two back-ends in one run, "
                         "shown as a trial spread)")
    overrides = config.merge(config.load_file(args.config) if args.config else {},
                             config.parse_set(args.set))
    opts = RunOptions(out_dir=args.out, force=args.force, align=args.align, progress=False,
                      machine=machine_info(), trust_pickles=args.trust_pickles)
    methods = None if args.methods is None else [m.strip() for m in args.methods.split(",")]
    store = ResultStore(args.out)
    with store.lock(on_wait=lambda msg: print(msg, file=sys.stderr)):
        try:
            summary = refuse(args.run_dir, overrides, opts, methods=methods)
        finally:
            store.write_table()
    print(f"{summary.refused} re-fused, {summary.reused} reused, {len(summary.failed)} failed "
          f"-> {args.out}", file=sys.stderr)
    for line in summary.failed:
        print(f"  FAILED {line}", file=sys.stderr)
    for line in summary.flagged:
        print(f"  FLAGGED {line}", file=sys.stderr)
    return 3 if summary.failed else 0
