"""``bench check-method NAME``: the conformance checks a method plug-in must pass."""

from __future__ import annotations

import sys

EXIT_CHECK_FAILED = 3


def add_parser(sub) -> None:
    p = sub.add_parser(
        "check-method", help="run the conformance checks on one method (plug-in authors)",
        description="Interface and default_conf, shapes and units on a known image shift, "
        "determinism, reset semantics, no state leaking between logs, a clear error on a "
        "colour / float / wrongly sized frame (and, for exact-flow reference methods, a "
        f"clear failure without it). Exit {EXIT_CHECK_FAILED} if a check fails.")
    p.add_argument("method", metavar="NAME", help="registered name or package.module:Class")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="parameter for the behavioural checks (e.g. backend=onnx)")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.config import parse_set
    from bench.conformance import check_method, method_info
    from bench.machine import pin_threads

    pin_threads(2)  # the run's default: checks see what a run sees
    info = method_info(args.method)
    conf = parse_set([f"{info.name}.{item}" for item in args.set]).get(info.name, {})
    results = check_method(info, conf)
    width = max(len(r.name) for r in results)
    for r in results:
        line = f"{'PASS' if r.ok else 'FAIL'}  {r.name:<{width}}"
        print((line + (f"  {r.detail}" if r.detail else "")).rstrip())
    failed = [r.name for r in results if not r.ok]
    verdict = f"{len(failed)} of {len(results)} checks failed" if failed else \
        f"all {len(results)} checks passed"
    print(f"{info.name} ({info.target}): {verdict}", file=sys.stderr)
    return EXIT_CHECK_FAILED if failed else 0
