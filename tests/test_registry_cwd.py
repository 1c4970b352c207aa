"""`bench run --methods my_pkg.my_module:MyEstimator` from the console script, for a plug-in
module in the current directory (not installed, not on PYTHONPATH)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import make_tiny_log
from tests.test_registry import PLUGIN_SRC

BENCH = Path(sys.executable).parent / "bench"


def test_console_script_runs_a_plugin_from_the_current_directory(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=4)
    work = tmp_path / "work"
    (work / "my_pkg").mkdir(parents=True)
    (work / "my_pkg" / "__init__.py").write_text("")
    (work / "my_pkg" / "my_module.py").write_text(PLUGIN_SRC.replace("ZeroEstimator",
                                                                      "MyEstimator"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    cmd = [str(BENCH), "run", "--methods", "my_pkg.my_module:MyEstimator", "--suite",
           str(log), "--out", str(tmp_path / "run"), "--max-frames", "3", "--warmup", "0",
           "--no-progress", "--no-report"]
    out = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    (res,) = [json.loads(p.read_text()) for p in (tmp_path / "run" / "results").glob("*.json")]
    assert res["status"] == "ok", res.get("error")
    assert res["method"]["name"] == "zero_flow"
    assert res["method"]["target"] == "my_pkg.my_module:MyEstimator"
    # from elsewhere the module is not found: the current directory is what made it work
    cmd[cmd.index("--out") + 1] = str(tmp_path / "run2")
    out = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert "my_pkg" in out.stderr and out.returncode != 0, out.stderr
