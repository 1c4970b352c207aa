"""The training loop of ``bench train ours``: deterministic, checkpointed per epoch."""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from methods.ours.model import (
    N_PARAMS,
    FeatureScoreNet,
    count_params,
    file_sha256,
    flops_per_patch,
    save_weights,
)
from methods.ours.patches import normalise_patches
from methods.ours.scoring import export_onnx


def _tensors(patches: np.ndarray, labels: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.from_numpy(normalise_patches(patches))[:, None],
            torch.from_numpy(labels.astype(np.float32)))


def _evaluate(model: FeatureScoreNet, x: torch.Tensor, y: torch.Tensor,
              groups: np.ndarray) -> dict[str, float]:
    """Loss, accuracy (s > 0.5), pooled AUC and the mean of per-sequence AUCs.

    The per-sequence AUC is what pruning within a frame relies on (it ranks candidates
    of one scene); the pooled one also needs scores comparable across scenes.
    """
    from methods.ours.train import roc_auc

    model.eval()
    with torch.inference_mode():
        logits = torch.cat([model.logits(x[i:i + 4096]) for i in range(0, len(x), 4096)])
    loss = float(nn.functional.binary_cross_entropy_with_logits(logits, y))
    s = torch.sigmoid(logits).numpy()
    yn = y.numpy().astype(np.uint8)
    per = [roc_auc(yn[groups == g], s[groups == g]) for g in np.unique(groups)]
    per = [a for a in per if np.isfinite(a)]
    return {"loss": loss, "accuracy": float(((s > 0.5) == (yn == 1)).mean()),
            "auc": roc_auc(yn, s), "auc_per_sequence": float(np.mean(per)) if per else np.nan}


def fit(data: dict[str, tuple[np.ndarray, np.ndarray]], stats: dict[str, Any], sources: list,
        args: argparse.Namespace) -> int:
    """Train on ``data["train"]``, validate on ``data["val"]``, write weights + ONNX + JSON."""
    torch.set_num_threads(max(1, args.threads))
    torch.use_deterministic_algorithms(True)
    xt, yt = _tensors(*data["train"][:2])
    xv, yv = _tensors(*data["val"][:2])
    gt, gv = data["train"][2], data["val"][2]
    digest = hashlib.sha1(data["train"][0].tobytes() + data["train"][1].tobytes()
                          + data["val"][0].tobytes()).hexdigest()
    run_key = json.dumps({"data": digest, "seed": args.seed, "epochs": args.epochs,
                          "batch": args.batch, "lr": args.lr})
    torch.manual_seed(args.seed)
    model = FeatureScoreNet()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    loss_fn = nn.BCEWithLogitsLoss()  # eq. 8 on sigmoid(logit), numerically stable
    ckpt_path = Path(args.out).with_suffix(".ckpt")
    history: list[dict[str, float]] = []
    start = 0
    if ckpt_path.is_file() and not args.fresh:
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ck.get("run_key") == run_key:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["opt"])
            torch.set_rng_state(ck["torch_rng"])
            history, start = ck["history"], ck["epoch"]
            print(f"resuming after epoch {start} from {ckpt_path}", flush=True)
    t0 = time.perf_counter()
    for epoch in range(start, args.epochs):
        model.train()
        g = torch.Generator().manual_seed(args.seed * 1000 + epoch)
        perm = torch.randperm(len(xt), generator=g)
        total = 0.0
        for i in range(0, len(perm), args.batch):
            b = perm[i:i + args.batch]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(model.logits(xt[b]), yt[b])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        ev = _evaluate(model, xv, yv, gv)
        history.append({"epoch": epoch + 1, "train_loss": total / len(perm),
                        **{f"val_{k}": v for k, v in ev.items()}})
        ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"run_key": run_key, "model": model.state_dict(), "opt": opt.state_dict(),
                    "torch_rng": torch.get_rng_state(), "history": history,
                    "epoch": epoch + 1}, ckpt_path)
        h = history[-1]
        print(f"epoch {epoch + 1}/{args.epochs}: train loss {h['train_loss']:.4f}, val loss "
              f"{h['val_loss']:.4f}, acc {h['val_accuracy']:.3f}, AUC {h['val_auc']:.3f} "
              f"(per sequence {h['val_auc_per_sequence']:.3f}) "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    train_ev = _evaluate(model, xt, yt, gt)
    meta = {
        "architecture": "Conv1-16 3x3/ReLU/pool2, Conv16-32 3x3/ReLU/pool2, FC2048-64/ReLU/"
                        "drop0.2, FC64-1/sigmoid (thesis 2.6.2)",
        "params": count_params(model), "params_expected": N_PARAMS,
        "flops_per_patch": flops_per_patch(model),
        "schedule": {"optimizer": "Adam", "lr": args.lr, "batch": args.batch,
                     "epochs": args.epochs, "seed": args.seed, "loss": "binary cross-entropy"},
        "data": {"sources": [{"name": s.name, "kind": s.kind, "frames": s.n_frames}
                             for s in sources], **stats},
        "history": history,
        "final": {"train": train_ev, "val": history[-1] if history else {}},
        "versions": {"torch": torch.__version__, "numpy": np.__version__,
                     "python": platform.python_version()},
    }
    out = Path(args.out)
    save_weights(model, out, meta)
    export_onnx(model.eval(), out.with_suffix(".onnx"))
    meta["sha256"] = {"pt": file_sha256(out), "onnx": file_sha256(out.with_suffix(".onnx"))}
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
    ckpt_path.unlink(missing_ok=True)
    v = history[-1]
    print(f"wrote {out} (+ .onnx, .json): val accuracy {v['val_accuracy']:.3f}, "
          f"AUC {v['val_auc']:.3f}", flush=True)
    return 0
