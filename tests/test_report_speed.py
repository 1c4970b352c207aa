"""Speed in reports: generated flights print their commanded speed; imported recordings
(no commanded speed in meta) print the mean speed measured from their ground truth."""

from __future__ import annotations

import json
from pathlib import Path

from bench.report.data import load_run
from bench.report.figures import FigureSkipped
from bench.report.figures_summary import fig_speed
from bench.report.tables import robustness_tables, trajectory_tables
from tests.test_report import make_fake_run


def _as_imported(run_dir: Path) -> dict[str, float]:
    """Make the fake run's logs look imported: no ``speed_mps`` tag; ``meta.json`` at the
    log path with the measured speed (commanded + 0.03). Returns log -> measured speed."""
    measured = {}
    for p in (run_dir / "results").glob("*.json"):
        r = json.loads(p.read_text())
        speed = r["log"]["tags"].pop("speed_mps")
        r["log"]["tags"]["trajectory"] = "unknown"
        measured[r["log"]["name"]] = round(speed + 0.03, 4)
        log = Path(r["log"]["path"])
        log.mkdir(parents=True, exist_ok=True)
        (log / "meta.json").write_text(json.dumps({"speed_mps": None,
                                                   "speed_measured_mps": speed + 0.03}))
        p.write_text(json.dumps(r))
    return measured


def _captions(run) -> str:
    return "\n".join(line for t in trajectory_tables(run) for line in t.caption)


def test_generated_logs_print_the_commanded_speed(tmp_path: Path) -> None:
    run = load_run(make_fake_run(tmp_path, speeds=(0.3, 0.7)))
    assert "0.70 m/s commanded" in _captions(run)  # the nominal log of each trajectory
    speed = robustness_tables(run)[0]
    assert speed.title == "Robustness to commanded speed"
    assert "measured" not in " ".join(speed.caption)


def test_imported_logs_print_the_measured_mean_speed(tmp_path: Path) -> None:
    run_dir = make_fake_run(tmp_path, speeds=(0.3, 0.7))
    measured = _as_imported(run_dir)
    run = load_run(run_dir)
    caps = _captions(run)
    assert "commanded" not in caps
    some_log, v = next(iter(measured.items()))
    assert f"log {some_log}, {v:.2f} m/s mean speed (measured)" in caps
    (speed,) = robustness_tables(run)
    assert speed.title == "Robustness to mean speed (measured)"
    assert any("@ 0.3 m/s" in h for h in speed.header)
    assert any("@ 0.7 m/s" in h for h in speed.header)
    assert "m/s commanded" not in " ".join(speed.caption)
    try:  # the figure no longer skips imported logs for want of a commanded speed
        assert fig_speed(run, tmp_path / "fig")
    except FigureSkipped as exc:  # pragma: no cover - a failure, reported with its reason
        raise AssertionError(f"fig_speed skipped: {exc}") from exc


def test_without_meta_nothing_is_claimed(tmp_path: Path) -> None:
    run_dir = make_fake_run(tmp_path, speeds=(0.3, 0.7))
    _as_imported(run_dir)
    for p in (tmp_path / "gone").glob("*/meta.json"):
        p.unlink()
    run = load_run(run_dir)
    assert "m/s" not in _captions(run).split("RMSE")[0]
    assert robustness_tables(run) == []
