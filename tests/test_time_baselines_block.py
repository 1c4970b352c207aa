"""docs/baselines.md's overhead block is what its stored measurement renders."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from bench.report.snippet import blocks

ROOT = Path(__file__).resolve().parent.parent


def test_overhead_block_is_the_stored_measurement_rendered() -> None:
    spec = importlib.util.spec_from_file_location("tb", ROOT / "scripts/time_baselines.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    data = json.loads((ROOT / "docs/data/baseline_overhead.json").read_text())
    (b,) = [b for b in blocks(ROOT / "docs/baselines.md") if b.name == "baseline-overhead"]
    assert b.text.strip() == mod.render(data).strip()
    names = {r["method"] for r in data["rows"]}
    assert {"orb_lk", "shitomasi_lk", "px4flow", "dis", "rlof"} <= names
    for r in data["rows"]:  # overhead is process() over the sum of the bare calls
        assert abs(r["sum_ms"] - sum(r["stages_ms"].values())) < 1e-9
        assert abs(r["overhead_median"] - (r["process_ms"] / r["sum_ms"] - 1)) < 1e-9
