"""The training loop of ``bench train ours``: augmentation, early stopping, held-out AUCs.

Deterministic for a seed (seeded torch generator per epoch, deterministic algorithms,
CPU); a checkpoint after every epoch and a record after every finished fold, keyed by
everything that determines them, so an interrupted run resumes.
"""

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

from bench.checkpoint import load_checkpoint, plain
from methods.ours.labels import REASON_LK, SURF_FLOOR
from methods.ours.model import (
    N_PARAMS,
    FeatureScoreNet,
    count_params,
    file_sha256,
    flops_per_patch,
    save_weights,
)
from methods.ours.patches import STD_FLOOR, normalise_patches
from methods.ours.scoring import export_onnx
from methods.ours.train import (
    SeqData,
    eval_subset,
    frame_auc,
    gather,
    min_eig_score,
    roc_auc,
    scene_folds,
    split_val,
)

#: Augmentation (kornia, on the fly, training only), on raw patches scaled to [0, 1]:
#: photometric changes (gamma, clipped brightness / contrast, a little noise and blur)
#: and small geometric jitter (the keypoint is rounded to the pixel; LK does not care
#: about the patch's orientation and the motion direction is unknown), so the network
#: cannot memorise a scene's exact grey levels or layout. Noise and blur stay small
#: (1 grey level, sigma <= 0.5 px): more would change the patch's signal-to-noise ratio
#: and texture scale, which is what decides its label.
AUGMENT = {"gamma": (0.7, 1.4), "brightness": 0.1, "contrast": 0.2, "noise_std": 0.004,
           "noise_p": 0.3, "blur_sigma": (0.1, 0.5), "blur_p": 0.2, "degrees": 10.0,
           "translate_px": 1.0, "scale": (0.95, 1.05), "rot90_flip": True}


def build_augment(size: int = 32) -> nn.Module:
    """kornia pipeline ``(B, 1, S, S)`` in [0, 1] -> same (runs on any torch device)."""
    import kornia.augmentation as kaug

    a = AUGMENT
    return nn.Sequential(
        kaug.RandomAffine(degrees=a["degrees"], translate=(a["translate_px"] / size,) * 2,
                       scale=a["scale"], padding_mode="reflection", p=0.5),
        kaug.ColorJiggle(brightness=a["brightness"], contrast=a["contrast"], p=0.5),
        kaug.RandomGamma(gamma=a["gamma"], p=0.5),
        kaug.RandomGaussianBlur((3, 3), a["blur_sigma"], p=a["blur_p"]),
        kaug.RandomGaussianNoise(std=a["noise_std"], p=a["noise_p"]),
    )


def normalise_torch(x: torch.Tensor) -> torch.Tensor:
    """``(B, 1, S, S)`` grey levels -> zero mean / unit variance per patch, exactly as
    :func:`~methods.ours.patches.normalise_patches` (population std, same floor)."""
    mean = x.mean(dim=(2, 3), keepdim=True)
    std = x.std(dim=(2, 3), keepdim=True, unbiased=False)
    return (x - mean) / std.clamp_min(STD_FLOOR)


def square_symmetries(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """One of the 8 exact symmetries of the square per sample (``(B, C, S, S)`` tensor)."""
    k = torch.randint(0, 4, (len(x),), generator=g)
    flip = torch.randint(0, 2, (len(x),), generator=g).bool()
    x = torch.where(flip[:, None, None, None], torch.flip(x, dims=(3,)), x)
    for r in range(1, 4):
        m = k == r
        if m.any():
            x[m] = torch.rot90(x[m], r, dims=(2, 3))
    return x


def augment_batch(raw: torch.Tensor, aug: nn.Module, g: torch.Generator) -> torch.Tensor:
    """``(B, 32, 32)`` uint8 -> augmented, normalised ``(B, 1, 32, 32)`` float32.

    Called on chunks of thousands of patches: kornia's cost is mostly per call.
    """
    x = raw[:, None].float() / 255.0
    if AUGMENT["rot90_flip"]:
        x = square_symmetries(x, g)
    x = aug(x).clamp(0.0, 1.0) * 255.0
    return normalise_torch(x)


def _logits(model: FeatureScoreNet, x: torch.Tensor) -> torch.Tensor:
    model.eval()
    with torch.inference_mode():
        return torch.cat([model.logits(x[i:i + 4096]) for i in range(0, len(x), 4096)])


def _norm(patches: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(normalise_patches(patches))[:, None]


def train_model(xt: np.ndarray, yt: np.ndarray, xv: np.ndarray, yv: np.ndarray,
                args: argparse.Namespace, ckpt_path: Path, tag: str
                ) -> tuple[FeatureScoreNet, list[dict[str, float]], int]:
    """Train with early stopping on validation loss; the best epoch's weights.

    Args:
        xt, yt: ``(N, 32, 32)`` uint8 raw training patches and ``(N,)`` labels.
        xv, yv: the validation scenes' (never augmented).

    Returns:
        ``(model at the best epoch, history, best epoch)``.
    """
    digest = hashlib.sha1(xt.tobytes() + yt.tobytes() + xv.tobytes() + yv.tobytes())
    run_key = json.dumps({"data": digest.hexdigest(), "seed": args.seed, "epochs": args.epochs,
                          "patience": args.patience, "batch": args.batch, "lr": args.lr,
                          "augment": None if args.no_augment else AUGMENT})
    torch.manual_seed(args.seed)
    model = FeatureScoreNet()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    loss_fn = nn.BCEWithLogitsLoss()  # eq. 8 on sigmoid(logit), numerically stable
    aug = None if args.no_augment else build_augment()
    xt_raw = torch.from_numpy(np.ascontiguousarray(xt))
    xt_norm = _norm(xt) if args.no_augment else None
    ytt = torch.from_numpy(yt.astype(np.float32))
    xvn, yvt = _norm(xv), torch.from_numpy(yv.astype(np.float32))
    history: list[dict[str, float]] = []
    best = {"loss": float("inf"), "epoch": 0, "state": None}
    start = 0
    if ckpt_path.is_file() and not args.fresh:
        ck = load_checkpoint(ckpt_path, what="training checkpoint",
                             hint="delete it or pass --fresh to train again")
        if ck.get("run_key") == run_key:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["opt"])
            history, start, best = ck["history"], ck["epoch"], ck["best"]
            print(f"{tag}: resuming after epoch {start} from {ckpt_path}", flush=True)
    t0 = time.perf_counter()
    for epoch in range(start, args.epochs):
        if epoch - best["epoch"] >= args.patience:
            break
        model.train()
        g = torch.Generator().manual_seed(args.seed * 1000 + epoch)
        torch.manual_seed(args.seed * 1000 + epoch)  # kornia draws from the global RNG
        perm = torch.randperm(len(ytt), generator=g)
        total = 0.0
        chunk = args.batch * 64  # augmented together, then cut into batches
        for c in range(0, len(perm), chunk):
            pc = perm[c:c + chunk]
            xc = xt_norm[pc] if aug is None else augment_batch(xt_raw[pc], aug, g)
            for i in range(0, len(pc), args.batch):
                xb, yb = xc[i:i + args.batch], ytt[pc[i:i + args.batch]]
                opt.zero_grad(set_to_none=True)
                loss = loss_fn(model.logits(xb), yb)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(yb)
        lv = _logits(model, xvn)
        val_loss = float(nn.functional.binary_cross_entropy_with_logits(lv, yvt))
        h = {"epoch": epoch + 1, "train_loss": total / len(perm), "val_loss": val_loss,
             "val_auc": roc_auc(yv, lv.numpy())}
        history.append(h)
        if val_loss < best["loss"]:
            best = {"loss": val_loss, "epoch": epoch + 1,
                    "state": {k: v.clone() for k, v in model.state_dict().items()}}
        ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"run_key": run_key, "model": model.state_dict(), "opt": opt.state_dict(),
                    "history": plain(history), "epoch": epoch + 1,
                    "best": {**best, "loss": float(best["loss"]), "epoch": int(best["epoch"])}},
                   ckpt_path)
        print(f"{tag} epoch {epoch + 1}/{args.epochs}: train loss {h['train_loss']:.4f}, "
              f"val loss {val_loss:.4f}, val AUC {h['val_auc']:.3f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if best["state"] is not None:
        model.load_state_dict(best["state"])
    return model.eval(), history, int(best["epoch"])


# ------------------------------------------------------------------------------ report
#: Phenomena whose failures a patch shows (texture, edges of shadows / highlights / boxes,
#: a moving object's own texture) versus those set by the unknown motion (speed: blur
#: and aliasing) -- the cause table separates them.
def cause_masks(sd: SeqData) -> dict[str, np.ndarray]:
    """Failure subsets of one sequence by cause (True = a failure of that cause)."""
    fail = sd.labels == 0
    lk = fail & (sd.reason == REASON_LK)
    drift = fail & ~lk
    tr = sd.tracks
    out = {"lk_lost": lk, "drift": drift}
    if (tr.surface >= SURF_FLOOR).any():
        out["drift_box_edge"] = drift & tr.box_edge
        out["drift_box_top"] = drift & (tr.surface >= 0) & ~tr.box_edge
        out["drift_floor"] = drift & (tr.surface == SURF_FLOOR) & ~tr.box_edge
    return out


def score_heldout(model: FeatureScoreNet, seqs: list[SeqData], max_frames: int
                  ) -> list[dict[str, Any]]:
    """Scores of whole frames of held-out sequences, with baseline scores."""
    rows = []
    for sd in seqs:
        idx = eval_subset(sd, max_frames)
        p = sd.tracks.patches[idx]
        s = torch.sigmoid(_logits(model, _norm(p))).numpy()
        rows.append({"sd": sd, "idx": idx, "cnn": s, "orb_response": sd.tracks.response[idx],
                     "min_eig": min_eig_score(p)})
    return rows


def auc_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-candidate and per-frame AUC (CNN and baselines) per sequence, per phenomenon,
    per speed and per failure cause, from held-out scores."""
    scorers = ("cnn", "orb_response", "min_eig")

    def block(parts: list[tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]]
              ) -> dict[str, Any]:
        y = np.concatenate([q[0] for q in parts])
        fr = np.concatenate([q[2] for q in parts])
        d: dict[str, Any] = {"candidates": int(len(y)), "survival_rate": float(y.mean())
                             if len(y) else float("nan")}
        for k in scorers:
            s = np.concatenate([q[1][k] for q in parts])
            d[f"auc_{k}"] = roc_auc(y, s)
            d[f"frame_auc_{k}"], d["frames"] = frame_auc(y, s, fr)
        return d

    def part(r, mask=None):
        sd, idx = r["sd"], r["idx"]
        m = slice(None) if mask is None else mask
        # frame ids offset by the row, so frames of two sequences never merge
        fr = sd.tracks.window[idx].astype(np.int64) + r["row"] * 10**7
        return (sd.labels[idx][m], {k: r[k][m] for k in scorers}, fr[m])

    for i, r in enumerate(rows):
        r["row"] = i

    out: dict[str, Any] = {"per_sequence": {}, "per_phenomenon": {}, "per_speed": {},
                           "per_cause": {}}
    for r in rows:
        out["per_sequence"][r["sd"].src.name] = {"scene": r["sd"].src.scene,
                                                 "phenomena": list(r["sd"].src.phenomena),
                                                 **block([part(r)])}
    out["all"] = block([part(r) for r in rows])
    # Pooled AUC also ranks scenes (and, across folds, models) against each other; the
    # mean of per-sequence AUCs is the within-scene figure pruning depends on.
    ps = list(out["per_sequence"].values())
    out["mean_per_sequence"] = {"candidates": int(sum(d["candidates"] for d in ps)),
                                "survival_rate": float(np.mean([d["survival_rate"] for d in ps])),
                                "frames": int(sum(d["frames"] for d in ps)),
                                **{k: float(np.nanmean([d[k] for d in ps])) for k in ps[0]
                                   if k.startswith(("auc_", "frame_auc_"))}} if ps else {}
    phen = sorted({p for r in rows for p in (r["sd"].src.phenomena or ("none",))})
    for p in phen:
        sel = [part(r) for r in rows if p in (r["sd"].src.phenomena or ("none",))]
        out["per_phenomenon"][p] = {"sequences": len(sel), **block(sel)}
    for name, lo, hi in (("<=0.5 m/s", 0, 0.55), ("0.7-1.0 m/s", 0.55, 1.05),
                         (">=1.2 m/s", 1.05, 99)):
        sel = [part(r) for r in rows if lo <= r["sd"].src.speed_mps < hi]
        if sel:
            out["per_speed"][name] = {"sequences": len(sel), **block(sel)}
    # Cause AUC: the failures of one cause against all survivors of the same sequences.
    causes: dict[str, list] = {}
    for r in rows:
        sd, idx = r["sd"], r["idx"]
        surv = sd.labels[idx] == 1
        for c, m in cause_masks(sd).items():
            mm = m[idx]
            if mm.any():
                causes.setdefault(c, []).append(part(r, surv | mm))
        for p in sd.src.phenomena or ("none",):  # drift failures by the log's phenomenon
            mm = (cause_masks(sd)["drift"])[idx]
            if mm.any():
                causes.setdefault(f"drift_in_{p}_logs", []).append(part(r, surv | mm))
    for c, sel in sorted(causes.items()):
        b = block(sel)
        b["failures"] = int(round(b["candidates"] * (1 - b["survival_rate"])))
        out["per_cause"][c] = b
    return out


def _cv(seqs: list[SeqData], args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Grouped K-fold: every scene scored by a model that never saw it."""
    scenes = sorted({sd.src.scene for sd in seqs})
    folds = scene_folds(scenes, args.folds, args.seed)
    rows, per_fold = [], []
    for k, test in enumerate(folds):
        rest = [s for s in scenes if s not in test]
        tr_sc, va_sc = split_val(rest, args.val_frac, args.seed + k)
        xt, yt = gather(seqs, tr_sc, args.per_log, args.seed, args.balance)
        xv, yv = gather(seqs, va_sc, args.per_log, args.seed, args.balance)
        print(f"fold {k + 1}/{len(folds)}: test {test}, val {va_sc}, {len(yt)} train / "
              f"{len(yv)} val samples", flush=True)
        model, hist, best = train_model(xt, yt, xv, yv, args,
                                        out.with_suffix(f".fold{k}.ckpt"), f"fold {k + 1}")
        held = [sd for sd in seqs if sd.src.scene in test]
        scored = score_heldout(model, held, args.eval_frames)
        rows += scored
        tb = auc_table(scored)
        per_fold.append({"test_scenes": test, "val_scenes": va_sc, "train_scenes": tr_sc,
                         "train_samples": int(len(yt)), "val_samples": int(len(yv)),
                         "best_epoch": best, "history": hist, "test": tb["all"]})
        print(f"fold {k + 1}: held-out AUC {tb['all']['auc_cnn']:.3f}, per frame "
              f"{tb['all']['frame_auc_cnn']:.3f} (min-eig {tb['all']['auc_min_eig']:.3f})",
              flush=True)
    return {"folds": per_fold, "heldout": auc_table(rows)}


def run(seqs: list[SeqData], stats: dict[str, Any], args: argparse.Namespace) -> int:
    """Cross-validated report, then the shipped model; write weights + ONNX + JSON."""
    torch.set_num_threads(max(1, args.threads))
    torch.use_deterministic_algorithms(True)
    out = Path(args.out)
    t0 = time.perf_counter()
    cv = _cv(seqs, args, out) if args.folds else None
    scenes = sorted({sd.src.scene for sd in seqs})
    tr_sc, va_sc = split_val(scenes, args.val_frac, args.seed)
    xt, yt = gather(seqs, tr_sc, args.per_log, args.seed, args.balance)
    xv, yv = gather(seqs, va_sc, args.per_log, args.seed, args.balance)
    print(f"final model: val {va_sc}, {len(yt)} train / {len(yv)} val samples", flush=True)
    model, hist, best = train_model(xt, yt, xv, yv, args, out.with_suffix(".ckpt"), "final")
    val_tab = auc_table(score_heldout(model, [sd for sd in seqs if sd.src.scene in va_sc],
                                      args.eval_frames))
    meta = {
        "architecture": "Conv1-16 3x3/ReLU/pool2, Conv16-32 3x3/ReLU/pool2, FC2048-64/ReLU/"
                        "drop0.2, FC64-1/sigmoid (thesis 2.6.2)",
        "params": count_params(model), "params_expected": N_PARAMS,
        "flops_per_patch": flops_per_patch(model),
        "schedule": {"optimizer": "Adam", "lr": args.lr, "batch": args.batch,
                     "max_epochs": args.epochs, "patience": args.patience,
                     "best_epoch": best, "seed": args.seed, "loss": "binary cross-entropy",
                     "per_log": args.per_log, "max_windows": args.max_windows,
                     "balance": args.balance,
                     "augment": None if args.no_augment else AUGMENT,
                     "threads": args.threads},
        "data": {"sources": [{"name": sd.src.name, "kind": sd.src.kind, "scene": sd.src.scene,
                              "frames": sd.src.n_frames, "reference": sd.src.ref or "fb"}
                             for sd in seqs], **stats},
        "final": {"train_scenes": tr_sc, "val_scenes": va_sc, "train_samples": int(len(yt)),
                  "val_samples": int(len(yv)), "history": hist,
                  "val_early_stopping_set": val_tab["all"]},
        "cv": cv,
        "train_time_s": round(time.perf_counter() - t0, 1),
        "versions": {"torch": torch.__version__, "numpy": np.__version__,
                     "kornia": _version("kornia"), "python": platform.python_version()},
        "command": "bench train ours " + " ".join(getattr(args, "argv", []) or []),
    }
    save_weights(model, out, meta)
    export_onnx(model.eval(), out.with_suffix(".onnx"))
    meta["sha256"] = {"pt": file_sha256(out), "onnx": file_sha256(out.with_suffix(".onnx"))}
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=_json) + "\n")
    for f in out.parent.glob(out.stem + "*.ckpt"):
        f.unlink(missing_ok=True)
    if cv:
        a = cv["heldout"]["all"]
        m = cv["heldout"]["mean_per_sequence"]
        print(f"held-out (grouped {args.folds}-fold by scene): AUC mean per sequence "
              f"{m['auc_cnn']:.3f} (pooled {a['auc_cnn']:.3f}), per frame "
              f"{m['frame_auc_cnn']:.3f}; min-eig {m['auc_min_eig']:.3f}", flush=True)
    print(f"wrote {out} (+ .onnx, .json); best epoch {best}", flush=True)
    return 0


def _version(mod: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(mod)
    except Exception:  # noqa: BLE001 - informational only
        return None


def _json(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ------------------------------------------------------------------------------ tables
def markdown_tables(meta: dict[str, Any]) -> str:
    """The model card's tables from a weights ``.json`` (so no figure is typed by hand)."""
    def f3(v: Any) -> str:
        return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) \
            else f"{v:.3f}"

    lines = ["### Labels per sequence", "",
             "| sequence | phenomena | speed (m/s) | rate (Hz) | candidates | survival | "
             "LK lost | drift | censored | survival, lowest-texture 20% | survival, box edge |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in meta["data"]["labels"]["per_sequence"]:
        lines.append(f"| {r['name']} | {', '.join(r['phenomena']) or '-'} | {r['speed_mps']:g} "
                     f"| {r['rate_hz']:g} | {r['candidates']} | {f3(r['survival_rate'])} | "
                     f"{r['fail_lk_lost']} | {r['fail_drift']} | {r['censored']} | "
                     f"{f3(r['survival_low_texture'])} | {f3(r['survival_box_edge'])} |")
    lines += ["", "### Labels per phenomenon (pooled over the sequences that have it)", "",
              "| phenomenon | sequences | candidates | survival |", "|---|---|---|---|"]
    for p, d in meta["data"]["labels"]["per_phenomenon"].items():
        lines.append(f"| {p} | {d['sequences']} | {d['candidates']} | "
                     f"{f3(d['survival_rate'])} |")
    cv = meta.get("cv")
    if cv:
        head = ("| {key} | n | survival | **AUC CNN** | AUC min-eig | AUC ORB resp. | "
                "**frame AUC CNN** | frame AUC min-eig | frames |")
        sep = "|---|---|---|---|---|---|---|---|---|"

        def row(name: str, d: dict[str, Any]) -> str:
            return (f"| {name} | {d['candidates']} | {f3(d['survival_rate'])} | "
                    f"**{f3(d['auc_cnn'])}** | {f3(d['auc_min_eig'])} | "
                    f"{f3(d['auc_orb_response'])} | **{f3(d['frame_auc_cnn'])}** | "
                    f"{f3(d['frame_auc_min_eig'])} | {d['frames']} |")

        h = cv["heldout"]
        lines += ["", "### Held-out AUC (grouped K-fold by scene: each scene scored by a "
                  "model that never saw it)", "", head.format(key="held-out sequence"), sep]
        lines += [row(k, d) for k, d in h["per_sequence"].items()]
        lines.append(row("**mean over held-out sequences**", h["mean_per_sequence"]))
        lines.append(row("all held-out, pooled", h["all"]))
        for title, key in (("phenomenon", "per_phenomenon"), ("speed", "per_speed"),
                           ("failure cause (its failures vs all survivors of the same "
                            "sequences)", "per_cause")):
            lines += ["", f"### Held-out AUC per {title}", "", head.format(key=title.split()[0]),
                      sep]
            lines += [row(k, d) for k, d in h[key].items()]
        lines += ["", "### Folds", "", "| fold | held-out scenes | early-stopping scenes | "
                  "train samples | best epoch | held-out AUC | frame AUC |",
                  "|---|---|---|---|---|---|---|"]
        for i, fd in enumerate(cv["folds"]):
            lines.append(f"| {i + 1} | {', '.join(fd['test_scenes'])} | "
                         f"{', '.join(fd['val_scenes'])} | {fd['train_samples']} | "
                         f"{fd['best_epoch']} | {f3(fd['test']['auc_cnn'])} | "
                         f"{f3(fd['test']['frame_auc_cnn'])} |")
    fin = meta["final"]
    lines += ["", "### Shipped model (all scenes but the early-stopping ones)", "",
              "| epoch | train loss | val loss | val AUC |", "|---|---|---|---|"]
    for e in fin["history"]:
        mark = " (best)" if e["epoch"] == meta["schedule"]["best_epoch"] else ""
        lines.append(f"| {e['epoch']}{mark} | {e['train_loss']:.4f} | {e['val_loss']:.4f} | "
                     f"{f3(e['val_auc'])} |")
    v = fin["val_early_stopping_set"]
    lines += ["", f"Early-stopping scenes ({', '.join(fin['val_scenes'])}; not independent: "
              f"they chose the epoch): AUC {f3(v['auc_cnn'])}, frame AUC "
              f"{f3(v['frame_auc_cnn'])}. Train samples {fin['train_samples']}, "
              f"validation samples {fin['val_samples']}, training time "
              f"{meta['train_time_s']:.0f} s, labels {meta['data']['label_time_s']:.0f} s.",
              "", f"Command: `{meta['command'].strip()}`"]
    return "\n".join(lines) + "\n"


def seeds_table(metas: dict[str, dict[str, Any]]) -> str:
    """The model card's training-seeds table from several weights ``.json`` records
    (``{file stem: record}``, first = the reference whose labels the others must share)."""
    def f3(v: Any) -> str:
        return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) \
            else f"{v:.3f}"

    ref = next(iter(metas.values()))["data"]["labels"]
    lines = ["| weights | seed | folds | early-stopping scenes | train / val samples | "
             "epochs run | best epoch | train loss | val loss | val AUC | whole-frame AUC | "
             "frame AUC | held-out AUC (CV) | training time (s) | labels as the first's | "
             ".pt sha256 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in metas.items():
        fin, sch = m["final"], m["schedule"]
        best = next(e for e in fin["history"] if e["epoch"] == sch["best_epoch"])
        v = fin["val_early_stopping_set"]
        cv = m.get("cv")
        held = f3(cv["heldout"]["mean_per_sequence"]["auc_cnn"]) if cv else "n/a (no folds)"
        lines.append(
            f"| {name} | {sch['seed']} | {len(cv['folds']) if cv else 0} | "
            f"{', '.join(fin['val_scenes'])} | {fin['train_samples']} / {fin['val_samples']} "
            f"| {len(fin['history'])} | {sch['best_epoch']} | {best['train_loss']:.4f} | "
            f"{best['val_loss']:.4f} | {f3(best['val_auc'])} | {f3(v['auc_cnn'])} | "
            f"{f3(v['frame_auc_cnn'])} | "
            f"{held} | {m['train_time_s']:.0f} | "
            f"{'yes' if m['data']['labels'] == ref else 'NO'} | `{m['sha256']['pt'][:12]}` |")
    lines += ["", "Train loss, val loss, val AUC: the best epoch's (val: the balanced "
              "samples of the early-stopping scenes, which chose the epoch, so not "
              "independent); whole-frame AUC and frame AUC (per-frame ranking): every "
              "candidate of evenly spaced whole frames (`--eval-frames`) of those "
              "scenes, scored after training. Held-out AUC: mean per flight over the "
              "grouped folds, where they were run; training time includes them. "
              "Commands:", ""]
    lines += [f"* {name}: `{m['command'].strip()}`" for name, m in metas.items()]
    return "\n".join(lines) + "\n"


BEGIN, END = "<!-- tables from the weights json: begin -->", "<!-- tables: end -->"
SEEDS_BEGIN, SEEDS_END = "<!-- seeds from the weights json: begin -->", "<!-- seeds: end -->"


def update_card(card: Path, meta: dict[str, Any] | None,
                seeds: dict[str, dict[str, Any]] | None = None) -> None:
    """Replace the text between :data:`BEGIN` and :data:`END` of ``card`` by the tables
    of ``meta``, and between :data:`SEEDS_BEGIN` and :data:`SEEDS_END` by the seeds'."""
    text = card.read_text()
    for begin, end, body in ((BEGIN, END, meta and markdown_tables(meta)),
                             (SEEDS_BEGIN, SEEDS_END, seeds and seeds_table(seeds))):
        if body:
            i, j = text.index(begin) + len(begin), text.index(end)
            text = text[:i] + "\n" + body + text[j:]
    card.write_text(text)


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m methods.ours.fit",
                                 description="The model card's tables from weights .json "
                                 "records (printed, or written into CARD's generated blocks)")
    ap.add_argument("json", type=Path, help="weights record of the tables (ours_v2.json)")
    ap.add_argument("card", type=Path, nargs="?", help="model card to update")
    ap.add_argument("--seeds", type=Path, nargs="+", default=[], metavar="JSON",
                    help="records of the training seeds (first = the reference) for the "
                    "seeds table")
    a = ap.parse_args(argv)
    meta = json.loads(a.json.read_text())
    seeds = {p.stem: json.loads(p.read_text()) for p in a.seeds} or None
    if a.card:
        update_card(a.card, meta, seeds)
    else:
        print(markdown_tables(meta) + ("\n" + seeds_table(seeds) if seeds else ""), end="")
    return 0


if __name__ == "__main__":  # python -m methods.ours.fit weights/ours_v2.json [CARD] [--seeds ...]
    raise SystemExit(_main())
