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


def cache_root() -> Path:
    """Where suites and textures are cached: ``$OFBENCH_CACHE`` or ``<repo>/datasets/cache``."""
    env = os.environ.get("OFBENCH_CACHE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "datasets" / "cache"
