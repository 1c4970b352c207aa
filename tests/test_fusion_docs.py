"""docs/backend.md's fusion blocks are what their stored re-fusions render, to the byte.

When this fails, a stored file in docs/data/ or the renderer changed: regenerate with
``python scripts/fusion_calibrate.py render --doc docs/backend.md``, never by hand.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from bench.errors import BenchError
from bench.fusion.tables import DATA_DIR, fusion_blocks, render, write_doc

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "backend.md"
BLOCKS = fusion_blocks(DOC)


def test_backend_doc_has_the_fusion_blocks():
    names = {b.name for b in BLOCKS}
    assert {"fusion-calibration", "fusion-train", "fusion-train-logs"} <= names, names


@pytest.mark.parametrize("block", BLOCKS, ids=[b.name for b in BLOCKS])
def test_committed_block_is_what_its_data_renders(block):
    assert render(block.options) == block.text, (
        f"docs/backend.md: block {block.name} differs from what docs/data renders; "
        "regenerate with `python scripts/fusion_calibrate.py render --doc docs/backend.md`")


def test_an_edited_number_or_changed_data_is_caught(tmp_path: Path):
    data = tmp_path / "data"
    shutil.copytree(DATA_DIR, data)
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- bench:results fusion-x data=train table=summary -->\n"
                   "<!-- bench:results-end fusion-x -->\n")
    assert write_doc(doc, data) == ["fusion-x"]
    text = doc.read_text()
    (b,) = fusion_blocks(doc)
    assert render(b.options, data) == b.text
    rec = json.loads((data / "fusion_train.json").read_text())
    rec["rows"][0]["vel_rmse_mps"] *= 2.0  # a stored result changes
    (data / "fusion_train.json").write_text(json.dumps(rec))
    assert render(b.options, data) != b.text
    doc.write_text(text.replace("| orb_lk | 18 |", "| orb_lk | 17 |"))  # a hand edit
    (b,) = fusion_blocks(doc)
    assert render(b.options, DATA_DIR) != b.text


def test_bad_block_options_fail_clearly(tmp_path: Path):
    with pytest.raises(BenchError, match="needs data=NAME"):
        render({})
    with pytest.raises(BenchError, match="unknown fusion table=pie"):
        render({"data": "train", "table": "pie"})
    with pytest.raises(BenchError, match="no stored re-fusion 'nope'"):
        render({"data": "nope"})


def test_the_defaults_are_the_calibrations_choice():
    """The back-end's camera-noise defaults are what the train calibration chose
    (docs/data/fusion_calibration.json), but ``cam_time_corr``, whose default is kept
    on the tracked methods' errors (docs/backend.md, "Calibration", step 3)."""
    from bench.backend import DEFAULT_BACKEND_CONF

    chosen = json.loads((DATA_DIR / "fusion_calibration.json").read_text())["chosen"]
    fusion = {k: v for k, v in chosen.items() if "." not in k and k != "cam_time_corr"}
    assert {"cam_feature_corr", "cam_floor_px", "cam_default_px", "cam_bias_frac",
            "cam_bias_tau_s"} <= set(fusion), fusion
    assert {k: DEFAULT_BACKEND_CONF[k] for k in fusion} == fusion
    assert abs(DEFAULT_BACKEND_CONF["cam_time_corr"] - chosen["cam_time_corr"]) <= 0.05
