"""Issue 28's security regression tests before and after the fix, as one table.

Runs ``tests/test_security.py -k hole`` against an old commit (a temporary git worktree,
default 39a97d7: the code the holes were found in) and against this checkout, and prints
``test | before | after`` in Markdown. In the old tree the editable install's import
finder is switched off, so no module can come from this checkout; the script checks that
none did.

    python scripts/security_regressions.py [--before 39a97d7]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEST = "tests/test_security.py"

#: Runs pytest in a tree with the editable finder removed, reports outcomes as JSON.
_RUNNER = r'''
import json, sys
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in getattr(f, "__module__", "")]
sys.path_hooks[:] = [h for h in sys.path_hooks if "editable" not in getattr(h, "__module__", "")]
sys.path_importer_cache.clear()
import pytest

class Collect:
    outcomes = {}
    def pytest_runtest_logreport(self, report):
        if report.when == "call" or report.outcome != "passed":
            reason = ""
            if report.failed:
                msg = str(report.longrepr.reprcrash.message).splitlines()[0]
                reason = msg[:90].replace("|", "/")
            self.outcomes.setdefault(report.nodeid.split("::")[-1], (report.outcome, reason))

c = Collect()
pytest.main(["-q", "-p", "no:cacheprovider", "-k", "hole", sys.argv[2]], plugins=[c])
leaked = sorted(m.__file__ for m in list(sys.modules.values())
                if (getattr(m, "__file__", None) or "").startswith(sys.argv[3])
                and not m.__file__.startswith(sys.argv[1]) and "/.venv/" not in m.__file__)
print("@@" + json.dumps({"outcomes": c.outcomes, "leaked": leaked}))
'''


def _run(tree: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", _RUNNER, str(tree), TEST, str(ROOT)],
                         cwd=tree, env=env, capture_output=True, text=True, check=False)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("@@")]
    if not lines:
        sys.exit(f"pytest in {tree} reported nothing:\n{out.stdout[-2000:]}{out.stderr[-2000:]}")
    return json.loads(lines[-1][2:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="39a97d7", help="the old commit (default 39a97d7)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ofbench-before-"))
    old = tmp / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old),
                    args.before], check=True, capture_output=True)
    try:
        shutil.copy(ROOT / TEST, old / TEST)
        before = _run(old)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)],
                       check=False, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    if before["leaked"]:
        sys.exit(f"the old tree imported modules of this checkout: {before['leaked']}")
    after = _run(ROOT)
    print(f"| test | before ({args.before}) | after |\n|---|---|---|")
    for name in after["outcomes"]:
        b, why = before["outcomes"].get(name, ("absent", ""))
        a, why_a = after["outcomes"][name]
        print(f"| `{name}` | {b}{': ' + why if why else ''} | {a}{': ' + why_a if why_a else ''} |")
    ok = all(before["outcomes"].get(n, ("",))[0] == "failed" and o[0] == "passed"
             for n, o in after["outcomes"].items())
    print(f"\n{len(after['outcomes'])} tests: " + ("every one failed before and passes now"
                                                  if ok else "NOT all failed before / pass now"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
