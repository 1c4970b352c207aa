"""The bad-input corpus of issue 28, as data: one :class:`Case` per hostile input.

Each case builds its input under a fresh folder (logs from :func:`conftest.make_tiny_log`,
then broken; nothing is shipped), gives the ``bench`` arguments, and states the clear
outcome it must get: a one-line error (exit 1), a recorded failure (exit 3 and a
``FAILED`` line), a flag (a ``FLAGGED`` line), a warning, or argparse's exit 2.

``tests/test_bad_inputs_corpus.py`` asserts every outcome; ``scripts/bad_inputs_table.py``
runs the same cases against any checkout (``--root``) and writes docs/bad_inputs.md, so the
before / after table comes from these cases, not from typing.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from conftest import make_tiny_log

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ROOT / "benchmarks" / "baseline.json"
FAST = ["--methods", "fpc", "--no-progress", "--no-report", "--warmup", "1"]


@dataclass
class Ctx:
    """Where a case builds its input: ``tmp`` is its own, ``shared`` outlives it (caches)."""

    tmp: Path
    shared: Path
    env: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Case:
    id: str
    #: where it comes from: traceback / silent / vague / exit / lost (issue 28's corpus) or
    #: new (kinds the issue does not list)
    kind: str
    setup: Callable[[Ctx], list[str]]
    #: expected outcome: "error" (exit 1, one ``bench: error:`` line), "failed" (exit 3, a
    #: FAILED line), "flagged" (exit 0, a FLAGGED line), "warn" (exit 0, a warning line),
    #: "argparse" (exit 2), "check" (bench check-method's exit 3, the failed check shown)
    outcome: str
    message: str


@dataclass
class Outcome:
    code: int | None
    out: str
    err: str
    exc: str | None  # an exception that escaped ``main`` (a traceback for the user)

    def line(self, needle: str = "") -> str:
        """The stderr line that holds ``needle`` (the first non-empty one without it)."""
        lines = [ln.strip() for ln in self.err.splitlines() if ln.strip()]
        hit = [ln for ln in lines if needle and needle in ln]
        return (hit or lines or [""])[0]

    def summary(self) -> str:
        """How a user sees it, in one table cell."""
        if self.exc is not None:
            return f"traceback: {self.exc}"
        lines = [ln.strip() for ln in self.err.splitlines() if ln.strip()]
        key = [ln for ln in lines if ln.startswith(("bench: error", "FAILED", "FLAGGED",
                                                    "bench:", "warning", "note"))
               or "FAILED" in ln or "FLAGGED" in ln or "warning" in ln.lower()]
        if self.code == 0 and not key:
            return "exit 0, silent"
        text = (key or lines or ["(nothing on stderr)"])[0]
        return f"exit {self.code}: {text}"


def run_case(case: Case, tmp: Path, shared: Path) -> Outcome:
    """Build the case's input under ``tmp`` and run ``bench`` in this process."""
    from bench.cli import main

    ctx = Ctx(tmp=tmp, shared=shared)
    argv = case.setup(ctx)
    old_env = {k: os.environ.get(k) for k in ctx.env}
    os.environ.update(ctx.env)
    old_cwd = os.getcwd()
    os.chdir(tmp)
    out, err = io.StringIO(), io.StringIO()
    code, exc = None, None
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as e:  # argparse
                code = e.code if isinstance(e.code, int) else 1
            except Exception as e:  # noqa: BLE001 - what escapes is what the user sees
                last = traceback.extract_tb(e.__traceback__)[-1]
                first = (str(e).splitlines() or [""])[0][:120]
                exc = f"{type(e).__name__}: {first} ({Path(last.filename).name}:{last.lineno})"
    finally:
        os.chdir(old_cwd)
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return Outcome(code, out.getvalue(), err.getvalue(), exc)


def check(case: Case, o: Outcome) -> str | None:
    """None when ``o`` is the clear outcome the case asks for, else what is wrong."""
    if o.exc is not None:
        return f"traceback {o.exc}"
    if "Traceback" in o.err:
        return "a traceback on stderr"
    want = {"error": 1, "failed": 3, "flagged": 0, "warn": 0, "argparse": 2,
            "check": 3}[case.outcome]
    if o.code != want:
        return f"exit {o.code}, expected {want}: {o.summary()}"
    lines = [ln for ln in o.err.splitlines() if ln.strip()]
    if case.outcome == "error" and (len(lines) != 1
                                    or not lines[0].startswith("bench: error: ")):
        return f"not one error line: {lines}"
    tag = {"failed": "FAILED", "flagged": "FLAGGED"}.get(case.outcome)
    if tag and not any(tag in ln and case.message in ln for ln in lines):
        return f"no {tag} line with {case.message!r}: {lines}"
    if case.outcome == "check":  # bench check-method prints its checks on stdout
        return None if case.message in o.out else f"{case.message!r} not in {o.out[:300]!r}"
    if case.message not in o.err:
        return f"{case.message!r} not on stderr: {o.err.strip()[:400]}"
    return None


# --------------------------------------------------------------------------- helpers
def _log(ctx: Ctx, name: str = "tiny", n: int = 6, **kw) -> Path:
    return make_tiny_log(ctx.tmp, name=name, n_frames=n, **kw)


def _run(log: Path, ctx: Ctx, *extra: str) -> list[str]:
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "out"), *FAST, *extra]


def _json(path: Path, edit: Callable[[dict], object]) -> None:
    d = json.loads(path.read_text())
    new = edit(d)
    path.write_text(json.dumps(d if new is None else new))


def _calib(log: Path, section: str, key: str, value: object) -> None:
    def edit(d: dict) -> None:
        d[section][key] = value
    _json(log / "calib.json", edit)


def _csv_rows(path: Path, edit: Callable[[list[list[str]]], None]) -> None:
    lines = path.read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    edit(rows)
    path.write_text("\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n")


def _base_run(ctx: Ctx, name: str = "tiny") -> Path:
    """A copy of one finished ``bench run`` (fpc on a tiny log), made once per session."""
    cached = ctx.shared / f"run-{name}"
    if not (cached / "results.csv").is_file():
        from bench.cli import main

        log = make_tiny_log(ctx.shared / "logs", name=name, n_frames=6)
        with contextlib.redirect_stderr(io.StringIO()):
            assert main(["run", "--suite", str(log), "--out", str(cached), *FAST]) == 0
    dst = ctx.tmp / "run"
    shutil.copytree(cached, dst)
    return dst


def _calib_file(ctx: Ctx) -> Path:
    """A valid calib.json (a tiny log's) for the importers."""
    log = make_tiny_log(ctx.tmp / "calib-src", n_frames=2)
    return log / "calib.json"


def _read_only(ctx: Ctx) -> Path:
    """An existing folder this process cannot write to. Root writes through a mode of
    0o555, so as root it is a folder of sysfs, which nobody writes to."""
    if os.geteuid() == 0 and Path("/sys/kernel").is_dir():
        return Path("/sys/kernel")
    ro = ctx.tmp / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return ro


def _one(run: Path, sub: str) -> Path:
    return sorted((run / sub).iterdir())[0]


# --------------------------------------------------------------------------- cases
CASES: list[Case] = []


def case(id: str, kind: str, outcome: str, message: str):
    def deco(fn: Callable[[Ctx], list[str]]) -> Callable[[Ctx], list[str]]:
        CASES.append(Case(id, kind, fn, outcome, message))
        return fn
    return deco


# --- issue 28: a log that raises while opening stops the suite
@case("format_version \"one\" in the first log of a suite", "lost", "failed",
      "meta.json: format_version must be the integer 1, got 'one'")
def _(ctx):
    _log(ctx, "a")
    _log(ctx, "b")
    _json(ctx.tmp / "a" / "meta.json", lambda d: d.update(format_version="one"))
    return ["run", "--suite", str(ctx.tmp), "--out", str(ctx.tmp / "out"), *FAST]


# --- issue 28: tracebacks
@case("meta.json is a list", "traceback", "failed", "meta.json: must be a JSON object, got a list")
def _(ctx):
    log = _log(ctx)
    (log / "meta.json").write_text("[1, 2]")
    return _run(log, ctx)


@case("calib.json is a number", "traceback", "failed",
      "calib.json: must be a JSON object, got a number")
def _(ctx):
    log = _log(ctx)
    (log / "calib.json").write_text("42")
    return _run(log, ctx)


@case("frame stamp overflows int64", "traceback", "failed",
      "frames.csv: line 2: timestamp 99999999999999999999 does not fit in int64 ns")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "frames.csv", lambda r: r[0].__setitem__(0, "99999999999999999999"))
    return _run(log, ctx)


@case("frame stamp reads --170", "traceback", "failed",
      "frames.csv: line 2: timestamp '--170' is not an integer (ns)")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "frames.csv", lambda r: r[0].__setitem__(0, "--170"))
    return _run(log, ctx)


@case("IMU stamp reads --170", "traceback", "failed",
      "imu.csv: timestamp '--170' in data row 1 is not an integer (ns)")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "imu.csv", lambda r: r[0].__setitem__(0, "--170"))
    return _run(log, ctx)


@case("IMU stamp overflows int64", "traceback", "failed",
      "imu.csv: data row 1: timestamp 99999999999999999999 does not fit in int64 ns")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "imu.csv", lambda r: r[0].__setitem__(0, "99999999999999999999"))
    return _run(log, ctx)


@case("TUM stamp 1e400", "traceback", "error", "est.txt:1: timestamp 1e400 is not finite")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "est.txt").write_text("1e400 0 0 1 0 0 0 1\n1.1 0 0 1 0 0 0 1\n")
    return ["evaluate", str(log), str(ctx.tmp / "est.txt")]


@case("a text file given as .mat", "traceback", "error", "x.mat: not a readable MATLAB file")
def _(ctx):
    (ctx.tmp / "x.mat").write_text("hello, not matlab\n")
    (ctx.tmp / "map.yaml").write_text("camera: {time: cam_time, images: frames/}\n"
                                      "imu: {var: imu, gyro: [0, 1, 2], accel: [3, 4, 5]}\n"
                                      "mocap: {var: pose}\n")
    return ["import", "matlab", str(ctx.tmp / "x.mat"), str(ctx.tmp / "dst"), "--calib",
            str(_calib_file(ctx)), "--mapping", str(ctx.tmp / "map.yaml")]


@case("bench new-method with a 300-character name", "traceback", "error",
      "method name 'aaaa")
def _(ctx):
    return ["new-method", "a" * 300]


@case("bench new-method where a file has the target's name", "traceback", "error",
      "bench-clash: exists and is a file")
def _(ctx):
    (ctx.tmp / "bench-clash").write_text("mine")
    return ["new-method", "clash", "--dir", str(ctx.tmp)]


@case("a result JSON that is a list", "traceback", "warn",
      "not a result (a JSON list, not an object); skipped")
def _(ctx):
    run = _base_run(ctx)
    _make_second_result(run, [1, 2, 3])
    return ["report", str(run)]


@case("a result JSON that lacks fields", "traceback", "warn",
      "lacks the field(s) log, method; skipped")
def _(ctx):
    run = _base_run(ctx)
    _make_second_result(run, {"key": "ffff", "status": "ok"})
    return ["report", str(run)]


@case("a truncated series/*.npz in bench report --figures", "traceback", "warn",
      ".npz: unreadable per-frame series")
def _(ctx):
    run = _base_run(ctx)
    p = _one(run, "series")
    p.write_bytes(p.read_bytes()[:100])
    return ["report", str(run), "--figures"]


@case("a truncated series/*.npz in bench export", "traceback", "error",
      ".npz: unreadable per-frame series")
def _(ctx):
    run = _base_run(ctx)
    p = _one(run, "series")
    p.write_bytes(p.read_bytes()[:100])
    return ["export", str(run), "--format", "tum", "--out", str(ctx.tmp / "x")]


@case("a read-only --out", "traceback", "error", "cannot write to the run folder")
def _(ctx):
    log = _log(ctx)
    return ["run", "--suite", str(log), "--out", str(_read_only(ctx)), *FAST]


@case("realtime report of a log named ../X", "traceback", "failed",
      "meta.json: name: '../X' cannot name a file or folder")
def _(ctx):
    log = _log(ctx)
    _json(log / "meta.json", lambda d: d.update(name="../X"))
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "out"), "--methods", "fpc",
            "--no-progress", "--realtime"]


# --- issue 28: silent acceptances
@case("every range reading negative", "silent", "failed",
      "range.csv: range_m is negative in data row 1")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "range.csv", lambda rows: [r.__setitem__(1, "-1.0") for r in rows])
    return _run(log, ctx)


@case("an IMU that stops after the first frame", "silent", "failed",
      "imu.csv: IMU samples end at")
def _(ctx):
    log = _log(ctx, n=12)
    t0 = int((log / "frames.csv").read_text().splitlines()[1].split(",")[0])
    _csv_rows(log / "imu.csv", lambda rows: rows.__setitem__(
        slice(None), [r for r in rows if int(r[0]) <= t0]))
    return _run(log, ctx)


@case("format_version 0", "silent", "failed", "meta.json: format_version must be the integer 1, "
      "got 0")
def _(ctx):
    log = _log(ctx)
    _json(log / "meta.json", lambda d: d.update(format_version=0))
    return _run(log, ctx)


@case("format_version missing", "silent", "failed", "meta.json: no format_version")
def _(ctx):
    log = _log(ctx)
    _json(log / "meta.json", lambda d: d.pop("format_version") and None)
    return _run(log, ctx)


@case("bench report with a truncated result", "silent", "warn",
      ".json: unreadable result (invalid JSON")
def _(ctx):
    run = _base_run(ctx)
    p = _one(run, "results")
    _make_second_result(run, None)
    q = sorted(p.parent.glob("*.json"))[-1]
    q.write_text(p.read_text()[:50])
    return ["report", str(run)]


@case("bench refuse RUN --out RUN", "silent", "error", "--out must be another folder than RUN_DIR")
def _(ctx):
    run = _base_run(ctx)
    return ["refuse", str(run), "--out", str(run), "--set", "fusion.derotation=thesis"]


@case("bench perf compare on an empty benchmark file", "silent", "error",
      "holds no benchmarks")
def _(ctx):
    (ctx.tmp / "perf.json").write_text(json.dumps({"benchmarks": []}))
    return ["perf", "compare", str(ctx.tmp / "perf.json"), "--baseline", str(BASELINE)]


@case("bench new-method fpc (a built-in's name)", "silent", "error",
      "method name 'fpc' is taken (built-in: methods.fpc:")
def _(ctx):
    return ["new-method", "fpc", "--dir", str(ctx.tmp)]


# --- issue 28: vague messages
@case("NaN fx in calib.json", "vague", "failed", "calib.json: camera.fx must be a positive "
      "finite number, got nan")
def _(ctx):
    log = _log(ctx)
    _calib(log, "camera", "fx", float("nan"))
    return _run(log, ctx)


@case("NaN cx in calib.json", "vague", "failed", "calib.json: camera.cx must be a finite number, "
      "got nan")
def _(ctx):
    log = _log(ctx)
    _calib(log, "camera", "cx", float("nan"))
    return _run(log, ctx)


@case("range all 0", "vague", "failed", "range.csv: every reading is 0 m")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "range.csv", lambda rows: [r.__setitem__(1, "0.0") for r in rows])
    return _run(log, ctx)


@case("text IMU noise in calib.json", "vague", "failed",
      "calib.json: imu.gyro_noise_density must be a positive finite number, got 'loud'")
def _(ctx):
    log = _log(ctx)
    _calib(log, "imu", "gyro_noise_density", "loud")
    return _run(log, ctx)


@case("negative IMU noise in calib.json", "vague", "failed",
      "calib.json: imu.accel_noise_density must be a positive finite number, got -0.002")
def _(ctx):
    log = _log(ctx)
    _calib(log, "imu", "accel_noise_density", -0.002)
    return _run(log, ctx)


@case("a 3-element distortion in calib.json", "vague", "failed",
      "calib.json: camera.distortion must hold 5 numbers (k1 k2 p1 p2 k3; OpenCV also takes "
      "4, 8, 12 or 14), got 3")
def _(ctx):
    log = _log(ctx)
    _calib(log, "camera", "distortion", [0.1, 0.0, 0.0])
    return _run(log, ctx)


@case("gyro 1e200 in imu.csv", "vague", "failed",
      "imu.csv: gyro_x_radps = 1e+200 in data row 3 is beyond any IMU's range")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "imu.csv", lambda rows: rows[2].__setitem__(1, "1e200"))
    return _run(log, ctx)


@case("a plug-in returning a NaN displacement", "vague", "failed",
      "tests.bad_plugins:NanDisp broke the Measurement contract: disp_px = [nan, 0.0]")
def _(ctx):
    log = _log(ctx)
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "out"), "--methods",
            "tests.bad_plugins:NanDisp", "--no-progress", "--no-report", "--warmup", "1"]


@case("a plug-in returning a wrong-shaped flow", "vague", "failed",
      "tests.bad_plugins:BadFlow broke the Measurement contract: flow_px must have "
      "shape (N, 2), got (3, 3)")
def _(ctx):
    log = _log(ctx)
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "out"), "--methods",
            "tests.bad_plugins:BadFlow", "--no-progress", "--no-report", "--warmup", "1"]


@case("a truncated measurements file", "vague", "failed", "measurements/")
def _(ctx):
    run = _base_run(ctx)
    p = _one(run, "measurements")
    p.write_bytes(p.read_bytes()[:40])
    return ["refuse", str(run), "--out", str(ctx.tmp / "re"), "--set",
            "fusion.derotation=thesis"]


@case("bench refuse of an unknown method", "vague", "error",
      "no results of method(s) nosuch (it has: fpc)")
def _(ctx):
    run = _base_run(ctx)
    return ["refuse", str(run), "--out", str(ctx.tmp / "re"), "--methods", "nosuch"]


# --- issue 28: exit codes
@case("--set fpc.crop=-5.0", "exit", "error", "fpc.crop must be")
def _(ctx):
    log = _log(ctx)
    return _run(log, ctx, "--set", "fpc.crop=-5.0")


@case("an unknown option (argparse)", "exit", "argparse", "unrecognized arguments")
def _(ctx):
    return ["run", "--no-such-option"]


def _make_second_result(run: Path, body: object) -> None:
    """Drop a second result file beside the run's good one (``None``: a copy of it)."""
    good = _one(run, "results")
    text = good.read_text() if body is None else json.dumps(body)
    (run / "results" / "ffff000000000000.json").write_text(text)


def _png(ctx: Ctx, log: Path, i: int, data: bytes) -> None:
    (log / "frames" / f"{i:06d}.png").write_bytes(data)


# --------------------------------------------------------------------------- new kinds
@case("an empty folder given as the suite", "new", "error",
      "neither a log folder (no meta.json) nor a folder of log folders")
def _(ctx):
    (ctx.tmp / "empty").mkdir()
    return ["run", "--suite", str(ctx.tmp / "empty"), *FAST]


@case("an empty frames/ folder", "new", "failed", "000000.png: missing frame")
def _(ctx):
    log = _log(ctx)
    shutil.rmtree(log / "frames")
    (log / "frames").mkdir()
    return _run(log, ctx)


@case("a zero-byte PNG", "new", "failed", "000003.png: not a PNG file")
def _(ctx):
    log = _log(ctx)
    _png(ctx, log, 3, b"")
    return _run(log, ctx)


@case("frames of mixed sizes", "new", "failed", "000002.png: frame is 80x50, calib.json says "
      "160x100")
def _(ctx):
    import cv2

    log = _log(ctx)
    cv2.imwrite(str(log / "frames" / "000002.png"), np.zeros((50, 80), np.uint8))
    return _run(log, ctx)


@case("a 16-bit frame", "new", "failed", "000001.png: frame is a 16-bit grayscale PNG")
def _(ctx):
    import cv2

    log = _log(ctx)
    cv2.imwrite(str(log / "frames" / "000001.png"), np.zeros((100, 160), np.uint16))
    return _run(log, ctx)


@case("a JPEG named .png", "new", "failed", "000002.png: not a PNG file")
def _(ctx):
    import cv2

    log = _log(ctx)
    ok, buf = cv2.imencode(".jpg", np.zeros((100, 160), np.uint8))
    _png(ctx, log, 2, buf.tobytes())
    return _run(log, ctx)


@case("duplicate frame timestamps", "new", "failed", "frames.csv: duplicate timestamp")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "frames.csv", lambda r: r[2].__setitem__(0, r[1][0]))
    return _run(log, ctx)


@case("frame timestamps going backwards", "new", "failed", "frames.csv: non-monotonic timestamp")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "frames.csv", lambda r: r.__setitem__(slice(1, 3), [r[2], r[1]]))
    return _run(log, ctx)


@case("NaN in the mocap positions", "new", "failed",
      "groundtruth.csv: NaN or infinite value in data row 4")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "groundtruth.csv", lambda r: r[3].__setitem__(1, "nan"))
    return _run(log, ctx)


@case("a zero quaternion in the mocap", "new", "failed",
      "groundtruth.csv: quaternion not unit norm in data row 2")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "groundtruth.csv", lambda r: r[1].__setitem__(
        slice(4, 8), ["0", "0", "0", "0"]))
    return _run(log, ctx)


@case("ground truth that ends before the frames", "new", "failed",
      "groundtruth.csv: ground truth spans")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "groundtruth.csv", lambda r: r.__setitem__(slice(None), r[:5]))
    return _run(log, ctx)


@case("a frames.csv row naming ../ outside frames/", "new", "failed",
      "frames.csv: line 3: '../meta.json' cannot name a file or folder")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "frames.csv", lambda r: r[1].__setitem__(1, "../meta.json"))
    return _run(log, ctx)


@case("a frames/ symlink loop", "new", "failed", "000000.png: missing frame")
def _(ctx):
    log = _log(ctx)
    shutil.rmtree(log / "frames")
    (log / "frames").symlink_to(log / "frames")
    return _run(log, ctx)


@case("a frame that is a folder", "new", "failed", "000004.png: missing frame")
def _(ctx):
    log = _log(ctx)
    (log / "frames" / "000004.png").unlink()
    (log / "frames" / "000004.png").mkdir()
    return _run(log, ctx)


@case("imu.csv with a missing column", "new", "failed", "imu.csv: header")
def _(ctx):
    log = _log(ctx)
    lines = (log / "imu.csv").read_text().splitlines()
    (log / "imu.csv").write_text("\n".join(",".join(ln.split(",")[:-1]) for ln in lines))
    return _run(log, ctx)


@case("imu.csv with a short row", "new", "failed",
      "imu.csv: malformed row: data row 5 has 3 fields, the header has 7")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "imu.csv", lambda r: r.__setitem__(4, r[4][:3]))
    return _run(log, ctx)


@case("imu.csv in UTF-16", "new", "failed", "imu.csv: unreadable")
def _(ctx):
    log = _log(ctx)
    (log / "imu.csv").write_bytes((log / "imu.csv").read_text().encode("utf-16"))
    return _run(log, ctx)


@case("meta.json that is not UTF-8", "new", "failed", "meta.json: invalid JSON")
def _(ctx):
    log = _log(ctx)
    (log / "meta.json").write_bytes(b'{"name": "\xff\xfe"}')
    return _run(log, ctx)


@case("a range column of text", "new", "failed", "range.csv: malformed row or non-numeric value")
def _(ctx):
    log = _log(ctx)
    _csv_rows(log / "range.csv", lambda r: r[2].__setitem__(1, "high"))
    return _run(log, ctx)


@case("a 'none' range sensor with readings", "new", "failed",
      "range.csv: 3 readings, but calib.json's range.model is \"none\"")
def _(ctx):
    log = _log(ctx)
    _calib(log, "range", "model", "none")
    _csv_rows(log / "range.csv", lambda r: r.__setitem__(slice(None), r[:3]))
    return _run(log, ctx)


@case("zero camera width in calib.json", "new", "failed",
      "calib.json: camera.width must be a positive integer, got 0")
def _(ctx):
    log = _log(ctx)
    _calib(log, "camera", "width", 0)
    return _run(log, ctx)


@case("an unknown calib.json field", "new", "failed",
      "calib.json: unknown field imu.gyro_nois (imu has: ")
def _(ctx):
    log = _log(ctx)
    _calib(log, "imu", "gyro_nois", 1e-4)
    return _run(log, ctx)


@case("R_body_camera not a rotation", "new", "failed",
      "calib.json: camera.R_body_camera is not a proper rotation")
def _(ctx):
    log = _log(ctx)
    _calib(log, "camera", "R_body_camera", [[1, 0, 0], [0, 1, 0], [0, 0, -1]])
    return _run(log, ctx)


@case("a log whose name holds unicode and spaces", "new", "flagged", "")
def _(ctx):
    # A name that is a fine file name runs normally; only the flag tally matters here.
    log = _log(ctx, "vuelo ñ 1")
    _calib(log, "range", "model", "none")
    (log / "range.csv").write_text("t_ns,range_m\n")
    return _run(log, ctx)


@case("a meta name with a control character", "new", "failed",
      "meta.json: name: 'a\\nb' cannot name a file or folder")
def _(ctx):
    log = _log(ctx)
    _json(log / "meta.json", lambda d: d.update(name="a\nb"))
    return _run(log, ctx)


@case("two logs with the same meta name", "new", "error",
      "two logs are named 'same' in their meta.json")
def _(ctx):
    for n in ("a", "b"):
        log = _log(ctx, n)
        _json(log / "meta.json", lambda d: d.update(name="same"))
    return ["run", "--suite", str(ctx.tmp), "--out", str(ctx.tmp / "out"), *FAST]


@case("a huge --rate", "new", "error", "--rate must be at most 10000 Hz, got 1e+12")
def _(ctx):
    log = _log(ctx)
    return _run(log, ctx, "--realtime", "--rate", "1e12")


@case("--rate inf", "new", "error", "--rate must be a positive number of Hz, got inf")
def _(ctx):
    log = _log(ctx)
    return _run(log, ctx, "--realtime", "--rate", "inf")


@case("--set with a NaN value", "new", "error", "fusion.cam_floor_px must be")
def _(ctx):
    log = _log(ctx)
    return _run(log, ctx, "--set", "fusion.cam_floor_px=nan")


@case("--set without =", "new", "error", "--set expects section.key=value, got 'fpc.crop'")
def _(ctx):
    log = _log(ctx)
    return _run(log, ctx, "--set", "fpc.crop")


@case("a --config file that is a list", "new", "error",
      "c.yaml: config must map section names to key: value mappings")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "c.yaml").write_text("- 1\n- 2\n")
    return _run(log, ctx, "--config", str(ctx.tmp / "c.yaml"))


@case("a --config file that does not exist", "new", "error", "nope.yaml: config file not found")
def _(ctx):
    log = _log(ctx)
    return _run(log, ctx, "--config", str(ctx.tmp / "nope.yaml"))


@case("an unknown method", "new", "error", "unknown method 'nosuch'")
def _(ctx):
    log = _log(ctx)
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "out"), "--methods", "nosuch",
            "--no-progress", "--no-report"]


@case("an empty --methods", "new", "error", "no methods selected")
def _(ctx):
    log = _log(ctx)
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "out"), "--methods", ",",
            "--no-progress", "--no-report"]


@case("a dotted plug-in path that does not import", "new", "failed",
      "no_such_pkg_xyz.mod:Est")
def _(ctx):
    log = _log(ctx)
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "out"), "--methods",
            "no_such_pkg_xyz.mod:Est", "--no-progress", "--no-report", "--warmup", "1"]


@case("--out that is an existing file", "new", "error", "f: cannot create the run directory")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "f").write_text("x")
    return ["run", "--suite", str(log), "--out", str(ctx.tmp / "f"), *FAST]


@case("bench report of a folder that is no run", "new", "error", "no results")
def _(ctx):
    (ctx.tmp / "nothing").mkdir()
    return ["report", str(ctx.tmp / "nothing")]


@case("bench report --diff of one run with itself missing", "new", "error", "no such run")
def _(ctx):
    run = _base_run(ctx)
    return ["report", "--diff", str(run), str(ctx.tmp / "gone")]


@case("bench export to a read-only folder", "new", "error", "cannot create the export folder")
def _(ctx):
    run = _base_run(ctx)
    return ["export", str(run), "--format", "tum", "--out", str(_read_only(ctx) / "x")]


@case("bench refuse of a run without measurements", "new", "failed",
      "no stored measurements for")
def _(ctx):
    run = _base_run(ctx)
    shutil.rmtree(run / "measurements")
    return ["refuse", str(run), "--out", str(ctx.tmp / "re"), "--set",
            "fusion.derotation=thesis"]


@case("an empty TUM file", "new", "error", "est.txt: no poses")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "est.txt").write_text("# nothing\n")
    return ["evaluate", str(log), str(ctx.tmp / "est.txt")]


@case("a TUM file with 5 columns", "new", "error", "est.txt:1: expected 8 fields")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "est.txt").write_text("1.0 0 0 1 0\n1.1 0 0 1 0\n")
    return ["evaluate", str(log), str(ctx.tmp / "est.txt")]


@case("a TUM file that does not overlap the ground truth", "new", "error",
      "no estimate sample could be paired with ground truth")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "est.txt").write_text("100.0 0 0 1 0 0 0 1\n100.1 0 0 1 0 0 0 1\n")
    return ["evaluate", str(log), str(ctx.tmp / "est.txt")]


@case("a manifest that is empty", "new", "error", "e.yaml: a suite manifest must be a mapping")
def _(ctx):
    (ctx.tmp / "e.yaml").write_text("")
    ctx.env["OFBENCH_CACHE"] = str(ctx.tmp / "cache")
    return ["datasets", "generate", str(ctx.tmp / "e.yaml")]


@case("a manifest log with a negative speed", "new", "error",
      "suite m, log line1d: trajectory needs speed >= 0")
def _(ctx):
    (ctx.tmp / "m.yaml").write_text("defaults: {motion: {kind: line1d, speed_mps: -1, "
                                    "duration_s: 1.0}}\n")
    ctx.env["OFBENCH_CACHE"] = str(ctx.tmp / "cache")
    return ["datasets", "generate", str(ctx.tmp / "m.yaml")]


@case("a manifest with an unknown scene", "new", "error", "unknown scene 'marble'")
def _(ctx):
    (ctx.tmp / "m.yaml").write_text("defaults: {scene: marble, motion: {kind: line1d, "
                                    "speed_mps: 0.5, duration_s: 1.0}}\n")
    ctx.env["OFBENCH_CACHE"] = str(ctx.tmp / "cache")
    return ["datasets", "generate", str(ctx.tmp / "m.yaml")]


@case("OFBENCH_SUITES pointing at a missing folder", "new", "error",
      "OFBENCH_SUITES=")
def _(ctx):
    ctx.env["OFBENCH_SUITES"] = str(ctx.tmp / "nowhere")
    return ["run", "--suite", "default", *FAST]


@case("bench import folder of an empty images folder", "new", "error",
      "images: no image files (.png, ")
def _(ctx):
    (ctx.tmp / "images").mkdir()
    (ctx.tmp / "traj.txt").write_text("0 0 0 1 0 0 0 1\n1 0 0 1 0 0 0 1\n")
    return ["import", "folder", str(ctx.tmp / "images"), str(ctx.tmp / "dst"), "--mocap",
            str(ctx.tmp / "traj.txt"), "--rate", "30", "--calib", str(_calib_file(ctx))]


@case("bench import folder with --rate 0", "new", "error",
      "camera rate must be a positive number of Hz, got 0.0")
def _(ctx):
    import cv2

    (ctx.tmp / "images").mkdir()
    for i in range(3):
        cv2.imwrite(str(ctx.tmp / "images" / f"{i}.png"), np.zeros((100, 160), np.uint8))
    (ctx.tmp / "traj.txt").write_text("0 0 0 1 0 0 0 1\n1 0 0 1 0 0 0 1\n")
    return ["import", "folder", str(ctx.tmp / "images"), str(ctx.tmp / "dst"), "--mocap",
            str(ctx.tmp / "traj.txt"), "--rate", "0", "--calib", str(_calib_file(ctx))]


@case("bench perf compare of a missing file", "new", "error", "nope.json")
def _(ctx):
    return ["perf", "compare", str(ctx.tmp / "nope.json")]


@case("bench check-method of an unknown method", "new", "error", "unknown method 'nosuch'")
def _(ctx):
    return ["check-method", "nosuch"]


@case("bench new-method with an upper-case name", "new", "error",
      "must be a lower-case Python identifier")
def _(ctx):
    return ["new-method", "MyFlow", "--dir", str(ctx.tmp)]


@case("--logs naming no log of the suite", "new", "error", "has no log 'nosuch' (it has: a, b)")
def _(ctx):
    _log(ctx, "a")
    _log(ctx, "b")
    return ["run", "--suite", str(ctx.tmp), "--logs", "nosuch", "--out", str(ctx.tmp / "out"),
            *FAST]


@case("R_body_camera given as text", "new", "failed",
      "calib.json: camera.R_body_camera must be a finite array of shape (3, 3)")
def _(ctx):
    log = _log(ctx)
    _calib(log, "camera", "R_body_camera", "identity")
    return _run(log, ctx)


@case("calib.json without cx", "new", "failed", "calib.json: camera.cx is missing")
def _(ctx):
    log = _log(ctx)
    _json(log / "calib.json", lambda d: d["camera"].pop("cx") and None)
    return _run(log, ctx)


@case("a 200-character log name", "new", "failed", "cannot name a file or folder (longer than")
def _(ctx):
    log = _log(ctx)
    _json(log / "meta.json", lambda d: d.update(name="n" * 200))
    return _run(log, ctx)


@case("groundtruth.csv with only its header", "new", "failed", "groundtruth.csv: no data rows")
def _(ctx):
    log = _log(ctx)
    p = log / "groundtruth.csv"
    p.write_text(p.read_text().splitlines()[0] + "\n")
    return _run(log, ctx)


@case("a --suite that is a dangling symbolic link", "new", "error", "no such log folder")
def _(ctx):
    (ctx.tmp / "link").symlink_to(ctx.tmp / "gone")
    return ["run", "--suite", str(ctx.tmp / "link"), *FAST]


@case("a manifest whose name template needs a missing key", "new", "error",
      "name template needs")
def _(ctx):
    (ctx.tmp / "m.yaml").write_text("name: \"{motion.nosuch}\"\ndefaults: {motion: {kind: "
                                    "line1d, speed_mps: 0.5, duration_s: 1.0}}\n")
    ctx.env["OFBENCH_CACHE"] = str(ctx.tmp / "cache")
    return ["datasets", "generate", str(ctx.tmp / "m.yaml")]


@case("a manifest with two logs of one name", "new", "error", "duplicate log names")
def _(ctx):
    (ctx.tmp / "m.yaml").write_text("defaults: {motion: {kind: line1d, speed_mps: 0.5, "
                                    "duration_s: 1.0}}\nlogs:\n  - {name: x}\n  - {name: x}\n")
    ctx.env["OFBENCH_CACHE"] = str(ctx.tmp / "cache")
    return ["datasets", "generate", str(ctx.tmp / "m.yaml")]


@case("a manifest path that is a folder", "new", "error", "no such suite manifest")
def _(ctx):
    (ctx.tmp / "d.yaml").mkdir()
    return ["datasets", "generate", str(ctx.tmp / "d.yaml")]


@case("a sweep grid without values", "new", "error", "--grid")
def _(ctx):
    log = _log(ctx)
    return ["sweep", "--grid", "fpc.crop", "--suite", str(log), "--out", str(ctx.tmp / "s")]


@case("a sweep grid value of the wrong type", "new", "error", "fpc.crop must be")
def _(ctx):
    log = _log(ctx)
    return ["sweep", "--grid", "fpc.crop=big,small", "--suite", str(log), "--out",
            str(ctx.tmp / "s")]


@case("bench check-method of a class that is no estimator", "new", "check",
      "FAIL  interface  unavailable: bench.errors:BenchError is not a "
      "bench.estimator.VelocityEstimator subclass")
def _(ctx):
    return ["check-method", "bench.errors:BenchError"]


@case("bench train of an unknown method", "new", "error", "unknown method 'nosuch'")
def _(ctx):
    return ["train", "nosuch"]


@case("bench import euroc of an empty folder", "new", "error", "mav0")
def _(ctx):
    (ctx.tmp / "euroc").mkdir()
    return ["import", "euroc", str(ctx.tmp / "euroc"), str(ctx.tmp / "dst")]


@case("bench import folder with a mocap file that is no Motive CSV", "new", "error", "m.csv")
def _(ctx):
    import cv2

    (ctx.tmp / "images").mkdir()
    for i in range(3):
        cv2.imwrite(str(ctx.tmp / "images" / f"{i}.png"), np.zeros((100, 160), np.uint8))
    (ctx.tmp / "m.csv").write_text("a,b,c\n1,2,3\n")
    return ["import", "folder", str(ctx.tmp / "images"), str(ctx.tmp / "dst"), "--mocap",
            str(ctx.tmp / "m.csv"), "--rate", "30", "--calib", str(_calib_file(ctx))]


@case("bench evaluate of an EuRoC CSV with a wrong header", "new", "error", "est.csv")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "est.csv").write_text("#time,x,y\n1,2,3\n")
    return ["evaluate", str(log), str(ctx.tmp / "est.csv")]


@case("bench report --html into a read-only folder", "new", "error", "report.html")
def _(ctx):
    run = _base_run(ctx)
    return ["report", str(run), "--html", str(_read_only(ctx) / "report.html")]


@case("bench report --diff where one run holds a broken result", "new", "warn",
      "not a result (a JSON list, not an object); skipped")
def _(ctx):
    run = _base_run(ctx)
    other = ctx.tmp / "other"
    shutil.copytree(run, other)
    _make_second_result(other, [1])
    return ["report", "--diff", str(run), str(other)]


@case("a --config JSON with NaN", "new", "error", "fusion.cam_floor_px must be")
def _(ctx):
    log = _log(ctx)
    (ctx.tmp / "c.json").write_text('{"fusion": {"cam_floor_px": NaN}}')
    return _run(log, ctx, "--config", str(ctx.tmp / "c.json"))
