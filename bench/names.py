"""Names from manifests, ``meta.json`` files and stored results, checked before they name
a file or folder.

Run folders, suite manifests and logs are exchanged between researchers, so every name
read from one is untrusted: ``"../../victim"`` or ``"/etc"`` as a log name must never
become a path outside the folder it is meant for. :func:`safe_component` is the one
check; :func:`safe_child` also confirms the joined path stays inside its parent (the
guard before anything is deleted).
"""

from __future__ import annotations

import os
import unicodedata
from pathlib import Path

from bench.errors import BenchError

#: Longest accepted name, in characters and in UTF-8 bytes: file systems take 255 bytes
#: per component and the suite appends suffixes (``__<method>__<trial>.json``, ``.tmp``).
MAX_NAME_CHARS = 128
MAX_NAME_BYTES = 200


class UnsafeNameError(BenchError):
    """A name that cannot be used as one file or folder name (the message says why)."""


def safe_component(name: object, what: str,
                   error: type[BenchError] = UnsafeNameError) -> str:
    """``name`` unchanged if it is usable as a single path component, else raise.

    ``what`` says where the name came from (``"log name in suite.yaml"``) and starts the
    one-line message. Refused: a non-string, the empty string, ``.`` and ``..``, any path
    separator (``/``, ``\\``, so no absolute path either), control characters (NUL,
    newline, ...), leading or trailing white space, and more than
    :data:`MAX_NAME_CHARS` characters or :data:`MAX_NAME_BYTES` UTF-8 bytes.

    Raises:
        UnsafeNameError: (a :class:`BenchError`; ``error`` instead, e.g. ``LogError`` or
            ``DatasetError`` where the caller's own type is expected) naming ``what``
            and the reason.
    """
    if not isinstance(name, str):
        raise error(f"{what}: must be a string, got {type(name).__name__} {_show(name)}")
    reason = _problem(name)
    if reason is not None:
        raise error(f"{what}: {_show(name)} cannot name a file or folder ({reason})")
    return name


def is_safe_component(name: object) -> bool:
    """Whether :func:`safe_component` accepts ``name``."""
    return isinstance(name, str) and _problem(name) is None


def safe_child(parent: str | os.PathLike, name: object, what: str,
               error: type[BenchError] = UnsafeNameError) -> Path:
    """``parent / name`` after :func:`safe_component`, confirmed (symbolic links resolved)
    to lie strictly inside ``parent``: the path to build before writing or deleting."""
    child = Path(parent) / safe_component(name, what, error)
    root = Path(parent).resolve()
    real = child.resolve()
    if real == root or root not in real.parents:
        raise error(f"{what}: {_show(name)} resolves to {real}, outside {root}")
    return child


def _problem(name: str) -> str | None:
    if not name:
        return "empty"
    if name in (".", ".."):
        return "a relative path step"
    seps = {"/", "\\", os.sep} | ({os.altsep} if os.altsep else set())
    if any(s in name for s in seps):
        return "a path separator" if not name.startswith(tuple(seps)) else "an absolute path"
    if any(unicodedata.category(c) == "Cc" for c in name):
        return "a control character"
    if name != name.strip():
        return "leading or trailing white space"
    if len(name) > MAX_NAME_CHARS or len(name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        return f"longer than {MAX_NAME_CHARS} characters"
    return None


def _show(name: object, n: int = 60) -> str:
    """A short printable form for one-line messages (control characters escaped)."""
    text = repr(name)
    return text if len(text) <= n else text[: n - 3] + "..."
