"""``bench run --executor dask`` on a 2-worker LocalCluster: the serial run's results, resume,
the worker-side log checks, timing windows that never overlap on a host, a killed worker."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import threading
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")

from bench.cli import main  # noqa: E402
from bench.executor import (  # noqa: E402
    TIMING_RESOURCE,
    ExecutorOptions,
    PassTask,
    check_options,
    plan,
    run_dask,
    run_pass,
)
from bench.registry import resolve  # noqa: E402
from bench.results import ResultStore  # noqa: E402
from bench.runner import RunOptions  # noqa: E402
from bench.runner import run as run_serial  # noqa: E402
from tests.conftest import make_tiny_log  # noqa: E402

#: orb_lk, fpc, and a count-matched control whose source (orb_lk) runs in the same run
METHODS = ["orb_lk", "fpc", "sel_response"]
OVERRIDES = {"sel_response": {"match": "orb_lk"}}


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("logs")
    return [make_tiny_log(d, name=f"tiny{i}", n_frames=14, seed=i,
                          v_world_mps=(0.3, -0.1 * i)) for i in range(2)]


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  resources={TIMING_RESOURCE: 1}, dashboard_address=":0",
                                  silence_logs=50) as cluster, distributed.Client(cluster) as c:
        yield c


def _opts(out: Path, **kw) -> RunOptions:
    return RunOptions(out_dir=out, warmup_frames=2, progress=False,
                      machine={"host": "client"}, **kw)


def _accuracy(store: ResultStore) -> dict[str, tuple]:
    """key -> (status, metrics, features) of every stored result."""
    return {r["key"]: (r["status"], r["metrics"], r["features"]) for r in store.all()}


def test_dask_run_equals_serial_and_resumes(tmp_path: Path, logs: list[Path], client) -> None:
    methods, logs = resolve(METHODS), logs[:1]
    serial = run_serial(logs, methods, OVERRIDES, _opts(tmp_path / "serial", trials=2))
    seen: list[str] = []
    dask = run_dask(logs, methods, OVERRIDES, _opts(tmp_path / "dask", trials=2), client,
                    on_result=lambda r: seen.append(r["key"]))
    assert serial.failed == [] and dask.failed == []
    assert dask.computed == serial.computed == 3 * 2
    a, b = _accuracy(ResultStore(tmp_path / "serial")), _accuracy(ResultStore(tmp_path / "dask"))
    assert sorted(a) == sorted(b) == sorted(seen)  # same keys, each written once
    assert a == b  # every accuracy column, exactly
    table_a = ResultStore(tmp_path / "serial").table().set_index("key").sort_index()
    table_b = ResultStore(tmp_path / "dask").table().set_index("key").sort_index()
    cols = [c for c in table_a if c.endswith(("_m", "_mps", "_frac", "_mean"))
            and not c.startswith("time")]
    assert cols and table_a[cols].equals(table_b[cols])
    # the control got orb_lk's counts from the task it depended on
    ctrl = [r for r in ResultStore(tmp_path / "dask").all()
            if r["method"]["name"] == "sel_response"]
    assert all(r["method"]["identity"]["count_matched"] for r in ctrl)
    # resume: nothing recomputed; --force: everything, into the same files
    again = run_dask(logs, methods, OVERRIDES, _opts(tmp_path / "dask", trials=2), client)
    assert (again.computed, again.reused) == (0, 6)
    forced = run_dask(logs, methods, OVERRIDES, _opts(tmp_path / "dask", trials=2, force=True),
                      client)
    assert (forced.computed, forced.reused) == (6, 0)
    assert len(list((tmp_path / "dask" / "results").glob("*.json"))) == 6
    # a serial re-run reuses the dask results (same keys)
    assert run_serial(logs, methods, OVERRIDES, _opts(tmp_path / "dask", trials=2)).reused == 6


def test_timing_windows_never_overlap_on_a_host(tmp_path: Path, logs: list[Path],
                                                client) -> None:
    run_dask(logs, resolve(["orb_lk", "fpc"]), {}, _opts(tmp_path / "r", trials=2), client)
    res = ResultStore(tmp_path / "r").all()
    assert len(res) == 8  # 2 logs x 2 methods x 2 trials
    windows: dict[str, list[tuple[int, int]]] = {}
    for r in res:
        m = r["machine"]
        assert m["host"] and m["cpu"] and m["host"] != "client"  # the worker's machine
        w = m["timing_window"]
        assert w["start_unix_ns"] < w["end_unix_ns"]
        windows.setdefault(w["host"], []).append((w["start_unix_ns"], w["end_unix_ns"]))
    workers = {r["machine"]["timing_window"]["worker"] for r in res}
    assert len(workers) == 2  # both workers ran passes ...
    for spans in windows.values():  # ... but never two at once on one host
        spans.sort()
        assert all(b0 >= a1 for (_, a1), (b0, _) in zip(spans, spans[1:], strict=False))


def test_ctrl_c_keeps_finished_results_and_a_rerun_resumes(tmp_path: Path, logs: list[Path],
                                                           client) -> None:
    methods = resolve(["orb_lk", "fpc"])

    def interrupt(_r: dict) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_dask(logs[:1], methods, {}, _opts(tmp_path / "c", trials=2), client,
                 on_result=interrupt)
    kept = ResultStore(tmp_path / "c").all()
    assert len(kept) == 1 and kept[0]["status"] == "ok"
    assert (tmp_path / "c" / "results.csv").is_file()  # the table is rebuilt anyway
    again = run_dask(logs[:1], methods, {}, _opts(tmp_path / "c", trials=2), client)
    assert (again.computed, again.reused) == (3, 1)


def _task(logs: list[Path], tmp_path: Path, **change) -> PassTask:
    methods = resolve(["orb_lk"])
    p = plan(logs[:1], methods, {}, _opts(tmp_path / "p"), ResultStore(tmp_path / "p"))
    return dataclasses.replace(p.tasks[0], **change)


def test_worker_names_itself_and_the_path_it_cannot_see(tmp_path: Path, logs: list[Path],
                                                        client) -> None:
    task = _task(logs, tmp_path, log_path=str(tmp_path / "elsewhere" / "tiny0"))
    [(key, res, series)] = client.submit(run_pass, task, pure=False).result()
    assert key == task.key and res["status"] == "failed" and series is None
    addrs = list(client.scheduler_info()["workers"])
    assert "worker " in res["error"] and any(a in res["error"] for a in addrs)
    assert str(tmp_path / "elsewhere" / "tiny0") in res["error"]
    assert "not found" in res["error"] and "shared" in res["error"]


def test_worker_refuses_a_log_whose_content_hash_differs(tmp_path: Path, logs: list[Path],
                                                         client) -> None:
    task = _task(logs, tmp_path, fingerprint="0" * 16)
    [(_, res, _)] = client.submit(run_pass, task, pure=False).result()
    assert res["status"] == "failed" and "differs from the client's copy" in res["error"]


@pytest.mark.slow
def test_a_killed_worker_loses_nothing_and_writes_nothing_twice(tmp_path: Path,
                                                                logs: list[Path]) -> None:
    methods = resolve(["orb_lk", "fpc"])
    seen: list[str] = []
    killed = threading.Event()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  resources={TIMING_RESOURCE: 1}, dashboard_address=":0",
                                  silence_logs=50) as cluster, distributed.Client(cluster) as c:
        pids = c.run(os.getpid)

        def on_result(r: dict) -> None:
            seen.append(r["key"])
            if not killed.is_set():  # kill a worker that is running a pass right now
                busy = [a for a, keys in c.processing().items() if keys] or list(pids)
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed.set()

        s = run_dask(logs, methods, {}, _opts(tmp_path / "k", trials=3), c, on_result=on_result)
    assert killed.is_set()
    assert s.failed == [] and s.computed == 2 * 2 * 3
    assert len(seen) == len(set(seen)) == 12
    files = list((tmp_path / "k" / "results").glob("*.json"))
    assert sorted(p.stem for p in files) == sorted(seen)
    assert all(json.loads(p.read_text())["status"] == "ok" for p in files)


@pytest.mark.slow
def test_cli_dask_run_matches_serial_table(tmp_path: Path, logs: list[Path],
                                           capsys: pytest.CaptureFixture) -> None:
    common = ["run", "--suite", str(logs[0]), "--methods", "orb_lk", "--warmup", "2",
              "--no-progress", "--no-report"]
    assert main(common + ["--out", str(tmp_path / "s")]) == 0
    assert main(common + ["--out", str(tmp_path / "d"), "--executor", "dask",
                          "--workers", "2"]) == 0
    a, b = _accuracy(ResultStore(tmp_path / "s")), _accuracy(ResultStore(tmp_path / "d"))
    assert a == b and len(a) == 1
    capsys.readouterr()
    assert main(common + ["--out", str(tmp_path / "d"), "--executor", "dask"]) == 0
    assert "0 computed, 1 reused" in capsys.readouterr().err


def test_unreachable_scheduler_is_one_line_exit_1(tmp_path: Path, logs: list[Path],
                                                  capsys: pytest.CaptureFixture) -> None:
    code = main(["run", "--suite", str(logs[0]), "--methods", "orb_lk", "--no-progress",
                 "--out", str(tmp_path / "x"), "--executor", "dask",
                 "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1
    assert err[0].startswith("bench: error: scheduler tcp://127.0.0.1:9 unreachable")


@pytest.mark.parametrize("ex, msg", [
    (ExecutorOptions(kind="serial", workers=2), "need --executor dask"),
    (ExecutorOptions(kind="dask", workers=0), "--workers must be >= 1"),
    (ExecutorOptions(kind="dask", scheduler="tcp://h:1", workers=2), "running scheduler"),
])
def test_executor_options_are_checked(ex: ExecutorOptions, msg: str) -> None:
    from bench.errors import ParameterError

    with pytest.raises(ParameterError, match=msg):
        check_options(ex)


def test_plan_records_a_log_that_breaks_the_reader(tmp_path: Path, logs: list[Path],
                                                    monkeypatch) -> None:
    """Any exception opening a log is that log's failed result on Dask too (issue 28)."""
    from bench import logio

    def boom(self, path) -> None:
        raise ValueError("reader bug")

    monkeypatch.setattr(logio.FlightLog, "__init__", boom)
    p = plan(logs[:1], resolve(["fpc"]), {}, _opts(tmp_path / "p"), ResultStore(tmp_path / "p"))
    assert not p.tasks
    [(_, res, _)] = p.emitted
    assert res["status"] == "failed"
    assert "cannot be opened" in res["error"] and "ValueError: reader bug" in res["error"]
