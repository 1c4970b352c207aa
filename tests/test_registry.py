"""Plug-in registry: built-ins, third-party entry points, dotted paths, broken plug-ins."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bench.errors import ParameterError, PluginError
from bench.registry import discover, resolve

PLUGIN_SRC = '''
from bench.estimator import Measurement, VelocityEstimator


class ZeroEstimator(VelocityEstimator):
    name = "zero_flow"
    description = "always reports zero displacement (test plug-in)"
    default_conf = {"gain": 1.0}

    def process(self, frame):
        import numpy as np
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=np.zeros(2))
'''


def make_plugin_dist(root: Path) -> Path:
    """A tiny installed-looking distribution: a package plus its .dist-info entry points."""
    (root / "zeroplug").mkdir(parents=True)
    (root / "zeroplug" / "__init__.py").write_text(PLUGIN_SRC)
    (root / "brokenplug").mkdir()
    (root / "brokenplug" / "__init__.py").write_text("import not_a_real_module_xyz\n")
    info = root / "zeroplug-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: zeroplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent("""\
        [bench.methods]
        zero_flow = zeroplug:ZeroEstimator
        broken = brokenplug:Nothing
        orb_lk = zeroplug:ZeroEstimator
        """))
    return root


def test_builtins_are_registered() -> None:
    found = discover()
    for name in ("orb_lk", "fpc", "superpoint", "ours"):
        assert name in found and found[name].origin == "built-in"
    assert found["orb_lk"].available and found["orb_lk"].default_conf["n_features"] > 0


def test_third_party_entry_point_and_broken_plugin(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(make_plugin_dist(tmp_path)))
    found = discover()
    assert found["zero_flow"].origin == "entry point" and found["zero_flow"].available
    assert found["zero_flow"].default_conf == {"gain": 1.0}
    broken = found["broken"]
    assert not broken.available and "not_a_real_module_xyz" in broken.error
    with pytest.raises(PluginError, match="unavailable"):
        broken.load()
    # A third party cannot shadow a built-in name.
    assert found["orb_lk"].origin == "built-in"
    # `all` includes the broken one (it will be reported as failed, not dropped).
    names = [m.name for m in resolve(["all"])]
    assert {"orb_lk", "zero_flow", "broken"} <= set(names)


def test_dotted_path_and_unknown_name(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(make_plugin_dist(tmp_path)))
    (m,) = resolve(["zeroplug:ZeroEstimator"])
    assert m.origin == "path" and m.name == "zero_flow" and m.available
    (bad,) = resolve(["zeroplug:Missing"])
    assert not bad.available and "has no attribute Missing" in bad.error
    (notest,) = resolve(["bench.errors:BenchError"])
    assert not notest.available and "not a bench.estimator.VelocityEstimator" in notest.error
    with pytest.raises(PluginError, match="unknown method 'nope'"):
        resolve(["nope"])


def test_parameters_are_type_checked() -> None:
    cls = resolve(["orb_lk"])[0].load()
    assert cls({"n_features": 800}).conf["n_features"] == 800
    with pytest.raises(ParameterError, match="no parameter 'n_featurs'"):
        cls({"n_featurs": 800})
    with pytest.raises(ParameterError, match="must be int"):
        cls({"n_features": "many"})


def test_bench_list_shows_plugins(tmp_path: Path) -> None:
    root = make_plugin_dist(tmp_path)
    out = subprocess.run([sys.executable, "-m", "bench", "list"], capture_output=True,
                         text=True, env={"PYTHONPATH": str(root), "PATH": ""}, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "zero_flow" in out.stdout and "[entry point]" in out.stdout
    assert "broken" in out.stdout and "UNAVAILABLE" in out.stdout
    assert "orb_lk" in out.stdout and "[built-in]" in out.stdout
