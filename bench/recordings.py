"""Real recordings as a suite: imported and calibrated on first use, never shipped.

A manifest with a ``recordings`` list (``bench/synth/suites/real.yaml``) names recordings
that live beside the checkout, under the data root: ``$OFBENCH_DATA``, else
``../shared/data`` from the checkout (or from the working directory). Each entry gives the
``bench import`` arguments (``{source}``: the recording's folder, ``{here}``: the folder of
the importer mappings, ``bench/importers``) and the ``bench calibrate`` ones. Logs are
cached outside any checkout (``$OFBENCH_CACHE/<suite>/``, else the user cache folder), so
no image derived from a recording ever lands in the repository; a log is rebuilt when its
key changes (the entry, the source files' sizes and times, the importer's and
calibrate's code). A recording that is absent is skipped with one line on stderr; a
suite with none present is a one-line error.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.errors import DatasetError

HERE = Path(__file__).resolve().parent / "importers"


def data_root() -> Path | None:
    """Where recordings are looked for (None: nowhere)."""
    env = os.environ.get("OFBENCH_DATA")
    if env:
        return Path(env).expanduser()
    from bench.synth import checkout_root

    for base in (checkout_root(), Path.cwd()):
        if base is not None and (base.parent / "shared" / "data").is_dir():
            return (base.parent / "shared" / "data").resolve()
    return None


def cache_folder(suite: str) -> Path:
    """``$OFBENCH_CACHE/<suite>`` or the user cache folder's: outside any checkout."""
    env = os.environ.get("OFBENCH_CACHE")
    if env:
        return Path(env).expanduser() / suite
    import platformdirs

    return Path(platformdirs.user_cache_dir("ofbench", appauthor=False)) / suite


def is_recordings(manifest: dict[str, Any]) -> bool:
    return "recordings" in manifest


@dataclass(frozen=True)
class RecordingSpec:
    """One recording of a manifest: what to import and how to calibrate it."""

    name: str
    source: str
    import_args: tuple[str, ...]
    calibrate_args: tuple[str, ...]

    def folder(self) -> Path | None:
        root = data_root()
        return None if root is None else root / self.source

    def present(self) -> bool:
        f = self.folder()
        return f is not None and f.is_dir()

    def key(self) -> str:
        """Hash of the entry, the source files (names, sizes, times) and the code."""
        h = hashlib.sha256(json.dumps([self.name, self.source, self.import_args,
                                       self.calibrate_args]).encode())
        f = self.folder()
        if f is not None and f.is_dir():
            for p in sorted(f.rglob("*")):
                if p.is_file():
                    st = p.stat()
                    h.update(f"{p.relative_to(f)}:{st.st_size}:{st.st_mtime_ns}".encode())
        code = [Path(__file__), Path(__file__).parent / "calibrate.py",
                *sorted((Path(__file__).parent / "importers").glob("*.py")),
                *sorted((Path(__file__).parent / "importers").glob("*.yaml"))]
        for p in code:
            h.update(p.read_bytes())
        return h.hexdigest()[:16]

    def args(self, dst: Path) -> list[str]:
        src = str(self.folder())
        out = [a.replace("{source}", src).replace("{here}", str(HERE))
               for a in self.import_args]
        if len(out) < 2:
            raise DatasetError(f"recording {self.name}: 'import' needs FORMAT and SRC")
        return ["import", out[0], out[1], str(dst), *out[2:], "--name", self.name, "--force",
                "--no-progress"]


def specs(manifest: dict[str, Any], suite: str) -> list[RecordingSpec]:
    """The recordings of a manifest (present or not), checked."""
    from bench.names import safe_component

    out = []
    entries = manifest.get("recordings")
    if not isinstance(entries, list) or not entries:
        raise DatasetError(f"suite {suite}: 'recordings' must be a non-empty list")
    for e in entries:
        if not isinstance(e, dict) or not {"name", "source", "import"} <= set(e):
            raise DatasetError(f"suite {suite}: each recording needs name, source and import")
        safe_component(e["name"], f"suite {suite}: recording name", DatasetError)
        safe_component(e["source"], f"suite {suite}: recording source", DatasetError)
        if not all(isinstance(a, str) for a in [*e["import"], *e.get("calibrate", [])]):
            raise DatasetError(f"suite {suite}, recording {e['name']}: import and calibrate "
                               "must list strings")
        out.append(RecordingSpec(e["name"], e["source"], tuple(e["import"]),
                                 tuple(e.get("calibrate", []))))
    return out


def build(suite: str, recs: list[RecordingSpec], folder: Path, *, force: bool = False,
          progress: bool = True) -> list[Path]:
    """Import and calibrate every present recording whose cached log is missing or stale;
    return the present ones' log folders."""
    from bench.cli import build_parser
    from bench.suites import cached_key

    present = [r for r in recs if r.present()]
    for r in recs:
        if not r.present():
            where = r.folder() or "no data root (../shared/data beside the checkout, or "\
                "$OFBENCH_DATA)"
            print(f"suite {suite}: skipping {r.name}: {where} not found", file=sys.stderr)
    if not present:
        raise DatasetError(f"suite {suite}: none of its recordings is present "
                           f"({', '.join(r.name for r in recs)}; data root "
                           f"{data_root() or 'not found'}): it runs where the data is")
    out = []
    parser = build_parser()
    for r in present:
        dst = folder / r.name
        key = r.key()
        if force or cached_key(dst) != key:
            if progress:
                print(f"suite {suite}: importing and calibrating {r.name} into {dst}",
                      file=sys.stderr, flush=True)
            for argv in (r.args(dst), ["calibrate", str(dst), *r.calibrate_args]):
                args = parser.parse_args(argv)
                args.func(args)
            meta_path = dst / "meta.json"
            meta = json.loads(meta_path.read_text())
            meta.setdefault("provenance", {})["key"] = key
            meta_path.write_text(json.dumps(meta, indent=2) + "\n")
        out.append(dst)
    return out
