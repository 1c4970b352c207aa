"""docs/benchmarks.md's issue-27 blocks are what their stored measurements render, to the
byte: the cost table per CPU class, the backend verdicts, peak RSS against log length."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from bench.report.snippet import blocks

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "benchmarks.md"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"ofb_script_{name}",
                                                  ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _block(name: str) -> str:
    found = [b.text for b in blocks(DOC) if b.name == name]
    assert found, f"docs/benchmarks.md has no block {name}"
    return found[0]


@pytest.mark.parametrize("stored", sorted((ROOT / "benchmarks").glob("cost-*.json")),
                         ids=lambda p: p.stem)
def test_cost_block_of_each_class_is_its_stored_table(stored: Path) -> None:
    data = json.loads(stored.read_text())
    tc = _script("time_cost")
    assert tc._block(data) == stored.stem  # the file is named by the class it measured
    text = _block(stored.stem)
    assert text == tc.render(data)
    assert data["_meta"]["cpu"] in text.splitlines()[0]  # CPU model in the header


def test_acceptance_block_is_the_verdict_file() -> None:
    from bench.inference import ACCEPTANCE_FILE

    if not ACCEPTANCE_FILE.is_file():
        pytest.skip("no verdicts stored yet")
    table = _script("accept_backends").render(json.loads(ACCEPTANCE_FILE.read_text()))
    assert _block("acceptance") == table


def test_rss_block_is_the_stored_measurement() -> None:
    stored = ROOT / "benchmarks" / "peak_rss.json"
    if not stored.is_file():
        pytest.skip("no peak RSS measurement stored yet")
    assert _block("rss") == _script("peak_rss").render(json.loads(stored.read_text()))
