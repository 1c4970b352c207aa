"""Plug-in registry: finds methods without the core importing any of them.

Sources, in order:

* entry points of the group ``bench.methods`` (built-ins are the ones this distribution,
  ``ofbench``, declares; others are third-party plug-ins);
* a dotted path ``package.module:ClassName`` given directly (``--methods``), importable
  from the installed packages or from the current directory (as ``python -m`` would
  find it; the ``bench`` console script's own ``sys.path`` starts at its ``bin/``).

A plug-in whose import fails is listed as unavailable with the reason; it never breaks
the others.
"""

from __future__ import annotations

import importlib
import os
import sys
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from bench.errors import PluginError
from bench.estimator import VelocityEstimator

GROUP = "bench.methods"
DISTRIBUTION = "ofbench"


@dataclass
class MethodInfo:
    """What the registry knows about one method."""

    name: str
    target: str  # "module:Class"
    origin: str  # "built-in" | "entry point" | "path"
    cls: type[VelocityEstimator] | None = None
    error: str | None = None
    description: str = ""
    default_conf: dict[str, Any] = field(default_factory=dict)
    #: Top-level module whose absence made the import fail (ModuleNotFoundError), if so.
    missing_module: str | None = None

    @property
    def available(self) -> bool:
        return self.cls is not None

    def load(self) -> type[VelocityEstimator]:
        """The estimator class, or :class:`PluginError` with the reason it is unavailable."""
        if self.cls is None:
            raise PluginError(f"method '{self.name}' is unavailable: {self.error}")
        return self.cls


def cwd_on_path() -> None:
    """Make modules of the current directory importable by dotted path.

    Appended, not prepended: an installed package keeps precedence over a folder of the
    same name that happens to be in the current directory.
    """
    cwd = os.getcwd()
    if not any(p in ("", cwd) or (p and os.path.abspath(p) == cwd) for p in sys.path):
        sys.path.append(cwd)


def _import_target(target: str) -> type[VelocityEstimator]:
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise PluginError(f"'{target}' is not of the form package.module:ClassName")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # a broken plug-in must not break the registry
        raise PluginError(f"import of {module_name} failed: {type(exc).__name__}: {exc}") from exc
    try:
        cls = getattr(module, attr)
    except AttributeError as exc:
        raise PluginError(f"{module_name} has no attribute {attr}") from exc
    check_estimator_class(cls, target)
    return cls


def check_estimator_class(cls: Any, target: str) -> None:
    """Raise :class:`PluginError` unless ``cls`` follows the estimator interface."""
    if not (isinstance(cls, type) and issubclass(cls, VelocityEstimator)):
        raise PluginError(f"{target} is not a bench.estimator.VelocityEstimator subclass")
    if not isinstance(cls.name, str) or not cls.name:
        raise PluginError(f"{target} does not set a non-empty class attribute 'name'")
    if cls.process is VelocityEstimator.process:
        raise PluginError(f"{target} does not implement process()")
    if not isinstance(cls.default_conf, dict):
        raise PluginError(f"{target}.default_conf must be a dict")


def _info(name: str, target: str, origin: str) -> MethodInfo:
    info = MethodInfo(name=name, target=target, origin=origin)
    try:
        cls = _import_target(target)
    except PluginError as exc:
        info.error = str(exc)
        cause = exc.__cause__
        if isinstance(cause, ModuleNotFoundError) and cause.name:
            info.missing_module = cause.name.split(".")[0]
        return info
    info.cls = cls
    info.description = cls.description
    info.default_conf = dict(cls.default_conf)
    return info


def discover() -> dict[str, MethodInfo]:
    """Every method registered through entry points, by name (built-ins first)."""
    found: dict[str, MethodInfo] = {}
    eps = sorted(entry_points(group=GROUP),
                 key=lambda ep: (_dist_name(ep) != DISTRIBUTION, ep.name))
    for ep in eps:
        if ep.name in found:
            continue  # first registration wins; built-ins cannot be shadowed
        origin = "built-in" if _dist_name(ep) == DISTRIBUTION else "entry point"
        found[ep.name] = _info(ep.name, ep.value, origin)
    return found


def optional_modules(dist: str = DISTRIBUTION) -> set[str]:
    """Import names of the distribution's optional dependencies (its extras), e.g.
    ``{"rosbags", "h5py", "pyarrow"}``: a method missing one of these may be skipped."""
    import re
    from importlib.metadata import PackageNotFoundError, requires

    try:
        reqs = requires(dist) or []
    except PackageNotFoundError:
        return set()
    out = set()
    for req in reqs:
        if "extra ==" in req:
            name = re.match(r"[A-Za-z0-9_.\-]+", req)
            if name and name.group(0).lower() != dist:
                out.add(name.group(0).lower().replace("-", "_"))
    return out


def _dist_name(ep: Any) -> str:
    dist = getattr(ep, "dist", None)
    return (dist.metadata["Name"] or "").lower() if dist is not None else ""


def resolve(specs: list[str] | tuple[str, ...]) -> list[MethodInfo]:
    """Method specs (names, ``all``, or ``module:Class`` paths) to registry entries.

    ``all`` expands to every registered method, including unavailable ones (they are
    reported as failed, never silently dropped).

    Raises:
        PluginError: a name that is neither registered nor a dotted path.
    """
    registered: dict[str, MethodInfo] | None = None
    out: list[MethodInfo] = []
    for spec in specs:
        for item in (s.strip() for s in spec.split(",")):
            if not item:
                continue
            if ":" in item:
                cwd_on_path()
                info = _info(item, item, "path")
                if info.cls is not None:
                    info.name = info.cls.name
                out.append(info)
                continue
            if registered is None:
                registered = discover()
            if item == "all":
                out.extend(registered.values())
            elif item in registered:
                out.append(registered[item])
            else:
                known = ", ".join(registered) or "none"
                raise PluginError(f"unknown method '{item}' (registered: {known}; "
                                  "or give package.module:ClassName)")
    seen: set[str] = set()
    return [m for m in out if not (m.name in seen or seen.add(m.name))]
