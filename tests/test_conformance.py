"""The conformance suite over every discovered method, and on deliberately broken plug-ins.

Each built-in (and installed plug-in) must pass ``bench.conformance.check_method``; each
broken plug-in below breaks one rule and must fail exactly the check for that rule, so
the suite is shown able to fail.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from bench.cli import main
from bench.conformance import check_method
from bench.estimator import Frame, Measurement, VelocityEstimator, check_image
from bench.registry import MethodInfo, discover

#: Methods whose instances build an inference session (seconds each): slow tier, and the
#: fast tier checks them with a fixed backend instead of the timed automatic choice.
COSTLY = {"ours", "superpoint"}


def _params() -> list:
    out = []
    for name in sorted(discover()):
        if name in COSTLY:
            out.append(pytest.param(name, {"backend": "onnx"}, id=f"{name}-onnx",
                                    marks=pytest.mark.slow))
            out.append(pytest.param(name, None, id=f"{name}-defaults", marks=pytest.mark.slow))
        else:
            out.append(pytest.param(name, None, id=name))
    return out


@pytest.mark.parametrize("name, conf", _params())
def test_every_registered_method_conforms(name: str, conf: dict | None) -> None:
    results = check_method(name, conf)
    failed = [f"{r.name}: {r.detail}" for r in results if not r.ok]
    assert not failed, "\n".join(failed)
    expected = {"interface", "shapes_units", "determinism", "reset", "no_leak", "bad_images"}
    if discover()[name].cls.uses_exact_flow:
        expected.add("exact_flow")  # e.g. sel_oracle: clear failure without it
    assert {r.name for r in results} == expected


# ---------------------------------------------------------------- broken plug-ins
class _Mean(VelocityEstimator):
    """A correct minimal method: phase correlation of consecutive frames."""

    name = "ok_flow"
    default_conf = {"gain": 1.0}

    def reset(self, calib) -> None:
        super().reset(calib)
        self._prev: np.ndarray | None = None

    def _shift(self, prev: np.ndarray, img: np.ndarray) -> np.ndarray:
        import cv2

        (du, dv), _ = cv2.phaseCorrelate(prev.astype(np.float64), img.astype(np.float64))
        return np.array([du, dv]) * self.conf["gain"]

    def process(self, frame: Frame) -> Measurement:
        check_image(frame.image, None if self._prev is None else self._prev.shape,
                    owner=self.name, index=frame.index)
        prev, self._prev = self._prev, frame.image
        if prev is None:
            return Measurement.invalid(frame.t_ns)
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=self._shift(prev, frame.image))


class WrongSign(_Mean):
    name = "wrong_sign"

    def _shift(self, prev, img):  # this frame -> previous: the sign convention broken
        return -super()._shift(prev, img)


class Leaky(_Mean):
    name = "leaky"

    def reset(self, calib) -> None:  # keeps the previous log's last frame
        self.calib = calib
        if not hasattr(self, "_prev"):
            self._prev = None


class SmoothsAcrossLogs(_Mean):
    name = "smooths_across_logs"

    def _shift(self, prev, img):  # a filter state that reset() never clears
        raw = super()._shift(prev, img)
        self._ema = 0.5 * raw + 0.5 * getattr(self, "_ema", raw)
        return self._ema


class Noisy(_Mean):
    name = "noisy"

    def _shift(self, prev, img):  # unseeded randomness
        return super()._shift(prev, img) + np.random.default_rng().normal(0, 0.01, 2)


class NoImageCheck(_Mean):
    name = "no_image_check"

    def process(self, frame):
        img = frame.image
        if img.ndim == 3:  # silently converts colour instead of refusing it
            img = img[..., 0]
        img = img.astype(np.uint8)
        prev, self._prev = self._prev, img
        if prev is None or prev.shape != img.shape:
            return Measurement.invalid(frame.t_ns)
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=self._shift(prev, img))


class ArrayConf(_Mean):
    name = "array_conf"
    default_conf = {"gain": np.float64(1.0), "kernel": np.ones(3)}


class IgnoresMissingExactFlow(_Mean):
    name = "bad_oracle"
    uses_exact_flow = True  # but runs happily without it


class BadShapes(_Mean):
    name = "bad_shapes"

    def process(self, frame):
        m = super().process(frame)
        if not m.valid:
            return m
        return Measurement(t_ns=m.t_ns, valid=True, disp_px=m.disp_px,
                           points_px=np.zeros((5, 2)), flow_px=np.zeros((4, 2)))


class BadCov(_Mean):
    """Reports ``cov_disp_px2 = BAD`` (set per subclass) on every valid frame."""

    name = "bad_cov"
    BAD: object = None

    def process(self, frame):
        m = super().process(frame)
        if not m.valid:
            return m
        return Measurement(t_ns=m.t_ns, valid=True, disp_px=m.disp_px,
                           cov_disp_px2=np.asarray(self.BAD, dtype=float))


def _bad_cov(name: str, value: object) -> type[BadCov]:
    return type(name, (BadCov,), {"BAD": value, "__module__": __name__})


AsymCov = _bad_cov("AsymCov", [[0.01, 0.005], [0.0, 0.01]])
IndefiniteCov = _bad_cov("IndefiniteCov", [[0.01, 0.02], [0.02, 0.01]])
NanCov = _bad_cov("NanCov", [[np.nan, 0.0], [0.0, 0.01]])
FlatCov = _bad_cov("FlatCov", [0.01, 0.01])


def _info(cls: type[VelocityEstimator]) -> MethodInfo:
    return MethodInfo(name=cls.name, target=f"{__name__}:{cls.__name__}", origin="path",
                      cls=cls)


def test_a_correct_minimal_method_passes() -> None:
    results = check_method(_info(_Mean))
    assert all(r.ok for r in results), [r for r in results if not r.ok]


@pytest.mark.parametrize("cls, check, words", [
    (WrongSign, "shapes_units", "for a shift of [3.0, 1.0] px (mean displacement in pixels"),
    (Leaky, "reset", "a second pass after reset() differs"),
    (Noisy, "determinism", "two fresh instances differ"),
    (NoImageCheck, "bad_images", "a colour (H, W, 3) frame: accepted"),
    (ArrayConf, "interface", "not plain data"),
    (IgnoresMissingExactFlow, "exact_flow", "ran without the exact flow"),
    (BadShapes, "shapes_units", "5 points_px but 4 flow_px"),
    (AsymCov, "shapes_units", "cov_disp_px2 must be a finite symmetric positive "
     "semi-definite 2x2 (px^2): not symmetric"),
    (IndefiniteCov, "shapes_units", "not positive semi-definite (eigenvalue -0.01)"),
    (NanCov, "shapes_units", "cov_disp_px2 must be a finite symmetric positive "
     "semi-definite 2x2 (px^2): not finite"),
    (FlatCov, "shapes_units", "shape (2,), not (2, 2)"),
])
def test_broken_plugins_fail_the_check_they_break(cls, check: str, words: str) -> None:
    results = {r.name: r for r in check_method(_info(cls))}
    assert not results[check].ok and words in results[check].detail, results[check]
    if check != "interface":
        assert results["interface"].ok


def test_a_valid_covariance_passes() -> None:
    ok = _bad_cov("GoodCov", [[0.01, 0.004], [0.004, 0.02]])
    assert all(r.ok for r in check_method(_info(ok)))
    singular = _bad_cov("SingularCov", [[0.01, 0.01], [0.01, 0.01]])  # PSD, rank 1: fine
    assert all(r.ok for r in check_method(_info(singular)))


def test_state_carried_across_logs_fails_no_leak() -> None:
    results = {r.name: r for r in check_method(_info(SmoothsAcrossLogs))}
    assert not results["no_leak"].ok and "left a trace" in results["no_leak"].detail
    assert results["shapes_units"].ok and results["bad_images"].ok


def test_check_method_cli_passes_builtin_and_fails_broken_plugin(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    assert main(["check-method", "fpc"]) == 0
    out = capsys.readouterr()
    assert "PASS  no_leak" in out.out and "fpc (methods.fpc:" in out.err
    # A plug-in on disk, imported by its dotted path as `bench run --methods` would
    (tmp_path / "broken_plugin.py").write_text(textwrap.dedent('''
        import numpy as np
        from bench.estimator import Measurement, VelocityEstimator

        class Broken(VelocityEstimator):
            name = "broken"
            default_conf = {}

            def process(self, frame):  # no pair logic, no image check, a constant guess
                return Measurement(t_ns=frame.t_ns, valid=True, disp_px=np.zeros(2))
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    assert main(["check-method", "broken_plugin:Broken"]) == 3
    out = capsys.readouterr()
    assert "FAIL  shapes_units  the first frame after reset() is valid" in out.out
    assert "FAIL  bad_images" in out.out
    assert "checks failed" in out.err
    assert main(["check-method", "nope"]) == 1
    assert "unknown method 'nope'" in capsys.readouterr().err


def test_benchmark_skips_only_a_declared_optional_dependency() -> None:
    from benchmarks.test_bench_methods import _skip_only_for_optional_dependency

    def unavailable(module: str | None) -> MethodInfo:
        return MethodInfo(name="m", target="m:M", origin="path", error="import failed",
                          missing_module=module)

    with pytest.raises(pytest.skip.Exception, match="needs the optional h5py"):
        _skip_only_for_optional_dependency("m", unavailable("h5py"))  # an extra: io
    for module in ("torch", None):  # a core dependency, or a plain bug in the plug-in
        with pytest.raises(pytest.fail.Exception, match="m unavailable"):
            _skip_only_for_optional_dependency("m", unavailable(module))
