"""Synthetic QDrone2 flights: physically modelled motion, sensors and camera images.

Modules: :mod:`~bench.synth.motion` (trajectories and attitude), :mod:`~bench.synth.sensors`
(IMU, range, mocap), :mod:`~bench.synth.scenes` (ground textures, train / eval split),
:mod:`~bench.synth.render` (image formation), :mod:`~bench.synth.phenomena` (shadow,
specular, low texture, repetition, 3-D objects, flicker), :mod:`~bench.synth.replay`
(recorded trajectories), :mod:`~bench.synth.generate` (one log).
"""

from __future__ import annotations

import os
from pathlib import Path

#: Bumped whenever generated data would change; part of every cache key.
GENERATOR_VERSION = "1.1"


def checkout_root() -> Path | None:
    """The source checkout this package runs from (editable install, ``pythonpath``), or
    None for an installed wheel."""
    root = Path(__file__).resolve().parents[2]
    return root if (root / "pyproject.toml").is_file() else None


def cache_root() -> Path:
    """Where suites and textures are cached: ``$OFBENCH_CACHE``; in a checkout its
    ``datasets/cache``; else the user cache folder (``~/.cache/ofbench`` on Linux)."""
    env = os.environ.get("OFBENCH_CACHE")
    if env:
        return Path(env).expanduser()
    root = checkout_root()
    if root is not None:
        return root / "datasets" / "cache"
    import platformdirs

    return Path(platformdirs.user_cache_dir("ofbench", appauthor=False))
