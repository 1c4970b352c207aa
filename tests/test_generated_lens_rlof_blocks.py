"""docs/baselines.md's ``rlof-sweep`` block, docs/importers.md's ``distortion`` block,
docs/superpoint.md's ``superpoint-scale`` and docs/backend.md's ``lk-shrink`` blocks are
what their scripts render from the stored JSON, to the byte; and the JSON says what the
code ships (rlof's defaults are the sweep's choice; superpoint's in
tests/test_superpoint.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.report.snippet import blocks
from scripts import distortion_table, lk_shrink, rlof_sweep, superpoint_scale

ROOT = Path(__file__).resolve().parent.parent
CASES = [("docs/baselines.md", "rlof-sweep", "docs/data/rlof_sweep.json", rlof_sweep.render),
         ("docs/importers.md", "distortion", "docs/data/distortion.json",
          distortion_table.render),
         ("docs/superpoint.md", "superpoint-scale", "docs/data/superpoint_scale.json",
          superpoint_scale.render),
         ("docs/backend.md", "lk-shrink", "docs/data/lk_shrink.json", lk_shrink.render)]


@pytest.mark.parametrize("doc, name, data, render", CASES, ids=[c[1] for c in CASES])
def test_block_is_its_json_rendered(doc, name, data, render) -> None:
    (block,) = [b for b in blocks(ROOT / doc) if b.name == name]
    stored = json.loads((ROOT / data).read_text())
    assert block.text == render(stored), f"regenerate: see {data}'s script --doc"


def test_rlof_defaults_are_the_sweeps_choice() -> None:
    from methods.rlof import RlofEstimator

    choice = json.loads((ROOT / "docs/data/rlof_sweep.json").read_text())["choice"]
    conf = RlofEstimator().conf
    assert {k: conf[k] for k in choice} == choice


def test_the_choice_rule() -> None:
    def row(rmse, ms, valid=1.0, failed=0):
        return {"meas_vel_rmse_mps": rmse, "time_mean_ms": ms, "valid_frac": valid,
                "n_failed": failed}

    # the cheapest of the tied settings when at least 20 % cheaper than the best
    assert rlof_sweep.choose([row(1.00, 100), row(1.015, 70), row(1.05, 10)]) == 1
    # a tie that saves too little keeps the best; a failed setting never wins
    assert rlof_sweep.choose([row(1.00, 100), row(1.01, 90), row(0.5, 1, failed=1)]) == 0
    # too few valid frames is no tie
    assert rlof_sweep.choose([row(1.00, 100), row(1.01, 10, valid=0.9)]) == 0
    # round 2: a tied base stays unless the alternative is 20 % cheaper
    assert rlof_sweep.choose([row(1.01, 100), row(1.00, 90)], base=0) == 0
    assert rlof_sweep.choose([row(1.01, 100), row(1.00, 70)], base=0) == 1
    assert rlof_sweep.choose([row(1.10, 10), row(1.00, 100)], base=0) == 1
