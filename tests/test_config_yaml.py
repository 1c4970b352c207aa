"""User-written values read as YAML 1.2 scalars: an exponent without a dot is a float."""

from __future__ import annotations

from pathlib import Path

from bench.config import load_file, load_yaml, parse_set


def test_exponent_without_a_dot_is_a_float_everywhere_the_suite_reads_yaml(tmp_path: Path):
    assert parse_set(["fusion.x=1e-4", "fusion.y=2E+3", "fusion.z=1e"]) == {
        "fusion": {"x": 1e-4, "y": 2000.0, "z": "1e"}}
    cfg = tmp_path / "c.yaml"
    cfg.write_text("fusion:\n  cam_floor_px: 3e-1\n  name: orb_lk\n")
    assert load_file(cfg) == {"fusion": {"cam_floor_px": 0.3, "name": "orb_lk"}}
    assert load_yaml("[1, 0.5, 5e-05, true, abc]") == [1, 0.5, 5e-05, True, "abc"]
