"""``bench export RUN --format tum|euroc``: a run's estimates as standard trajectory files.

One file per stored (log, method, trial) estimate, plus each log's ground truth in the
same frame (world), so evo / rpg_trajectory_evaluation can check the numbers::

    evo_ape tum OUT/<log>.groundtruth.txt OUT/<log>.<method>.txt
"""

from __future__ import annotations

import sys
from pathlib import Path

SUFFIX = {"tum": ".txt", "euroc": ".csv"}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "export", help="write a run's fused estimates as TUM or EuRoC trajectory files",
        description="Write every ok result's fused (EKF) trajectory in the world frame as "
        "TUM text (seconds, qx qy qz qw) or EuRoC CSV (ns, qw qx qy qz, velocity), with "
        "each log's ground truth beside it in the same frame. Files: "
        "<log>.<method>[.trial<k>].<ext> and <log>.groundtruth.<ext>.")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run directory of `bench run`")
    p.add_argument("--format", required=True, choices=tuple(SUFFIX), help="file format")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: RUN_DIR/export-<format>)")
    p.add_argument("--methods", default=None, metavar="A,B", help="only these methods")
    p.set_defaults(func=run)


def run(args) -> int:
    from bench.errors import BenchError, LogError
    from bench.logio import open_log
    from bench.names import safe_component
    from bench.results import ResultStore
    from bench.trajectory import Trajectory
    from bench.trajio import write_euroc, write_tum

    store = ResultStore(args.run_dir)
    if not args.run_dir.is_dir():
        raise BenchError(f"{args.run_dir}: no such run directory")
    wanted = None if args.methods is None else {m.strip() for m in args.methods.split(",")}
    results = [r for r in store.all() if r.get("status") == "ok" and r.get("mode") != "realtime"
               and (wanted is None or r["method"]["name"] in wanted)]
    if not results:
        raise BenchError(f"{args.run_dir}: no ok results to export"
                         + (f" for {', '.join(sorted(wanted))}" if wanted else ""))
    ext = SUFFIX[args.format]
    multi_trial = len({r.get("trial", 0) for r in results}) > 1
    names = {}  # key -> (log name, file name): every name checked before anything is written
    for r in results:
        where = f"{store.result_path(r.get('key'))}"
        log_name = safe_component(r["log"]["name"], f"{where}: log name")
        method = safe_component(r["method"]["name"], f"{where}: method name")
        trial = f".trial{r.get('trial', 0)}" if multi_trial else ""
        names[r["key"]] = log_name, safe_component(f"{log_name}.{method}{trial}{ext}",
                                                   f"{where}: export file name")
    out = args.out or args.run_dir / f"export-{args.format}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BenchError(f"{out}: cannot create the export folder ({exc.strerror})") from exc
    write = write_tum if args.format == "tum" else write_euroc
    n, logs = 0, {}
    for r in sorted(results, key=lambda r: (r["log"]["name"], r["method"]["name"], r["trial"])):
        s = store.load_series(r["key"])
        traj = Trajectory(s["t_ns"], s["est_p_world_m"], s["est_q_world_body"],
                          s["est_v_world_mps"])
        log_name, file_name = names[r["key"]]
        write(out / file_name, traj)
        n += 1
        logs.setdefault(log_name, r["log"].get("path"))
    for log_name, path in logs.items():
        try:
            write(out / f"{log_name}.groundtruth{ext}", open_log(path).groundtruth)
        except (LogError, TypeError) as exc:
            print(f"  note: no ground truth for {log_name} ({exc})", file=sys.stderr)
    print(f"wrote {n} estimates and {len(logs)} ground truths ({args.format}, world frame) "
          f"to {out}", file=sys.stderr)
    return 0
