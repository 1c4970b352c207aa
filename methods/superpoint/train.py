"""``bench train superpoint``: the SuperPoint recipe, scaled to a few CPU-minutes.

Phases (each resumable from its checkpoint in ``--work``):

1. ``magicpoint``: backbone + detector head on rendered shapes with known corners
   (:mod:`methods.superpoint.shapes`), 65-class cell cross-entropy.
2. ``adapt``: homographic adaptation: MagicPoint's heatmaps on random homographic warps
   of ground-texture crops from the TRAINING scenes, un-warped and averaged; their local
   maxima become pseudo ground truth.
3. ``joint``: the whole net on warped texture pairs: detector loss on the pseudo labels in
   both images, SuperPoint's descriptor hinge loss between them.

Every step's data comes from ``seed`` and the step number, so a resumed run reproduces an
uninterrupted one. The defaults are the recipe of the shipped weights (MODEL_CARD.md);
the result goes to ``--export`` (default ``WORK/superpoint_ofbench_v1.pt``).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as fn

from bench.checkpoint import load_checkpoint, plain
from bench.errors import BenchError
from methods.superpoint import shapes
from methods.superpoint.model import SuperPointNet

log = logging.getLogger(__name__)

DEFAULT_WORK = Path("build/superpoint_train")
SHIPPED = Path(__file__).parent / "weights" / "superpoint_ofbench_v1.pt"


CL = torch.channels_last  # ~25 % faster convolutions on the CPU (oneDNN) than NCHW


def _to_tensor(imgs: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(imgs.astype(np.float32) / 255.0)[:, None].contiguous(memory_format=CL)


def _ckpt(work: Path, phase: str) -> Path:
    return work / f"{phase}.ckpt"


def _load(work: Path, phase: str, net: torch.nn.Module, opt: torch.optim.Optimizer) -> dict:
    path = _ckpt(work, phase)
    if not path.exists():
        return {"step": 0, "losses": [], "elapsed_s": 0.0}
    state = load_checkpoint(path, what=f"{phase} checkpoint",
                            hint=f"delete it (or use another --work) to train {phase} again")
    net.load_state_dict(state["net"])
    opt.load_state_dict(state["opt"])
    return state["meta"]


def _save(work: Path, phase: str, net: torch.nn.Module, opt: torch.optim.Optimizer,
          meta: dict) -> None:
    work.mkdir(parents=True, exist_ok=True)
    tmp = _ckpt(work, phase).with_suffix(".tmp")
    torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "meta": plain(meta)}, tmp)
    tmp.replace(_ckpt(work, phase))  # atomic: a kill mid-write never corrupts the checkpoint
    (work / f"{phase}_losses.json").write_text(json.dumps(meta))


def detector_loss(net: SuperPointNet, feat: torch.Tensor, labels: torch.Tensor,
                  valid: torch.Tensor | None = None) -> torch.Tensor:
    """Cell cross-entropy; ``labels`` ``(B, Hc, Wc)`` in 0..64, ``valid`` masks cells."""
    ce = fn.cross_entropy(net.detector_logits(feat), labels, reduction="none")
    if valid is None:
        return ce.mean()
    return (ce * valid).sum() / valid.sum().clamp(min=1)


def train_magicpoint(args: argparse.Namespace) -> SuperPointNet:
    """Phase 1: detector on synthetic shapes. Returns the trained net (eval mode)."""
    torch.manual_seed(args.seed)
    net = SuperPointNet(batch_norm=True)
    with torch.no_grad():
        # Prior init (as RetinaNet): ~98 % of cells hold no corner; starting the dustbin
        # logit at that prior saves the thousands of steps the BN bias needs to get there.
        net.convPb.bn.bias[-1] = float(np.log(0.98 / (0.02 / 64)))
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    meta = _load(args.work, "magicpoint", net, opt)
    net.to(memory_format=CL).train()
    t_last, t0 = time.monotonic(), time.monotonic() - meta["elapsed_s"]
    while meta["step"] < args.mp_steps:
        step = meta["step"]
        imgs, labs, _ = shapes.batch(args.seed * 1_000_003 + step, args.batch, args.height,
                                     args.width)
        loss = detector_loss(net, net.encode(_to_tensor(imgs)), torch.from_numpy(labs))
        opt.zero_grad()
        loss.backward()
        opt.step()
        meta["losses"].append(round(float(loss.detach()), 5))
        meta["step"] = step + 1
        now = time.monotonic()
        if now - t_last > args.ckpt_s or meta["step"] == args.mp_steps:
            meta["elapsed_s"] = now - t0
            _save(args.work, "magicpoint", net, opt, meta)
            t_last = now
            log.info("magicpoint step %d loss(last 50) %.4f  %.0f s", meta["step"],
                     np.mean(meta["losses"][-50:]), meta["elapsed_s"])
    return net.to(memory_format=torch.contiguous_format).eval()


def train_joint(args: argparse.Namespace, net: SuperPointNet, data: dict) -> SuperPointNet:
    """Phase 3: whole net on warped texture pairs (pseudo-label detector + descriptor loss)."""
    from methods.superpoint.adapt import descriptor_loss, joint_batch

    opt = torch.optim.Adam(net.parameters(), lr=args.joint_lr)
    meta = _load(args.work, "joint", net, opt)
    net.to(memory_format=CL).train()
    t_last, t0 = time.monotonic(), time.monotonic() - meta["elapsed_s"]
    meta.setdefault("det_losses", [])
    meta.setdefault("desc_losses", [])
    while meta["step"] < args.joint_steps:
        step = meta["step"]
        a, b, la, lb, vb, H = joint_batch(data, step, args.seed, args.joint_batch)
        feat = net.encode(torch.cat([a, b]).contiguous(memory_format=CL))
        fa, fb = feat.chunk(2)
        det = detector_loss(net, fa, la) + detector_loss(net, fb, lb, vb)
        desc = descriptor_loss(net.descriptors(fa), net.descriptors(fb), H, vb)
        loss = det + args.lambda_desc * desc
        opt.zero_grad()
        loss.backward()
        opt.step()
        meta["losses"].append(round(float(loss.detach()), 5))
        meta["det_losses"].append(round(float(det.detach()), 5))
        meta["desc_losses"].append(round(float(desc.detach()), 5))
        meta["step"] = step + 1
        now = time.monotonic()
        if now - t_last > args.ckpt_s or meta["step"] == args.joint_steps:
            meta["elapsed_s"] = now - t0
            _save(args.work, "joint", net, opt, meta)
            t_last = now
            log.info("joint step %d det %.4f desc %.4f  %.0f s", meta["step"],
                     np.mean(meta["det_losses"][-50:]), np.mean(meta["desc_losses"][-50:]),
                     meta["elapsed_s"])
    return net.to(memory_format=torch.contiguous_format).eval()


def _phase_net(args: argparse.Namespace, phase: str) -> SuperPointNet:
    """The net saved at the end of ``phase`` (its checkpoint must be complete)."""
    path = _ckpt(args.work, phase)
    if not path.exists():
        raise BenchError(f"no {phase} checkpoint in {args.work}: run --phases {phase} first")
    net = SuperPointNet(batch_norm=True)
    net.load_state_dict(load_checkpoint(path, what=f"{phase} checkpoint",
                                        hint=f"run --phases {phase} again")["net"])
    return net.eval()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench train superpoint", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=DEFAULT_WORK, help="checkpoint folder")
    p.add_argument("--phases", default="magicpoint,adapt,joint",
                   help="comma list of magicpoint,adapt,joint (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--mp-steps", type=int, default=807, help="MagicPoint steps")
    p.add_argument("--adapt-images", type=int, default=960, help="adaptation crops")
    p.add_argument("--texture-size", type=int, default=768, help="training texture side, px")
    p.add_argument("--adapt-warps", type=int, default=12, help="homographies per crop")
    p.add_argument("--adapt-threshold", type=float, default=0.015)
    p.add_argument("--adapt-top-k", type=int, default=150)
    p.add_argument("--joint-steps", type=int, default=400)
    p.add_argument("--joint-batch", type=int, default=4, help="image pairs per step")
    p.add_argument("--joint-lr", type=float, default=3e-4)
    p.add_argument("--lambda-desc", type=float, default=1.0, help="descriptor loss weight")
    p.add_argument("--ckpt-s", type=float, default=60.0, help="checkpoint every N seconds")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--half", action="store_true", help="export float16 tensors")
    p.add_argument("--export", type=Path, default=None,
                   help="write the final weights here (default: WORK/superpoint_ofbench_v1.pt; "
                   f"the shipped file is {SHIPPED})")
    return p


def main(argv: list[str]) -> int:
    """Entry point of ``bench train superpoint``; returns an exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(args.threads)
    if args.height % 8 or args.width % 8:
        raise BenchError("--height and --width must be multiples of 8")
    phases = [s.strip() for s in args.phases.split(",") if s.strip()]
    unknown = set(phases) - {"magicpoint", "adapt", "joint"}
    if unknown:
        raise BenchError(f"unknown phase(s) {sorted(unknown)}; use magicpoint, adapt, joint")
    net = None
    if "magicpoint" in phases:
        net = train_magicpoint(args)
    data = None
    if "adapt" in phases or "joint" in phases:
        from methods.superpoint.adapt import pseudo_labels

        data = pseudo_labels(net or _phase_net(args, "magicpoint"), args.adapt_images,
                             seed=args.seed, height=args.height, width=args.width,
                             n_warps=args.adapt_warps, threshold=args.adapt_threshold,
                             top_k=args.adapt_top_k, path=args.work / "adapt.npz",
                             texture_size=args.texture_size)
        log.info("adapt: %d crops, %.1f keypoints each", len(data["counts"]),
                 float(np.mean(data["counts"])))
    if "joint" in phases:
        joint_init = _ckpt(args.work, "joint").exists()
        net = train_joint(args, SuperPointNet(batch_norm=True) if joint_init
                          else _phase_net(args, "magicpoint"), data)
    export(args, net or _phase_net(args, "joint" if "joint" in phases else "magicpoint"))
    return 0


def export(args: argparse.Namespace, net: SuperPointNet) -> None:
    """Write the weights in the ofbench format with the training record as metadata."""
    from methods.superpoint.weights import save_ofbench

    record = {}
    for phase in ("magicpoint", "joint"):
        f = args.work / f"{phase}_losses.json"
        if f.exists():
            m = json.loads(f.read_text())
            record[phase] = {"steps": m["step"], "elapsed_s": round(m["elapsed_s"], 1)}
    meta = {"trained_by": "bench train superpoint", "seed": args.seed,
            "crop": [args.height, args.width], "phases": record}
    path = args.export or args.work / SHIPPED.name
    sha = save_ofbench(net, path, meta, half=args.half)
    log.info("exported %s sha256 %s", path, sha)
