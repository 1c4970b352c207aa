"""Issue 28's six security holes, as regression tests with harmless payloads.

A shared run folder, checkpoint folder, manifest or result must never run code or write
outside its folder. Each payload only creates a marker file (a pickle whose
``__reduce__`` opens one for writing) or points at a victim folder under ``tmp_path``;
each test fails on the code before the fix (39a97d7: the marker appears, the victim is
deleted or a file lands outside ``--out``) and passes now.

The ``test_hole*`` tests use only ``bench.cli.main``, the trainers' entry points and
files, so the same file runs against an old checkout (``-k hole``:
``scripts/security_regressions.py`` runs them there and here); ``test_hole_extra_*`` are
holes found beside the six; the other tests cover what the fix added.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from bench.cli import main
from tests.conftest import make_tiny_log

FAST = ["--methods", "fpc", "--no-progress", "--no-report", "--warmup", "1"]


class Payload:
    """Unpickling this creates ``marker`` (``open(marker, "w")``) and nothing else."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _call(argv: list[str]) -> int | str:
    """``bench ARGV``'s exit code, or the exception that escaped it (old code crashes
    after running the payload; the marker check comes first either way)."""
    try:
        return main(argv)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - recorded, asserted on below
        return f"{type(exc).__name__}: {exc}"


def _run_with_poisoned_measurements(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A run of fpc on a tiny log whose stored measurements are replaced by a pickle
    payload under the name older versions read (``measurements/<mkey>.pkl``)."""
    log = make_tiny_log(tmp_path, n_frames=6)
    run = tmp_path / "run"
    assert main(["run", "--suite", str(log), "--out", str(run), *FAST]) == 0
    marker = tmp_path / "PWNED"
    stored = sorted((run / "measurements").iterdir())
    assert stored, "the run stored no measurements: nothing to poison"
    for p in stored:
        p.unlink()
        p.with_suffix(".pkl").write_bytes(pickle.dumps({"format": 1, "x": Payload(marker)}))
    return log, run, marker


# --- hole 1: `bench refuse RUN --out X` unpickled RUN/measurements/*.pkl
def test_hole1_refuse_never_unpickles_a_run_folder(tmp_path: Path, capsys) -> None:
    _, run, marker = _run_with_poisoned_measurements(tmp_path)
    capsys.readouterr()
    code = _call(["refuse", str(run), "--out", str(tmp_path / "re"), "--set",
                  "fusion.cam_floor_px=0.9"])
    assert not marker.exists(), "bench refuse ran code from the run folder"
    err = capsys.readouterr().err
    assert code == 1, code
    assert "pickle" in err and "--trust-pickles" in err and "--force" in err


# --- hole 2: `bench run --out RUN` with a new fusion setting unpickled them too
def test_hole2_run_into_a_foreign_folder_never_unpickles(tmp_path: Path, capsys, caplog) -> None:
    log, run, marker = _run_with_poisoned_measurements(tmp_path)
    capsys.readouterr()
    code = _call(["run", "--suite", str(log), "--out", str(run), *FAST,
                  "--set", "fusion.cam_floor_px=0.9"])
    assert not marker.exists(), "bench run ran code from the run folder"
    assert code == 0, code  # the front-end measured again instead
    assert "--trust-pickles" in capsys.readouterr().err + caplog.text  # and said why


# --- hole 3: training checkpoints loaded with torch.load(weights_only=False)
@pytest.mark.parametrize("phases", ["magicpoint", "adapt"])
def test_hole3_superpoint_trainer_never_unpickles_work(tmp_path: Path, phases: str,
                                                            capsys) -> None:
    """``magicpoint``: resuming a checkpoint (train.py:55); ``adapt``: the finished
    phase's net (train.py:153)."""
    import torch

    work, marker = tmp_path / "work", tmp_path / "PWNED"
    work.mkdir()
    torch.save({"net": Payload(marker), "opt": {}, "meta": {}}, work / "magicpoint.ckpt")
    code = _call(["train", "superpoint", "--work", str(work), "--phases", phases,
                  "--mp-steps", "1", "--batch", "2", "--height", "64", "--width", "64",
                  "--adapt-images", "1", "--adapt-warps", "1", "--texture-size", "200"])
    assert not marker.exists(), "bench train superpoint ran code from --work"
    assert code == 1, code
    assert "magicpoint.ckpt" in capsys.readouterr().err


def test_hole3_ours_trainer_never_unpickles_its_checkpoint(tmp_path: Path) -> None:
    """methods/ours/fit.py:136, resuming a per-epoch checkpoint."""
    import argparse

    import torch

    from bench.errors import BenchError
    from methods.ours.fit import train_model

    ckpt, marker = tmp_path / "t.ckpt", tmp_path / "PWNED"
    torch.save({"run_key": "x", "model": Payload(marker)}, ckpt)
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (64, 32, 32)).astype(np.uint8)
    y = (np.arange(64) % 2).astype(np.uint8)
    args = argparse.Namespace(seed=0, epochs=1, patience=1, batch=32, lr=1e-3,
                              no_augment=True, fresh=False)
    raised: Exception | None = None
    try:
        train_model(x[:48], y[:48], x[48:], y[48:], args, ckpt, "t")
    except Exception as exc:  # noqa: BLE001 - asserted on below, after the marker
        raised = exc
    assert not marker.exists(), "the ours trainer ran code from its checkpoint"
    assert isinstance(raised, BenchError) and "t.ckpt" in str(raised), raised


# --- holes 4 and 5: a manifest's log name deleted / wrote folders outside the cache
_MANIFEST = """\
name: evil
defaults:
  motion: {{kind: line1d, speed_mps: 0.3, duration_s: 0.3, hover_s: 0.1, ramp_s: 0.1,
           amplitude_m: 0.2}}
  camera: {{width: 96, height: 64, fx: 200.0, fy: 200.0, cx: 48.0, cy: 32.0, rate_hz: 20.0}}
  scene: mat_eval
logs:
  - {{name: {name}}}
"""


def _victim(tmp_path: Path) -> Path:
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "thesis_draft.txt").write_text("years of work")
    return victim


def _generate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str) -> int | str:
    from bench.synth import phenomena

    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    man = tmp_path / "evil.yaml"
    man.write_text(_MANIFEST.format(name=json.dumps(name)))
    return _call(["datasets", "generate", str(man)])


def test_hole4_manifest_log_name_with_dotdot_stays_in_cache(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch,
                                                          capsys) -> None:
    victim = _victim(tmp_path)
    # the suite folder is cache/evil-<hash>: two levels up is tmp_path
    code = _generate(tmp_path, monkeypatch, "../../victim")
    assert (victim / "thesis_draft.txt").is_file(), "generation deleted a folder outside the cache"
    assert not (victim / "meta.json").exists(), "generation wrote outside the cache"
    assert code == 1, code
    assert "cannot name a file or folder" in capsys.readouterr().err


def test_hole5_manifest_absolute_log_name_writes_nowhere(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch,
                                                   capsys) -> None:
    victim = _victim(tmp_path)
    code = _generate(tmp_path, monkeypatch, str(victim))
    assert (victim / "thesis_draft.txt").is_file(), "generation deleted an absolute path"
    assert not (victim / "meta.json").exists(), "generation wrote to an absolute path"
    assert code == 1, code
    assert "cannot name a file or folder" in capsys.readouterr().err


# --- hole 6: `bench export` wrote outside --out for a log name holding ../
def test_hole6_export_stays_in_out(tmp_path: Path, capsys) -> None:
    log = make_tiny_log(tmp_path, n_frames=6)
    run = tmp_path / "run"
    assert main(["run", "--suite", str(log), "--out", str(run), *FAST]) == 0
    for p in (run / "results").glob("*.json"):
        r = json.loads(p.read_text())
        r["log"]["name"] = "../escaped"
        p.write_text(json.dumps(r))
    out = tmp_path / "run" / "x"
    before = {p for p in tmp_path.rglob("*")}
    code = _call(["export", str(run), "--format", "tum", "--out", str(out)])
    escaped = [p for p in tmp_path.rglob("*") if p not in before and out not in p.parents
               and p != out]
    assert not escaped, f"bench export wrote outside --out: {escaped}"
    assert code == 1, code
    assert "cannot name a file or folder" in capsys.readouterr().err


# --- from the rest of issue 28: a log that raises anything while opening is its own failure
def test_hole_lost_suite_a_log_raising_while_opening_fails_alone(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     capsys) -> None:
    from bench import runner

    logs = tmp_path / "logs"
    make_tiny_log(logs, name="a_bad", n_frames=6)
    make_tiny_log(logs, name="b_good", n_frames=6)
    real_open = runner.open_log

    def open_log(path, *a, **k):
        if Path(path).name == "a_bad":
            raise ZeroDivisionError("an unforeseen bug while opening")
        return real_open(path, *a, **k)

    monkeypatch.setattr(runner, "open_log", open_log)
    run = tmp_path / "run"
    code = _call(["run", "--suite", str(logs), "--out", str(run), *FAST])
    assert code == 3, code
    err = capsys.readouterr().err
    assert "FAILED" in err and "ZeroDivisionError" in err
    status = {json.loads(p.read_text())["log"]["name"]: json.loads(p.read_text())["status"]
              for p in (run / "results").glob("*.json")}
    assert status == {"a_bad": "failed", "b_good": "ok"}


def test_hole_lost_suite_text_format_version_fails_alone(tmp_path: Path, capsys) -> None:
    """Issue 28's case: ``format_version: "one"`` stopped the whole suite."""
    logs = tmp_path / "logs"
    bad = make_tiny_log(logs, name="a_bad", n_frames=6)
    make_tiny_log(logs, name="b_good", n_frames=6)
    meta = json.loads((bad / "meta.json").read_text())
    (bad / "meta.json").write_text(json.dumps({**meta, "format_version": "one"}))
    run = tmp_path / "run"
    code = _call(["run", "--suite", str(logs), "--out", str(run), *FAST])
    assert code == 3, code
    status = {json.loads(p.read_text())["log"]["path"]: json.loads(p.read_text())["status"]
              for p in (run / "results").glob("*.json")}
    assert status == {str(bad): "failed", str(logs / "b_good"): "ok"}


# --- beyond the six: the safe paths keep working, and the checks are the core's ---------
def test_trusted_old_pickles_load_and_convert_to_identical_results(tmp_path: Path,
                                                                   capsys) -> None:
    """An older run's own pickles: refused by default, loaded behind --trust-pickles, and
    converted once by `bench convert-measurements`; all three re-fuse to equal numbers."""
    from bench.measurements_io import decode

    log = make_tiny_log(tmp_path, n_frames=6)
    run = tmp_path / "run"
    assert main(["run", "--suite", str(log), "--out", str(run), *FAST]) == 0
    setting = ["--set", "fusion.cam_floor_px=0.9"]
    assert main(["refuse", str(run), "--out", str(tmp_path / "npz"), *setting]) == 0
    for p in (run / "measurements").glob("*.npz"):  # as an older version stored them
        rec = {**decode(p.read_bytes(), str(p)), "format": 1}
        p.with_suffix(".pkl").write_bytes(pickle.dumps(rec))
        p.unlink()
    assert main(["refuse", str(run), "--out", str(tmp_path / "no"), *setting]) == 1
    assert main(["refuse", str(run), "--out", str(tmp_path / "trusted"), *setting,
                 "--trust-pickles"]) == 0
    capsys.readouterr()
    assert main(["run", "--suite", str(log), "--out", str(run), *FAST, "--set",
                 "fusion.cam_floor_px=0.8", "--trust-pickles"]) == 0
    assert "1 re-fused from stored measurements" in capsys.readouterr().err
    assert main(["convert-measurements", str(run)]) == 1  # the flag is required
    assert main(["convert-measurements", str(run), "--trust-pickles"]) == 0
    assert not list((run / "measurements").glob("*.pkl"))
    assert main(["refuse", str(run), "--out", str(tmp_path / "converted"), *setting]) == 0

    def metrics(d: str) -> list:
        return [json.loads(p.read_text())["metrics"]
                for p in sorted((tmp_path / d / "results").glob("*.json"))]

    assert metrics("npz") == metrics("trusted") == metrics("converted") != []


def test_a_pickle_named_npz_is_refused(tmp_path: Path, capsys) -> None:
    log = make_tiny_log(tmp_path, n_frames=6)
    run, marker = tmp_path / "run", tmp_path / "PWNED"
    assert main(["run", "--suite", str(log), "--out", str(run), *FAST]) == 0
    for p in (run / "measurements").glob("*.npz"):
        p.write_bytes(pickle.dumps({"x": Payload(marker)}))
    capsys.readouterr()
    code = main(["refuse", str(run), "--out", str(tmp_path / "re"), "--set",
                 "fusion.cam_floor_px=0.9"])
    assert not marker.exists()
    assert code == 3 and "unreadable measurements file" in capsys.readouterr().err


def test_measurements_round_trip_exactly(tmp_path: Path) -> None:
    """Types, dtypes and shapes survive (a re-fused pass must equal a fresh one)."""
    from bench.estimator import Measurement
    from bench.measurements_io import MeasurementsError, decode, encode

    m = Measurement(t_ns=2**62, valid=True, disp_px=np.array([0.5, np.nan]),
                    points_px=np.arange(6, dtype=np.float32).reshape(3, 2),
                    scores=np.array([], np.float32), cov_disp_px2=np.eye(2),
                    diagnostics={"tau": 0.25, "n": np.int16(3), "f32": np.float32(0.1)},
                    extras={"candidates_px": np.zeros((0, 2)), 7: (1, "a", None)})
    rec = {"mkey": "k", "measurements": [m, Measurement.invalid(5)], "times_ns": [1, 2],
           "$odd": {"$nd": 1}, "flag": np.bool_(True)}
    back = decode(encode(rec), "x")
    got = back["measurements"][0]
    assert got.t_ns == 2**62 and type(got.t_ns) is int
    assert got.points_px.dtype == np.float32 and got.points_px.shape == (3, 2)
    assert np.array_equal(got.disp_px, m.disp_px, equal_nan=True)
    assert got.scores.dtype == np.float32 and got.scores.shape == (0,)
    assert type(got.diagnostics["tau"]) is float and type(got.diagnostics["n"]) is np.int16
    f32 = got.diagnostics["f32"]
    assert type(f32) is np.float32 and f32 == m.diagnostics["f32"]
    assert got.extras[7] == (1, "a", None) and got.extras["candidates_px"].shape == (0, 2)
    assert back["$odd"] == {"$nd": 1} and type(back["flag"]) is np.bool_
    assert back["measurements"][1] == Measurement.invalid(5)
    with pytest.raises(MeasurementsError, match="cannot store a PosixPath"):
        encode({"p": Path("x")})
    with pytest.raises(MeasurementsError, match="dtype object"):
        encode({"a": np.array([None])})


@pytest.mark.parametrize("name, ok", [
    ("line1d_0.5mps_normal", True), ("my_pkg.mod:Est", True), ("..", False), (".", False),
    ("", False), ("a/b", False), ("/etc", False), ("a\\b", False), ("a\x00b", False),
    ("tab\there", False), (" pad", False), ("x" * 129, False), (5, False)])
def test_safe_component(name, ok: bool) -> None:
    from bench.errors import BenchError
    from bench.names import is_safe_component, safe_component

    assert is_safe_component(name) is ok
    if ok:
        assert safe_component(name, "w") == name
    else:
        with pytest.raises(BenchError, match=r"^log name: "):
            safe_component(name, "log name")


def test_safe_child_refuses_a_link_out_of_its_folder(tmp_path: Path) -> None:
    from bench.names import UnsafeNameError, safe_child

    (tmp_path / "cache").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "cache" / "log").symlink_to(tmp_path / "elsewhere")
    assert safe_child(tmp_path / "cache", "new", "w") == tmp_path / "cache" / "new"
    with pytest.raises(UnsafeNameError, match="outside"):
        safe_child(tmp_path / "cache", "log", "w")


def test_hole_extra_a_result_key_is_one_file_name(tmp_path: Path, capsys) -> None:
    """A foreign result's key or mkey names files in the run folder: `../x` is refused."""
    log = make_tiny_log(tmp_path, n_frames=6)
    run = tmp_path / "run"
    assert main(["run", "--suite", str(log), "--out", str(run), *FAST]) == 0
    (p,) = (run / "results").glob("*.json")
    r = json.loads(p.read_text())
    p.write_text(json.dumps({**r, "mkey": "../../../elsewhere"}))
    capsys.readouterr()
    assert main(["refuse", str(run), "--out", str(tmp_path / "re"), "--set",
                 "fusion.cam_floor_px=0.9"]) == 1
    assert "cannot name a file or folder" in capsys.readouterr().err


def test_hole_extra_a_log_replaces_only_a_log(tmp_path: Path) -> None:
    """Writing a log over an existing folder that is not a log (a mistyped `bench import`
    destination) is refused; the folder is left as it was."""
    from bench.errors import LogError

    keep = tmp_path / "notes"
    keep.mkdir()
    (keep / "draft.txt").write_text("keep me")
    with pytest.raises(LogError, match="not an ofbench log folder"):
        make_tiny_log(tmp_path, name="notes", n_frames=3)
    assert (keep / "draft.txt").read_text() == "keep me"
    assert not (tmp_path / "notes.partial").exists()
    make_tiny_log(tmp_path, name="log", n_frames=3)
    make_tiny_log(tmp_path, name="log", n_frames=4)  # a log over a log: replaced
    assert len((tmp_path / "log" / "frames.csv").read_text().splitlines()) == 5
    (tmp_path / "empty").mkdir()
    make_tiny_log(tmp_path, name="empty", n_frames=3)  # an empty folder: replaced
    assert (tmp_path / "empty" / "meta.json").is_file()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(LogError, match="not an ofbench log folder"):
        make_tiny_log(tmp_path, name="link", n_frames=3)  # never through a link
    assert (tmp_path / "link").is_symlink() and not any((tmp_path / "elsewhere").iterdir())


def test_hole_extra_euroc_frame_names_stay_in_the_dataset(tmp_path: Path) -> None:
    """EuRoC's cam0/data.csv names image files: a name that climbs out of data/ is refused
    (the import would copy a file from elsewhere into a log meant to be shared)."""
    import shutil

    from bench.errors import LogError
    from bench.importers.euroc import read_euroc
    from tests.test_import_euroc import write_euroc

    src = write_euroc(tmp_path / "E")
    csv = src / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    t, name = lines[1].split(",")
    shutil.move(src / "mav0" / "cam0" / "data" / name, tmp_path / name)
    lines[1] = f"{t},../../../../{name}"  # data/ -> cam0 -> mav0 -> E -> tmp_path
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError, match="image file name"):
        read_euroc(src)


def test_hole_extra_scene_name_never_reads_outside_the_cache(tmp_path: Path) -> None:
    """A manifest's ``scene:`` names the cached texture file: only known scenes do."""
    import cv2

    from bench.errors import DatasetError
    from bench.synth.scenes import cached_scene_texture

    (tmp_path / "cache" / "textures").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "outside-8-v1.png"), np.full((8, 8), 7, np.uint8))
    with pytest.raises(DatasetError, match="unknown scene"):
        cached_scene_texture("../../outside", 8, cache_dir=tmp_path / "cache", version="1")


def _npz(**arrays) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _doc(record, version=2) -> np.ndarray:
    text = json.dumps({"schema": "ofbench-measurements", "version": version, "record": record})
    return np.frombuffer(text.encode(), np.uint8)


@pytest.mark.parametrize("data, match", [
    (b"", "unreadable"),
    (b"PK\x03\x04junk", "unreadable"),
    (pickle.dumps({"a": 1}), "unreadable"),
    (_npz(x=np.zeros(3)), "no 'record'"),
    (_npz(record=_doc({}), x=np.zeros(1)), "unexpected members"),
    (_npz(record=_doc({}), pool_0=np.array([None, 1], dtype=object)), "unreadable"),
    (_npz(record=_doc({}, version=1)), "format 1, this version reads 2"),
    (_npz(record=_doc({"a": {"$nd": [0, 0, [2**40, 2**40, 0]]}}), pool_0=np.zeros(3)),
     "corrupt"),
    (_npz(record=_doc({"a": {"$nd": [0, 2, [4]]}}), pool_0=np.zeros(3)), "past its pool"),
    (_npz(record=_doc({"m": {"$measurement": {"t_ns": 1, "valid": True, "x": 1}}})),
     "unknown measurement field 'x'"),
    (_npz(record=_doc([1])), "not a mapping"),
])
def test_hostile_measurement_files_are_one_line_errors(data: bytes, match: str) -> None:
    import io

    from bench.measurements_io import MeasurementsError, decode

    np.save(buf := io.BytesIO(), np.zeros(3))  # a plain .npy, too
    for blob in (data, buf.getvalue()):
        with pytest.raises(MeasurementsError, match=r"^F: ") as exc:
            decode(blob, "F")
        assert "\n" not in str(exc.value)
    with pytest.raises(MeasurementsError, match=match):
        decode(data, "F")


def test_hole_extra_a_stored_non_result_is_computed_again(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=6)
    run = tmp_path / "run"
    argv = ["run", "--suite", str(log), "--out", str(run), *FAST]
    assert main(argv) == 0
    for p in (run / "results").glob("*.json"):
        p.write_text("[1, 2]")
    assert main(argv) == 0
    (r,) = [json.loads(p.read_text()) for p in (run / "results").glob("*.json")]
    assert r["status"] == "ok"


def test_own_checkpoints_still_resume_under_weights_only(tmp_path: Path, capsys) -> None:
    """The trainers' own checkpoints (state dicts, optimiser state, plain metadata) load
    with ``weights_only=True``: ours resumes after its last epoch with the same weights."""
    import argparse

    import torch

    from methods.ours.fit import train_model

    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (96, 32, 32)).astype(np.uint8)
    y = (np.arange(96) % 2).astype(np.uint8)
    args = argparse.Namespace(seed=1, epochs=2, patience=5, batch=32, lr=1e-3,
                              no_augment=True, fresh=False)
    ckpt = tmp_path / "t.ckpt"
    first, hist, _ = train_model(x[:64], y[:64], x[64:], y[64:], args, ckpt, "t")
    capsys.readouterr()
    again, hist2, _ = train_model(x[:64], y[:64], x[64:], y[64:], args, ckpt, "t")
    assert "resuming after epoch 2" in capsys.readouterr().out
    assert hist2 == hist
    for a, b in zip(first.parameters(), again.parameters(), strict=True):
        assert torch.equal(a, b)
