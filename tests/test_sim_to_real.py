"""scripts/sim_to_real.py: the sim-to-real table is what the stored runs render, and its
ratios and rank agreement are computed right (they can fail)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from bench.report.snippet import blocks

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("sim_to_real", ROOT / "scripts" / "sim_to_real.py")
s2r = importlib.util.module_from_spec(spec)
spec.loader.exec_module(s2r)


def _store(run: Path, rmse: dict[str, tuple[float, float] | None],
           valid: dict[str, float] | None = None) -> Path:
    (run / "results").mkdir(parents=True)
    for k, (name, v) in enumerate(rmse.items()):
        r = {"method": {"name": name}, "trial": 0, "status": "ok" if v else "failed",
             "features": {"valid_frac": (valid or {}).get(name, 1.0)} if v else {},
             "log": {"name": run.name, "n_frames": 300},
             "machine": {"git_commit": "abc", "date": "2026-12-24T00:00:00"},
             "metrics": {"meas_vel_rmse_mps": v[0], "vel_rmse_mps": v[1]} if v else {}}
        (run / "results" / f"{k:04d}.json").write_text(json.dumps(r))
    return run


def test_ratios_and_ranking(tmp_path: Path) -> None:
    real = _store(tmp_path / "real", {"a": (0.3, 0.1), "b": (0.6, 0.2), "c": (0.9, 0.3),
                                      "d": (1.2, 0.4), "oracle": None})
    twin = _store(tmp_path / "twin", {"a": (0.1, 0.1), "b": (0.2, 0.22), "c": (0.3, 0.21),
                                      "d": (0.4, 0.4), "oracle": (0.05, 0.05)},
                  valid={"d": 0.1})
    c = s2r.compare(s2r.load(real), s2r.load(twin))
    rows = {r["method"]: r for r in c["rows"]}
    assert rows["a"]["ratio_raw"] == pytest.approx(3.0)
    assert rows["b"]["ratio_fused"] == pytest.approx(0.2 / 0.22)
    assert rows["oracle"]["ratio_raw"] is None  # failed on the real log: no ratio
    raw, fused = c["agreement"]["raw"], c["agreement"]["fused"]
    assert raw["tau"] == pytest.approx(1.0) and raw["n"] == 4
    assert raw["within_target"] == 0  # every raw ratio is 3x
    assert fused["tau"] == pytest.approx(2 / 3)  # b and c swapped
    assert fused["within_target"] == 4 and fused["within_moonshot"] == 3  # c: 1.43x
    # d measured on 10 % of the twin's frames: left out of the well-measured ranking.
    assert c["agreement"]["fused_valid"]["n"] == 3
    assert c["agreement"]["fused_valid"]["tau"] == pytest.approx(1 / 3)
    text = s2r.render(real, twin)
    assert "| `a` | 100 % / 100 % | 0.300 | 0.100 | 3.00 |" in text
    assert "| `d` | 100 % / 10 % |" in text and "| `oracle` | - / 100 % | failed |" in text


def test_committed_block_is_what_the_stored_runs_render() -> None:
    doc = ROOT / "docs" / "synthetic.md"
    block = {b.name: b for b in blocks(doc)}["sim-to-real"]
    if block.text.startswith("(not generated yet"):
        pytest.skip("the sim-to-real runs are not stored yet (scripts/twin_runs.sh)")
    assert (s2r.REAL / "results").is_dir() and (s2r.TWIN / "results").is_dir()
    assert s2r.render(s2r.REAL, s2r.TWIN) == block.text, (
        "regenerate with `python scripts/sim_to_real.py --doc docs/synthetic.md`")
