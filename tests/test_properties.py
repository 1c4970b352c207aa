"""Property-based tests (hypothesis): the log reader, trajectory readers and config parser.

Random corruption of any file of a small log, random trajectory text, random ``--set``
items and config files: each gives a valid result or one clear error line (naming the
file, for logs), never a traceback from deep inside numpy, pandas or json.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from conftest import make_tiny_log
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.config import load_file, parse_set
from bench.errors import BenchError, LogError, ParameterError
from bench.logio import open_log
from bench.trajectory import Trajectory
from bench.trajio import read_euroc, read_tum, write_euroc, write_tum

LOG_FILES = ("meta.json", "calib.json", "frames.csv", "imu.csv", "range.csv",
             "groundtruth.csv", "frames/000002.png")
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def pristine_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_log(tmp_path_factory.mktemp("pristine"), n_frames=5)


def _corrupt(data: bytes, op: str, pos_frac: float, payload: bytes) -> bytes:
    pos = int(pos_frac * len(data))
    if op == "truncate":
        return data[:pos]
    if op == "flip":
        return data[:pos] + bytes([data[pos] ^ 0xFF]) + data[pos + 1:] if data else payload
    if op == "insert":
        return data[:pos] + payload + data[pos:]
    if op == "overwrite":
        return data[:pos] + payload + data[pos + len(payload):]
    lines = data.split(b"\n")
    i = min(int(pos_frac * len(lines)), len(lines) - 1)
    if op == "drop_line":
        return b"\n".join(lines[:i] + lines[i + 1:])
    if op == "dup_line":
        return b"\n".join(lines[:i + 1] + lines[i:])
    return b"\n".join(lines[:i] + [payload] + lines[i + 1:])  # replace_line


@SETTINGS
@given(target=st.sampled_from(LOG_FILES),
       op=st.sampled_from(("truncate", "flip", "insert", "overwrite", "drop_line", "dup_line",
                           "replace_line")),
       pos_frac=st.floats(0, 1, exclude_max=True),
       payload=st.one_of(st.binary(min_size=1, max_size=12),
                         st.sampled_from([b"nan", b"-1", b"1e400", b",", b"\"x\"", b"{}",
                                          b"[]", b"null", b"1,2", b"\xff\xfe", b"  "])))
def test_corrupt_log_opens_or_fails_naming_the_file(pristine_log: Path, target: str, op: str,
                                                    pos_frac: float, payload: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log"
        shutil.copytree(pristine_log, log)
        f = log / target
        f.write_bytes(_corrupt(f.read_bytes(), op, pos_frac, payload))
        try:
            opened = open_log(log)
            for _ in opened.iter_frames():  # pixels are checked when streamed
                pass
        except LogError as exc:
            text = str(exc)
            assert "\n" not in text and text
            # the error names the file it is about (frames.csv may point at a frame file)
            names = {target.split("/")[-1]} | ({"frames"} if target == "frames.csv" else set())
            assert any(n in text for n in names) or "groundtruth.csv" in text, (target, text)
        else:
            assert len(opened) >= 2


_TUM_LINE = st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                               st.sampled_from(["", "x", "1e", "-", "#", ","])),
                     min_size=0, max_size=10).map(" ".join)


@SETTINGS
@given(lines=st.lists(st.one_of(_TUM_LINE, st.text(max_size=30)), max_size=6),
       reader=st.sampled_from([read_tum, read_euroc]), sep=st.sampled_from([" ", ","]))
def test_trajectory_readers_return_or_raise_bench_error(tmp_path: Path, lines, reader,
                                                        sep) -> None:
    f = tmp_path / "traj.txt"
    f.write_bytes("\n".join(ln.replace(" ", sep) for ln in lines)
                  .encode("utf-8", "surrogatepass"))
    try:
        traj = reader(f)
    except BenchError as exc:
        assert "\n" not in str(exc)
    else:
        assert len(traj) >= 1 and np.all(np.diff(traj.t_ns) > 0)
        assert np.allclose(np.linalg.norm(traj.q_world_body, axis=1), 1.0)


@SETTINGS
@given(t0=st.integers(0, 2**62), steps=st.lists(st.integers(1, 10**9), min_size=1,
                                                max_size=20),
       seed=st.integers(0, 2**32 - 1))
def test_trajectory_files_round_trip_exactly(tmp_path: Path, t0: int, steps, seed) -> None:
    rng = np.random.default_rng(seed)
    t = t0 + np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    q = rng.normal(size=(len(t), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    traj = Trajectory(t, rng.normal(scale=100, size=(len(t), 3)), q,
                      rng.normal(size=(len(t), 3)))
    for write, read in ((write_tum, read_tum), (write_euroc, read_euroc)):
        back = read(write(tmp_path / "t", traj))
        np.testing.assert_array_equal(back.t_ns, t)  # int64 ns, never through a float
        np.testing.assert_allclose(back.p_world_m, traj.p_world_m, rtol=1e-8, atol=1e-7)
        np.testing.assert_allclose(np.abs(np.sum(back.q_world_body * q, axis=1)), 1.0,
                                   atol=1e-7)


@SETTINGS
@given(items=st.lists(st.text(max_size=25), max_size=4))
def test_parse_set_returns_overrides_or_a_parameter_error(items) -> None:
    try:
        out = parse_set(items)
    except ParameterError as exc:
        assert "\n" not in str(exc)
    else:
        assert all(isinstance(k, str) and isinstance(v, dict) for k, v in out.items())


_IDENT = st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True)


@SETTINGS
@given(section=_IDENT, key=_IDENT,
       value=st.one_of(st.integers(-10**6, 10**6), st.booleans(),
                       st.floats(-1e6, 1e6, allow_nan=False).filter(lambda x: x != int(x))))
def test_parse_set_round_trips_typed_values(section, key, value) -> None:
    text = str(value).lower() if isinstance(value, bool) else repr(value)
    assert parse_set([f"{section}.{key}={text}"]) == {section: {key: value}}


@SETTINGS
@given(text=st.text(max_size=60), suffix=st.sampled_from([".yaml", ".json"]))
def test_config_file_parses_or_raises_parameter_error(tmp_path: Path, text: str,
                                                      suffix: str) -> None:
    f = tmp_path / f"c{suffix}"
    f.write_bytes(text.encode("utf-8", "surrogatepass"))
    try:
        out = load_file(f)
    except ParameterError as exc:
        assert "\n" not in str(exc) and str(f) in str(exc)
    else:
        assert all(isinstance(k, str) and isinstance(v, dict) for k, v in out.items())
