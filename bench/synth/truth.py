"""Write the optional ``truth.npz`` into generated logs that predate it.

``python -m bench.synth.truth PATH...``: each PATH is a log folder, a folder of log
folders, or a suite name (its cache folder). Logs keep their bytes; only ``truth.npz``
is added (:func:`bench.synth.generate.backfill_truth`: poses and boxes from the recorded
parameters, no rendering). A log whose cache key does not match this generator is
skipped with a message: regenerate it instead.
"""

from __future__ import annotations

import sys
from pathlib import Path

from bench.errors import DatasetError


def main(argv: list[str] | None = None) -> int:
    from bench.suites import suite_folder
    from bench.synth.generate import backfill_truth

    args = sys.argv[1:] if argv is None else argv
    if not args:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 1
    bad = 0
    for arg in args:
        p = Path(arg)
        root = p if p.is_dir() else suite_folder(arg)
        logs = [root] if (root / "meta.json").is_file() else sorted(
            c for c in root.glob("*") if (c / "meta.json").is_file())
        for log in logs:
            try:
                print(f"{log}: {'written' if backfill_truth(log) else 'has truth.npz'}")
            except DatasetError as exc:
                bad += 1
                print(f"{log}: skipped ({exc})", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
