"""The shared tracker, the selectors, the controls, and parameter parity in a run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from skimage import data

from bench.cli import main
from bench.errors import BenchError, ParameterError
from bench.selection import grid_order, make_selector, oracle_post_selector
from bench.tracking import (
    LK_KEYS,
    SELECTION_DEFAULTS,
    TRACKER_DEFAULTS,
    Candidates,
    CandidateTracker,
    StageClock,
)
from methods.controls import GridSelect, MinEigSelect, OracleSelect, RandomSelect, ResponseSelect
from tests.conftest import make_tiny_log
from tests.test_orb_lk import calib_for, crop, frame, run_pair, shifted


def _cand(n: int, seed: int = 0) -> Candidates:
    rng = np.random.default_rng(seed)
    return Candidates(rng.uniform(0, 300, (n, 2)).astype(np.float32),
                      rng.uniform(0, 1, n).astype(np.float32))


def test_response_and_random_selectors_keep_n_keep() -> None:
    img = crop(data.gravel())
    c = _cand(500)
    keep, _ = make_selector("response", 40)(img, c, StageClock())
    assert len(keep) == 40
    assert c.response[keep].min() >= np.sort(c.response)[-40]
    r1, _ = make_selector("random", 40, seed=3)(img, c, StageClock())
    r2, _ = make_selector("random", 40, seed=3)(img, c, StageClock())
    r3, _ = make_selector("random", 40, seed=4)(img, c, StageClock())
    assert len(set(r1)) == 40 and np.array_equal(r1, r2) and not np.array_equal(r1, r3)
    few = _cand(10)
    assert len(make_selector("grid", 40)(img, few, StageClock())[0]) == 10
    with pytest.raises(ParameterError, match="selector"):
        make_selector("best", 40)


def test_min_eig_selector_prefers_textured_candidates() -> None:
    img = crop(data.gravel()).copy()
    img[:, :150] = 128  # the left part is flat: no gradient, minimum eigenvalue 0
    c = _cand(400, seed=1)
    keep, _ = make_selector("min_eig", 50)(img, c, StageClock())
    assert np.all(c.points_px[keep, 0] > 148)


def test_grid_order_spreads_before_it_repeats_a_cell() -> None:
    pts = np.array([[5, 5], [6, 6], [7, 7], [55, 5], [5, 55]], np.float32)
    resp = np.array([0.9, 0.8, 0.7, 0.1, 0.2], np.float32)
    order = grid_order(pts, resp, 40)
    # the first three picks come from three different cells, strongest cell first
    assert list(order[:3]) == [0, 4, 3] and list(order[3:]) == [1, 2]


def test_oracle_keeps_the_features_nearest_the_exact_flow() -> None:
    p0 = np.zeros((6, 2), np.float32)
    p1 = np.array([[1, 0], [0, 0], [5, 0], [1.1, 0], [0.9, 0], [3, 0]], np.float32)
    ok = np.array([True, True, True, True, False, True])
    post = oracle_post_selector(lambda i, j, p: p + [1.0, 0.0], 2)
    kept = post(0, 1, p0, p1, ok)
    assert list(np.flatnonzero(kept)) == [0, 3]  # index 4 is nearer but failed LK
    with pytest.raises(BenchError, match="exact flow"):
        oracle_post_selector(None, 2)(0, 1, p0, p1, ok)


def test_tracker_reports_stages_and_counts() -> None:
    img = data.gravel()
    tr = CandidateTracker(TRACKER_DEFAULTS, select=make_selector("response", 60),
                          with_response=True)
    first = tr.step(0, 0, crop(img))
    m = tr.step(1, 1, shifted(img, 1.0, 0.5))
    assert not first.valid and m.valid
    assert m.n_selected == 60 and m.n_detected > 60 and m.n_tracked <= 60
    assert {"stage_track_ms", "stage_detect_ms", "stage_select_ms"} <= set(m.diagnostics)
    np.testing.assert_allclose(m.disp_px, [1.0, 0.5], atol=0.06)


@pytest.mark.parametrize("cls", [RandomSelect, ResponseSelect, MinEigSelect, GridSelect])
def test_controls_track_a_shift_with_n_keep_features(cls) -> None:
    img = data.grass()
    m = run_pair(cls({"n_keep": 80}), crop(img), shifted(img, -1.3, 0.7))
    assert m.valid and m.n_selected == 80 and m.n_detected > 80
    np.testing.assert_allclose(m.disp_px, [-1.3, 0.7], atol=0.08)


def test_oracle_fails_clearly_without_exact_flow() -> None:
    img = data.grass()
    est = OracleSelect()
    est.set_exact_flow(None)
    with pytest.raises(BenchError, match="exact flow"):
        run_pair(est, crop(img), shifted(img, 1.0, 0.0))


def test_oracle_with_exact_flow_keeps_n_keep() -> None:
    img = data.grass()

    class Shift:  # exact flow of a pure image shift
        def map(self, i, j, p):
            return p + np.array([1.0, 0.25]) * (j - i)

    est = OracleSelect({"n_keep": 30})
    est.set_exact_flow(Shift())
    est.reset(calib_for(crop(img)))
    est.process(frame(0, crop(img)))
    m = est.process(frame(1, shifted(img, 1.0, 0.25)))
    assert m.valid and m.n_tracked == 30
    np.testing.assert_allclose(m.disp_px, [1.0, 0.25], atol=0.02)


def _results(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "results").glob("*.json"))]


def test_default_run_parameters_differ_only_in_the_selector(tmp_path: Path) -> None:
    """Parity: the stored effective parameters of a default run of every tracking method
    share orb_lk's detector and tracker; superpoint keeps as many points as ORB proposes,
    and the controls keep ours' selection budget."""
    log = make_tiny_log(tmp_path, n_frames=4)
    methods = "orb_lk,ours,superpoint,sel_random,sel_response,sel_mineig,sel_grid"
    assert main(["run", "--methods", methods, "--suite", str(log), "--out",
                 str(tmp_path / "run"), "--no-progress", "--warmup", "0", "--no-report"]) == 0
    params = {r["method"]["name"]: r["method"]["params"] for r in _results(tmp_path / "run")}
    assert set(params) == set(methods.split(","))
    base = params["orb_lk"]
    assert base == dict(TRACKER_DEFAULTS)
    selector_keys = {"tau0", "n_target", "alpha", "tau_min", "tau_max", "weights",
                     "weights_per_trial", "backend",
                     "threads", "keep_candidates", "n_keep", "seed", "block_size", "cell_px",
                     "match"}
    for name in ("ours", "sel_random", "sel_response", "sel_mineig", "sel_grid"):
        p = params[name]
        assert {k: v for k, v in p.items() if k not in selector_keys} == base, name
    sp = params["superpoint"]
    assert {k: sp[k] for k in (*LK_KEYS, "min_tracked")} == \
           {k: base[k] for k in (*LK_KEYS, "min_tracked")}
    assert sp["top_k"] == base["n_features"]
    budget = {params["ours"]["n_target"]} | {params[n]["n_keep"] for n in params
                                             if n.startswith("sel_")}
    assert budget == {SELECTION_DEFAULTS["n_keep"]}


def _series_by_method(run: Path) -> dict[str, dict]:
    out = {}
    for r in _results(run):
        if r["status"] == "ok":
            key = next(p.stem for p in (run / "results").glob("*.json")
                       if json.loads(p.read_text()) == r)
            with np.load(run / "series" / f"{key}.npz") as z:
                out[(r["method"]["name"], r["trial"])] = {k: z[k] for k in z.files}
    return out


def test_controls_keep_ours_count_frame_by_frame(tmp_path: Path) -> None:
    """Count matching: with the default match=ours, every control keeps in every frame
    exactly as many candidates as ours kept there, whether ours runs in the same
    invocation or was stored by an earlier one; match="" is the fixed budget."""
    log = make_tiny_log(tmp_path, n_frames=8)
    run = tmp_path / "run"
    common = ["--suite", str(log), "--out", str(run), "--no-progress", "--warmup", "0",
              "--no-report", "--set", "ours.n_target=40", "--set", "ours.tau0=0.6"]
    assert main(["run", "--methods", "sel_random", *common]) == 3  # ours not there yet
    failed = _results(run)
    assert len(failed) == 1 and "run ours first" in failed[0]["error"]
    assert main(["run", "--methods", "ours,sel_random,sel_mineig", *common]) == 0
    assert main(["run", "--methods", "sel_random", "--trials", "2", *common]) == 0
    assert main(["run", "--methods", "sel_response", *common,
                 "--set", "sel_response.match=", "--set", "sel_response.n_keep=17"]) == 0
    ser = _series_by_method(run)
    ours = ser[("ours", 0)]["n_selected"]
    assert len(set(ours[1:].tolist())) > 1  # the threshold moves: counts vary per frame
    for name, trial in (("sel_random", 0), ("sel_random", 1), ("sel_mineig", 0)):
        np.testing.assert_array_equal(ser[(name, trial)]["n_selected"], ours, err_msg=name)
    fixed = ser[("sel_response", 0)]["n_selected"][1:]
    assert set(fixed.tolist()) == {17}
    matched = [r for r in _results(run) if r["status"] == "ok" and r["method"]["name"]
               in ("sel_random", "sel_mineig")]
    assert all(r["method"]["count_source"]["method"] == "ours" for r in matched)


def test_report_has_a_selection_table_with_a_verdict(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=6)
    run = tmp_path / "run"
    code = main(["run", "--methods", "orb_lk,ours,sel_random,sel_response,sel_oracle",
                 "--suite", str(log), "--out", str(run), "--no-progress", "--warmup", "0",
                 "--no-report", "--trials", "2", "--set", "sel_random.n_keep=20",
                 "--set", "sel_response.n_keep=20", "--set", "ours.n_target=20"])
    assert code == 3  # the oracle fails: the tiny log has no exact flow
    res = _results(run)
    rnd = [r for r in res if r["method"]["name"] == "sel_random"]
    assert len(rnd) == 2 and all(r["status"] == "ok" for r in rnd)
    oracle = [r for r in res if r["method"]["name"] == "sel_oracle"]
    assert oracle and all("exact flow" in r["error"] for r in oracle)
    ok = [r for r in res if r["status"] == "ok"]
    assert all("stages_ms" in r["timing"] and "track" in r["timing"]["stages_ms"] for r in ok
               if r["method"]["name"] != "fpc")
    assert main(["report", str(run), "--out", str(tmp_path / "rep")]) == 0
    md = "\n".join(p.read_text() for p in (tmp_path / "rep").glob("*.md"))
    assert "Selection controls: tiny" in md and "Verdict on Vel. RMSE" in md
    assert "Random-k" in md and "Oracle-k" in md
    # the generated block tallies the verdict on the fused and on the raw measurement
    from bench.report.data import load_run
    from bench.report.snippet import summary_markdown

    text = summary_markdown(load_run(run), "RUN")
    assert "In all: vs Random-k:" in text
    assert "before fusion (Meas., the front-end alone): vs Random-k:" in text


def test_snippet_replaces_only_its_block(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=5)
    run = tmp_path / "myrun"
    assert main(["run", "--methods", "orb_lk,fpc", "--suite", str(log), "--out", str(run),
                 "--no-progress", "--warmup", "0", "--no-report"]) == 0
    doc = tmp_path / "README.md"
    doc.write_text("intro\n<!-- bench:results myrun -->\nstale 0.123\n"
                   "<!-- bench:results-end myrun -->\nafter\n")
    assert main(["report", str(run), "--snippet", str(doc), "--quiet"]) == 0
    text = doc.read_text()
    assert text.startswith("intro\n") and text.endswith("after\n") and "stale" not in text
    assert "| `orb_lk` |" in text and "| `fpc` |" in text and "2 stored results" in text
    assert main(["report", str(run), "--snippet", str(doc), "--snippet-name", "other"]) == 1


def test_threshold_tuning_reports_whether_tau_moves(tmp_path: Path) -> None:
    from methods.ours.tune import main as tune_main

    log = make_tiny_log(tmp_path, n_frames=8)
    meta = json.loads((log / "meta.json").read_text())
    (log / "meta.json").write_text(json.dumps({**meta, "split": "train"}))
    out = tmp_path / "tune.json"
    assert tune_main(["--suite", "none", "--logs", str(log), "--n-target", "20", "400",
                      "--alpha", "1e-3", "--tau0", "0.65", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert len(res["grid"]) == 2 and res["best"] in res["grid"]
    for r in res["grid"]:
        assert 0.0 <= r["tau_at_bound_frac"] <= 1.0 and r["kept_mean"] > 0
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- bench:results tau-tuning -->\nSTALE\n"
                   "<!-- bench:results-end tau-tuning -->\n")
    assert tune_main(["--json", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    assert "STALE" not in text and text.count("\n| 0.65 |") + text.count("| **0.65** |") == 2


def test_rate_figure_and_rate_table_from_logs_at_two_rates(tmp_path: Path) -> None:
    from bench.report.data import load_run
    from bench.report.figures_summary import fig_rate
    from bench.report.tables_extra import condition_tables

    suite = tmp_path / "suite"
    suite.mkdir()
    for hz in (30.0, 60.0):
        make_tiny_log(suite, name=f"r{int(hz)}", n_frames=6, rate_hz=hz)
    run = tmp_path / "run"
    assert main(["run", "--methods", "orb_lk", "--suite", str(suite), "--out", str(run),
                 "--no-progress", "--warmup", "0", "--no-report"]) == 0
    data = load_run(run)
    assert sorted(data.df["camera_hz"]) == [30.0, 60.0]
    paths = fig_rate(data, tmp_path / "fig")
    assert any(p.suffix == ".png" and p.stat().st_size > 1000 for p in paths)
    (table,) = [t for t in condition_tables(data) if t.name == "by_camera_hz"]
    assert table.header == ["Method", "30.0 Hz", "60.0 Hz"] and len(table.rows) == 1
