"""Issue 28's bad-input corpus (tests/bad_inputs_corpus.py): every case gets its clear outcome.

One case per hostile input: the listed tracebacks, silent acceptances, vague messages and
exit codes of issue 28, and kinds it does not list. ``bench`` runs in-process; each case
asserts the exit code, that nothing escapes as a traceback, and the line that names the
file and field. docs/bad_inputs.md is the same cases' before / after table
(``scripts/bad_inputs_table.py``).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from bad_inputs_corpus import CASES, check, run_case


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("corpus-shared")


def _restore_modes(root: Path) -> None:
    for p in root.rglob("*"):  # read-only folders a case made, so pytest can clean up
        if p.is_dir() and not p.is_symlink():
            p.chmod(0o755)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_gets_a_clear_outcome(case, tmp_path, shared) -> None:
    outcome = run_case(case, tmp_path, shared)
    _restore_modes(tmp_path)
    problem = check(case, outcome)
    assert problem is None, f"{case.id}: {problem}"


def test_corpus_is_large_and_covers_the_issue() -> None:
    kinds = pd.Series([c.kind for c in CASES]).value_counts()
    assert kinds["new"] >= 30  # the issue asks for 30 cases of kinds it does not list
    assert {"traceback", "silent", "vague", "exit", "lost"} <= set(kinds.index)
    assert len({c.id for c in CASES}) == len(CASES)


def test_a_log_that_breaks_while_opening_fails_alone(tmp_path, shared) -> None:
    """The suite goes on after a log whose meta.json breaks the reader."""
    case = next(c for c in CASES if c.kind == "lost")
    outcome = run_case(case, tmp_path, shared)
    assert outcome.code == 3
    table = pd.read_csv(tmp_path / "out" / "results.csv")
    assert dict(zip(table["log"], table["status"], strict=True)) == {"a": "failed", "b": "ok"}


def test_the_docs_table_has_every_case() -> None:
    """docs/bad_inputs.md is regenerated when a case is added (scripts/bad_inputs_table.py)."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "bad_inputs.md").read_text()
    rows = {ln.split(" | ")[0].removeprefix("| ") for ln in doc.splitlines()
            if ln.startswith("| ") and not ln.startswith("| case |")}
    assert rows == {c.id for c in CASES}


def test_a_parameter_the_constructor_refuses_stops_before_anything_runs(tmp_path,
                                                                       shared) -> None:
    case = next(c for c in CASES if c.id == "--set fpc.crop=-5.0")
    outcome = run_case(case, tmp_path, shared)
    assert outcome.code == 1 and "fpc.crop must be in (0, 1]" in outcome.err
    assert not (tmp_path / "out").exists()  # no run folder, no result
