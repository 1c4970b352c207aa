"""Stored front-end passes (``RUN_DIR/measurements/<mkey>.npz``) in a format that cannot
carry code.

Run folders are exchanged between researchers, so a measurements file is foreign input:
it is read with ``numpy.load(allow_pickle=False)`` and holds only a UTF-8 JSON document
(member ``record``) and flat numeric pools (``pool_<i>``, one per dtype) that the JSON's
array references index. Decoding builds nothing but plain values, NumPy arrays and
scalars, tuples and :class:`~bench.estimator.Measurement` records, and it restores each
exactly (dtype, shape, Python vs NumPy scalar), so re-fusing a stored pass gives the
result a fresh pass gives.

Older versions stored a pickle (``<mkey>.pkl``), which runs code on load: it is read only
behind an explicit ``trust_pickles`` (``--trust-pickles``), see :func:`load_pickle`.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import BenchError

#: ``schema`` of the JSON document of a measurements file.
SCHEMA = "ofbench-measurements"
#: Version of the stored-measurement file format; a file of another version is refused.
MEASUREMENTS_FORMAT = 2
#: The pickle format of older versions (read only behind ``--trust-pickles``).
PICKLE_FORMAT = 1
#: dtype kinds a pool may hold: bool, integers, floats, complex (never objects).
_KINDS = frozenset("biufc")


class MeasurementsError(BenchError):
    """A measurements file that cannot be read: corrupt, of another version, or not ours."""


class PickledMeasurementsError(MeasurementsError):
    """An older run's pickle, refused because loading it could run code."""


def encode(record: Mapping[str, Any]) -> bytes:
    """The ``.npz`` bytes of one record (``bench.runner.measurements_record``).

    Raises:
        MeasurementsError: the record holds a value of a type the format cannot store.
    """
    enc = _Encoder()
    doc = {"schema": SCHEMA, "version": MEASUREMENTS_FORMAT, "record": enc.value(dict(record))}
    blob = json.dumps(doc, separators=(",", ":"), allow_nan=True).encode("utf-8")
    arrays = {"record": np.frombuffer(blob, np.uint8)}
    for i, parts in enumerate(enc.pools):
        arrays[f"pool_{i}"] = np.concatenate(parts) if parts else np.empty(0)
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # uncompressed: deflating ~10 MB of flows costs ~1 s per pass
    return buf.getvalue()


def decode(data: bytes, where: str) -> dict[str, Any]:
    """The record stored by :func:`encode`; ``where`` (the file) names every error.

    Raises:
        MeasurementsError: not an ``.npz`` of this schema and version, or inconsistent.
    """
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            names = set(z.files)
            if "record" not in names:
                raise MeasurementsError(f"{where}: not a measurements file (no 'record')")
            n_pools = len(names) - 1
            if names != {"record", *(f"pool_{i}" for i in range(n_pools))}:
                raise MeasurementsError(f"{where}: unexpected members {sorted(names)}")
            doc = json.loads(z["record"].tobytes().decode("utf-8"))
            pools = [z[f"pool_{i}"] for i in range(n_pools)]
    except MeasurementsError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError, RecursionError,
            UnicodeDecodeError, TypeError) as exc:  # truncated, garbage, objects, a .npy
        raise MeasurementsError(f"{where}: unreadable measurements file "
                                f"({type(exc).__name__}: {exc}); re-measure with "
                                "`bench run ... --force`") from exc
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise MeasurementsError(f"{where}: not an ofbench measurements file")
    if doc.get("version") != MEASUREMENTS_FORMAT:
        raise MeasurementsError(f"{where}: measurements format {doc.get('version')!r}, this "
                                f"version reads {MEASUREMENTS_FORMAT}; re-measure with "
                                "`bench run ... --force`")
    for i, p in enumerate(pools):
        if p.ndim != 1 or p.dtype.kind not in _KINDS:
            raise MeasurementsError(f"{where}: pool_{i} is {p.dtype} {p.shape}, not a flat "
                                    "numeric pool")
    try:
        rec = _Decoder(pools, where).value(doc.get("record"))
    except (RecursionError, ValueError, TypeError) as exc:  # nesting, reshape, bad keys
        raise MeasurementsError(f"{where}: corrupt measurements file "
                                f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(rec, dict):
        raise MeasurementsError(f"{where}: the record is not a mapping")
    return rec


def load_pickle(path: Path) -> dict[str, Any]:
    """An older version's pickled record. It runs whatever code the file holds: call it
    only on a run folder the user said to trust (``--trust-pickles``)."""
    import pickle

    try:
        rec = pickle.loads(path.read_bytes())
    except Exception as exc:  # unpickling raises anything; the file is named either way
        raise MeasurementsError(f"{path}: unreadable pickled measurements "
                                f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(rec, dict) or rec.get("format") != PICKLE_FORMAT:
        raise MeasurementsError(f"{path}: not a pickled measurements record of format "
                                f"{PICKLE_FORMAT}")
    return rec


def pickle_refusal(path: Path, n_more: int = 0) -> str:
    """The one line that refuses an older run's pickle (and ``n_more`` others beside it)
    and says what to do instead."""
    more = f" (and {n_more} more)" if n_more else ""
    return (f"{path}{more}: measurements stored as a pickle by an older ofbench; not loaded "
            "(a pickle can run code). Re-measure with `bench run ... --force`, or, if you "
            "trust this run folder, pass --trust-pickles (or convert it once with "
            "`bench convert-measurements RUN_DIR --trust-pickles`)")


# --- the value codec ---------------------------------------------------------------------
# JSON carries the structure; every array or NumPy scalar is a reference
# {"$nd": [pool, offset, shape]} / {"$np": [pool, offset]} into a flat pool of its dtype.
# Tuples, dicts with non-string or "$"-keys and Measurements are tagged the same way.

_TAGS = ("$nd", "$np", "$tuple", "$dict", "$measurement")


class _Encoder:
    def __init__(self) -> None:
        self.pools: list[list[np.ndarray]] = []
        self._dtype_pool: dict[str, int] = {}
        self._fill: list[int] = []

    def _put(self, a: np.ndarray) -> tuple[int, int]:
        if a.dtype.kind not in _KINDS:
            raise MeasurementsError(f"cannot store an array of dtype {a.dtype} "
                                    "(numeric arrays only)")
        i = self._dtype_pool.setdefault(a.dtype.str, len(self.pools))
        if i == len(self.pools):
            self.pools.append([])
            self._fill.append(0)
        off = self._fill[i]
        self.pools[i].append(np.ascontiguousarray(a).reshape(-1))
        self._fill[i] += a.size
        return i, off

    def value(self, v: Any) -> Any:
        if v is None or isinstance(v, bool | str):
            return v
        if isinstance(v, np.ndarray):
            i, off = self._put(v)
            return {"$nd": [i, off, list(v.shape)]}
        if isinstance(v, np.generic):  # before int/float: np.float64 is a float
            i, off = self._put(np.asarray(v).reshape(1))
            return {"$np": [i, off]}
        if isinstance(v, int | float):
            return v
        if isinstance(v, tuple):
            return {"$tuple": [self.value(x) for x in v]}
        if isinstance(v, list):
            return [self.value(x) for x in v]
        if isinstance(v, Mapping):
            if all(isinstance(k, str) and not k.startswith("$") for k in v):
                return {k: self.value(x) for k, x in v.items()}
            return {"$dict": [[self.value(k), self.value(x)] for k, x in v.items()]}
        from bench.estimator import Measurement

        if isinstance(v, Measurement):
            return {"$measurement": {f.name: self.value(getattr(v, f.name))
                                     for f in dataclasses.fields(v)}}
        raise MeasurementsError(f"cannot store a {type(v).__name__} in a measurements file")


class _Decoder:
    def __init__(self, pools: list[np.ndarray], where: str) -> None:
        self.pools = pools
        self.where = where

    def _bad(self, what: str) -> MeasurementsError:
        return MeasurementsError(f"{self.where}: corrupt measurements file ({what})")

    def _take(self, i: Any, off: Any, shape: list[Any]) -> np.ndarray:
        if not (isinstance(i, int) and isinstance(off, int) and 0 <= i < len(self.pools)
                and off >= 0 and all(isinstance(s, int) and s >= 0 for s in shape)):
            raise self._bad("a bad array reference")
        n = math.prod(shape)  # Python ints: a hostile shape cannot overflow
        pool = self.pools[i]
        if off + n > len(pool):
            raise self._bad("an array reference past its pool")
        return pool[off:off + n].reshape(shape).copy()

    def value(self, v: Any) -> Any:
        if isinstance(v, list):
            return [self.value(x) for x in v]
        if not isinstance(v, dict):
            return v
        if len(v) != 1 or next(iter(v)) not in _TAGS:
            return {k: self.value(x) for k, x in v.items()}
        tag, body = next(iter(v.items()))
        if tag == "$nd":
            if not (isinstance(body, list) and len(body) == 3 and isinstance(body[2], list)):
                raise self._bad("a bad array reference")
            return self._take(body[0], body[1], body[2])
        if tag == "$np":
            if not (isinstance(body, list) and len(body) == 2):
                raise self._bad("a bad scalar reference")
            return self._take(body[0], body[1], [1])[0]
        if not isinstance(body, list | dict):
            raise self._bad(f"a bad {tag}")
        if tag == "$tuple":
            return tuple(self.value(x) for x in body)
        if tag == "$dict":
            if not all(isinstance(kv, list) and len(kv) == 2 for kv in body):
                raise self._bad("a bad mapping")
            try:
                return {self.value(k): self.value(x) for k, x in body}
            except TypeError as exc:  # an unhashable key
                raise self._bad("an unhashable mapping key") from exc
        from bench.estimator import Measurement

        if not isinstance(body, dict):
            raise self._bad("a bad measurement")
        known = {f.name for f in dataclasses.fields(Measurement)}
        unknown = sorted(set(body) - known)
        if unknown:
            raise self._bad(f"unknown measurement field {unknown[0]!r}")
        try:
            return Measurement(**{k: self.value(x) for k, x in body.items()})
        except TypeError as exc:  # a required field missing
            raise self._bad(f"an incomplete measurement: {exc}") from exc
