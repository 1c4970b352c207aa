"""``bench convert-measurements RUN_DIR --trust-pickles``: an older run's pickled
front-end measurements (``measurements/*.pkl``) rewritten once in the format that cannot
carry code (``.npz``), so that the run folder can be re-fused and shared without
``--trust-pickles``.

Loading a pickle runs whatever code it holds: convert only run folders you made yourself
or otherwise trust. The flag is required, so the choice is always explicit.
"""

from __future__ import annotations

import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "convert-measurements",
        help="rewrite an older run's pickled measurements as .npz (trusted folders only)",
        description="Rewrite RUN_DIR/measurements/*.pkl (stored by older versions) as "
        ".npz files that cannot carry code, and remove the pickles. Loading a pickle "
        "runs its code: --trust-pickles is required and says that you trust RUN_DIR.")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run directory of `bench run`")
    p.add_argument("--trust-pickles", action="store_true",
                   help="required: you trust RUN_DIR's pickles (they run code when loaded)")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.errors import BenchError
    from bench.measurements_io import MeasurementsError
    from bench.names import is_safe_component
    from bench.results import ResultStore

    folder = args.run_dir / "measurements"
    if not folder.is_dir():
        raise BenchError(f"{args.run_dir}: no measurements/ folder (not a run directory "
                         "with stored measurements)")
    pickles = sorted(p for p in folder.glob("*.pkl") if is_safe_component(p.stem))
    if not args.trust_pickles:
        raise BenchError(f"{folder}: {len(pickles)} pickled measurement files; loading them "
                         "runs their code: pass --trust-pickles if you trust this run folder "
                         "(or re-measure with `bench run ... --force`)")
    store = ResultStore(args.run_dir)
    done, failed = 0, 0
    with store.lock(on_wait=lambda msg: print(msg, file=sys.stderr, flush=True)):
        for p in pickles:
            try:
                rec = store.get_measurements(p.stem, trust_pickles=True)
                if rec is not None:
                    store.put_measurements(p.stem, rec)  # removes the pickle
                    done += 1
            except (MeasurementsError, OSError) as exc:
                print(f"  FAILED {exc}", file=sys.stderr)
                failed += 1
    print(f"{done} converted, {failed} failed -> {folder}", file=sys.stderr)
    return 3 if failed else 0
