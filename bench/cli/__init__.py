"""The ``bench`` command: parses arguments and calls the core. One module per subcommand.

Each module in :data:`COMMANDS` defines ``add_parser(subparsers)`` which registers its
subcommand and sets ``func(args) -> int``. Heavy imports happen inside ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from bench import __version__
from bench.errors import BenchError

COMMANDS = (
    "bench.cli.list_cmd",
    "bench.cli.train_cmd",
    "bench.cli.datasets_cmd",
    "bench.cli.run_cmd",
    "bench.cli.sweep_cmd",
    "bench.cli.evaluate_cmd",
    "bench.cli.new_method_cmd",
    "bench.cli.check_cmd",
    "bench.cli.report_cmd",
    "bench.cli.export_cmd",
    "bench.cli.refuse_cmd",
    "bench.cli.convert_cmd",
    "bench.cli.perf_cmd",
    "bench.cli.import_cmd",
    "bench.cli.calibrate_cmd",
    "bench.cli.twin_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bench",
        description="Optical-flow velocity estimation benchmark for quadrotors.",
    )
    parser.add_argument("--version", action="version", version=f"ofbench {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except BenchError as exc:
        print(f"bench: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into `head` and closed early: not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("bench: interrupted (results written so far are kept)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
