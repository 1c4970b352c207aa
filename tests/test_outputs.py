"""What a user reads after a run: the summary's scope and columns, exported trajectories,
the Pareto legend, progress output in captured logs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from conftest import make_tiny_log

from bench.cli import main

FAST = ["--no-report", "--warmup", "1", "--no-progress"]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """orb_lk then fpc into one folder (the default-out case of the issue)."""
    tmp = tmp_path_factory.mktemp("runs")
    log = make_tiny_log(tmp, n_frames=10)
    out = tmp / "out"
    assert main(["run", "--suite", str(log), "--out", str(out), "--methods", "orb_lk",
                 *FAST]) == 0
    return log, out


def test_summary_shows_this_runs_methods_and_names_the_others(two_runs, capsys) -> None:
    log, out = two_runs
    assert main(["run", "--suite", str(log), "--out", str(out), "--methods", "fpc",
                 "--warmup", "1", "--no-progress"]) == 0
    text = capsys.readouterr().out
    rows = [ln for ln in text.splitlines() if ln.startswith("| ")]
    assert rows[0].startswith("| Method | RMSE (m) | Vel. RMSE (m/s) | Raw Vel. RMSE (m/s) |")
    assert "| Comp. Time (ms) |" in rows[0]
    assert any(r.startswith("| FPC |") for r in rows)
    assert not any(r.startswith("| ORB |") for r in rows)  # stored, not of this run
    assert "Methods: FPC = `fpc`" in text
    assert f"Not shown: stored results of orb_lk from earlier runs in {out}" in text
    vel = float(next(r for r in rows if r.startswith("| FPC |")).split("|")[3])
    stored = json.loads(next((out / "results").glob("*.json")).read_text())
    assert 0 <= vel < 1  # a velocity RMSE in m/s, not a placeholder
    assert stored["status"] == "ok"


@pytest.mark.parametrize("fmt, ext", [("tum", "txt"), ("euroc", "csv")])
def test_export_writes_files_that_evaluate_reproduces(two_runs, capsys, fmt, ext) -> None:
    _, out = two_runs
    dest = out.parent / f"export-{fmt}"
    assert main(["export", str(out), "--format", fmt, "--out", str(dest),
                 "--methods", "orb_lk"]) == 0
    assert "wrote 1 estimates and 1 ground truths" in capsys.readouterr().err
    est, gt = dest / f"tiny.orb_lk.{ext}", dest / f"tiny.groundtruth.{ext}"
    assert est.is_file() and gt.is_file()
    assert main(["evaluate", str(gt), str(est), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    stored = next(r for r in (json.loads(p.read_text()) for p in (out / "results").glob("*.json"))
                  if r["method"]["name"] == "orb_lk")
    assert m["pos_rmse_m"] == pytest.approx(stored["metrics"]["pos_rmse_m"], rel=1e-4, abs=1e-6)


def test_export_errors_are_one_line(tmp_path, capsys) -> None:
    assert main(["export", str(tmp_path / "nope"), "--format", "tum"]) == 1
    assert "no such run directory" in capsys.readouterr().err


def test_pareto_legend_matches_what_is_drawn(monkeypatch, two_runs) -> None:
    from bench.report import figures_summary
    from bench.report.data import load_run

    _, out = two_runs
    seen: list[list[str]] = []

    def capture(fig, out_dir, name):
        ax = fig.axes[0]
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        front = next(ln for ln in ax.get_lines() if str(ln.get_label()).startswith("Pareto"))
        seen.append(labels + [f"points={len(front.get_xdata())} ls={front.get_linestyle()}"])
        return []

    monkeypatch.setattr(figures_summary, "save", capture)
    run = load_run(out)
    fpc = run.df["method"] == "fpc"
    # fpc faster and more accurate than orb_lk: a front of one point, no line
    run.df.loc[fpc, "time_mean_ms"] = 0.5
    run.df.loc[fpc, "pos_rmse_xy_m"] = 1e-4
    figures_summary.fig_pareto(run, out / "fig")
    assert "Pareto front: FPC dominates" in seen[-1] and "points=1 ls=None" in seen[-1]
    run.df.loc[fpc, "pos_rmse_xy_m"] = 10.0  # faster but worse: both on the front
    figures_summary.fig_pareto(run, out / "fig")
    assert "Pareto front" in seen[-1] and "points=2 ls=-" in seen[-1]


def test_progress_is_thinned_when_stderr_is_not_a_terminal(tmp_path, capsys) -> None:
    log = make_tiny_log(tmp_path, n_frames=30)
    assert main(["run", "--suite", str(log), "--out", str(tmp_path / "o"), "--methods", "fpc",
                 "--no-report", "--warmup", "1"]) == 0
    err = capsys.readouterr().err
    redraws = len(re.findall(r"\d+/30", err))
    assert redraws <= 3, err  # start and end at most, not one per frame


def test_throttle_limits_explicit_refreshes(monkeypatch) -> None:
    from bench import progress

    monkeypatch.setattr(progress, "on_tty", lambda: False)
    t = progress.Throttle()
    assert [t.ready() for _ in range(100)].count(True) == 1
    monkeypatch.setattr(progress, "on_tty", lambda: True)
    assert all(progress.Throttle().ready() for _ in range(3))
    assert progress.bar_kwargs() == {}


def test_plug_in_markers_tell_methods_apart_once_colours_repeat() -> None:
    """More plug-ins than colours: every (colour, marker) and (colour, line style) pair
    is distinct (points and lines alike)."""
    from bench.report.figures import color, linestyle, marker

    methods = ["orb_lk", "fpc", "ours", *[f"m{i}" for i in range(11)]]
    pairs = [(color(m, methods), marker(m, methods)) for m in methods]
    assert len(set(pairs)) == len(methods)
    lines = [(color(m, methods), linestyle(m, methods)) for m in methods]
    assert len(set(lines)) == len(methods)
