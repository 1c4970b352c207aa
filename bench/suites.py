"""Suites: named sets of logs, generated on first use and cached.

A suite is a manifest ``bench/synth/suites/<name>.yaml`` (package data) that expands to
:class:`~bench.synth.generate.FlightSpec` s. Each log is cached under
``<cache>/<suite>/<log>/`` (:func:`bench.synth.cache_root`) and reused only while the
cache key in its ``meta.json`` (hash of generator version + every parameter) matches.

Wherever a suite name is accepted, a path to a user's own manifest (``*.yaml``) is too;
its logs are cached under ``<cache>/<stem>-<hash of its path>/``. The environment variable
``OFBENCH_SUITES`` replaces the folder of named manifests.
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import functools
import hashlib
import itertools
import json
import os
import re
import sys
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml

from bench.config import load_yaml
from bench.errors import DatasetError
from bench.names import safe_child, safe_component

#: The built-in manifests: package data of :mod:`bench.synth` (in a wheel too).
MANIFEST_PACKAGE = "bench.synth"
MANIFEST_SUBDIR = "suites"
#: Files of a log folder besides meta.json (a folder with them but no meta.json is a
#: broken log, not an empty suite folder).
_LOG_FILES = ("calib.json", "frames.csv", "imu.csv", "range.csv", "groundtruth.csv")


@dataclass(frozen=True)
class SuiteInfo:
    """What ``bench datasets`` shows for a suite."""

    name: str
    description: str
    logs: tuple[str, ...]
    generated: tuple[bool, ...]
    disk_bytes: int
    folder: Path

    @property
    def complete(self) -> bool:
        return all(self.generated)


_resources = contextlib.ExitStack()
atexit.register(_resources.close)


@functools.lru_cache(maxsize=1)
def builtin_manifest_dir() -> Path:
    """The folder of the built-in manifests, through importlib.resources (a real folder
    of an installed or checked-out package; extracted once from a zipped one)."""
    from importlib.resources import as_file, files

    return _resources.enter_context(as_file(files(MANIFEST_PACKAGE) / MANIFEST_SUBDIR))


def manifest_dir() -> Path:
    """``$OFBENCH_SUITES`` (it replaces the built-in folder) or the built-in manifests."""
    env = os.environ.get("OFBENCH_SUITES")
    return Path(env) if env else builtin_manifest_dir()


def _manifests() -> dict[str, Path]:
    d = manifest_dir()
    return {p.stem: p for p in sorted(d.glob("*.yaml"))} if d.is_dir() else {}


def is_manifest_path(name: str) -> bool:
    """True for a suite given as a manifest file path rather than a name."""
    return name.endswith((".yaml", ".yml"))


def _manifest_path(name: str) -> Path:
    """The manifest file of a suite name or of a manifest path."""
    if is_manifest_path(name):
        p = Path(name).expanduser()
        if not p.is_file():
            raise DatasetError(f"{p}: no such suite manifest")
        return p
    found = _manifests()
    if name not in found:
        known = ", ".join(found) or "none"
        env = os.environ.get("OFBENCH_SUITES")
        where = (f"; OFBENCH_SUITES={env} is not a folder" if env and not Path(env).is_dir()
                 else f"; OFBENCH_SUITES={env} replaces the built-in suites" if env else "")
        raise DatasetError(f"unknown suite '{name}' (known: {known}{where}; or give a "
                           "manifest path or a log folder)")
    return found[name]


def suite_name(name: str) -> str:
    """The suite's name: itself, or a manifest path's stem (it seeds the logs)."""
    return Path(name).stem if is_manifest_path(name) else name


def _load_manifest(name: str) -> dict[str, Any]:
    path = _manifest_path(name)
    try:
        data = load_yaml(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable manifest ({exc})") from exc
    except yaml.YAMLError as exc:
        msg = " ".join(str(exc).split())
        raise DatasetError(f"{path}: invalid YAML ({msg})") from exc
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: a suite manifest must be a mapping")
    return data


def _set(d: dict, dotted: str, value: Any) -> None:
    *head, last = dotted.split(".")
    for k in head:
        d = d.setdefault(k, {})
    d[last] = value


def _get(d: dict, dotted: str) -> Any:
    for k in dotted.split("."):
        d = d[k]
    return d


def _merge(base: dict, over: dict) -> dict:
    out = json.loads(json.dumps(base))
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def expand_manifest(data: dict[str, Any], suite: str) -> list[dict[str, Any]]:
    """Manifest -> flight dicts: ``defaults`` x ``matrix``, then ``by``, ``cycle``, ``logs``."""
    defaults = data.get("defaults", {}) or {}
    matrix = data.get("matrix", {}) or {}
    rows = []
    # Without a matrix the defaults are one log, unless explicit logs are listed.
    combos = itertools.product(*matrix.values()) if matrix else [] if data.get("logs") else [()]
    for combo in combos:
        d = json.loads(json.dumps(defaults))
        for key, value in zip(matrix, combo, strict=True):
            _set(d, key, value)
        rows.append(d)
    for key, table in (data.get("by", {}) or {}).items():
        for d in rows:
            rows_val = table.get(_get(d, key))
            if rows_val is None:
                raise DatasetError(f"suite {suite}: 'by.{key}' has no entry for {_get(d, key)!r}")
            d.update(_merge(d, rows_val))
    for i, d in enumerate(rows):
        for key, values in (data.get("cycle", {}) or {}).items():
            _set(d, key, values[i % len(values)])
    rows += [_merge(defaults, extra) for extra in data.get("logs", []) or []]
    template = data.get("name", "{motion.kind}")
    for d in rows:
        if "name" not in d:
            try:
                d["name"] = re.sub(r"\{([\w.]+)\}", lambda m, d=d: str(_get(d, m.group(1))),
                                   template)
            except (KeyError, TypeError) as exc:
                raise DatasetError(f"suite {suite}: name template needs {exc}") from exc
        # the name becomes the log's folder in the cache: one plain file name only
        safe_component(d["name"], f"suite {suite}: log name", DatasetError)
        # Stable per-log seed from suite and name (reordering a manifest changes nothing).
        d.setdefault("seed", int(hashlib.sha256(f"{suite}/{d['name']}".encode()).hexdigest()[:8],
                                 16) % (2**31))
    names = [d["name"] for d in rows]
    if len(set(names)) != len(names):
        raise DatasetError(f"suite {suite}: duplicate log names")
    return rows


def flight_spec(d: dict[str, Any], *, base_dir: Path | None = None):
    """A :class:`~bench.synth.generate.FlightSpec` from a manifest row (clear errors).

    A relative replay path is taken relative to ``base_dir`` (the manifest's folder).
    """
    from bench.synth.generate import FlightSpec
    from bench.synth.motion import MotionParams
    from bench.synth.render import CameraParams

    d = dict(d)
    try:
        if "motion" not in d:
            raise DatasetError(f"log {d.get('name')}: no 'motion' entry")
        motion_d = dict(d.pop("motion"))
        if "replay" in motion_d or motion_d.get("kind") == "replay":
            from bench.synth.replay import ReplayParams

            motion_d.pop("kind", None)
            rp = Path(str(motion_d.get("replay", ""))).expanduser()
            if base_dir is not None and not rp.is_absolute():
                motion_d["replay"] = str((base_dir / rp).resolve())
            motion = ReplayParams(**motion_d)
        else:
            motion = MotionParams(**motion_d)
        camera = CameraParams(**d.pop("camera", {}))
        known = {f.name for f in fields(FlightSpec)}
        bad = set(d) - known
        if bad:
            raise DatasetError(f"log {d.get('name')}: unknown keys {sorted(bad)}")
        for key in ("phenomena", "imu_bias_init_sigma"):
            if key in d:
                d[key] = tuple(d[key])
        return FlightSpec(motion=motion, camera=camera, **d)
    except (TypeError, KeyError) as exc:
        raise DatasetError(f"log {d.get('name')}: malformed entry ({exc})") from exc


def suite_specs(name: str) -> list:
    """The flight specs of suite ``name`` (a name or a manifest path)."""
    base = _manifest_path(name).resolve().parent
    data = _load_manifest(name)
    if "recordings" in data:  # real recordings, imported on first use (bench/recordings.py)
        from bench.recordings import specs

        return specs(data, suite_name(name))
    return [flight_spec(d, base_dir=base) for d in expand_manifest(data, suite_name(name))]


def _cached_key(folder: Path) -> str | None:
    try:
        meta = json.loads((folder / "meta.json").read_text())
        return meta.get("provenance", {}).get("key")
    except (OSError, ValueError):
        return None


@contextmanager
def _lock(folder: Path, *, verbose: bool = True):
    """Exclusive lock: parallel callers never write the same log twice."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if verbose:
                print(f"waiting for another process that is generating {folder.name} ...",
                      file=sys.stderr, flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def suite_folder(name: str) -> Path:
    """Cache folder of a suite; a manifest path gets its own (two my_suite.yaml differ)."""
    from bench.synth import cache_root

    if "recordings" in _load_manifest(name):  # never inside a checkout
        from bench.recordings import cache_folder

        return cache_folder(suite_name(name))
    if is_manifest_path(name):
        path = str(_manifest_path(name).resolve())
        return cache_root() / f"{suite_name(name)}-{hashlib.sha256(path.encode()).hexdigest()[:8]}"
    return cache_root() / name


def cached_key(folder: Path) -> str | None:
    """The generator cache key stored in a log folder's ``meta.json`` (None: no log)."""
    return _cached_key(folder)


def _precheck(name: str, specs: Sequence[Any]) -> None:
    """The generator's own checks of each flight (scene, lighting, camera, motion), run
    on every spec before the first is generated, naming the log."""
    from bench.synth.generate import _check
    from bench.synth.motion import Motion, MotionParams

    for spec in specs:
        try:
            _check(spec)
            if isinstance(spec.motion, MotionParams):
                Motion(spec.motion)
        except DatasetError as exc:
            raise DatasetError(f"suite {suite_name(name)}, log {spec.name}: {exc}") from None


def _only(name: str, specs: list, only: Sequence[str] | None) -> list:
    """The specs named in ``only`` (all when None); an unknown name is a DatasetError."""
    if only is None:
        return specs
    names = [s.name for s in specs]
    unknown = [n for n in only if n not in names]
    if unknown:
        raise DatasetError(f"suite {suite_name(name)} has no log '{unknown[0]}' (it has: "
                           f"{', '.join(names)})")
    return [s for s in specs if s.name in set(only)]


def build_suite(name: str, *, force: bool = False, progress: bool = True,
                generate_many: Callable[[Sequence[tuple[Any, Path]]], None] | None = None,
                only: Sequence[str] | None = None) -> list[Path]:
    """Generate every missing or stale log of suite ``name``; return all log folders.

    ``generate_many([(spec, folder), ...])`` writes the missing logs elsewhere (e.g.
    :func:`bench.executor.dask_generator`: one task per flight); by default they are
    generated here, one after the other. Either way the suite folder is locked meanwhile.
    """
    from bench.synth.generate import generate_log

    specs = _only(name, suite_specs(name), only)
    folder = suite_folder(name)
    if "recordings" in _load_manifest(name):
        from bench.recordings import build

        with _lock(folder, verbose=progress):
            return build(suite_name(name), specs, folder, force=force, progress=progress)
    out: list[Path] = []
    with _lock(folder, verbose=progress):
        for s in specs:  # inside the suite's cache folder, links resolved, or nothing runs
            safe_child(folder, s.name, f"suite {name}: log name", DatasetError)
        todo = [s for s in specs if force or _cached_key(folder / s.name) != s.key()]
        _precheck(name, todo)  # a bad entry is one line before any log is generated
        if generate_many is not None:
            generate_many([(s, folder / s.name) for s in todo])
            return [folder / s.name for s in specs]
        bar = None
        if todo and progress:
            from tqdm import tqdm

            from bench.progress import Throttle, bar_kwargs

            bar = tqdm(total=len(todo), unit="log", desc=f"generating {name}", leave=True,
                       **bar_kwargs())
            throttle = Throttle()  # one line per frame would flood a captured log
        for spec in specs:
            path = folder / spec.name
            if spec in todo:
                if bar is not None:
                    bar.set_postfix_str(spec.name)

                    def tick(done: int, total: int, _b=bar, _n=spec.name) -> None:
                        _b.set_postfix_str(f"{_n} {done}/{total}", refresh=False)
                        if throttle.ready():
                            _b.refresh()

                generate_log(spec, path, progress=tick if bar is not None else None)
                if bar is not None:
                    bar.update(1)
            out.append(path)
        if bar is not None:
            bar.close()
    return out


def suite_logs(spec: str, *, generate: bool = True, progress: bool = True,
               only: Sequence[str] | None = None) -> list[Path]:
    """Log folders of a suite name, a manifest path, one log folder, or a folder of logs.

    Suites are generated on first use (``generate=True``) and cached.

    Raises:
        DatasetError: unknown name, a folder with no logs, or a suite not yet generated
            while ``generate`` is False.
    """
    p = Path(spec).expanduser()
    if p.is_dir():
        if (p / "meta.json").is_file():
            return [p]
        if any((p / f).exists() for f in _LOG_FILES):
            raise DatasetError(f"{p / 'meta.json'}: missing file (the folder has other log "
                               "files, so it looks like a log)")
        logs = sorted(c for c in p.iterdir() if (c / "meta.json").is_file())
        if not logs:
            broken = sorted(c.name for c in p.iterdir()
                            if c.is_dir() and any((c / f).exists() for f in _LOG_FILES))
            hint = (f"; {', '.join(broken[:3])} lack meta.json" if broken else "")
            raise DatasetError(f"{p}: neither a log folder (no meta.json) nor a folder of log "
                               f"folders{hint}")
        if only is not None:
            by_name = {c.name: c for c in logs}
            unknown = [n for n in only if n not in by_name]
            if unknown:
                raise DatasetError(f"{p} has no log '{unknown[0]}' (it has: "
                                   f"{', '.join(by_name)})")
            logs = [c for c in logs if c.name in set(only)]
        return logs
    if p.is_file() and not is_manifest_path(spec):
        raise DatasetError(f"{p}: is a file, not a log folder (or a suite manifest .yaml)")
    if not is_manifest_path(spec) and spec not in _manifests():
        if "/" in spec or os.sep in spec:
            raise DatasetError(f"{spec}: no such log folder")
        _load_manifest(spec)  # raises with the list of known suites
    if generate:
        return build_suite(spec, progress=progress, only=only)
    specs = _only(spec, suite_specs(spec), only)
    folder = suite_folder(spec)
    stale = [s.name for s in specs if _cached_key(folder / s.name) != s.key()]
    if stale:
        raise DatasetError(f"suite {spec}: {len(stale)} log(s) not generated or stale "
                           f"(run: bench datasets generate {spec})")
    return [folder / s.name for s in specs]


def _du(path: Path) -> int:
    if not path.exists():
        return 0
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def list_suites() -> dict[str, SuiteInfo]:
    """Every manifest with its logs, which are generated (key matches) and disk size."""
    out = {}
    for name in _manifests():
        data = _load_manifest(name)
        specs = suite_specs(name)
        folder = suite_folder(name)
        gen = tuple(_cached_key(folder / s.name) == s.key() for s in specs)
        out[name] = SuiteInfo(name=name, description=str(data.get("description", "")),
                              logs=tuple(s.name for s in specs), generated=gen,
                              disk_bytes=sum(_du(folder / s.name) for s in specs),
                              folder=folder)
    return out
