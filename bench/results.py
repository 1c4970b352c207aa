"""Results store of one run directory: one JSON per (log, method, trial), written atomically.

Layout of ``RUN_DIR``::

    results/<key>.json     one result (status ok/failed, metrics, timing, parameters, ...)
    series/<key>.npz       per-frame series for figures (time, velocity, features, timing)
    results.csv            the tidy table, one row per result (rebuilt from results/)
    results.parquet        the same, if pyarrow is installed

``key`` hashes everything that determines a result (log content, method, effective
parameters, weights identity, code version, back-end parameters, trial), so a re-run
reuses what is still valid and an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from bench import measurements_io
from bench.errors import BenchError
from bench.names import safe_component

#: Fields every stored result has (what tables, reports and exports read).
RESULT_FIELDS = ("key", "status", "log", "method")


def result_problem(r: Any) -> str | None:
    """Why ``r`` (a parsed ``results/*.json``) is not a usable result, or None."""
    if not isinstance(r, dict):
        kind = "list" if isinstance(r, list) else type(r).__name__
        return f"not a result (a JSON {kind}, not an object)"
    missing = [k for k in RESULT_FIELDS if k not in r]
    if missing:
        return f"not a complete result: lacks the field(s) {', '.join(missing)}"
    bad = [k for k in ("log", "method") if not isinstance(r[k], dict) or "name" not in r[k]]
    if bad:
        return f"not a complete result: {', '.join(bad)} has no name"
    return None


def stable_hash(obj: Any, n: int = 16) -> str:
    """Hex digest of a JSON-serialisable object (sorted keys, numpy made plain)."""
    blob = json.dumps(obj, sort_keys=True, default=_plain, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


def _plain(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, Mapping):
        return dict(x)
    if isinstance(x, tuple | set):
        return list(x)
    return str(x)


def plain_copy(obj: Any) -> Any:
    """``obj`` as its JSON text holds it (what a stored result reads back)."""
    return json.loads(json.dumps(obj, default=_plain))


def files_hash(paths: Iterable[Path]) -> str:
    """Content hash of files (sorted by path)."""
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(str(p.name).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def log_fingerprint(log_path: Path) -> str:
    """Hash of a log's tables and metadata (frames are covered by frames.csv + provenance).

    Frame pixels are not hashed (too slow for long logs); their file sizes are.
    """
    base = [log_path / n for n in ("meta.json", "calib.json", "frames.csv", "imu.csv",
                                   "range.csv", "groundtruth.csv")]
    sizes = sum(f.stat().st_size for f in (log_path / "frames").glob("*.png"))
    return stable_hash([files_hash([p for p in base if p.exists()]), sizes])


def _file_mode() -> int:
    """``0o666`` less the process umask: what ``open()`` would give a new file."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``path`` via a temporary file and a rename, with the user's umask applied
    (``mkstemp`` alone creates files mode 0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True, default=_plain)
                              + "\n").encode())


def atomic_write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


#: Version of the stored-measurement file format (``measurements/<key>.npz``).
MEASUREMENTS_FORMAT = measurements_io.MEASUREMENTS_FORMAT


class ResultStore:
    """Read and write the results of one run directory."""

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.run_dir = Path(run_dir)

    @contextmanager
    def lock(self, *, on_wait: Callable[[str], None] | None = None) -> Iterator[None]:
        """Exclusive lock of the run directory for one writing run.

        A second ``bench run`` into the same directory waits here (``on_wait`` is told
        once why); it then reuses every result the first one stored instead of computing
        it again. The lock is an ``flock``: the kernel releases it when a process dies.
        """
        import fcntl

        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BenchError(f"{self.run_dir}: cannot create the run directory "
                             f"({exc.strerror})") from exc
        path = self.run_dir / ".lock"
        try:
            f = open(path, "a+")  # noqa: SIM115 - closed by the with below
        except OSError as exc:  # a read-only folder: said before anything runs
            raise BenchError(f"{self.run_dir}: cannot write to the run folder "
                             f"({exc.strerror})") from exc
        with f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                holder = f.read().strip() or "?"
                if on_wait is not None:
                    on_wait(f"waiting for another run writing to {self.run_dir} (pid {holder}); "
                            "its results will be reused")
                fcntl.flock(f, fcntl.LOCK_EX)
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()}\n")
            f.flush()
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def result_path(self, key: str) -> Path:
        return self.run_dir / "results" / f"{self._key(key)}.json"

    def series_path(self, key: str) -> Path:
        return self.run_dir / "series" / f"{self._key(key)}.npz"

    def get(self, key: str) -> dict[str, Any] | None:
        p = self.result_path(key)
        if not p.is_file():
            return None
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError):
            return None  # a torn file cannot exist (atomic writes) but never trust it
        return r if result_problem(r) is None else None  # computed again, then replaced

    def put(self, key: str, result: Mapping[str, Any],
            series: Mapping[str, np.ndarray] | None = None) -> None:
        """Write the series first, then the result, so a result never lacks its series."""
        if series is not None:
            atomic_write_npz(self.series_path(key), series)
        atomic_write_json(self.result_path(key), {**result, "key": key})

    def measurements_path(self, mkey: str) -> Path:
        return self.run_dir / "measurements" / f"{self._key(mkey)}.npz"

    def legacy_measurements_path(self, mkey: str) -> Path:
        """Where an older version stored the pass as a pickle (read only if trusted)."""
        return self.run_dir / "measurements" / f"{self._key(mkey)}.pkl"

    def put_measurements(self, mkey: str, record: Mapping[str, Any]) -> None:
        """Store one front-end pass (``bench.runner.measurements_record``), atomically, as
        an ``.npz`` that cannot carry code (:mod:`bench.measurements_io`); an older
        pickle of the same pass is removed.

        Raises:
            MeasurementsError: the record holds a value the format cannot store.
        """
        atomic_write_bytes(self.measurements_path(mkey), measurements_io.encode(record))
        self.legacy_measurements_path(mkey).unlink(missing_ok=True)

    def get_measurements(self, mkey: str, *,
                         trust_pickles: bool = False) -> dict[str, Any] | None:
        """A stored front-end pass, or None when none is stored.

        An older version's pickle is loaded only with ``trust_pickles`` (it can run
        code); without, it raises :class:`~bench.measurements_io.PickledMeasurementsError`.

        Raises:
            MeasurementsError: unreadable, of another format version, of another pass, or
                (untrusted) a pickle; the message names the file and says what to do.
        """
        p = self.measurements_path(mkey)
        if p.is_file():
            rec = measurements_io.decode(p.read_bytes(), str(p))
        else:
            old = self.legacy_measurements_path(mkey)
            if not old.is_file():
                return None
            if not trust_pickles:
                raise measurements_io.PickledMeasurementsError(
                    measurements_io.pickle_refusal(old))
            rec, p = measurements_io.load_pickle(old), old
        if rec.get("mkey") != mkey:
            raise measurements_io.MeasurementsError(
                f"{p}: holds the measurements of {rec.get('mkey')!r}, not of {mkey}")
        return rec

    def _key(self, key: str) -> str:
        """A result or measurements key from a (possibly foreign) result: one file name."""
        return safe_component(key, f"{self.run_dir}: result key")

    def all(self) -> list[dict[str, Any]]:
        d = self.run_dir / "results"
        if not d.is_dir():
            return []
        out = []
        for p in sorted(d.glob("*.json")):
            try:
                r = json.loads(p.read_text())
            except (OSError, ValueError) as exc:  # UnicodeDecodeError is a ValueError
                self._skip(p, f"unreadable result (invalid JSON: {exc})")
                continue
            problem = result_problem(r)
            if problem is not None:
                self._skip(p, problem)
                continue
            out.append(r)
        return out

    def _skip(self, path: Path, why: str) -> None:
        """Say once per file that a stored result is left out (never silently)."""
        seen = self.__dict__.setdefault("_skipped", set())
        if path not in seen:
            seen.add(path)
            print(f"warning: {path}: {why}; skipped", file=sys.stderr)

    def load_series(self, key: str) -> dict[str, np.ndarray]:
        p = self.series_path(key)
        if not p.is_file():
            raise BenchError(f"{p}: no per-frame series for result {key}")
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise BenchError(f"{p}: unreadable per-frame series ({type(exc).__name__}: "
                             f"{exc}); re-run the result with `bench run ... --force`") from exc

    def write_table(self) -> Path:
        """Rebuild ``results.csv`` (and ``.parquet``) from every stored result."""
        import pandas as pd

        rows = [flatten_result(r) for r in self.all()]
        df = pd.DataFrame(rows)
        if not df.empty:
            df = df.sort_values(["log", "method", "trial"], kind="stable")
        out = self.run_dir / "results.csv"
        atomic_write_bytes(out, df.to_csv(index=False).encode())
        try:
            import pyarrow  # noqa: F401

            buf = df.to_parquet(index=False)
            atomic_write_bytes(self.run_dir / "results.parquet", buf)
        except ImportError:
            pass
        return out

    def table(self):
        """The tidy table as a pandas DataFrame (from the stored JSON results)."""
        import pandas as pd

        return pd.DataFrame([flatten_result(r) for r in self.all()])


def flatten_result(r: Mapping[str, Any]) -> dict[str, Any]:
    """One tidy row: tags, metrics, timing and features as columns; dicts as JSON text."""
    row: dict[str, Any] = {
        "log": r.get("log", {}).get("name"),
        "method": r.get("method", {}).get("name"),
        "trial": r.get("trial", 0),
        "status": r.get("status"),
        "error": r.get("error"),
        "flags": "; ".join(r.get("flags", [])) or None,
    }
    for k, v in r.get("log", {}).get("tags", {}).items():
        row[k] = v
    for section in ("metrics", "timing", "features", "realtime"):
        for k, v in (r.get(section) or {}).items():
            if isinstance(v, Mapping):  # e.g. timing.stages_ms -> stages_ms.detect
                row.update({f"{k}.{sub}": x for sub, x in v.items()})
            else:
                row[k] = v
    row["params"] = json.dumps(r.get("method", {}).get("params", {}), sort_keys=True,
                               default=_plain)
    row["identity"] = json.dumps(r.get("method", {}).get("identity", {}), sort_keys=True,
                                 default=_plain)
    row["fusion"] = json.dumps(r.get("fusion", {}), sort_keys=True, default=_plain)
    m = r.get("machine", {})
    for k in ("git_commit", "cpu", "threads", "date"):
        row[k] = m.get(k)
    # the back-end's commit where it differs from the front-end pass's (`bench refuse`)
    row["fused_commit"] = (r.get("fused_by") or {}).get("git_commit") or m.get("git_commit")
    row["versions"] = json.dumps(m.get("versions", {}), sort_keys=True)
    row["key"] = r.get("key")
    return row
