"""``bench train NAME [ARGS...]``: run a method's own training entry point (its ``trainer``)."""

from __future__ import annotations

import argparse
import importlib

from bench.errors import PluginError


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a method's model (e.g. bench train ours)",
                       description="Runs the trainer a method declares. Arguments after "
                       "NAME go to the trainer; `bench train NAME --help` lists them.")
    p.add_argument("name", help="registered method name")
    p.add_argument("trainer_args", nargs=argparse.REMAINDER, help="arguments for the trainer")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.registry import resolve

    cls = resolve([args.name])[0].load()
    if not cls.trainer:
        raise PluginError(f"method '{cls.name}' has nothing to train")
    module_name, _, func = cls.trainer.partition(":")
    try:
        fn = getattr(importlib.import_module(module_name), func)
    except (ImportError, AttributeError) as exc:
        raise PluginError(f"trainer {cls.trainer} of '{cls.name}' cannot be loaded: {exc}") from exc
    return int(fn(list(args.trainer_args)) or 0)
