"""Training checkpoints that load without running code: ``torch.load(weights_only=True)``.

A ``--work`` folder may come from someone else, and a full ``torch.load`` unpickles
anything. Checkpoints therefore hold only tensors, state dicts and plain values (dicts,
lists, tuples, str, int, float, bool, None); :func:`plain` makes metadata so before it
is saved, and :func:`load_checkpoint` refuses anything else with one line.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from bench.errors import BenchError


def plain(meta: Any) -> Any:
    """``meta`` as plain JSON values (NumPy scalars and arrays made Python numbers and
    lists), so that a checkpoint holding it loads with ``weights_only=True``."""
    from bench.results import plain_copy

    return plain_copy(meta)


def load_checkpoint(path: str | os.PathLike, *, what: str = "checkpoint",
                    hint: str = "delete it to start again") -> dict[str, Any]:
    """The dict stored at ``path`` by ``torch.save``, loaded with ``weights_only=True``
    on the CPU.

    Raises:
        BenchError: unreadable, not a dict, or holding anything but tensors and plain
            values (a pickled object is refused, never run); the line names the file,
            says why, and ends with ``hint``.
    """
    import torch

    path = Path(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds (UnpicklingError, RuntimeError, ...)
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise BenchError(f"{path}: not a {what} that loads safely (tensors and plain values "
                         f"only): {type(exc).__name__}: {first[:200]}; {hint}") from exc
    if not isinstance(obj, dict):
        raise BenchError(f"{path}: not a {what} (holds a {type(obj).__name__}, not a dict); "
                         f"{hint}")
    return obj

