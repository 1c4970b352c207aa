"""``bench list``: every registered method, its origin, status and default parameters."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("list", help="list registered methods")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.registry import discover

    methods = discover()
    if args.json:
        print(json.dumps([{"name": m.name, "origin": m.origin, "target": m.target,
                           "available": m.available, "error": m.error,
                           "description": m.description, "default_conf": m.default_conf}
                          for m in methods.values()], indent=2, default=str))
        return 0
    if not methods:
        print("no methods registered (is ofbench installed?)")
    for m in methods.values():
        status = "" if m.available else f"  UNAVAILABLE: {m.error}"
        print(f"{m.name:<12} [{m.origin}] {m.description}{status}")
        if m.available:
            params = ", ".join(f"{k}={v!r}" for k, v in m.default_conf.items())
            print(f"{'':<12}   defaults: {params or '(none)'}")
    return 0
