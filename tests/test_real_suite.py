"""The ``real`` suite: real recordings beside the checkout (../shared/data), imported and
calibrated on first use, cached outside the checkout; absent data is one clear line."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import recordings
from bench.cli import main
from bench.errors import DatasetError
from bench.suites import suite_folder, suite_logs, suite_specs

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_manifest_names_the_recordings_and_caches_outside_the_checkout(monkeypatch, tmp_path):
    monkeypatch.delenv("OFBENCH_CACHE", raising=False)
    specs = suite_specs("real")
    assert [s.name for s in specs] == ["ris_flight"]
    root = Path(__file__).resolve().parents[1]
    assert not suite_folder("real").resolve().is_relative_to(root)
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path))
    assert suite_folder("real") == tmp_path / "real"


def test_absent_data_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("OFBENCH_DATA", str(tmp_path / "nowhere"))
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    with pytest.raises(DatasetError, match="none of its recordings is present"):
        suite_logs("real")
    assert main(["run", "--suite", "real", "--methods", "fpc", "--out",
                 str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "skipping ris_flight" in err and "none of its recordings is present" in err
    assert "Traceback" not in err


def test_bad_entries_are_refused():
    with pytest.raises(DatasetError, match="each recording needs name, source and import"):
        recordings.specs({"recordings": [{"name": "x"}]}, "mine")
    with pytest.raises(DatasetError, match="recording source"):
        recordings.specs({"recordings": [{"name": "x", "source": "../up", "import": []}]},
                         "mine")


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "ris_flight").is_dir(),
                    reason="the real recording ../shared/data/ris_flight is absent")
def test_ris_flight_imports_and_calibrates(monkeypatch, tmp_path):
    """The whole first use on the real flight (about 5 minutes on 2 cores)."""
    from bench.logio import open_log

    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path))
    monkeypatch.setenv("OFBENCH_DATA", str(DATA))
    (log_path,) = suite_logs("real", progress=False)
    log = open_log(log_path)
    cal = log.meta["provenance"]["calibrated"][-1]
    assert cal["median_px"] < 0.6  # px: the calibrated motion field explains the flow
    assert cal["attitude_conjugated"] is False  # the mapping states the convention
    assert len(log) >= 500
    assert "derived:range" in log.meta["phenomena"]


def _script(name: str):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_docs_blocks_are_their_stored_measurement():
    """docs/real_flights.md's calibrate blocks are scripts/real_flights_doc.py's rendering
    of docs/data/real_flights.json, to the byte."""
    import json

    from bench.report.snippet import blocks

    root = Path(__file__).resolve().parents[1]
    mod = _script("real_flights_doc")
    data = json.loads((root / "docs/data/real_flights.json").read_text())
    found = {b.name: b.text for b in blocks(root / "docs/real_flights.md")}
    for name in mod.BLOCKS:
        assert found[name].strip() == mod.render(name, data).strip(), name


def test_readme_real_block_is_its_stored_runs():
    from bench.report.snippet import blocks

    root = Path(__file__).resolve().parents[1]
    mod = _script("real_table")
    text = {b.name: b.text for b in blocks(root / "README.md")}["real"]
    run, before = root / "reports/reference/real", root / "reports/reference/real_uncalibrated"
    cmd = ("python scripts/real_table.py reports/reference/real --before "
           "reports/reference/real_uncalibrated --doc README.md")
    want = mod.render(mod.load(run), mod.load(before), cmd)
    assert text.strip() == want.strip()
