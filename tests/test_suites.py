"""Suite manifests, resolution, caching keyed by generator version and parameters."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import suites
from bench.cli import main
from bench.errors import DatasetError
from bench.synth import phenomena
from bench.synth.scenes import EVAL_SCENES, TRAIN_SCENES

TINY_MANIFEST = """
name: tiny
description: two tiny flights
defaults:
  motion: {speed_mps: 0.3, duration_s: 0.5, hover_s: 0.1, ramp_s: 0.2, amplitude_m: 0.2}
  camera: {width: 96, height: 64, fx: 200.0, fy: 200.0, cx: 48.0, cy: 32.0, rate_hz: 20.0}
  scene: mat_eval
matrix:
  motion.kind: [line1d, line2d]
cycle:
  lighting: [normal, low]
name: "{motion.kind}_{lighting}"
"""


@pytest.fixture
def tiny_suite(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    man = tmp_path / "suites"
    man.mkdir()
    (man / "tiny.yaml").write_text(TINY_MANIFEST)
    monkeypatch.setenv("OFBENCH_SUITES", str(man))
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    return tmp_path / "cache"


def test_shipped_manifests_expand_as_documented() -> None:
    default = suites.suite_specs("default")
    assert [s.motion.kind for s in default] == ["line1d", "line2d", "circle", "spiral"]
    assert {s.motion.speed_mps for s in default} == {0.5}
    assert {s.lighting for s in default} == {"normal"}
    assert {(s.camera.width, s.camera.height, s.camera.fx) for s in default} == {(640, 400, 525)}
    frames = sum(int((s.motion.duration_s - 0.2) * s.camera.rate_hz) + 1 for s in default)
    assert 1000 <= frames <= 1500
    thesis = suites.suite_specs("thesis")
    assert len(thesis) == 24
    assert {(s.motion.kind, s.motion.speed_mps, s.lighting) for s in thesis} == {
        (k, v, li) for k in ("line1d", "line2d", "circle", "spiral") for v in (0.3, 0.5, 0.7)
        for li in ("normal", "low")}
    assert {s.scene for s in default + thesis} <= set(EVAL_SCENES)


def test_phenomena_suite_switches_each_on_alone() -> None:
    from bench.synth.generate import PHENOMENA

    specs = suites.suite_specs("phenomena")
    assert sorted(p for s in specs for p in s.phenomena) == sorted(PHENOMENA)
    assert all(len(s.phenomena) <= 1 for s in specs)
    assert len({(s.motion, s.scene, s.lighting, s.seed) for s in specs}) == 1  # same flight


def test_train_suite_never_uses_eval_scenes() -> None:
    train = suites.suite_specs("train")
    assert {s.scene for s in train} == set(TRAIN_SCENES)
    assert not set(TRAIN_SCENES) & set(EVAL_SCENES)


def test_generate_once_then_reuse_and_refresh_stale(tiny_suite: Path) -> None:
    logs = suites.suite_logs("tiny", progress=False)
    assert [p.name for p in logs] == ["line1d_normal", "line2d_low"]
    mtimes = [(p / "meta.json").stat().st_mtime_ns for p in logs]
    again = suites.suite_logs("tiny", progress=False)
    assert again == logs
    assert [(p / "meta.json").stat().st_mtime_ns for p in again] == mtimes  # reused
    assert suites.suite_logs("tiny", generate=False) == logs
    info = suites.list_suites()["tiny"]
    assert info.complete and info.disk_bytes > 0 and info.logs == ("line1d_normal", "line2d_low")
    # Change one parameter: that log is stale, the other is kept.
    man = Path(suites.manifest_dir()) / "tiny.yaml"
    man.write_text(TINY_MANIFEST.replace("cycle:", "logs:\n  - {name: extra, motion: "
                                         "{kind: circle, radius_m: 0.2}}\ncycle:"))
    with pytest.raises(DatasetError, match="not generated or stale"):
        suites.suite_logs("tiny", generate=False)
    logs2 = suites.suite_logs("tiny", progress=False)
    assert [p.name for p in logs2] == ["line1d_normal", "line2d_low", "extra"]
    assert [(p / "meta.json").stat().st_mtime_ns for p in logs2[:2]] == mtimes


def test_stale_key_is_regenerated(tiny_suite: Path) -> None:
    logs = suites.suite_logs("tiny", progress=False)
    meta = logs[0] / "meta.json"
    meta.write_text(meta.read_text().replace('"key": "', '"key": "old'))
    assert not suites.list_suites()["tiny"].generated[0]
    suites.suite_logs("tiny", progress=False)
    assert suites.list_suites()["tiny"].complete


def test_paths_resolve_to_logs(tiny_suite: Path) -> None:
    logs = suites.suite_logs("tiny", progress=False)
    assert suites.suite_logs(str(logs[0])) == [logs[0]]
    assert suites.suite_logs(str(logs[0].parent)) == sorted(logs)
    with pytest.raises(DatasetError, match="neither a log folder"):
        suites.suite_logs(str(tiny_suite.parent / "suites"))
    with pytest.raises(DatasetError, match="no such log folder"):
        suites.suite_logs(str(tiny_suite / "nope" / "x"))


def test_unknown_suite_is_a_dataset_error(tiny_suite: Path) -> None:
    with pytest.raises(DatasetError, match="unknown suite 'nope'.*tiny"):
        suites.suite_logs("nope")


def test_bad_manifest_entries_are_clear(tiny_suite: Path) -> None:
    man = Path(suites.manifest_dir()) / "tiny.yaml"
    man.write_text(TINY_MANIFEST + "logs:\n  - {name: bad, colour: red, motion: {kind: circle}}\n")
    with pytest.raises(DatasetError, match="unknown keys"):
        suites.suite_specs("tiny")


def test_cli_lists_and_generates(tiny_suite: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["datasets"]) == 0
    assert "0/2 generated" in capsys.readouterr().out
    assert main(["datasets", "generate", "tiny", "--quiet"]) == 0
    assert main(["datasets", "list", "--logs"]) == 0
    out = capsys.readouterr().out
    assert "generated" in out and "* line2d_low" in out
    assert main(["datasets", "generate", "nope"]) == 1
    assert "unknown suite" in capsys.readouterr().err


def test_manifest_replay_path_is_relative_to_the_manifest(tiny_suite: Path) -> None:
    man = Path(suites.manifest_dir())
    rows = "\n".join(f"{i * 0.05:.2f} {0.1 * i * 0.05:.4f} 0 1 0 0 0 1" for i in range(40))
    (man / "rec.txt").write_text(rows + "\n")
    (man / "rp.yaml").write_text("name: rp\nlogs:\n  - {name: r, scene: mat_eval, "
                                 "motion: {replay: rec.txt}, camera: {width: 96, height: 64, "
                                 "fx: 200.0, fy: 200.0, cx: 48.0, cy: 32.0}}\n")
    (spec,) = suites.suite_specs("rp")
    assert Path(spec.motion.replay) == (man / "rec.txt").resolve()
    (log,) = suites.suite_logs("rp", progress=False)
    assert (log / "meta.json").is_file()


def _frames(spec) -> int:
    return int((spec.motion.duration_s - 0.2) * 1e9 // int(round(1e9 / spec.camera.rate_hz))) + 1


def test_hard_suite_covers_speeds_rates_and_every_phenomenon_on_eval_scenes() -> None:
    from bench.synth.generate import PHENOMENA

    hard = suites.suite_specs("hard")
    assert {s.scene for s in hard} <= set(EVAL_SCENES)
    assert {p for s in hard for p in s.phenomena} == set(PHENOMENA)
    assert {s.motion.speed_mps for s in hard} == {1.0, 1.5}
    assert {s.camera.rate_hz for s in hard} == {30.0, 60.0, 120.0}
    assert "low" in {s.lighting for s in hard}
    # The speed x rate matrix is one flight apart from speed and rate: a clean curve.
    lab = [s for s in hard if s.name.startswith("lab_")]
    assert {(s.motion.speed_mps, s.camera.rate_hz) for s in lab} == {
        (v, r) for v in (1.0, 1.5) for r in (30.0, 60.0, 120.0)}
    assert len({(s.scene, s.seed, s.phenomena, s.motion.seed) for s in lab}) == 1
    assert 1500 <= sum(_frames(s) for s in hard) <= 2600  # minutes to generate, not hours


def test_train_suite_shares_the_phenomena_and_speeds_not_the_layouts() -> None:
    from bench.synth.generate import PHENOMENA

    train, hard = suites.suite_specs("train"), suites.suite_specs("hard")
    assert {p for s in train for p in s.phenomena} == set(PHENOMENA)
    assert max(s.motion.speed_mps for s in train) == 1.5
    assert "aggressive" in {s.motion.kind for s in train}
    assert not {s.motion.seed for s in train} & {s.motion.seed for s in hard}
    assert not {s.seed for s in train} & {s.seed for s in hard}
    assert 3300 <= sum(_frames(s) for s in train) <= 4100  # about the old 3690 frames
