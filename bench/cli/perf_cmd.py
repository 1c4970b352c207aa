"""``bench perf``: the performance regression guard over pytest-benchmark JSON.

``bench perf compare RUN.json... [--baseline B] [--threshold X]`` prints normalised ratios
against the baseline and exits 4 on a regression; ``bench perf update-baseline RUN.json...``
writes the baseline; ``bench perf show RUN.json...`` prints the table alone. Several JSON
files are merged benchmark by benchmark (median), e.g. the A runs of an interleaved A/B.
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # bench.perfguard imports numpy; the parser must stay light
    from bench import perfguard as pg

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
    path, how, cls = pg.choose_baseline(args.baseline, runs)
    baseline = pg.load_baseline(path)
    cpu = pg.cpu_of(runs[0].machine_info)
    same_class = bool(cls) and pg.baseline_class(baseline, path) == cls
    rows = pg.compare(pg.combine(runs), baseline, threshold=args.threshold, cpu=cpu,
                      same_class=same_class)
    print(format_context(runs, baseline) + f"\nbaseline file: {path} ({how})")
    print(format_table(rows, threshold=args.threshold))
    if cpu and pg.baseline_cpu(baseline) not in ("", cpu) and not same_class:
        print(f"bench perf: no baseline for {cpu}" + (f" (CPU class {cls})" if cls else "")
              + f" beside {args.baseline}: fell back to {path.name}, nothing compared "
              f"(norms do not carry across CPU classes); record one with `bench perf "
              f"update-baseline RUN.json --baseline {args.baseline.parent}/"
              f"{args.baseline.stem}-{cls or 'NAME'}.json`", file=sys.stderr)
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

    print(format_run(pg.combine([pg.load_run(p) for p in args.runs])))
    return 0


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def format_table(rows: Sequence[pg.Row], *, threshold: float = DEFAULT_THRESHOLD) -> str:
    """A fixed-width table plus a one-line summary (what CI prints)."""
    head = ("benchmark", "group", "median ms", "IQR ms", "ref ms", "norm", "base", "change",
            "status")
    body = [(r.key, r.group or "-", _fmt(r.median_ms, ".3f"), _fmt(r.iqr_ms, ".3f"),
             _fmt(r.ref_ms, ".3f"), _fmt(r.norm, ".3f"), _fmt(r.base_norm, ".3f"),
             "-" if r.change is None else f"x{r.change:.2f}",
             r.status + (f" ({r.note})" if r.note else "")) for r in rows]
    widths = [max(len(h), *(len(line[i]) for line in body)) if body else len(h)
              for i, h in enumerate(head)]
    lines = ["  ".join(c.ljust(w) if i in (0, 1, 8) else c.rjust(w)
                       for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()
             for cells in (head, *body)]
    lines.insert(1, "-" * len(lines[0]))
    summary = ", ".join(f"{n} {s}" for s, n in sorted(Counter(r.status for r in rows).items()))
    lines.append(f"norm = median / reference-op median (same rounds); change = norm / "
                 f"baseline norm; fails above x{threshold:.2f}. {summary or 'no benchmarks'}")
    return "\n".join(lines)


def _where(machine_info: dict[str, Any], commit_info: dict[str, Any]) -> str:
    ofb = machine_info.get("ofbench") or {}
    cpu = ofb.get("cpu") or (machine_info.get("cpu") or {}).get("brand_raw") or "?"
    commit = str(commit_info.get("id") or ofb.get("git_commit") or "?")[:12]
    return (f"{cpu} ({ofb.get('cpu_count', '?')} cpus), commit {commit}"
            f"{'-dirty' if commit_info.get('dirty') else ''}")


def format_context(runs: Sequence[pg.Run], baseline: dict[str, Any]) -> str:
    """Two lines naming the machines and commits of the run(s) and of the baseline."""
    first = baseline.get("runs") or [{}]
    return (f"run:      {len(runs)} file(s), {_where(runs[0].machine_info, runs[0].commit_info)}"
            f"\nbaseline: {len(first)} run(s), "
            f"{_where(first[0].get('machine_info') or {}, first[0].get('commit_info') or {})}, "
            f"created {baseline.get('created', '?')}")


def format_run(current: dict[str, pg.Combined]) -> str:
    """The table without a baseline (``bench perf show``)."""
    from bench.perfguard import Row

    rows = [Row(c.key, c.group, "", median_ms=c.median_s * 1e3, iqr_ms=c.iqr_s * 1e3,
                ref_ms=c.ref_median_s * 1e3, norm=c.norm) for c in current.values()]
    return "\n".join(format_table(rows).splitlines()[:-1])
