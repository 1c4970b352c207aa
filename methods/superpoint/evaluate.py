"""Detection metrics of SuperPoint weights (the model card's numbers).

``python -m methods.superpoint.evaluate [--weights FILE] [--out FILE.json]`` measures:

* parameter count and FLOPs per frame at the run resolution (FlopCounterMode);
* corner precision / recall (2 px) on held-out rendered shapes, ORB beside it;
* repeatability against ORB on texture pairs of the EVALUATION scenes (never trained on)
  under known random homographies (SuperPoint's protocol: top-k points, 3 px, points in
  the shared view only);
* ms per dense forward pass, eager PyTorch vs ONNX Runtime, and their keypoint agreement.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from methods.superpoint import shapes
from methods.superpoint.homography import inside, sample_homography, texture_crops, warp_points
from methods.superpoint.model import count_parameters, extract_keypoints, flops_per_frame
from methods.superpoint.onnx_backend import OnnxBackend, TorchBackend, keypoint_agreement, time_ms
from methods.superpoint.weights import load_weights

HELD_OUT_SEED = 987_654_321  # far from the training seeds (seed * 1_000_003 + step)


def _orb(n: int):
    return cv2.ORB_create(nfeatures=n, scaleFactor=1.2, nlevels=8, fastThreshold=20)


def orb_points(orb, img: np.ndarray) -> np.ndarray:
    kps = orb.detect(img, None)
    return cv2.KeyPoint_convert(kps).reshape(-1, 2) if kps else np.zeros((0, 2), np.float32)


def _near(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    """``(len(a),)`` bool: each point of ``a`` has a point of ``b`` within ``eps`` px."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(len(a), bool)
    d, _ = cKDTree(b).query(a, k=1)
    return d <= eps


def precision_recall(detect, n_images: int, eps: float = 2.0) -> dict[str, float]:
    """Corner precision/recall of ``detect(img) -> (N, 2)`` on held-out synthetic shapes."""
    imgs, _, gts = shapes.batch(HELD_OUT_SEED, n_images)
    tp_det = n_det = tp_gt = n_gt = 0
    for img, gt in zip(imgs, gts, strict=True):
        det = detect(img)
        tp_det += int(_near(det, gt, eps).sum())
        tp_gt += int(_near(gt, det, eps).sum())
        n_det, n_gt = n_det + len(det), n_gt + len(gt)
    return {"precision": tp_det / max(n_det, 1), "recall": tp_gt / max(n_gt, 1),
            "detections_per_image": n_det / n_images, "corners_per_image": n_gt / n_images}


def repeatability(detect, pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  eps: float = 3.0) -> dict[str, float]:
    """Mean repeatability over ``(img1, img2, H_2_1)`` pairs (SuperPoint paper, eq. in 6.2)."""
    reps, counts = [], []
    for img1, img2, H in pairs:
        h, w = img1.shape
        p1, p2 = detect(img1), detect(img2)
        p1w = warp_points(H, p1)
        p2w = warp_points(np.linalg.inv(H), p2)
        k1, k2 = inside(p1w, h, w), inside(p2w, h, w)  # in the shared view only
        n = int(k1.sum() + k2.sum())
        if n == 0:
            continue
        rep = _near(p1w[k1], p2, eps).sum() + _near(p2w[k2], p1, eps).sum()
        reps.append(rep / n)
        counts.append(n / 2)
    return {"repeatability": float(np.mean(reps)), "points_per_image": float(np.mean(counts)),
            "pairs": len(reps)}


def eval_pairs(n_per_scene: int, height: int, width: int, seed: int = 5
               ) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Texture pairs of each evaluation scene: crop, its warp by a known homography."""
    from bench.synth.scenes import EVAL_SCENES, scene_texture

    rng = np.random.default_rng(seed)
    out = {}
    for scene in EVAL_SCENES:
        tex = scene_texture(scene, 1024, seed=seed)[0]
        crops = texture_crops([tex], n_per_scene, rng, height, width, zoom=(0.8, 1.25))
        pairs = []
        for img in crops:
            H = sample_homography(rng, height, width)
            pairs.append((img, cv2.warpPerspective(img, H, (width, height),
                                                   flags=cv2.INTER_LINEAR), H))
        out[scene] = pairs
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m methods.superpoint.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", default=None, help="weight file (default: the shipped one)")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--run-size", default="640x400", help="run resolution WxH (FLOPs, timing)")
    p.add_argument("--shapes", type=int, default=200, help="held-out synthetic images")
    p.add_argument("--pairs", type=int, default=20, help="texture pairs per eval scene")
    p.add_argument("--pair-size", default="320x240", help="texture pair resolution WxH")
    p.add_argument("--top-k", type=int, default=300, help="points per image for repeatability")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10, help="timed forward passes per back-end")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    net, info = load_weights(args.weights)
    rw, rh = (int(v) for v in args.run_size.split("x"))
    pw, ph = (int(v) for v in args.pair_size.split("x"))
    res: dict = {"weights": info.identity(), "weights_meta": info.meta,
                 "parameters": count_parameters(net),
                 "gflops_per_frame": round(flops_per_frame(net, rh, rw) / 1e9, 3),
                 "run_size": [rw, rh]}
    ort = OnnxBackend(net, threads=args.threads)

    def sp(top_k: int, threshold: float = 0.015):
        def detect(img: np.ndarray) -> np.ndarray:
            heat, _ = ort(img.astype(np.float32) / 255.0)
            return extract_keypoints(heat, nms_radius=4, border_px=4, threshold=threshold,
                                     top_k=top_k).points_px
        return detect

    orb500 = _orb(500)
    res["synthetic_shapes"] = {"superpoint": precision_recall(sp(0), args.shapes),
                               "orb": precision_recall(lambda im: orb_points(orb500, im),
                                                       args.shapes)}
    orb_k = _orb(args.top_k)
    rep: dict = {}
    for scene, pairs in eval_pairs(args.pairs, ph, pw).items():
        # pure top-k (no threshold), as SuperPoint's protocol: both detectors give k points
        rep[scene] = {"superpoint": repeatability(sp(args.top_k, threshold=0.0), pairs),
                      "orb": repeatability(lambda im: orb_points(orb_k, im), pairs)}
    res["repeatability"] = {"top_k": args.top_k, "eps_px": 3.0, "size": [pw, ph], **rep}
    res["repeatability"]["mean"] = {m: float(np.mean([rep[s][m]["repeatability"] for s in rep]))
                                    for m in ("superpoint", "orb")}
    x = eval_pairs(1, rh, rw)["gravel"][0][0].astype(np.float32) / 255.0  # a run-size image
    eager = TorchBackend(net, threads=args.threads)

    def kp(h):
        return extract_keypoints(h, nms_radius=4, border_px=4, threshold=0.015, top_k=500).points_px

    res["timing"] = {"size": [rw, rh], "threads": args.threads,
                     "torch_ms": round(time_ms(eager, x, repeats=args.repeats), 1),
                     "onnx_ms": round(time_ms(ort, x, repeats=args.repeats), 1),
                     "keypoint_agreement": keypoint_agreement(kp(eager(x)[0]), kp(ort(x)[0])),
                     "load_average": os.getloadavg(),
                     "cpu": platform.processor() or platform.machine(),
                     "torch": torch.__version__}
    text = json.dumps(res, indent=1, default=float)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
