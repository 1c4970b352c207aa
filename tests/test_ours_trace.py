"""Algorithm 1's tau statistics and traces read back from a stored run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.cli import main
from methods.ours import trace
from tests.conftest import make_tiny_log


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("trace")
    log = make_tiny_log(tmp, n_frames=8)
    run = tmp / "run"
    assert main(["run", "--methods", "ours,orb_lk", "--suite", str(log), "--out", str(run),
                 "--no-progress", "--warmup", "0", "--no-report",
                 "--set", "ours.n_target=40", "--set", "ours.tau0=0.6",
                 "--set", "ours.alpha=0.002"]) == 0
    return run


def test_rows_summarise_the_stored_tau_series(run_dir: Path, tmp_path: Path) -> None:
    rows = trace.log_rows(run_dir)
    assert len(rows) == 1  # ours only: orb_lk has no threshold
    r = rows[0]
    tau = r["trace"]["tau"]
    assert r["n_frames"] == len(tau) and abs(r["tau_mean"] - sum(tau) / len(tau)) < 1e-4
    assert tau[0] == pytest.approx(0.6)  # tau0
    assert 0.0 <= r["at_min_frac"] + r["at_max_frac"] <= 1.0
    # Algorithm 1: each step moves tau by alpha * (kept - N_target), clipped to the bounds
    kept = r["trace"]["kept"]
    for i in range(len(tau) - 1):
        want = min(0.8, max(0.5, tau[i] + 0.002 * (kept[i] - 40)))
        assert tau[i + 1] == pytest.approx(want, abs=1e-4)


def test_a_pass_refused_under_other_fusion_settings_is_one_row(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=6)
    run = tmp_path / "run"
    args = ["run", "--methods", "ours", "--suite", str(log), "--out", str(run),
            "--no-progress", "--warmup", "0", "--no-report"]
    assert main(args) == 0
    assert main([*args, "--set", "fusion.cam_time_corr=0.1"]) == 0  # re-fused, same pass
    assert len(list((run / "results").glob("*.json"))) == 2
    assert len(trace.log_rows(run)) == 1


def test_json_doc_and_figure_round_trip(run_dir: Path, tmp_path: Path) -> None:
    doc = tmp_path / "doc.md"
    doc.write_text("x\n<!-- bench:results tau -->\nold\n<!-- bench:results-end tau -->\ny\n")
    js, png = tmp_path / "tau.json", tmp_path / "tau.png"
    assert trace.main([str(run_dir), "--json", str(js), "--figure", str(png),
                       "--doc", str(doc)]) == 0
    def block(text: str) -> str:
        return text.split("<!-- bench:results tau -->", 1)[1].split("<!-- bench:results-end")[0]

    first = block(doc.read_text())
    assert "old" not in first and f"| {run_dir.name} | tiny |" in first
    assert doc.read_text().startswith("x\n") and doc.read_text().endswith("y\n")
    assert png.stat().st_size > 1000
    doc.write_text("<!-- bench:results tau -->\n<!-- bench:results-end tau -->\n")
    assert trace.main(["--from-json", str(js), "--doc", str(doc)]) == 0
    assert block(doc.read_text()) == first
    assert json.loads(js.read_text())[0]["log"] == "tiny"
