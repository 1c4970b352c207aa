"""The bench CLI: help, user mistakes as one line + exit 1, run / resume / failures, scaffold."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bench.cli import main
from tests.conftest import make_tiny_log

ROOT = Path(__file__).resolve().parent.parent


def bench(*args: str, env: dict | None = None, cwd: Path | None = None):
    return subprocess.run([sys.executable, "-m", "bench", *args], capture_output=True,
                          text=True, timeout=600, cwd=cwd,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def test_help_lists_commands() -> None:
    out = bench("--help")
    assert out.returncode == 0
    for cmd in ("list", "run", "train", "new-method"):
        assert cmd in out.stdout


@pytest.mark.parametrize("args, message", [
    (["run", "--methods", "nope", "--suite", "x"], "unknown method 'nope'"),
    (["run", "--methods", "orb_lk", "--set", "orb_lk.n_featurs=3", "--suite", "TINY"],
     "no parameter 'n_featurs'"),
    (["run", "--methods", "orb_lk", "--set", "badformat", "--suite", "TINY"],
     "--set expects section.key=value"),
    (["run", "--methods", "orb_lk", "--config", "/nonexistent.yaml"], "config file not found"),
    (["run", "--methods", "orb_lk", "--suite", "/nonexistent/log"], "/nonexistent/log"),
    (["train", "orb_lk"], "has nothing to train"),
])
def test_user_mistakes_are_one_line(tmp_path: Path, capsys, args, message) -> None:
    log = make_tiny_log(tmp_path, n_frames=4)
    args = [str(log) if a == "TINY" else a for a in args]
    code = main(args)
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert err.startswith("bench: error:") and message in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err


def _results(run_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((run_dir / "results").glob("*.json"))]


def test_run_tiny_log_resume_and_failure(tmp_path: Path, capsys) -> None:
    log = make_tiny_log(tmp_path, n_frames=10)
    out = tmp_path / "run"
    argv = ["run", "--methods", "orb_lk", "--suite", str(log), "--out", str(out),
            "--no-progress", "--warmup", "2"]
    assert main(argv) == 0
    (res,) = _results(out)
    from methods.orb_lk import OrbLkEstimator

    assert res["status"] == "ok" and res["method"]["params"] == OrbLkEstimator.default_conf
    assert res["timing"]["n_timed"] == 9 and res["timing"]["hz"] > 0
    assert res["metrics"]["vel_rmse_mps"] < 0.1  # exact tiny log: constant velocity
    assert res["machine"]["threads"] >= 1 and res["machine"]["cpu"]
    assert (out / "results.csv").is_file() and (out / "series").is_dir()
    mtime = (out / "results" / f"{res['key']}.json").stat().st_mtime_ns
    # A re-run reuses the stored result ...
    assert main(argv) == 0
    assert "0 computed, 1 reused" in capsys.readouterr().err
    assert (out / "results" / f"{res['key']}.json").stat().st_mtime_ns == mtime
    # ... a changed parameter is a new result, the old one is kept.
    assert main([*argv, "--set", "orb_lk.n_features=300"]) == 0
    assert {r["method"]["params"]["n_features"] for r in _results(out)} == {
        OrbLkEstimator.default_conf["n_features"], 300}
    assert len(_results(out)) == 2
    # A method that raises is recorded as failed; the others still run; exit code 3.
    bad = tmp_path / "badplug"
    bad.mkdir()
    (bad / "raiser.py").write_text(
        "from bench.estimator import VelocityEstimator\n"
        "class Raiser(VelocityEstimator):\n"
        "    name = 'raiser'\n"
        "    def process(self, frame):\n"
        "        if frame.index == 3:\n"
        "            raise RuntimeError('boom')\n"
        "        from bench.estimator import Measurement\n"
        "        return Measurement.invalid(frame.t_ns)\n")
    sys.path.insert(0, str(bad))
    try:
        code = main(["run", "--methods", "raiser:Raiser,orb_lk", "--suite", str(log),
                     "--out", str(tmp_path / "run2"), "--no-progress", "--warmup", "0"])
    finally:
        sys.path.remove(str(bad))
    assert code == 3
    by_method = {r["method"]["name"]: r for r in _results(tmp_path / "run2")}
    assert by_method["orb_lk"]["status"] == "ok"
    assert by_method["raiser"]["status"] == "failed"
    assert "frame 3: RuntimeError: boom" in by_method["raiser"]["error"]


def test_interrupted_run_resumes(tmp_path: Path, capsys) -> None:
    logs = tmp_path / "logs"
    for i in range(3):
        make_tiny_log(logs, name=f"tiny{i}", n_frames=6, seed=i)
    out = tmp_path / "run"
    from bench.registry import resolve
    from bench.runner import RunOptions, run

    calls = []

    def interrupt(result):
        calls.append(result["log"]["name"])
        if len(calls) == 2:
            raise KeyboardInterrupt

    opts = RunOptions(out_dir=out, warmup_frames=0, progress=False)
    logs_list = sorted(p for p in logs.iterdir())
    with pytest.raises(KeyboardInterrupt):
        run(logs_list, resolve(["orb_lk"]), {}, opts, on_result=interrupt)
    assert len(_results(out)) == 2  # both finished results survived the interruption
    summary = run(logs_list, resolve(["orb_lk"]), {}, opts)
    assert (summary.computed, summary.reused) == (1, 2)


def test_realtime_mode(tmp_path: Path, capsys) -> None:
    log = make_tiny_log(tmp_path, n_frames=12)
    out = tmp_path / "rt"
    code = main(["run", "--methods", "orb_lk", "--suite", str(log), "--out", str(out),
                 "--realtime", "--rate", "30", "--no-progress", "--warmup", "1"])
    assert code == 0
    (res,) = _results(out)
    rt = res["realtime"]
    assert rt["rt_frames_offered"] == 12
    assert rt["rt_frames_processed"] + rt["rt_frames_dropped"] == 12
    assert rt["rt_latency_median_ms"] > 0
    assert "Latency median (ms)" in capsys.readouterr().out


def test_new_method_scaffold_works(tmp_path: Path) -> None:
    assert main(["new-method", "my_flow", "--dir", str(tmp_path)]) == 0
    root = tmp_path / "bench-my-flow"
    text = (root / "pyproject.toml").read_text()
    assert '[project.entry-points."bench.methods"]' in text
    assert 'my_flow = "bench_my_flow.estimator:MyFlowEstimator"' in text
    env = {"PYTHONPATH": f"{root}{os.pathsep}{ROOT}"}
    t = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        str(root / "tests")], capture_output=True, text=True, timeout=300,
                       cwd=root, env={**os.environ, **env})
    assert t.returncode == 0, t.stdout + t.stderr
    assert main(["new-method", "my_flow", "--dir", str(tmp_path)]) == 1


def test_readme_test_command_is_what_ci_runs() -> None:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, flags=re.S)
    install, test_cmd = blocks[0].strip(), blocks[1].strip()
    assert "bench run --methods all" in install and "torch==2.13.0" in install
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmd in ci.splitlines()


def test_ci_runs_the_slow_tier() -> None:
    """addopts deselects the slow tests; CI must select them in a command of its own."""
    assert "-m 'not slow'" in (ROOT / "pyproject.toml").read_text()
    ci = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines()
          if ln.strip() and not ln.lstrip().startswith("#")]
    assert any("-m pytest" in ln and "-m slow" in ln for ln in ci), ci
