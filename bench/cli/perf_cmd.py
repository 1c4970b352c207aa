"""``bench perf``: the performance regression guard over pytest-benchmark JSON.

``bench perf compare RUN.json... [--baseline B] [--threshold X]`` prints normalised ratios
against the baseline and exits 4 on a regression; ``bench perf update-baseline RUN.json...``
writes the baseline; ``bench perf show RUN.json...`` prints the table alone. Several JSON
files are merged benchmark by benchmark (median), e.g. the A runs of an interleaved A/B.
"""

from __future__ import annotations

import sys
from pathlib import Path

EXIT_REGRESSION = 4
# Copies of bench.perfguard's defaults (that module imports numpy; the parser must not).
DEFAULT_BASELINE = Path("benchmarks") / "baseline.json"
DEFAULT_THRESHOLD = 1.5


def add_parser(sub) -> None:
    p = sub.add_parser(
        "perf", help="compare benchmark runs against the committed baseline",
        description="Performance guard. Times are normalised by a reference op timed in the "
        "same rounds, so only ratios are compared (see docs/benchmarks.md).")
    psub = p.add_subparsers(dest="perf_command", metavar="ACTION")
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])

    c = psub.add_parser("compare", help="ratios vs the baseline; exit "
                        f"{EXIT_REGRESSION} on a regression",
                        description="Print each benchmark's normalised ratio next to the "
                        "baseline's; exit code "
                        f"{EXIT_REGRESSION} if any grew by more than --threshold. Benchmarks "
                        "missing from the run or the baseline are listed, never failed.")
    c.add_argument("runs", nargs="+", type=Path, metavar="RUN.json",
                   help="pytest-benchmark --benchmark-json output(s); several are merged")
    c.add_argument("--baseline", type=Path, default=DEFAULT_BASELINE,
                   help=f"baseline file (default: {DEFAULT_BASELINE})")
    c.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                   help=f"fail when norm / baseline norm exceeds this (default "
                   f"{DEFAULT_THRESHOLD})")
    c.set_defaults(func=run_compare)

    u = psub.add_parser("update-baseline", help="write the baseline from run(s)",
                        description="Write normalised ratios and machine metadata of the "
                        "run(s) as the new baseline.")
    u.add_argument("runs", nargs="+", type=Path, metavar="RUN.json")
    u.add_argument("--baseline", type=Path, default=DEFAULT_BASELINE,
                   help=f"where to write (default: {DEFAULT_BASELINE})")
    u.set_defaults(func=run_update)

    s = psub.add_parser("show", help="print the normalised table of run(s)")
    s.add_argument("runs", nargs="+", type=Path, metavar="RUN.json")
    s.set_defaults(func=run_show)


def run_compare(args) -> int:
    from bench import perfguard as pg

    runs = [pg.load_run(p) for p in args.runs]
    baseline = pg.load_baseline(args.baseline)
    rows = pg.compare(pg.combine(runs), baseline, threshold=args.threshold)
    print(pg.format_context(runs, baseline))
    print(pg.format_table(rows, threshold=args.threshold))
    bad = pg.regressions(rows)
    if bad:
        print(f"bench perf: {len(bad)} regression(s) above x{args.threshold:.2f}: "
              + ", ".join(r.key for r in bad), file=sys.stderr)
        return EXIT_REGRESSION
    return 0


def run_update(args) -> int:
    from bench import perfguard as pg

    runs = [pg.load_run(p) for p in args.runs]
    baseline = pg.make_baseline(runs)
    pg.write_baseline(args.baseline, baseline)
    print(f"wrote {args.baseline}: {len(baseline['benchmarks'])} benchmarks from "
          f"{len(runs)} run(s)")
    return 0


def run_show(args) -> int:
    from bench import perfguard as pg

    print(pg.format_run(pg.combine([pg.load_run(p) for p in args.runs])))
    return 0
