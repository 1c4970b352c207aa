"""``bench new-method NAME``: scaffold a plug-in package (pyproject, estimator, test)."""

from __future__ import annotations

import keyword
import re
import sys
from pathlib import Path

from bench.errors import BenchError
from bench.names import MAX_NAME_CHARS

_PYPROJECT = '''[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "{dist}"
version = "0.1.0"
description = "{name}: a velocity-estimator plug-in for ofbench"
requires-python = ">=3.10"
dependencies = ["ofbench", "numpy"]  # cv2 comes with ofbench (the contrib build)

# This line is what makes `bench list` and `bench run --methods {name}` find the method.
[project.entry-points."bench.methods"]
{name} = "{pkg}.estimator:{cls}"

[tool.setuptools]
packages = ["{pkg}"]
'''

_ESTIMATOR = '''"""{name}: describe your method here (what it detects, how it tracks)."""

from __future__ import annotations

import cv2
import numpy as np

from bench.estimator import Frame, Measurement, VelocityEstimator, check_image


class {cls}(VelocityEstimator):
    name = "{name}"
    description = "Shi-Tomasi corners + pyramidal LK (template: replace with your method)"
    # Every parameter with its default; `bench run --set {name}.max_corners=300` overrides.
    default_conf = {{"max_corners": 400, "quality": 0.01, "min_distance": 7, "lk_window": 21}}

    def reset(self, calib) -> None:
        super().reset(calib)
        self._prev = None  # previous frame, (H, W) uint8

    def process(self, frame: Frame) -> Measurement:
        # A colour, float or wrongly sized frame: one clear error (bench check-method tests it)
        check_image(frame.image, None if self._prev is None else self._prev.shape,
                    owner=self.name, index=frame.index)
        prev, self._prev = self._prev, frame.image
        if prev is None:
            return Measurement.invalid(frame.t_ns)
        c = self.conf
        p0 = cv2.goodFeaturesToTrack(prev, c["max_corners"], c["quality"], c["min_distance"])
        if p0 is None:
            return Measurement.invalid(frame.t_ns)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            prev, frame.image, p0, None, winSize=(c["lk_window"], c["lk_window"]))
        ok = status.ravel() == 1
        if not ok.any():
            return Measurement.invalid(frame.t_ns, n_detected=len(p0), n_selected=len(p0))
        flow = (p1 - p0)[ok, 0]
        # Pixel displacement only: the suite's back-end converts it to metric velocity
        # (range + eq. 16), removes rotation (gyro, eq. 17-18) and chains the frames.
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=flow.mean(axis=0),
                           n_detected=len(p0), n_selected=len(p0), n_tracked=int(ok.sum()),
                           points_px=p0[ok, 0], flow_px=flow)
'''

_TEST = '''"""Conformance tests: the suite's checks (`bench check-method`), then a known shift."""

import numpy as np

from bench.calib import CameraCalib
from bench.conformance import check_method
from bench.estimator import Frame, ImuBatch, Measurement
from bench.registry import check_estimator_class
from {pkg}.estimator import {cls}


def test_conformance():
    """Interface, shapes and units, determinism, reset, no leaks, bad images."""
    failed = [r for r in check_method("{pkg}.estimator:{cls}") if not r.ok]
    assert not failed, "\\n".join(f"{{r.name}}: {{r.detail}}" for r in failed)


def test_interface_and_known_shift():
    check_estimator_class({cls}, "{pkg}.estimator:{cls}")
    rng = np.random.default_rng(0)
    big = (rng.random((140, 200)) * 255).astype(np.uint8)
    import cv2

    big = cv2.GaussianBlur(big, (0, 0), 1.5)
    a, b = big[10:110, 10:170], big[10:110, 7:167]  # content moves +3 px in u
    est = {cls}()
    est.reset(CameraCalib(width=160, height=100, fx=100.0, fy=100.0, cx=80.0, cy=50.0))
    m0 = est.process(Frame(0, 0, a, ImuBatch.empty()))
    m1 = est.process(Frame(1, 33_000_000, b, ImuBatch.empty(), dt_s=0.033))
    assert isinstance(m0, Measurement) and not m0.valid
    assert m1.valid and abs(m1.disp_px[0] - 3.0) < 0.2 and abs(m1.disp_px[1]) < 0.2
'''


def add_parser(sub) -> None:
    p = sub.add_parser("new-method", help="scaffold a new method plug-in package")
    p.add_argument("name", help="method name (a Python identifier, e.g. my_flow)")
    p.add_argument("--dir", type=Path, default=Path("."),
                   help="where to create the package folder (default: .)")
    p.set_defaults(func=run)


def run(args) -> int:
    name = args.name
    shown = name if len(name) <= 40 else name[:37] + "..."
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name) or keyword.iskeyword(name):
        raise BenchError(f"method name {shown!r} must be a lower-case Python identifier")
    if len(name) > MAX_NAME_CHARS:  # it names a folder, a package and a class
        raise BenchError(f"method name {shown!r} is {len(name)} characters long; at most "
                         f"{MAX_NAME_CHARS}")
    from bench.registry import discover

    taken = discover().get(name)
    if taken is not None:  # the entry point would shadow it, or be shadowed
        raise BenchError(f"method name {name!r} is taken ({taken.origin}: {taken.target}); "
                         "choose another")
    pkg = f"bench_{name}"
    cls = "".join(p.capitalize() for p in name.split("_")) + "Estimator"
    root = args.dir / f"bench-{name.replace('_', '-')}"
    if root.is_file() or root.is_symlink() and not root.is_dir():
        raise BenchError(f"{root}: exists and is a file, not a folder")
    if root.exists():
        raise BenchError(f"{root} already exists")
    if not args.dir.is_dir():
        raise BenchError(f"{args.dir}: no such folder (--dir)")
    fmt = {"name": name, "pkg": pkg, "cls": cls, "dist": f"bench-{name.replace('_', '-')}"}
    try:
        (root / pkg).mkdir(parents=True)
    except OSError as exc:
        raise BenchError(f"{root}: cannot create the package folder ({exc.strerror})") from exc
    (root / "tests").mkdir()
    (root / "pyproject.toml").write_text(_PYPROJECT.format(**fmt))
    (root / pkg / "__init__.py").write_text(f'"""{name} plug-in for ofbench."""\n')
    (root / pkg / "estimator.py").write_text(_ESTIMATOR.format(**fmt))
    (root / "tests" / f"test_{name}.py").write_text(_TEST.format(**fmt))
    print(f"created {root}\nnext:\n  pip install -e {root}\n  bench list\n"
          f"  pytest {root / 'tests'}\n  bench run --methods {name},orb_lk", file=sys.stdout)
    return 0
