"""The performance guard: synthetic pytest-benchmark JSON and one real short run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bench import perfguard as pg
from bench.cli import main, perf_cmd

REF_ID = pg.REFERENCE_ID


def _bench(name: str, median_s: float, *, ref_s: float | None = 4e-3, group: str = "g",
           iqr_s: float | None = None, **extra) -> dict:
    """One benchmark entry in pytest-benchmark 5's JSON layout."""
    iqr = median_s * 0.05 if iqr_s is None else iqr_s
    info = dict(extra)
    if ref_s is not None:
        info.update({pg.REF_MEDIAN_KEY: ref_s, pg.REF_IQR_KEY: ref_s * 0.05,
                     pg.REF_ID_KEY: REF_ID})
    stats = {"min": median_s * 0.9, "max": median_s * 1.3, "mean": median_s * 1.02,
             "stddev": iqr, "rounds": 25, "median": median_s, "iqr": iqr,
             "q1": median_s - iqr / 2, "q3": median_s + iqr / 2, "iqr_outliers": 0,
             "stddev_outliers": 1, "outliers": "1;0", "ld15iqr": median_s * 0.9,
             "hd15iqr": median_s * 1.2, "ops": 1 / median_s, "total": median_s * 25,
             "iterations": 1}
    return {"group": group, "name": name.split("::")[-1], "fullname": name, "params": None,
            "param": None, "extra_info": info, "options": {"disable_gc": False,
            "timer": "perf_counter", "min_rounds": 5, "max_time": 1.0, "min_time": 5e-06,
            "warmup": False}, "stats": stats}


def _write_run(path: Path, benches: list[dict]) -> Path:
    doc = {"machine_info": {"node": "testhost", "processor": "x86_64", "cpu": {"count": 2},
                            "ofbench": {"threads": 1}},
           "commit_info": {"id": "abc123", "dirty": False}, "benchmarks": benches,
           "datetime": "2026-01-01T00:00:00+00:00", "version": "5.3.1"}
    path.write_text(json.dumps(doc))
    return path


M = "benchmarks/test_bench_methods.py::test_method_frame"


@pytest.fixture
def baseline(tmp_path: Path) -> Path:
    run = _write_run(tmp_path / "base.json", [
        _bench(f"{M}[orb_lk]", 10e-3, threads=1), _bench(f"{M}[fpc]", 5e-3, threads=1),
        _bench(f"{M}[gone]", 7e-3, threads=1)])
    out = tmp_path / "baseline.json"
    assert main(["perf", "update-baseline", str(run), "--baseline", str(out)]) == 0
    return out


def test_slowed_method_is_flagged_unchanged_is_not(tmp_path, baseline, capsys) -> None:
    # The whole machine is 1.4x slower (reference op too); fpc is unchanged in code,
    # orb_lk is deliberately 2x slower on top. Absolute times would flag both.
    load = 1.4
    run = _write_run(tmp_path / "run.json", [
        _bench(f"{M}[orb_lk]", 2 * load * 10e-3, ref_s=load * 4e-3, threads=1),
        _bench(f"{M}[fpc]", load * 5e-3, ref_s=load * 4e-3, threads=1),
        _bench(f"{M}[new]", 1e-3, ref_s=load * 4e-3, threads=1)])
    rows = {r.key: r for r in pg.compare(pg.combine([pg.load_run(run)]),
                                         pg.load_baseline(baseline), threshold=1.5)}
    assert rows["test_bench_methods.py::test_method_frame[orb_lk]"].status == "REGRESSION"
    assert rows["test_bench_methods.py::test_method_frame[orb_lk]"].change == pytest.approx(2.0)
    assert rows["test_bench_methods.py::test_method_frame[fpc]"].status == "ok"
    assert rows["test_bench_methods.py::test_method_frame[fpc]"].change == pytest.approx(1.0)
    assert rows["test_bench_methods.py::test_method_frame[new]"].status == "new"
    assert rows["test_bench_methods.py::test_method_frame[gone]"].status == "missing"

    code = main(["perf", "compare", str(run), "--baseline", str(baseline)])
    out, err = capsys.readouterr()
    assert code == perf_cmd.EXIT_REGRESSION
    assert "REGRESSION" in out and "x2.00" in out and "orb_lk" in err and "fpc" not in err
    assert "baseline: 1 run(s)" in out and "commit abc123" in out


def test_missing_and_new_alone_do_not_fail(tmp_path, baseline, capsys) -> None:
    run = _write_run(tmp_path / "run.json", [_bench(f"{M}[fpc]", 5.5e-3, threads=1),
                                             _bench(f"{M}[brand_new]", 1e-3, threads=1)])
    assert main(["perf", "compare", str(run), "--baseline", str(baseline)]) == 0
    out = capsys.readouterr().out
    assert "missing" in out and "new" in out and "REGRESSION" not in out


def test_threshold_is_a_parameter_and_faster_is_reported(tmp_path, baseline, capsys) -> None:
    run = _write_run(tmp_path / "run.json", [_bench(f"{M}[orb_lk]", 13e-3, threads=1),
                                             _bench(f"{M}[fpc]", 2e-3, threads=1)])
    assert main(["perf", "compare", str(run), "--baseline", str(baseline)]) == 0
    assert main(["perf", "compare", str(run), "--baseline", str(baseline),
                 "--threshold", "1.2"]) == perf_cmd.EXIT_REGRESSION
    rows = {r.key.split("[")[-1]: r.status for r in pg.compare(
        pg.combine([pg.load_run(run)]), pg.load_baseline(baseline), threshold=1.2)}
    assert rows["orb_lk]"] == "REGRESSION" and rows["fpc]"] == "faster"
    capsys.readouterr()


def test_a_benchmark_may_declare_a_looser_limit(tmp_path) -> None:
    base = pg.make_baseline([pg.load_run(_write_run(tmp_path / "b.json", [
        _bench("t.py::test_noisy", 10e-3), _bench("t.py::test_plain", 10e-3)]))])
    run = pg.combine([pg.load_run(_write_run(tmp_path / "r.json", [
        _bench("t.py::test_noisy", 17e-3, **{pg.THRESHOLD_KEY: 2.0}),
        _bench("t.py::test_plain", 17e-3)]))])
    rows = {r.key: r for r in pg.compare(run, base, threshold=1.5)}
    assert rows["t.py::test_noisy"].status == "ok" and "x2.00" in rows["t.py::test_noisy"].note
    assert rows["t.py::test_plain"].status == "REGRESSION"


def test_thread_mismatch_is_not_compared(tmp_path, baseline) -> None:
    run = _write_run(tmp_path / "run.json", [_bench(f"{M}[orb_lk]", 50e-3, threads=2)])
    (row,) = [r for r in pg.compare(pg.combine([pg.load_run(run)]),
                                    pg.load_baseline(baseline)) if "orb_lk" in r.key]
    assert row.status == "not compared" and "threads 2" in row.note


def test_timer_mismatch_is_not_compared(tmp_path, baseline) -> None:
    b = _bench(f"{M}[orb_lk]", 10e-3, threads=1)
    b["options"]["timer"] = "time.process_time"
    (row,) = [r for r in pg.compare(pg.combine([pg.load_run(_write_run(tmp_path / "t.json", [b]))]),
                                    pg.load_baseline(baseline)) if "orb_lk" in r.key]
    assert row.status == "not compared" and "timer time.process_time" in row.note


def test_reference_benchmark_fallback_and_merge(tmp_path) -> None:
    # No interleaved timing: the run's reference benchmark divides instead.
    ref = _bench("b/test_m.py::test_reference_op", 4e-3, ref_s=None, **{pg.IS_REF_KEY: True})
    runs = [pg.load_run(_write_run(tmp_path / f"r{i}.json", [
        ref | {"stats": {**ref["stats"], "median": r}},
        _bench("b/test_m.py::test_x", m, ref_s=None)]))
        for i, (r, m) in enumerate([(4e-3, 8e-3), (5e-3, 15e-3), (4e-3, 10e-3)])]
    st = runs[1].stats["test_m.py::test_x"]
    assert st.ref_source == "reference benchmark" and st.norm == pytest.approx(3.0)
    merged = pg.combine(runs)["test_m.py::test_x"]
    assert merged.norm == pytest.approx(2.5)  # median of 2.0, 3.0, 2.5
    assert merged.norms == pytest.approx((2.0, 3.0, 2.5))


@pytest.mark.parametrize("content, message", [
    ("not json", "cannot read benchmark JSON"),
    ('{"x": 1}', "not a pytest-benchmark JSON"),
    ('{"benchmarks": [{"name": "t"}]}', "lacks name or stats"),
])
def test_bad_run_files_give_one_line_errors(tmp_path, capsys, content, message) -> None:
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(pg.PerfError, match=message):
        pg.load_run(p)
    assert main(["perf", "show", str(p)]) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_not_comparable_inputs_are_errors(tmp_path, baseline) -> None:
    no_ref = _write_run(tmp_path / "n.json", [_bench("t.py::test_a", 1e-3, ref_s=None)])
    with pytest.raises(pg.PerfError, match="no interleaved reference"):
        pg.load_run(no_ref)
    other = _bench("t.py::test_a", 1e-3)
    other["extra_info"][pg.REF_ID_KEY] = "another-op/v9"
    run = pg.combine([pg.load_run(_write_run(tmp_path / "o.json", [other]))])
    with pytest.raises(pg.PerfError, match="differs from the baseline"):
        pg.compare(run, pg.load_baseline(baseline))
    with pytest.raises(pg.PerfError, match="threshold must be > 1"):
        pg.compare(run, pg.load_baseline(baseline) | {"reference_id": None}, threshold=0.9)
    (tmp_path / "fake.json").write_text('{"format": "x"}')
    with pytest.raises(pg.PerfError, match="not an ofbench baseline"):
        pg.load_baseline(tmp_path / "fake.json")
    with pytest.raises(pg.PerfError, match="baseline not found"):
        pg.load_baseline(tmp_path / "absent.json")


def test_baseline_records_ratios_and_machine(tmp_path, baseline) -> None:
    doc = pg.load_baseline(baseline)
    entry = doc["benchmarks"]["test_bench_methods.py::test_method_frame[orb_lk]"]
    assert entry["norm"] == pytest.approx(2.5) and entry["norm_runs"] == pytest.approx([2.5])
    assert doc["reference_id"] == REF_ID
    assert doc["runs"][0]["machine_info"]["node"] == "testhost"


def test_cli_defaults_match_the_module() -> None:
    assert perf_cmd.DEFAULT_BASELINE == pg.DEFAULT_BASELINE
    assert perf_cmd.DEFAULT_THRESHOLD == pg.DEFAULT_THRESHOLD


_REAL_BENCH = textwrap.dedent("""
    import os

    import cv2
    import numpy as np

    from bench.perfguard import benchmark_with_reference

    cv2.setNumThreads(1)  # (not bench.machine.pin_threads: importing torch costs seconds)
    FACTOR = int(os.environ["SLOW_FACTOR"])
    DATA = np.random.default_rng(0).random(60_000)


    def work():
        return np.sort(DATA)


    def slowed_copy():  # identical to work() when FACTOR == 1
        for _ in range(FACTOR):
            out = np.sort(DATA)
        return out


    def test_unchanged(benchmark):
        benchmark.extra_info["threads"] = 1
        benchmark_with_reference(benchmark, work, rounds=11, warmup_rounds=2)


    def test_slowed(benchmark):
        benchmark.extra_info["threads"] = 1
        benchmark_with_reference(benchmark, slowed_copy, rounds=11, warmup_rounds=2)
""")


# CPU time: immune to preemption on a shared machine (docs/benchmarks.md), as in CI.
TIMER = ["--benchmark-timer", "time.process_time"]


def _real_run(tmp_path: Path, factor: int) -> Path:
    out = tmp_path / f"real_x{factor}.json"
    env = {**os.environ, "SLOW_FACTOR": str(factor), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", str(tmp_path / "test_trivial_bench.py"), "-q",
         "-p", "no:cacheprovider", "--benchmark-enable", "--benchmark-json", str(out),
         *TIMER],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out


def test_real_benchmark_run_flags_the_slowed_copy(tmp_path, capsys) -> None:
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # keep the project's addopts out
    (tmp_path / "test_trivial_bench.py").write_text(_REAL_BENCH)
    base_json = _real_run(tmp_path, 1)
    base = tmp_path / "baseline.json"
    assert main(["perf", "update-baseline", str(base_json), "--baseline", str(base)]) == 0
    run_json = _real_run(tmp_path, 3)
    run = pg.load_run(run_json)
    assert {s.ref_source for s in run.stats.values()} == {"interleaved"}
    rows = {r.key: r for r in pg.compare(pg.combine([run]), pg.load_baseline(base))}
    slowed = rows["test_trivial_bench.py::test_slowed"]
    unchanged = rows["test_trivial_bench.py::test_unchanged"]
    assert slowed.status == "REGRESSION", (slowed, unchanged)
    assert unchanged.status == "ok", (slowed, unchanged)
    assert main(["perf", "compare", str(run_json), "--baseline", str(base)]) == \
        perf_cmd.EXIT_REGRESSION
    capsys.readouterr()


def _with_cpu(path: Path, cpu: str) -> Path:
    doc = json.loads(path.read_text())
    doc["machine_info"]["ofbench"]["cpu"] = cpu
    path.write_text(json.dumps(doc))
    return path


def test_baseline_of_the_runs_cpu_is_chosen_and_other_cpus_are_not_compared(
        tmp_path, capsys) -> None:
    """Norms do not carry across CPU models: a run is compared with the baseline of its
    own CPU (a sibling baseline-*.json), and with none of them if none matches."""
    benches = [_bench(f"{M}[orb_lk]", 10e-3, threads=1)]
    xeon = _with_cpu(_write_run(tmp_path / "x.json", benches), "Xeon")
    epyc = _with_cpu(_write_run(tmp_path / "e.json", [_bench(f"{M}[orb_lk]", 20e-3,
                                                             threads=1)]), "EPYC")
    base = tmp_path / "baseline.json"
    assert main(["perf", "update-baseline", str(xeon), "--baseline", str(base)]) == 0
    # an EPYC run 2x slower relative to the reference op: no EPYC baseline yet
    capsys.readouterr()
    assert main(["perf", "compare", str(epyc), "--baseline", str(base)]) == 0
    out = capsys.readouterr()
    assert "not compared" in out.out and "no baseline for EPYC" in out.err
    assert main(["perf", "update-baseline", str(epyc), "--baseline",
                 str(tmp_path / "baseline-epyc.json")]) == 0
    assert pg.select_baseline(base, [pg.load_run(epyc)]).name == "baseline-epyc.json"
    assert pg.select_baseline(base, [pg.load_run(xeon)]) == base
    slow = _with_cpu(_write_run(tmp_path / "s.json", [_bench(f"{M}[orb_lk]", 40e-3,
                                                             threads=1)]), "EPYC")
    assert main(["perf", "compare", str(slow), "--baseline", str(base)]) == perf_cmd.EXIT_REGRESSION


def _with_class(path: Path, cpu: str, cls: str) -> Path:
    doc = json.loads(path.read_text())
    doc["machine_info"]["ofbench"].update({"cpu": cpu, "cpu_class": cls})
    path.write_text(json.dumps(doc))
    return path


def test_baseline_is_chosen_by_cpu_class_and_a_class_without_one_falls_back(
        tmp_path, capsys) -> None:
    """A baseline named baseline-<class>.json serves every CPU model of its class; a class
    with none falls back to the given file, compares nothing, says so, and passes."""
    base = tmp_path / "baseline.json"
    xeon = _with_class(_write_run(tmp_path / "x.json", [_bench(f"{M}[orb_lk]", 10e-3,
                                                               threads=1)]), "Xeon", "")
    assert main(["perf", "update-baseline", str(xeon), "--baseline", str(base)]) == 0
    zen4 = _with_cpu(_write_run(tmp_path / "z4.json", [_bench(f"{M}[orb_lk]", 20e-3,
                                                              threads=1)]), "EPYC 9654")
    amd = tmp_path / "baseline-amd_avx512_bf16.json"  # recorded on another model, no class
    assert main(["perf", "update-baseline", str(zen4), "--baseline", str(amd)]) == 0
    capsys.readouterr()
    zen5 = _with_class(_write_run(tmp_path / "z5.json", [_bench(f"{M}[orb_lk]", 20e-3,
                                                                threads=1)]),
                       "EPYC 9B45", "amd_avx512_bf16")
    path, how, cls = pg.choose_baseline(base, [pg.load_run(zen5)])
    assert path == amd and "CPU class amd_avx512_bf16" in how and cls == "amd_avx512_bf16"
    assert main(["perf", "compare", str(zen5), "--baseline", str(base)]) == 0
    out = capsys.readouterr().out
    assert "chosen by CPU class amd_avx512_bf16" in out and " ok" in out
    slow = _with_class(_write_run(tmp_path / "s.json", [_bench(f"{M}[orb_lk]", 40e-3,
                                                               threads=1)]),
                       "EPYC 9B45", "amd_avx512_bf16")
    assert main(["perf", "compare", str(slow), "--baseline", str(base)]) == \
        perf_cmd.EXIT_REGRESSION  # compared across models of one class
    capsys.readouterr()
    amx = _with_class(_write_run(tmp_path / "a.json", [_bench(f"{M}[orb_lk]", 40e-3,
                                                              threads=1)]),
                      "Xeon Platinum 8480", "intel_amx")
    assert main(["perf", "compare", str(amx), "--baseline", str(base)]) == 0
    got = capsys.readouterr()
    assert "fallback: no baseline for CPU class intel_amx" in got.out
    assert "not compared" in got.out and "baseline-intel_amx.json" in got.err
