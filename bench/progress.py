"""Progress bars that stay out of captured logs.

On a terminal, tqdm redraws one line in place. Into a file or pipe (CI logs, ``2> log``)
every redraw is a new line: there the bars refresh at most every :data:`LOG_INTERVAL_S`.
"""

from __future__ import annotations

import sys
import time
from typing import Any

#: Seconds between two progress lines when stderr is not a terminal.
LOG_INTERVAL_S = 30.0


def on_tty() -> bool:
    """True when stderr is an interactive terminal."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stream
        return False


def bar_kwargs() -> dict[str, Any]:
    """tqdm keyword arguments: the defaults on a terminal, thinned refreshes otherwise."""
    return {} if on_tty() else {"mininterval": LOG_INTERVAL_S, "maxinterval": 2 * LOG_INTERVAL_S}


class Throttle:
    """``ready()`` is True on a terminal, else at most once per :data:`LOG_INTERVAL_S`
    (for explicit ``bar.refresh()`` calls, which tqdm does not throttle itself)."""

    def __init__(self) -> None:
        self.tty = on_tty()
        self._last = -float("inf")

    def ready(self) -> bool:
        if self.tty:
            return True
        now = time.monotonic()
        if now - self._last >= LOG_INTERVAL_S:
            self._last = now
            return True
        return False
