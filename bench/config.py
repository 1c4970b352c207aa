"""Parameter overrides: defaults < config file < ``--set section.key=value``.

Sections are method names (``orb_lk``) or back-end sections (``fusion``). The effective
parameters are what each result records.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from bench.errors import ParameterError

Overrides = dict[str, dict[str, Any]]


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: ``1e-4`` and ``2e-05`` are floats, not
    strings (YAML 1.1, which PyYAML follows, demands a dot in the mantissa)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def load_yaml(text: str) -> Any:
    """A YAML document (or scalar) as the suite reads every user-written value."""
    return yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader subclass)


def parse_set(items: Iterable[str]) -> Overrides:
    """``["orb_lk.n_features=800"]`` -> ``{"orb_lk": {"n_features": 800}}``.

    Values are parsed as YAML scalars, so ``800`` is an int, ``0.5`` a float, ``true`` a bool.
    """
    out: Overrides = {}
    for item in items:
        key, sep, raw = item.partition("=")
        section, dot, param = key.strip().partition(".")
        if not sep or not dot or not section or not param:
            raise ParameterError(f"--set expects section.key=value, got {item!r}")
        try:
            value = load_yaml(raw) if raw.strip() else ""
        except yaml.YAMLError as exc:
            raise ParameterError(f"--set {item!r}: cannot parse value ({_one_line(exc)})"
                                 ) from exc
        out.setdefault(section, {})[param] = value
    return out


def load_file(path: str | Path) -> Overrides:
    """A YAML or JSON file mapping section -> {key: value}."""
    p = Path(path)
    if not p.is_file():
        raise ParameterError(f"{p}: config file not found")
    try:
        data = json.loads(p.read_text()) if p.suffix == ".json" else load_yaml(p.read_text())
    except (ValueError, yaml.YAMLError) as exc:
        raise ParameterError(f"{p}: cannot parse config ({_one_line(exc)})") from exc
    data = data or {}
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise ParameterError(f"{p}: config must map section names to key: value mappings")
    return {str(k): dict(v) for k, v in data.items()}


def _one_line(exc: BaseException) -> str:
    """A parser's message on one line (YAML's span several)."""
    return " ".join(str(exc).split())


def merge(*layers: Overrides) -> Overrides:
    """Later layers win, key by key."""
    out: Overrides = {}
    for layer in layers:
        for section, params in layer.items():
            out.setdefault(section, {}).update(params)
    return out
