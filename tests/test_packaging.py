"""What an installed wheel needs besides code (issue 28): the suite manifests as package
data read through importlib.resources, a user cache folder outside a checkout
(``OFBENCH_CACHE`` winning), one stated version, a CHANGELOG. The wheel itself is built,
installed and run outside the tree by ``scripts/wheel_smoke.sh`` in CI (``.ci/run``)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

import pandas as pd
import pytest
from conftest import make_tiny_log

import bench
from bench import suites, synth
from bench.cli import main

ROOT = Path(__file__).resolve().parents[1]
tomllib = pytest.importorskip("tomllib")  # Python 3.11+


def test_builtin_manifests_are_package_data_read_through_importlib_resources(
        monkeypatch) -> None:
    monkeypatch.delenv("OFBENCH_SUITES", raising=False)
    res = files("bench.synth") / "suites"
    names = sorted(p.name for p in res.iterdir() if p.name.endswith(".yaml"))
    assert {"default.yaml", "thesis.yaml", "train.yaml", "hard.yaml"} <= set(names)
    assert suites.manifest_dir() == Path(str(res))
    assert {f"{n}.yaml" for n in suites.list_suites()} == set(names)
    # setuptools ships them (suites/ is a data folder, not a package)
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "suites/*.yaml" in cfg["tool"]["setuptools"]["package-data"]["bench.synth"]
    assert not (ROOT / "datasets" / "suites").exists()  # one place, not two


def test_cache_is_the_user_cache_folder_outside_a_checkout(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("OFBENCH_CACHE", raising=False)
    assert synth.checkout_root() == ROOT  # the tests run from the checkout
    assert synth.cache_root() == ROOT / "datasets" / "cache"
    monkeypatch.setattr(synth, "checkout_root", lambda: None)  # as from an installed wheel
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert synth.cache_root() == tmp_path / "xdg" / "ofbench"
    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "mine"))
    assert synth.cache_root() == tmp_path / "mine"  # the variable wins everywhere


def test_version_is_stated_once() -> None:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in cfg["project"] and "version" in cfg["project"]["dynamic"]
    assert cfg["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "bench.__version__"}
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert f"## {bench.__version__}" in changelog and "## Unreleased" in changelog


def test_logs_option_runs_only_the_named_logs(tmp_path, capsys) -> None:
    for name in ("a", "b", "c"):
        make_tiny_log(tmp_path / "suite", name=name, n_frames=5)
    code = main(["run", "--suite", str(tmp_path / "suite"), "--logs", "c,a", "--out",
                 str(tmp_path / "o"), "--methods", "fpc", "--no-progress", "--no-report",
                 "--warmup", "1"])
    assert code == 0, capsys.readouterr().err
    assert sorted(pd.read_csv(tmp_path / "o" / "results.csv")["log"]) == ["a", "c"]


def test_logs_option_generates_only_the_named_logs_of_a_suite(tmp_path, monkeypatch) -> None:
    from bench.synth import phenomena

    monkeypatch.setenv("OFBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 256)
    man = tmp_path / "two.yaml"
    man.write_text("defaults:\n  motion: {kind: line1d, duration_s: 0.5, hover_s: 0.1, "
                   "ramp_s: 0.2, amplitude_m: 0.2}\n  camera: {width: 96, height: 64, "
                   "fx: 200.0, fy: 200.0, cx: 48.0, cy: 32.0, rate_hz: 20.0}\n"
                   "  scene: mat_eval\nmatrix:\n  motion.speed_mps: [0.3, 0.5]\n"
                   "name: \"s{motion.speed_mps}\"\n")
    logs = suites.suite_logs(str(man), progress=False, only=["s0.5"])
    assert [p.name for p in logs] == ["s0.5"]
    assert sorted(p.name for p in suites.suite_folder(str(man)).iterdir()
                  if (p / "meta.json").is_file()) == ["s0.5"]
