"""Peak RSS against log length: ``orb_lk``, ``ours`` and the main job on a 10 s and a 60 s log.

Each cell is one ``bench run`` in a fresh child process (``--methods M --suite LOG``,
defaults otherwise: measurements stored, one trial), whose peak resident set
(``getrusage(RUSAGE_SELF).ru_maxrss``) it prints at exit. The logs are the default
suite's circle flight at 10 s and 60 s (``benchmarks/memory_suite.yaml``, generated on
first use). ``--before REV`` runs the same cells on the tree at git revision REV too (a
temporary worktree), so before and after are measured on one machine in one sitting::

    python scripts/peak_rss.py [--before REV] [--configs orb_lk,ours,all] [--json J] [--doc F]

``--from-json J --doc F`` re-renders a stored measurement into F's ``rss`` block.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SUITE = ROOT / "benchmarks" / "memory_suite.yaml"
#: cells: one method, ours, the main job's set, and dis (the per-frame arrays that grow
#: with the log: 16000 samples a frame)
CONFIGS = {"orb_lk": "orb_lk", "ours": "ours", "all": "all", "dis": "dis"}


def _child(argv: list[str]) -> None:
    sys.path.insert(0, os.getcwd())  # the tree under test (cwd), not this script's
    from bench.cli import main

    t0 = time.perf_counter()
    try:
        rc = main(argv)
    finally:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print("@@" + json.dumps({"peak_rss_mb": round(peak_mb, 1),
                                 "wall_s": round(time.perf_counter() - t0, 1)}), flush=True)
    sys.exit(rc if isinstance(rc, int) else 0)


def _cell(tree: Path, methods: str, log: Path, tmp: Path) -> dict:
    out = tmp / f"run-{os.getpid()}-{time.monotonic_ns()}"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "run", "--methods",
           methods, "--suite", str(log), "--out", str(out), "--no-progress", "--no-report"]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    res = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    line = next((x for x in res.stdout.splitlines() if x.startswith("@@")), None)
    if line is None or res.returncode not in (0, 3):
        raise SystemExit(f"{methods} on {log.name} failed ({res.returncode}):\n"
                         f"{res.stderr[-3000:]}")
    return json.loads(line[2:])


def measure(configs: list[str], before: str | None, *, only_logs: list[str] | None = None,
            json_out: Path | None = None) -> dict:
    sys.path.insert(0, str(ROOT))
    from bench.logio import open_log
    from bench.machine import cpu_model, git_commit
    from bench.suites import suite_logs

    logs = suite_logs(str(SUITE))
    frames = {p.name: len(open_log(p)) for p in logs}
    todo = {cfg: [p for p in logs if only_logs is None or p.name in only_logs or cfg != "all"]
            for cfg in configs}  # --all-logs limits the main job's (the slow) cells
    out: dict = {"_meta": {"cpu": cpu_model(), "commit": git_commit() or "unknown",
                           "before": before, "logs": frames,
                           "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
                           "load_1min_start": round(os.getloadavg()[0], 2)}}
    with tempfile.TemporaryDirectory(prefix="ofb-rss-") as tmp:
        trees = {"after": ROOT}
        if before:
            wt = Path(tmp) / "before"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt),
                            before], check=True, capture_output=True)
            trees = {"before": wt, "after": ROOT}
        try:
            for cfg in configs:
                for log in todo[cfg]:
                    for label, tree in trees.items():  # interleaved: before, after per cell
                        r = _cell(tree, CONFIGS[cfg], log, Path(tmp))
                        out.setdefault(label, {}).setdefault(cfg, {})[log.name] = r
                        print(f"{label:6s} {cfg:7s} {log.name:22s} peak {r['peak_rss_mb']:7.0f}"
                              f" MB  wall {r['wall_s']:6.1f} s", flush=True)
                        if json_out is not None:  # kept cell by cell: a long run may stop
                            out["_meta"]["load_1min_end"] = round(os.getloadavg()[0], 2)
                            json_out.write_text(json.dumps(out, indent=1) + "\n")
        finally:
            if before:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(trees["before"])], capture_output=True)
    out["_meta"]["load_1min_end"] = round(os.getloadavg()[0], 2)
    return out


def render(m: dict) -> str:
    meta = m["_meta"]
    logs = list(meta["logs"])
    labels = [k for k in ("before", "after") if k in m]
    out = [f"Measured {meta['date_utc']} UTC at {meta['commit']}"
           + (f" (before: {meta['before']})" if meta.get("before") else "")
           + f" on {meta['cpu']}, load average {meta['load_1min_start']} -> "
           f"{meta['load_1min_end']} (a shared machine); peak RSS of one `bench run` "
           "process, MB." + (f" {meta['note']}." if meta.get("note") else ""), "",
           "| methods | " + " | ".join(f"{lab}: {n} ({meta['logs'][n]} frames)"
                                      for lab in labels for n in logs)
           + " | " + " | ".join(f"{lab}: 60 s / 10 s" for lab in labels) + " |",
           "|---|" + "---|" * (len(labels) * (len(logs) + 1))]
    for cfg in m[labels[-1]]:
        def cell(lab: str, n: str) -> str:
            c = m.get(lab, {}).get(cfg, {}).get(n)  # noqa: B023
            return f"{c['peak_rss_mb']:.0f}" if c else "not measured"

        cells = [cell(lab, n) for lab in labels for n in logs]
        ratios = []
        for lab in labels:
            got = m.get(lab, {}).get(cfg, {})
            ratios.append(f"{got[logs[-1]]['peak_rss_mb'] / got[logs[0]]['peak_rss_mb']:.2f}x"
                          if logs[0] in got and logs[-1] in got else "-")
        name = "main job (`--methods all`)" if cfg == "all" else f"`{cfg}`"
        out.append(f"| {name} | " + " | ".join(cells + ratios) + " |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        _child(argv[1:])
        return
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", default="orb_lk,ours,all")
    p.add_argument("--all-logs", help="comma-separated log names the main job (all) runs "
                   "on (default: both; its 60 s cells take the longest)")
    p.add_argument("--before", help="git revision to measure as the 'before' column")
    p.add_argument("--json", type=Path)
    p.add_argument("--doc", type=Path, help="write the table into this doc's 'rss' block")
    p.add_argument("--from-json", type=Path, help="render a stored --json; measure nothing")
    a = p.parse_args(argv)
    m = (json.loads(a.from_json.read_text()) if a.from_json
         else measure(a.configs.split(","), a.before,
                      only_logs=a.all_logs.split(",") if a.all_logs else None, json_out=a.json))
    table = render(m)
    print(table)
    if a.json and not a.from_json:
        a.json.write_text(json.dumps(m, indent=1) + "\n")
    if a.doc:
        sys.path.insert(0, str(ROOT))
        from bench.report.snippet import replace_block

        replace_block(a.doc, "rss", table)
        print(f"wrote block 'rss' of {a.doc}")


if __name__ == "__main__":
    main()
