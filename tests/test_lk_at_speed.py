"""docs/lk_at_speed.md's block is what its stored measurement renders."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from bench.report.snippet import blocks

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("lk_at_speed", ROOT / "scripts/lk_at_speed.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name,data,n_logs", [("lk-at-speed", "lk_at_speed.json", 6),
                                              ("lk-at-speed-default",
                                               "lk_at_speed_default.json", 4)])
def test_block_is_the_stored_measurement_rendered(name: str, data: str, n_logs: int) -> None:
    stored = json.loads((ROOT / "docs/data" / data).read_text())
    (b,) = [b for b in blocks(ROOT / "docs/lk_at_speed.md") if b.name == name]
    assert b.text.strip() == _script().render(stored).strip()
    assert len(stored["rows"]) == n_logs  # hard: the six lab flights; default: all four


def test_a_log_without_exact_flow_is_refused(tmp_path: Path) -> None:
    from bench.errors import BenchError
    from tests.conftest import make_tiny_log

    log = make_tiny_log(tmp_path, n_frames=4)
    with pytest.raises(BenchError, match="no exact flow"):
        _script().measure_log(log, n_pairs=2)


@pytest.mark.slow
def test_measure_log_on_the_default_suite() -> None:
    """On a generated flight every variant runs and reports finite figures; the exact
    start is never much worse than plain LK's (on these slow flights LK's start is not
    the problem, so the two agree closely)."""
    import math

    from bench.suites import suite_logs

    path = suite_logs("default", progress=False)[0]
    row = _script().measure_log(path, n_pairs=3)
    assert row["pairs"] == 3 and row["flow_px"] > 0.5 and row["blur_px"] > 0
    for v in ("plain", "rotation", "exact"):
        assert math.isfinite(row[f"{v}_err_px"]) and 0 <= row[f"{v}_off"] <= 1
    assert row["exact_err_px"] <= 1.05 * row["plain_err_px"] + 0.01
