"""Sample-frame figure for the docs: ``python -m bench.synth.figure [OUT.png]``.

Renders short flights (same pose, same seed) in normal and low light, with each
phenomenon switched on alone, and over the evaluation scenes; tiles one frame of each.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from bench.logio import open_log
from bench.synth.generate import FlightSpec, generate_log
from bench.synth.motion import MotionParams

_PANELS = (
    ("gravel, normal light", "gravel", "normal", ()),
    ("gravel, low light", "gravel", "low", ()),
    ("drone shadow", "gravel", "normal", ("shadow",)),
    ("specular highlight", "gravel", "normal", ("specular",)),
    ("low-texture patches", "gravel", "normal", ("lowtexture",)),
    ("repetitive dot grid", "gravel", "normal", ("repetitive",)),
    ("3-D boxes (parallax)", "gravel", "normal", ("objects",)),
    ("100 Hz flicker: frames k | k+1", "gravel", "normal", ("flicker",)),
    ("brick", "brick", "normal", ()),
    ("grass", "grass", "normal", ()),
    ("printed mat (eval seed)", "mat_eval", "normal", ()),
    ("grass, low light", "grass", "low", ()),
)


def render_panels(work: Path, *, width: int = 480) -> np.ndarray:
    """The tiled figure, ``(rows * h, 3 * width)`` uint8."""
    tiles = []
    for i, (label, scene, light, phen) in enumerate(_PANELS):
        spec = FlightSpec(f"fig{i}", MotionParams("line2d", 0.5, 1.5, hover_s=0.2, ramp_s=0.5),
                          scene=scene, lighting=light, phenomena=phen,
                          flicker_depth=0.3, seed=11)
        log = open_log(generate_log(spec, work / f"fig{i}"))
        k = len(log) - 2
        img = log.read_image(k)
        half = img.shape[1] // 2
        if "flicker" in phen:
            img = np.hstack([img[:, :half], log.read_image(k + 1)[:, half:]])
        ex = log.meta["camera_exposure"]
        label = f"{label}  [{ex['exposure_ms_median']:.1f} ms, gain {ex['gain_median']:.1f}]"
        h = int(round(img.shape[0] * width / img.shape[1]))
        tile = cv2.cvtColor(cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA),
                            cv2.COLOR_GRAY2BGR)
        cv2.rectangle(tile, (0, 0), (width, 24), (0, 0, 0), -1)
        cv2.putText(tile, label, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(cv2.copyMakeBorder(tile, 2, 2, 2, 2, cv2.BORDER_CONSTANT,
                                        value=(255, 255, 255)))
    rows = [np.hstack(tiles[r:r + 3]) for r in range(0, len(tiles), 3)]
    return np.vstack(rows)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0] if argv else "docs/img/synthetic_frames.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        fig = render_panels(Path(tmp))
    cv2.imwrite(str(out), fig, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out} ({fig.shape[1]}x{fig.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
