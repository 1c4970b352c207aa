"""Stored front-end measurements: a change of back-end settings re-fuses them (the
front-end does not run again) and gives exactly the result a fresh run gives."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.cli import main
from bench.measurements_io import MeasurementsError
from bench.registry import resolve
from bench.results import ResultStore
from bench.runner import RunOptions, job_keys
from bench.runner import run as run_suite
from tests.conftest import make_tiny_log

# sel_mineig keeps sel_random's per-frame count (a count-matched control and its source),
# without the CNN.
COMMON = ["--no-progress", "--warmup", "0", "--no-report", "--set", "sel_random.match=",
          "--set", "sel_random.n_keep=30", "--set", "sel_mineig.match=sel_random"]


def _ok(run: Path, skip: set[str] = frozenset()) -> dict[tuple[str, int], dict]:
    out = {}
    for p in sorted((run / "results").glob("*.json")):
        r = json.loads(p.read_text())
        if r["key"] in skip:
            continue
        assert r["status"] == "ok", r.get("error")
        out[(r["method"]["name"], r["trial"])] = r
    return out


def test_new_fusion_settings_refuse_stored_measurements(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch,
                                                        capsys) -> None:
    log = make_tiny_log(tmp_path, n_frames=8)
    run, fresh = tmp_path / "run", tmp_path / "fresh"
    methods = ["--methods", "orb_lk,sel_random,sel_mineig", "--suite", str(log)]
    assert main(["run", *methods, "--out", str(run), *COMMON]) == 0
    first = _ok(run)
    assert len(list((run / "measurements").glob("*.npz"))) == 3

    # From here on the front-end must not run: a process() call would fail the job.
    from bench import runner

    def no_pass(*a, **k):
        raise AssertionError("the front-end ran again")

    monkeypatch.setattr(runner, "_log_pass", no_pass)
    setting = ["--set", "fusion.cam_floor_px=0.9"]
    capsys.readouterr()
    assert main(["run", *methods, "--out", str(run), *COMMON, *setting]) == 0
    assert "3 re-fused from stored measurements" in capsys.readouterr().err
    refused = _ok(run, skip={x["key"] for x in first.values()})
    assert len(refused) == 3
    monkeypatch.undo()

    # A fresh run with the same settings in another directory: the same numbers.
    assert main(["run", *methods, "--out", str(fresh), *COMMON, *setting]) == 0
    for k, r in _ok(fresh).items():
        assert refused[k]["key"] == r["key"]
        assert refused[k]["metrics"] == r["metrics"]
        assert refused[k]["fusion_stats"] == {**r["fusion_stats"], "loop_cpu_s":
                                              refused[k]["fusion_stats"]["loop_cpu_s"],
                                              "geometry_time_s":
                                              refused[k]["fusion_stats"]["geometry_time_s"]}
        assert refused[k]["features"] == r["features"]
        # the re-fused result keeps the front-end pass's identity and timing
        assert refused[k]["timing"]["time_mean_ms"] == first[k]["timing"]["time_mean_ms"]
        assert refused[k]["method"]["identity"] == first[k]["method"]["identity"]
    # the settings changed the fused numbers (the test is not vacuous)
    assert any(refused[k]["metrics"]["vel_rmse_mps"] != first[k]["metrics"]["vel_rmse_mps"]
               for k in refused)


def test_measurement_key_ignores_fusion_and_result_key_does_not(tmp_path: Path) -> None:
    info = resolve(["orb_lk"])[0]
    a = job_keys("fp", 8, info, {"x": 1}, 0, {"cam_floor_px": 0.3}, "none")
    b = job_keys("fp", 8, info, {"x": 1}, 0, {"cam_floor_px": 0.4}, "none")
    c = job_keys("fp", 8, info, {"x": 2}, 0, {"cam_floor_px": 0.3}, "none")
    assert a[0] == b[0] and a[1] != b[1]
    assert c[0] != a[0]
    assert job_keys("fp", 8, info, {"x": 1}, 0, {"cam_floor_px": 0.3}, "se3")[0] == a[0]


def test_force_and_keep_measurements_off(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=5)
    info = resolve(["orb_lk"])
    opts = RunOptions(out_dir=tmp_path / "run", warmup_frames=0, progress=False,
                      keep_measurements=False)
    s = run_suite([log], info, {}, opts)
    assert s.computed == 1 and not (tmp_path / "run" / "measurements").exists()
    opts = RunOptions(out_dir=tmp_path / "run", warmup_frames=0, progress=False)
    run_suite([log], info, {}, opts)  # reused: nothing stored either
    s = run_suite([log], info, {"fusion": {"cam_floor_px": 0.9}}, opts)
    assert s.computed == 1 and s.refused == 0  # nothing stored to re-fuse
    s = run_suite([log], info, {"fusion": {"cam_floor_px": 0.5}}, opts)
    assert s.refused == 1
    forced = RunOptions(out_dir=tmp_path / "run", warmup_frames=0, progress=False, force=True)
    s = run_suite([log], info, {"fusion": {"cam_floor_px": 0.7}}, forced)
    assert s.computed == 1 and s.refused == 0


def test_unreadable_measurements_are_computed_again(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=5)
    info = resolve(["orb_lk"])
    opts = RunOptions(out_dir=tmp_path / "run", warmup_frames=0, progress=False)
    run_suite([log], info, {}, opts)
    (npz,) = (tmp_path / "run" / "measurements").glob("*.npz")
    npz.write_bytes(npz.read_bytes()[:100])  # truncated
    with pytest.raises(MeasurementsError, match=f"{npz.name}: unreadable measurements file"):
        ResultStore(tmp_path / "run").get_measurements(npz.stem)
    s = run_suite([log], info, {"fusion": {"cam_floor_px": 0.9}}, opts)
    assert s.computed == 1 and s.refused == 0


def test_bench_refuse_fuses_another_runs_measurements(tmp_path: Path, capsys) -> None:
    """`bench refuse SRC --out DST --set fusion...`: every result of SRC fused again from
    its stored measurements, equal to a fresh run with those settings; count sources
    point into DST; a missing measurement file is a recorded failure, not a crash."""
    log = make_tiny_log(tmp_path, n_frames=8)
    src, dst, fresh = tmp_path / "src", tmp_path / "dst", tmp_path / "fresh"
    methods = ["--methods", "orb_lk,sel_random,sel_mineig", "--suite", str(log)]
    assert main(["run", *methods, "--out", str(src), *COMMON]) == 0
    setting = ["--set", "fusion.cam_floor_px=0.9"]
    assert main(["refuse", str(src), "--out", str(dst), *setting]) == 0
    assert "3 re-fused" in capsys.readouterr().err
    assert main(["run", *methods, "--out", str(fresh), *COMMON, *setting]) == 0
    got, want = _ok(dst), _ok(fresh)
    assert set(got) == set(want)
    for k in want:
        assert got[k]["key"] == want[k]["key"]  # the same key as `bench run` computes
        assert got[k]["metrics"] == want[k]["metrics"]
        assert got[k]["refused_from"]["run"] == str(src)
    cs = got[("sel_mineig", 0)]["method"]["count_source"]
    assert cs == {"method": "sel_random", "key": got[("sel_random", 0)]["key"]}
    assert main(["refuse", str(src), "--out", str(dst), *setting]) == 0  # all reused
    assert "0 re-fused, 3 reused" in capsys.readouterr().err
    for p in (src / "measurements").glob("*.npz"):
        p.unlink()
    code = main(["refuse", str(src), "--out", str(tmp_path / "dst2"), *setting])
    assert code == 3 and "no stored measurements" in capsys.readouterr().err
    assert main(["refuse", str(src), "--out", str(dst), "--set", "orb_lk.n_features=9"]) == 1


def test_block_header_names_the_fusing_commit(tmp_path: Path) -> None:
    """A generated block names the back-end's commit where it differs from the
    front-end's (results re-fused at another commit)."""
    from bench.report.data import load_run
    from bench.report.snippet import summary_markdown

    log = make_tiny_log(tmp_path, n_frames=5)
    run = tmp_path / "run"
    opts = RunOptions(out_dir=run, warmup_frames=0, progress=False,
                      machine={"git_commit": "aaaa"})
    run_suite([log], resolve(["orb_lk"]), {}, opts)
    assert "fused at" not in summary_markdown(load_run(run), "RUN")
    (p,) = (run / "results").glob("*.json")
    r = json.loads(p.read_text())
    r["fused_by"]["git_commit"] = "bbbb"
    p.write_text(json.dumps(r))
    head = summary_markdown(load_run(run), "RUN").splitlines()[0]
    assert "commit aaaa; fused at commit bbbb;" in head
    # a method measured and fused at the fusing commit joins the run: the header still
    # says that the others were fused there
    run_suite([log], resolve(["fpc"]), {}, RunOptions(
        out_dir=run, warmup_frames=0, progress=False, machine={"git_commit": "bbbb"}))
    head = summary_markdown(load_run(run), "RUN").splitlines()[0]
    assert "commit aaaa, bbbb; fused at commit bbbb;" in head


def test_height_from_groundtruth_is_flagged_in_the_result(tmp_path: Path) -> None:
    """fusion.height_source=mocap scales the flow by ground truth: the result is ok but
    flagged (and the run's summary lists it), never passed off as deployable."""
    log = make_tiny_log(tmp_path, n_frames=5)
    opts = RunOptions(out_dir=tmp_path / "run", warmup_frames=0, progress=False)
    s = run_suite([log], resolve(["orb_lk"]), {"fusion": {"height_source": "mocap"}}, opts)
    (r,) = ResultStore(tmp_path / "run").all()
    assert r["status"] == "ok" and any(f.startswith("height_mocap") for f in r["flags"])
    assert s.flagged and "height_mocap" in s.flagged[0]
    s = run_suite([log], resolve(["orb_lk"]), {}, opts)
    assert not s.flagged


def test_no_measurements_flag_stores_none(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=4)
    run = tmp_path / "run"
    assert main(["run", "--methods", "orb_lk", "--suite", str(log), "--out", str(run),
                 "--no-measurements", *COMMON]) == 0
    assert not (run / "measurements").exists() and list((run / "results").glob("*.json"))
