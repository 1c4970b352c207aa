"""3-D objects on the floor (boxes): parallax that breaks the planar-scene model.

Two static sets exist: ``objects`` (3-15 cm tall, small) and ``clutter`` (lab boxes and
crates 0.1-0.5 m tall, 12-40 cm wide: at 1 m altitude a 0.5 m top is twice as close as
the floor, so its image motion is twice the floor's). A moving box (``moving_object``,
:mod:`bench.synth.phenomena`) is drawn by the same code at a different pose per sub-frame.

Every visible face is a plane, rendered through its own plane-induced homography and
composited with an anti-aliased coverage mask (painter's order: far boxes first, sides
before tops). Only the face's bounding box in the image is warped.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bench.synth.scenes import printed_mat

_FACE_TEXELS = 96
_BOX_PATTERN_SEED = 7001  # neither a train nor an eval mat seed


@dataclass(frozen=True)
class Box:
    """An upright box: centre ``(x, y)``, half sizes ``(a, b)``, height, yaw (world)."""

    x: float
    y: float
    a: float
    b: float
    h: float
    yaw: float

    def footprint_contains(self, xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = xy - [self.x, self.y]
        u = c * d[..., 0] + s * d[..., 1]
        v = -s * d[..., 0] + c * d[..., 1]
        return (np.abs(u) <= self.a) & (np.abs(v) <= self.b)

    def faces(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(origin, e1, e2, outward normal)`` per face (edges span the face), top last."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
        ctr = np.array([self.x, self.y, 0.0])
        out = []
        for n, t, half_n, half_t in ((ex, ey, self.a, self.b), (-ex, -ey, self.a, self.b),
                                     (ey, -ex, self.b, self.a), (-ey, ex, self.b, self.a)):
            o = ctr + n * half_n - t * half_t
            out.append((o, 2 * half_t * t, self.h * ez, n))
        top_o = ctr - ex * self.a - ey * self.b + ez * self.h
        out.append((top_o, 2 * self.a * ex, 2 * self.b * ey, ez))
        return out


def place_boxes(path_xy: np.ndarray, rng: np.random.Generator, n: int = 5, *,
                half_size_m: tuple[float, float] = (0.04, 0.10),
                height_m: tuple[float, float] = (0.03, 0.15),
                offset_m: float = 0.35, avoid: tuple[Box, ...] = ()) -> list[Box]:
    """Boxes near the flight path (so the camera passes over them), not overlapping.

    Args:
        path_xy: ``(N, 2)`` world XY (m) of the flight path.
        n: boxes wanted (fewer when no free spot is found in ``50 n`` draws).
        half_size_m: range of the half sizes ``a, b`` (m), drawn uniformly.
        height_m: range of the heights (m), drawn uniformly.
        offset_m: box centres lie within this (m, per axis) of a path point.
        avoid: boxes already on the floor (the new ones keep clear of them too).
    """
    boxes: list[Box] = []
    for _ in range(50 * n):
        if len(boxes) == n:
            break
        x, y = path_xy[rng.integers(len(path_xy))] + rng.uniform(-offset_m, offset_m, 2)
        a, b = rng.uniform(*half_size_m, 2)
        cand = Box(float(x), float(y), float(a), float(b), float(rng.uniform(*height_m)),
                   float(rng.uniform(0, np.pi)))
        if all(np.hypot(cand.x - o.x, cand.y - o.y) > 1.5 * (max(cand.a, cand.b) + max(o.a, o.b))
               for o in (*avoid, *boxes)):
            boxes.append(cand)
    return boxes


class BoxRenderer:
    """Composites boxes into canvas renders of the floor."""

    def __init__(self, boxes: list[Box], rng: np.random.Generator, *,
                 face_texels: int = _FACE_TEXELS) -> None:
        self.boxes = list(boxes)
        pattern = printed_mat(face_texels * 4, _BOX_PATTERN_SEED)
        self.textures = []
        for _ in boxes:  # a different crop of the print per box, sides shaded darker
            i, j = rng.integers(0, face_texels * 3, 2)
            self.textures.append(np.ascontiguousarray(
                pattern[i:i + face_texels, j:j + face_texels]))
        self._ones = {face_texels: np.ones((face_texels, face_texels), np.float32)}

    def extend(self, other: BoxRenderer) -> None:
        """Add another set's boxes (drawn together, in one painter's order)."""
        self.boxes += other.boxes
        self.textures += other.textures
        self._ones.update(other._ones)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Floor height (m) under points ``xy (N, 2)``: box tops or 0."""
        h = np.zeros(len(xy))
        for b in self.boxes:
            h = np.where(b.footprint_contains(xy), np.maximum(h, b.h), h)
        return h

    def composite(self, img: np.ndarray, K: np.ndarray, R_world_camera: np.ndarray,
                  c_world_m: np.ndarray, extra: tuple[tuple[Box, np.ndarray], ...] = ()) -> None:
        """Draw the visible faces into ``img`` (canvas radiance, in place).

        ``extra``: ``(box, face texture)`` pairs posed for this instant (moving objects),
        sorted into the same painter's order as the static boxes.
        """
        R_cw = R_world_camera.T
        items = list(zip(self.boxes, self.textures, strict=True)) + list(extra)
        order = sorted(range(len(items)), key=lambda k: -np.hypot(
            items[k][0].x - c_world_m[0], items[k][0].y - c_world_m[1]))
        H_img, W_img = img.shape
        for k in order:
            box, tex = items[k]
            s = 1.0 / tex.shape[0]
            ones = self._ones.get(tex.shape[0])
            if ones is None:
                ones = self._ones[tex.shape[0]] = np.ones(tex.shape, np.float32)
            for o, e1, e2, n in box.faces():
                if np.dot(n, c_world_m - (o + 0.5 * (e1 + e2))) <= 0:
                    continue  # back face
                corners = np.array([o, o + e1, o + e1 + e2, o + e2])
                cam = (corners - c_world_m) @ R_cw.T
                if (cam[:, 2] < 0.02).any():
                    continue
                px = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
                x0, y0 = np.floor(px.min(0)).astype(int) - 1
                x1, y1 = np.ceil(px.max(0)).astype(int) + 2
                x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W_img), min(y1, H_img)
                if x1 <= x0 or y1 <= y0:
                    continue
                # Face texel (j, i) -> world o + e1 s j + e2 s i -> pixel, then into the ROI.
                H = K @ np.column_stack([R_cw @ (e1 * s), R_cw @ (e2 * s), R_cw @ (o - c_world_m)])
                H = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H
                size = (x1 - x0, y1 - y0)
                shade = 1.0 if n[2] > 0.5 else 0.65  # sides get less of the overhead light
                face = cv2.warpPerspective(tex, H, size, flags=cv2.INTER_LINEAR,
                                           borderMode=cv2.BORDER_REPLICATE)
                mask = cv2.warpPerspective(ones, H, size, flags=cv2.INTER_LINEAR,
                                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                roi = img[y0:y1, x0:x1]
                roi += mask * (shade * face - roi)
