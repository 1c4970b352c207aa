"""Ground textures: real photographs that ship with scikit-image and printed-mat patterns.

A scene is a grayscale albedo map of the floor covering the whole flight area at the
finest texel size ``TEXEL_M`` (1/1050 m: one texel per pixel at 1 m with f = 1050, the
thesis camera). Photos are made seamless without visible repetition:

* stochastic textures (gravel, grass, ...) by histogram-preserving blending of randomly
  offset copies on a triangle grid (Heitz & Neyret, HPG 2018): non-periodic, no seams;
* structured ones (brick, page, text) by periodic tiling of their periodic component
  (Moisan 2011, "periodic plus smooth"), which removes the border discontinuity.

Train and eval scenes never share a photo or a pattern seed (the CNN and SuperPoint
engineers train on :data:`TRAIN_SCENES` only).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from scipy.special import ndtr, ndtri

from bench.errors import DatasetError

TEXEL_M = 1.0 / 1050.0
EVAL_PHOTOS = ("gravel", "brick", "grass")
TRAIN_PHOTOS = ("moon", "coffee", "coins", "camera", "page", "text", "rocket", "retina",
                "horse", "hubble_deep_field", "astronaut", "chelsea", "motorcycle_left",
                "ihc", "microaneurysms")
_STRUCTURED = {"page", "text", "coins", "horse"}
#: Printed-mat seeds: disjoint ranges keep eval patterns out of training.
_MAT_SEEDS = {"mat_eval": 9001, "mat_train0": 101, "mat_train1": 102, "mat_train2": 103}

EVAL_SCENES: tuple[str, ...] = (*EVAL_PHOTOS, "mat_eval")
TRAIN_SCENES: tuple[str, ...] = (*TRAIN_PHOTOS, "mat_train0", "mat_train1", "mat_train2")

#: Physical size of one photo texel, relative to TEXEL_M (small photos are magnified so a
#: tile is not tiny; 1.0 keeps native resolution).
_PHOTO_SCALE = {"microaneurysms": 3.0, "text": 1.5, "page": 1.5, "chelsea": 1.5, "coins": 1.5}


#: A scene ``mosaic:PATH`` is a floor mosaic (bench.synth.twin): a 16-bit PNG with a
#: JSON beside it (``texel_m``, ``x0_m``, ``y0_m``: the world position of pixel (0, 0)).
MOSAIC_PREFIX = "mosaic:"


def mosaic_texture(scene: str, size: int) -> np.ndarray:
    """``(size, size)`` albedo at :data:`TEXEL_M` centred on the world origin, resampled
    from the mosaic of ``scene``; outside it, the mosaic's mean."""
    import json

    path = Path(scene[len(MOSAIC_PREFIX):])
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    try:
        meta = json.loads(path.with_suffix(".json").read_text())
        texel, x0, y0 = float(meta["texel_m"]), float(meta["x0_m"]), float(meta["y0_m"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{path}: not a floor mosaic with its .json ({exc})") from exc
    if img is None or img.ndim != 2:
        raise DatasetError(f"{path}: not a grey floor mosaic image")
    albedo = img.astype(np.float32) / float(np.iinfo(img.dtype).max)
    X0 = -TEXEL_M * (size - 1) / 2  # MipTexture's texel (0, 0)
    M = np.array([[TEXEL_M / texel, 0.0, (X0 - x0) / texel],
                  [0.0, TEXEL_M / texel, (X0 - y0) / texel]])
    return cv2.warpAffine(albedo, M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float(albedo.mean()))


def split_of(scene: str) -> str:
    """``"train"`` or ``"eval"``; DatasetError for an unknown scene."""
    if scene.startswith(MOSAIC_PREFIX):  # a real log's own floor: never trained on
        if not Path(scene[len(MOSAIC_PREFIX):]).is_file():
            raise DatasetError(f"scene {scene}: no such mosaic file")
        return "eval"
    if scene in EVAL_SCENES:
        return "eval"
    if scene in TRAIN_SCENES:
        return "train"
    raise DatasetError(f"unknown scene '{scene}' (eval: {', '.join(EVAL_SCENES)}; "
                       f"train: {', '.join(TRAIN_SCENES)})")


def load_photo(name: str) -> np.ndarray:
    """``(H, W)`` float32 gray in [0, 1] of a photo in scikit-image's data_dir (no download)."""
    import skimage.data

    files = sorted(Path(skimage.data.data_dir).glob(f"{name}.*"))
    if not files:
        raise DatasetError(f"scikit-image photo '{name}' is not in {skimage.data.data_dir}")
    img = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{files[0]}: unreadable image")
    img = img.astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 255.0)
    if img.ndim == 3:
        if img.shape[2] == 4:  # RGBA (horse): composite over white paper
            img = img[..., :3] * img[..., 3:] + (1 - img[..., 3:])
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    scale = _PHOTO_SCALE.get(name, 1.0)
    if scale != 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    return np.clip(img, 0.0, 1.0)


def periodic_component(img: np.ndarray) -> np.ndarray:
    """Moisan's periodic component: ``img`` minus the smooth part that makes borders jump."""
    u = img.astype(np.float64)
    v = np.zeros_like(u)
    v[0, :] += u[-1, :] - u[0, :]
    v[-1, :] += u[0, :] - u[-1, :]
    v[:, 0] += u[:, -1] - u[:, 0]
    v[:, -1] += u[:, 0] - u[:, -1]
    h, w = u.shape
    q = np.arange(h)[:, None]
    r = np.arange(w)[None, :]
    den = 2 * np.cos(2 * np.pi * q / h) + 2 * np.cos(2 * np.pi * r / w) - 4
    den[0, 0] = 1.0
    s = np.fft.fft2(v) / den
    s[0, 0] = 0.0
    return (u - np.real(np.fft.ifft2(s))).astype(np.float32)


def _gaussianize(tile: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map a tile to a standard normal through its histogram; return (gauss, sorted values)."""
    flat = tile.ravel()
    order = np.argsort(flat, kind="stable")
    ranks = np.empty(flat.size)
    ranks[order] = (np.arange(flat.size) + 0.5) / flat.size
    return ndtri(ranks).reshape(tile.shape).astype(np.float32), flat[order]


def blend_synthesis(tile: np.ndarray, size: int, rng: np.random.Generator, *,
                    cell: float | None = None) -> np.ndarray:
    """Non-periodic ``(size, size)`` texture from a periodic tile (Heitz & Neyret 2018).

    Each texel blends the tile at three random offsets (one per vertex of its triangle)
    with variance-preserving weights in Gaussianised space, then maps back through the
    tile's histogram, so the output keeps the tile's histogram and has no seams.
    """
    th, tw = tile.shape
    gauss, lut = _gaussianize(tile)
    cell = cell or 0.35 * min(th, tw)
    ii, jj = np.mgrid[0:size, 0:size].astype(np.float32)
    # Skewed coordinates: unit cells split into two triangles along a diagonal.
    a = jj / cell - ii / (cell * np.sqrt(3.0))
    b = ii * 2 / (cell * np.sqrt(3.0))
    ia, ib = np.floor(a), np.floor(b)
    fa, fb = a - ia, b - ib
    upper = fa + fb > 1
    verts = [(ia + upper, ib + upper), (ia + 1, ib), (ia, ib + 1)]
    w0 = np.where(upper, fa + fb - 1, 1 - fa - fb)
    weights = [w0, np.where(upper, 1 - fb, fa), np.where(upper, 1 - fa, fb)]
    n_cells = int(size / cell) + 3
    offs = rng.integers(0, max(th, tw) * 16, size=(n_cells + 2, n_cells + 2, 2))
    acc = np.zeros((size, size), np.float32)
    wsum = np.zeros((size, size), np.float32)
    for (va, vb), w in zip(verts, weights, strict=True):
        w = w.astype(np.float32) ** 2  # sharpened weights: less ghosting (paper's gamma)
        o = offs[np.clip(va.astype(int) + 1, 0, n_cells + 1), np.clip(vb.astype(int), 0,
                                                                       n_cells + 1)]
        ri = ((ii.astype(np.int64) + o[..., 0]) % th)
        rj = ((jj.astype(np.int64) + o[..., 1]) % tw)
        acc += w * gauss[ri, rj]
        wsum += w * w
    g = acc / np.sqrt(wsum)
    q = np.minimum(ndtr(g.astype(np.float64)) * lut.size, lut.size - 1)
    return lut[q.astype(np.int64)]


def printed_mat(size: int, seed: int) -> np.ndarray:
    """``(size, size)`` float32 albedo of a printed foam mat: shapes, strokes, glyphs.

    Shapes are drawn at several scales (2 mm to 10 cm) with anti-aliased edges, the kind
    of high-contrast, non-repeating print labs put under optical-flow drones.
    """
    rng = np.random.default_rng(seed)
    img = np.full((size, size), int(rng.uniform(115, 155)), np.uint8)
    area_m2 = (size * TEXEL_M) ** 2
    for scale_m, density in ((0.08, 80), (0.03, 500), (0.012, 2500), (0.005, 8000)):
        n = int(density * area_m2)
        r = scale_m / TEXEL_M
        cx, cy = rng.uniform(0, size, (2, n))
        val = rng.integers(10, 245, n)
        kind = rng.integers(0, 4, n)
        sz = rng.uniform(0.3, 1.0, n) * r
        ang = rng.uniform(0, 180, n)
        for k in range(n):
            c = (float(cx[k]), float(cy[k]))
            v = int(val[k])
            if kind[k] == 0:
                cv2.circle(img, (int(c[0] * 16), int(c[1] * 16)), int(sz[k] * 8), v, -1,
                           cv2.LINE_AA, shift=4)
            elif kind[k] == 1:
                box = cv2.boxPoints((c, (float(sz[k]), float(sz[k]) * 0.5), float(ang[k])))
                cv2.fillPoly(img, [np.round(box * 16).astype(np.int32)], v, cv2.LINE_AA, 4)
            elif kind[k] == 2:
                d = np.array([np.cos(np.radians(ang[k])), np.sin(np.radians(ang[k]))]) * sz[k]
                p0 = np.round((np.array(c) - d) * 16).astype(int)
                p1 = np.round((np.array(c) + d) * 16).astype(int)
                cv2.line(img, tuple(p0), tuple(p1), v, max(1, int(sz[k] / 6)), cv2.LINE_AA, 4)
            else:
                cv2.putText(img, chr(65 + int(rng.integers(0, 26))), (int(c[0]), int(c[1])),
                            cv2.FONT_HERSHEY_SIMPLEX, float(sz[k]) / 22, v,
                            max(1, int(sz[k] / 10)), cv2.LINE_AA)
    return img.astype(np.float32) / 255.0


def scene_texture(name: str, size: int, *, seed: int = 0) -> tuple[np.ndarray, float]:
    """Ground albedo of ``name`` covering ``size x size`` texels.

    Args:
        name: a scene of :data:`TRAIN_SCENES` or :data:`EVAL_SCENES`.
        size: side in texels (``size * TEXEL_M`` metres).
        seed: seed of the tiling offsets (printed mats use their own fixed seed).

    Returns:
        ``(albedo (size, size) float32 in [0.03, 0.95], metres per texel)``.
    """
    split_of(name)
    if name in _MAT_SEEDS:
        img = printed_mat(size, _MAT_SEEDS[name])
    else:
        tile = periodic_component(load_photo(name))
        if name in _STRUCTURED:
            reps = (-(-size // tile.shape[0]), -(-size // tile.shape[1]))
            img = np.tile(tile, reps)[:size, :size]
        else:
            img = blend_synthesis(tile, size, np.random.default_rng(seed))
    # Paper, paint and stone reflect 3-95 %: no perfectly black or white floor.
    return (0.03 + 0.92 * np.clip(img, 0.0, 1.0)).astype(np.float32), TEXEL_M


def cached_scene_texture(name: str, size: int, *, cache_dir: Path | None = None,
                         version: str = "") -> np.ndarray:
    """:func:`scene_texture` (seed 0) cached as an 8-bit PNG: the same floor for every log.

    8 bits are what the source photos carry; the albedo is 0.03 + 0.92 * DN / 255.
    """
    from bench.synth import GENERATOR_VERSION, cache_root

    version = version or GENERATOR_VERSION
    folder = (cache_dir or cache_root()) / "textures"
    split_of(name)  # a known scene, before its name names a cached file
    if name.startswith(MOSAIC_PREFIX):
        return mosaic_texture(name, size)
    f = folder / f"{name}-{size}-v{version}.png"
    if f.is_file():
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is not None and img.shape == (size, size) and img.dtype == np.uint8:
            return (0.03 + 0.92 / 255.0 * img).astype(np.float32)
    albedo, _ = scene_texture(name, size)
    q = np.rint((albedo - 0.03) / 0.92 * 255.0).clip(0, 255).astype(np.uint8)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = f.with_name(f.stem + f".{os.getpid()}.tmp.png")
    if cv2.imwrite(str(tmp), q):
        os.replace(tmp, f)
    return (0.03 + 0.92 / 255.0 * q).astype(np.float32)
