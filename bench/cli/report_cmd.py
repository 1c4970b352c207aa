"""``bench report``: tables and figures of a stored run, from its results only."""

from __future__ import annotations

import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "report", help="regenerate tables and figures of a stored run",
        description="Render the tables (Markdown and LaTeX) and optionally the figures of a "
        "run directory written by `bench run`. Reads the stored results only; never runs a "
        "method. The Markdown tables are also printed.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run directory of `bench run`")
    p.add_argument("--format", default="md,tex", metavar="md,tex",
                   help="comma-separated table formats (default: md,tex)")
    p.add_argument("--figures", action="store_true", help="also draw the figures (PNG + PDF)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: RUN_DIR/report)")
    p.add_argument("--quiet", action="store_true", help="do not print the tables")
    p.add_argument("--snippet", type=Path, default=None, metavar="FILE",
                   help="only regenerate the marked results block of FILE (e.g. README.md) "
                        "from this run")
    p.add_argument("--snippet-name", default=None, metavar="NAME",
                   help="name of the block in FILE (default: the run folder's name)")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.report import write_report

    if args.snippet is not None:
        from bench.report.snippet import write_snippet

        body = write_snippet(args.run_dir, args.snippet, args.snippet_name)
        if not args.quiet:
            print(body)
        print(f"updated {args.snippet}", file=sys.stderr)
        return 0

    formats = [f.strip() for f in args.format.split(",") if f.strip()]
    res = write_report(args.run_dir, args.out, formats=formats, figures=args.figures)
    if not args.quiet:
        print(res.markdown)
    for note in res.skipped:
        print(f"  note: {note}", file=sys.stderr)
    out = args.out or Path(args.run_dir) / "report"
    n_fig = sum(1 for p in res.files if p.suffix == ".png")
    print(f"wrote {len(res.files)} files to {out} ({n_fig} figures as PNG + PDF)",
          file=sys.stderr)
    return 0
