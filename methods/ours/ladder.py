"""The ladder of issue 31: why the CNN ranks candidates worse than min-eig, step by step.

Each step answers one question with a held-out figure (grouped 3-fold CV by scene, the
folds of ``bench train ours``, mean per flight of the per-candidate AUC, the same whole
frames scored for the CNN, min-eig and the ORB response):

1. ``learn``: can the 136,001-parameter network regress min-eig (and the ORB response)
   from the same patches, with the thesis's per-patch normalisation and without it?
   (held-out R^2 of log min-eig / log response.)
2. ``labels``: held-out AUC against the number of training labels (1x, 3x, 10x the
   shipped recipe's samples, drawn from the same labelled flights).
3. ``agree``: label agreement between two renders of the same flight with different
   camera-noise seeds (the label's ceiling): ``methods/ours/noise_agree.py``.
4. ``inputs``: input variants that keep contrast: raw patch (/255), the thesis's
   normalised patch plus its log contrast as a second channel, the thesis's normalised
   patch; and (5) min-eig as a teacher (an auxiliary regression head target).

Every step writes its record into ``methods/ours/weights/ladder.json`` (one key per
step, with the command); :func:`markdown_table` renders the model card's ladder table
from it, so no figure is typed. Training scenes only: the train suite; the held-out
scene of each fold is never seen by its model, and early stopping uses a further
held-out scene group of the training scenes.

    nice python -m methods.ours.ladder learn      # one step per call, resumable
    python -m methods.ours.ladder table methods/ours/MODEL_CARD.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.synth import cache_root
from methods.ours.train import (
    DEFAULT_CACHE,
    SeqData,
    eval_subset,
    label_sequences,
    log_source,
    min_eig_score,
    roc_auc,
    scene_folds,
    split_val,
)

LADDER_JSON = Path(__file__).parent / "weights" / "ladder.json"
TRAIN_SUITE = cache_root() / "train"  # where bench datasets generate train puts it


def load_seqs(suite_dir: Path = TRAIN_SUITE, max_windows: int = 40,
              cache: Path | None = DEFAULT_CACHE) -> list[SeqData]:
    """The labelled candidates of the train suite's flights (the shipped recipe's labels)."""
    from methods.ours.labels import LabelConf

    folders = sorted(p for p in Path(suite_dir).iterdir() if (p / "meta.json").is_file())
    if not folders:
        raise SystemExit(f"{suite_dir}: no logs (run `bench datasets generate train`)")
    sources = [log_source(p, "suite") for p in folders]
    return label_sequences(sources, replace(LabelConf()), cache, max_windows)


# ------------------------------------------------------------------------------ inputs
#: Input variants: name -> (channels, what it is). ``norm`` is the thesis's (and
#: ``ours``'); the others change the network's input, so they belong to a separate
#: plug-in (``ours_plus``), never to ``ours``.
INPUTS = {
    "norm": (1, "32x32 patch, zero mean / unit variance per patch (thesis 2.6.1, ours)"),
    "raw": (1, "32x32 patch in grey levels / 255 (contrast kept)"),
    "norm+contrast": (2, "normalised patch + its local contrast (5x5 std, grey levels "
                         "/ 32) as a second channel"),
    "norm+mineig": (2, "normalised patch + log10 min-eig of the raw patch as a constant "
                       "second channel"),
}


def local_contrast(patches: np.ndarray) -> np.ndarray:
    """``(N, S, S)`` uint8 -> ``(N, S, S)`` float32 5x5 local standard deviation / 32."""
    import cv2

    x = patches.astype(np.float32)
    out = np.empty_like(x)
    for i in range(len(x)):  # cv2.blur per patch: reflected borders, C speed
        m = cv2.blur(x[i], (5, 5), borderType=cv2.BORDER_REFLECT_101)
        m2 = cv2.blur(x[i] * x[i], (5, 5), borderType=cv2.BORDER_REFLECT_101)
        out[i] = np.sqrt(np.maximum(m2 - m * m, 0.0))
    return out / 32.0


def log_mineig(patches: np.ndarray) -> np.ndarray:
    """``(N,)`` log10 of the raw min-eig (grey levels^2), floored at 1e-3."""
    return np.log10(np.maximum(min_eig_score(patches), 1e-3)).astype(np.float32)


def make_input(patches: np.ndarray, kind: str) -> np.ndarray:
    """``(N, 32, 32)`` uint8 raw patches -> ``(N, C, 32, 32)`` float32 network input."""
    from methods.ours.patches import normalise_patches

    if kind == "raw":
        return (patches.astype(np.float32) / 255.0)[:, None]
    norm = normalise_patches(patches)[:, None]
    if kind == "norm":
        return norm
    if kind == "norm+contrast":
        return np.concatenate([norm, local_contrast(patches)[:, None]], axis=1)
    if kind == "norm+mineig":
        c = np.broadcast_to(log_mineig(patches)[:, None, None, None] / 3.0, norm.shape)
        return np.concatenate([norm, c], axis=1).astype(np.float32)
    raise ValueError(f"unknown input variant {kind!r} (known: {', '.join(INPUTS)})")


def make_net(in_ch: int = 1, n_out: int = 1):
    """The thesis's network (``in_ch=1, n_out=1``: exactly ``FeatureScoreNet``, 136,001
    parameters) or the same layers with more input channels / a second (auxiliary)
    output, for the ``ours_plus`` variants."""
    from torch import nn

    from methods.ours.model import FeatureScoreNet

    if in_ch == 1 and n_out == 1:
        return FeatureScoreNet()
    net = nn.Module()
    net.features = nn.Sequential(
        nn.Conv2d(in_ch, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
        nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2))
    net.head = nn.Sequential(nn.Flatten(), nn.Linear(2048, 64), nn.ReLU(), nn.Dropout(0.2),
                             nn.Linear(64, n_out))
    return net


def net_out(net, x):
    """``(B, n_out)`` pre-sigmoid outputs of :func:`make_net`'s networks."""
    return net.head(net.features(x))


def n_params(net) -> int:
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


# ------------------------------------------------------------------------------ samples
def draw(seqs: list[SeqData], scenes: list[str], per_log: int, seed: int,
         balance: bool = True) -> list[tuple[int, np.ndarray]]:
    """``[(sequence index, candidate indices)]``: the draw of
    :func:`methods.ours.train.gather` (pooled balance: at most ``2 * per_log`` per
    flight, then the majority class subsampled), kept as indices so that every target
    (label, min-eig, response) of the same candidates can be read."""
    rng = np.random.default_rng(seed)
    parts = []
    for i, sd in enumerate(seqs):
        if sd.src.scene in scenes:
            n = min(len(sd.labels), 2 * per_log)
            parts.append((i, np.sort(rng.choice(len(sd.labels), n, replace=False))))
    if not balance:
        return parts
    y = np.concatenate([seqs[i].labels[idx] for i, idx in parts])
    pos, neg = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
    n = min(len(pos), len(neg))
    keep = np.zeros(len(y), bool)
    keep[np.concatenate([rng.choice(pos, n, replace=False),
                         rng.choice(neg, n, replace=False)])] = True
    out, o = [], 0
    for i, idx in parts:
        out.append((i, idx[keep[o:o + len(idx)]]))
        o += len(idx)
    return out


def take(seqs: list[SeqData], parts: list[tuple[int, np.ndarray]], field: str) -> np.ndarray:
    """Concatenated ``field`` (``patches``, ``labels``, ``response``) of drawn candidates."""
    def get(sd: SeqData, idx: np.ndarray) -> np.ndarray:
        return sd.labels[idx] if field == "labels" else getattr(sd.tracks, field)[idx]

    return np.concatenate([get(seqs[i], idx) for i, idx in parts])


def targets(seqs: list[SeqData], parts: list[tuple[int, np.ndarray]], kind: str) -> np.ndarray:
    """Regression targets of drawn candidates: ``mineig`` (log10 raw min-eig),
    ``mineig_norm`` (log10 min-eig of the normalised patch: present in the thesis's
    input by construction, the capacity check) or ``response`` (log10 ORB response)."""
    from methods.ours.patches import normalise_patches

    p = take(seqs, parts, "patches")
    if kind == "mineig":
        return log_mineig(p)
    if kind == "mineig_norm":
        return np.log10(np.maximum(min_eig_score(normalise_patches(p)), 1e-6)).astype(np.float32)
    if kind == "response":
        return np.log10(np.maximum(take(seqs, parts, "response"), 1e-9)).astype(np.float32)
    raise ValueError(kind)


# ------------------------------------------------------------------------------ training
def symmetries(x, g):
    """One of the 8 exact symmetries of the square per sample (the trainer's own)."""
    from methods.ours.fit import square_symmetries

    return square_symmetries(x, g)


def fit_net(xt: np.ndarray, yt: np.ndarray, xv: np.ndarray, yv: np.ndarray, *, task: str,
            seed: int, n_out: int = 1, aux_t: np.ndarray | None = None,
            aux_v: np.ndarray | None = None, aux_w: float = 1.0, epochs: int = 10,
            patience: int = 2, batch: int = 64, lr: float = 1e-3,
            max_epoch_s: float | None = None) -> tuple[Any, list[dict[str, float]]]:
    """Adam + early stopping on validation loss (the shipped recipe without kornia's
    photometric augmentation: only the 8 square symmetries, which change no contrast).

    ``task``: ``"bce"`` (labels, output 0) or ``"mse"`` (standardised regression target).
    ``aux_t``: an auxiliary standardised target on output 1 (min-eig as a teacher),
    weighted ``aux_w`` in the loss; early stopping watches the main loss only.
    Returns the best epoch's network (eval mode) and the history.
    """
    import torch
    from torch import nn

    torch.manual_seed(seed)
    net = make_net(xt.shape[1], n_out)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    main = nn.BCEWithLogitsLoss() if task == "bce" else nn.MSELoss()
    Xt, Yt = torch.from_numpy(xt), torch.from_numpy(yt.astype(np.float32))
    Xv, Yv = torch.from_numpy(xv), torch.from_numpy(yv.astype(np.float32))
    At = None if aux_t is None else torch.from_numpy(aux_t.astype(np.float32))
    best, hist, t0 = {"loss": float("inf"), "epoch": 0, "state": None}, [], time.perf_counter()
    for ep in range(epochs):
        if ep - best["epoch"] >= patience:
            break
        net.train()
        g = torch.Generator().manual_seed(seed * 1000 + ep)
        perm = torch.randperm(len(Yt), generator=g)
        tot = 0.0
        for i in range(0, len(perm), batch):
            b = perm[i:i + batch]
            out = net_out(net, symmetries(Xt[b].clone(), g))
            loss = main(out[:, 0], Yt[b])
            if At is not None:
                loss = loss + aux_w * nn.functional.mse_loss(out[:, 1], At[b])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(b)
        vo = predict(net, Xv)
        vl = float(main(torch.from_numpy(vo), Yv))
        hist.append({"epoch": ep + 1, "train_loss": tot / len(perm), "val_loss": vl,
                     "s": round(time.perf_counter() - t0, 1)})
        print(f"    epoch {ep + 1}: train {tot / len(perm):.4f} val {vl:.4f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        if vl < best["loss"]:
            best = {"loss": vl, "epoch": ep + 1,
                    "state": {k: v.clone() for k, v in net.state_dict().items()}}
        if max_epoch_s and time.perf_counter() - t0 > max_epoch_s * (ep + 1) * 3:
            break
    net.load_state_dict(best["state"])
    return net.eval(), hist


def predict(net, x, out: int = 0) -> np.ndarray:
    """Output ``out`` (pre-sigmoid) of ``net`` on ``x`` (array or tensor), in chunks."""
    import torch

    x = torch.from_numpy(x) if isinstance(x, np.ndarray) else x
    net.eval()
    with torch.inference_mode():
        return torch.cat([net_out(net, x[i:i + 4096])[:, out]
                          for i in range(0, len(x), 4096)]).numpy()


# ------------------------------------------------------------------------------ CV
def folds_of(seqs: list[SeqData], k: int = 3, seed: int = 0, val_frac: float = 0.2
             ) -> list[tuple[list[str], list[str], list[str]]]:
    """``[(test scenes, train scenes, early-stopping scenes)]``: ``bench train ours``'s."""
    scenes = sorted({sd.src.scene for sd in seqs})
    out = []
    for j, test in enumerate(scene_folds(scenes, k, seed)):
        rest = [s for s in scenes if s not in test]
        tr, va = split_val(rest, val_frac, seed + j)
        out.append((test, tr, va))
    return out


def heldout_parts(seqs: list[SeqData], scenes: list[str], eval_frames: int = 12
                  ) -> list[tuple[int, np.ndarray]]:
    """Whole evenly spaced frames of the held-out flights (``bench train ours``'s)."""
    return [(i, eval_subset(sd, eval_frames)) for i, sd in enumerate(seqs)
            if sd.src.scene in scenes]


def r2(y: np.ndarray, p: np.ndarray) -> float:
    return float(1.0 - np.mean((y - p) ** 2) / np.var(y))


# ------------------------------------------------------------------------------ steps
SCORE_CACHE = Path.home() / ".cache" / "ofbench" / "ours-ladder"
#: Variants of the classification steps: name -> (input, auxiliary target or None).
CLASSIFIERS = {
    "norm": ("norm", None),
    "raw": ("raw", None),
    "norm+contrast": ("norm+contrast", None),
    "norm+mineig": ("norm+mineig", None),
    "norm, min-eig aux": ("norm", "mineig"),
    "raw, min-eig aux": ("raw", "mineig"),
}
REGRESSIONS = [(inp, tgt) for inp in ("norm", "raw")
               for tgt in ("mineig", "response", "mineig_norm")]


def _std(t: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return ((t - ref.mean()) / max(float(ref.std()), 1e-6)).astype(np.float32)


def load_record(path: Path = LADDER_JSON) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {}


def save_record(rec: dict[str, Any], path: Path = LADDER_JSON) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=1, sort_keys=True, default=float) + "\n")
    tmp.replace(path)


def run_regression(seqs: list[SeqData], inp: str, tgt: str, *, seed: int = 0,
                   per_log: int = 600, epochs: int = 10) -> dict[str, Any]:
    """Held-out R^2 of a regression of ``tgt`` from input ``inp`` (3 grouped folds):
    pooled, per flight, within flight (each flight's mean removed from target and
    prediction: the ranking inside a flight that selection uses) and Spearman's rho."""
    from scipy.stats import spearmanr

    ys, ps, per_seq = [], [], {}
    folds = []
    for j, (test, tr, va) in enumerate(folds_of(seqs, seed=seed)):
        pt, pv = draw(seqs, tr, per_log, seed, False), draw(seqs, va, per_log, seed, False)
        ph = heldout_parts(seqs, test)
        yt_raw = targets(seqs, pt, tgt)
        print(f"  {inp} -> {tgt}, fold {j + 1}: {len(yt_raw)} train", flush=True)
        net, hist = fit_net(make_input(take(seqs, pt, "patches"), inp), _std(yt_raw, yt_raw),
                            make_input(take(seqs, pv, "patches"), inp),
                            _std(targets(seqs, pv, tgt), yt_raw), task="mse", seed=seed,
                            epochs=epochs)
        for i, idx in ph:
            y = targets(seqs, [(i, idx)], tgt)
            p = predict(net, make_input(seqs[i].tracks.patches[idx], inp)) \
                * max(float(yt_raw.std()), 1e-6) + yt_raw.mean()
            ys.append(y), ps.append(p)
            per_seq[seqs[i].src.name] = {"r2": r2(y, p),
                                         "r2_within": r2(y - y.mean(), p - p.mean()),
                                         "spearman": float(spearmanr(y, p)[0])}
        folds.append({"test": test, "val": va, "train_samples": int(len(yt_raw)),
                      "best_epoch": int(np.argmin([h["val_loss"] for h in hist]) + 1),
                      "history": hist})
    y, p = np.concatenate(ys), np.concatenate(ps)
    mean = {k: float(np.mean([v[k] for v in per_seq.values()]))
            for k in ("r2", "r2_within", "spearman")}
    return {"input": inp, "target": tgt, "r2_pooled": r2(y, p),
            "r2_mean_per_sequence": mean["r2"],
            "r2_within_mean_per_sequence": mean["r2_within"],
            "spearman_mean_per_sequence": mean["spearman"],
            "per_sequence": per_seq, "folds": folds, "heldout_candidates": int(len(y))}


def run_classifier(seqs: list[SeqData], name: str, *, seed: int = 0, mult: float = 1.0,
                   epochs: int = 10, tag: str = "") -> dict[str, Any]:
    """Held-out AUC tables (``fit.auc_table``) of one variant, 3 grouped folds; each
    fold's held-out scores are cached so an interrupted step resumes per fold."""
    from methods.ours.fit import auc_table

    inp, aux = CLASSIFIERS[name]
    per_log = int(round(1200 * mult))
    rows, folds = [], []
    key = f"{tag or name}|seed{seed}|x{mult:g}|e{epochs}".replace(" ", "_").replace(",", "")
    for j, (test, tr, va) in enumerate(folds_of(seqs, seed=seed)):
        f = SCORE_CACHE / f"{key.replace('|', '_').replace('+', 'p')}_fold{j}.npz"
        ph = heldout_parts(seqs, test)
        if f.is_file():
            z = np.load(f, allow_pickle=False)
            s_all, info = z["scores"], json.loads(str(z["info"]))
        else:
            pt, pv = draw(seqs, tr, per_log, seed), draw(seqs, va, per_log, seed)
            yt, yv = take(seqs, pt, "labels"), take(seqs, pv, "labels")
            xt = make_input(take(seqs, pt, "patches"), inp)
            print(f"  {name} x{mult:g}, fold {j + 1}: {len(yt)} train / {len(yv)} val",
                  flush=True)
            kw: dict[str, Any] = {}
            if aux:
                at = targets(seqs, pt, aux)
                kw = {"n_out": 2, "aux_t": _std(at, at)}
            net, hist = fit_net(xt, yt, make_input(take(seqs, pv, "patches"), inp), yv,
                                task="bce", seed=seed, epochs=epochs, **kw)
            s_all = np.concatenate([predict(net, make_input(seqs[i].tracks.patches[idx], inp))
                                    for i, idx in ph])
            info = {"test": test, "val": va, "train_samples": int(len(yt)),
                    "params": n_params(net),
                    "best_epoch": int(np.argmin([h["val_loss"] for h in hist]) + 1),
                    "history": hist}
            f.parent.mkdir(parents=True, exist_ok=True)
            np.savez(f, scores=s_all, info=np.array(json.dumps(info)))
        o = 0
        for i, idx in ph:
            sd = seqs[i]
            rows.append({"sd": sd, "idx": idx, "cnn": s_all[o:o + len(idx)],
                         "orb_response": sd.tracks.response[idx],
                         "min_eig": min_eig_score(sd.tracks.patches[idx])})
            o += len(idx)
        folds.append(info)
    tb = auc_table(rows)
    return {"variant": name, "input": inp, "input_what": INPUTS[inp][1], "aux": aux,
            "seed": seed, "label_mult": mult, "per_log": per_log,
            "params": folds[0]["params"],
            "train_samples": [fd["train_samples"] for fd in folds],
            "mean_per_sequence": tb["mean_per_sequence"], "pooled": tb["all"],
            "per_sequence": {k: {a: v[a] for a in ("auc_cnn", "auc_min_eig",
                                                  "auc_orb_response")}
                             for k, v in tb["per_sequence"].items()},
            "folds": folds}


def run_baselines(seqs: list[SeqData]) -> dict[str, Any]:
    """Training-free scores on the held-out frames of every fold: min-eig of the raw
    patch, of the thesis's normalised patch (what survives the normalisation) and the
    patch's standard deviation (contrast alone), mean per flight."""
    from methods.ours.patches import normalise_patches

    per = {}
    for test, _, _ in folds_of(seqs):
        for i, idx in heldout_parts(seqs, test):
            sd = seqs[i]
            p, y = sd.tracks.patches[idx], sd.labels[idx]
            per[sd.src.name] = {
                "auc_min_eig_raw": roc_auc(y, min_eig_score(p)),
                "auc_min_eig_normalised": roc_auc(y, min_eig_score(normalise_patches(p))),
                "auc_patch_std": roc_auc(y, p.reshape(len(p), -1).std(1))}
    keys = next(iter(per.values())).keys()
    return {"mean_per_sequence": {k: float(np.nanmean([v[k] for v in per.values()]))
                                  for k in keys}, "per_sequence": per}


# ------------------------------------------------------------------------------ card
LADDER_BEGIN, LADDER_END = "<!-- ladder from ladder.json: begin -->", "<!-- ladder: end -->"
REAL_BEGIN, REAL_END = "<!-- real from real_eval.json: begin -->", "<!-- real: end -->"


def _f3(v: Any) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.3f}"


def markdown_table(rec: dict[str, Any], shipped: dict[str, Any] | None = None) -> str:
    """The model card's ladder tables from ``ladder.json`` (and the shipped weights'
    record for step 0), so that no figure is typed."""
    lines = ["| step | variant | params | train samples / fold | **AUC CNN** | AUC min-eig | "
             "AUC ORB resp. | frame AUC CNN | frame AUC min-eig | command |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def row(step: str, name: str, params: Any, n: Any, m: dict[str, Any], cmd: str) -> None:
        lines.append(f"| {step} | {name} | {params} | {n} | **{_f3(m.get('auc_cnn'))}** | "
                     f"{_f3(m.get('auc_min_eig'))} | {_f3(m.get('auc_orb_response'))} | "
                     f"{_f3(m.get('frame_auc_cnn'))} | {_f3(m.get('frame_auc_min_eig'))} | "
                     f"`{cmd.strip()}` |")

    if shipped and shipped.get("cv"):
        n = "/".join(str(f["train_samples"]) for f in shipped["cv"]["folds"])
        row("0", "shipped `ours_v2` (thesis input, kornia augmentation)", shipped["params"], n,
            shipped["cv"]["heldout"]["mean_per_sequence"], shipped["command"])
    for r in rec.get("curve", {}).values():
        row("2", f"{r['variant']}, {r['label_mult']:g}x labels", r["params"],
            "/".join(map(str, r["train_samples"])), r["mean_per_sequence"], r["command"])
    for k, r in rec.get("inputs", {}).items():
        step = "5" if r["aux"] or "mineig" in r["input"] else "4"
        row(step, f"{k}: {r['input_what']}" + (", min-eig auxiliary target" if r["aux"] else ""),
            r["params"], "/".join(map(str, r["train_samples"])), r["mean_per_sequence"],
            r["command"])
    out = ["Held-out AUC, mean per flight over the 18 training flights, grouped 3-fold CV by "
           "scene (`bench train ours`'s folds and whole-frame held-out candidates; min-eig "
           "and ORB response scored on the same candidates). Steps 2, 4, 5: the ladder's "
           "recipe (the shipped one without kornia's photometric augmentation, the 8 "
           "square symmetries only; seed 0).", "", *lines]
    b = rec.get("baselines")
    if b:
        m = b["mean_per_sequence"]
        out += ["", f"**What the thesis's normalisation leaves** (training-free scores on the "
                f"same held-out frames, mean per flight): min-eig of the raw patch "
                f"{_f3(m['auc_min_eig_raw'])}, min-eig of the normalised patch "
                f"{_f3(m['auc_min_eig_normalised'])}, the patch's standard deviation alone "
                f"{_f3(m['auc_patch_std'])}. `{b['command']}`"]
    if rec.get("learn"):
        out += ["", "**Step 1: can the network learn the cue?** Held-out regression of the "
                "target from the patch (same network, MSE on the standardised target, same "
                "folds; R^2 within flight: each flight's mean removed from target and "
                "prediction, the ranking selection uses):", "",
                "| input | target | R^2 pooled | R^2 within flight (mean) | Spearman rho "
                "(mean per flight) | command |", "|---|---|---|---|---|---|"]
        for r in rec["learn"].values():
            out.append(f"| {INPUTS[r['input']][1]} | log10 {r['target']} | "
                       f"{_f3(r['r2_pooled'])} | {_f3(r.get('r2_within_mean_per_sequence'))} "
                       f"| {_f3(r.get('spearman_mean_per_sequence'))} | `{r['command']}` |")
    ag = rec.get("agree")
    if ag:
        m = ag["mean_per_sequence"]
        out += ["", f"**Step 3: label agreement across camera-noise seeds** ({ag['renders']} "
                f"renders of each flight differing only in the camera's noise stream; "
                f"candidates matched within {ag['match_px']:g} px at the same start frame: "
                f"{ag['matched_fraction']:.0%} of them on average, the ones ORB re-detects, "
                f"survival {m['survival']:.3f}): agreement {m['agreement']:.3f}, Cohen's kappa "
                f"{m['kappa']:.3f}, ceiling AUC (survival frequency over the other renders "
                f"as the score) {m['ceiling_auc']:.3f}, mean per flight. "
                f"`{ag['command']}`"]
    return "\n".join(out) + "\n"


REAL_JSON = LADDER_JSON.parent / "real_eval.json"


def real_table(real: dict[str, Any]) -> str:
    """Step 6's block from ``real_eval.json``: AUC on real patches, the score
    distribution, kept count and valid fraction (replayed) per lower bound tau_min."""
    lines = ["| weights | labels | candidates | survival | **AUC CNN** | AUC min-eig | "
             "AUC ORB resp. | frame AUC CNN | frame AUC min-eig | score median (q10-q90) | "
             "scores > 0.5 | tau_min: kept/frame of candidates, valid frames |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in real.values():
        q = r["scores_real"]
        rp = "; ".join(f"{k}: {v['kept_per_frame']:.1f}/{v['candidates_per_frame']:.0f}, "
                       f"{v['valid_fraction']:.0%}" for k, v in r["replay"].items())
        lines.append(f"| {r['weights']} | {r['labels']} | {r['candidates']} | "
                     f"{_f3(r['survival'])} | **{_f3(r['auc_cnn'])}** | "
                     f"{_f3(r['auc_min_eig'])} | {_f3(r['auc_orb_response'])} | "
                     f"{_f3(r['frame_auc_cnn'])} | {_f3(r['frame_auc_min_eig'])} | "
                     f"{q['median']:.3f} ({q['q10']:.3f}-{q['q90']:.3f}) | "
                     f"{q['above_0.5']:.1%} | {rp} |")
    lines += ["", "Why the scores are low: the same weights on the train suite's candidates, and "
              "on a synthetic checkerboard floor (like the real flight's) at each Gaussian "
              "blur (`real_eval.blur_probe`): median score (fraction above 0.5).", "",
              "| weights | train suite | checkerboard, blur sigma (px): median (> 0.5) |",
              "|---|---|---|"]
    for r in real.values():
        syn = r.get("scores_train_suite") or {}
        pr = r.get("checkerboard_blur_probe") or {}
        lines.append(f"| {r['weights']} | {_f3(syn.get('median'))} "
                     f"({syn.get('above_0.5', float('nan')):.0%}) | "
                     + "; ".join(f"{k}: {v['median']:.3f} ({v['above_0.5']:.0%})"
                                 for k, v in pr.items()) + " |")
    r0 = next(iter(real.values()))
    lines += ["", f"Log `{Path(r0['log']).name}` frames {r0['test_frames'][0]}-"
              f"{r0['test_frames'][1] - 1} of {r0['log_frames']}, none used for training or "
              f"selection. Command: `{r0['command']}`"]
    return "\n".join(lines) + "\n"


DOC_BEGIN, DOC_END = "<!-- ladder findings: begin -->", "<!-- ladder findings: end -->"


BLUR_JSON = LADDER_JSON.parent / "ours_v2_blur.json"


def findings(rec: dict[str, Any], real: dict[str, Any] | None,
             blur: dict[str, Any] | None = None) -> str:
    """The ladder's findings as bullets for docs/ours.md, every figure from the records
    (``blur``: the ``ours_v2_blur`` weights' training record)."""
    out = []
    ln = rec.get("learn", {})
    for tgt in ("mineig", "response"):
        n, r = ln.get(f"norm:{tgt}"), ln.get(f"raw:{tgt}")
        if n:
            txt = (f"* **Step 1, {'min-eig' if tgt == 'mineig' else 'ORB response'}**: from "
                   f"the thesis's normalised patch the network regresses the raw log "
                   f"{tgt} with held-out R^2 {_f3(n['r2_pooled'])} pooled, "
                   f"{_f3(n.get('r2_within_mean_per_sequence'))} within a flight "
                   f"(Spearman {_f3(n.get('spearman_mean_per_sequence'))})")
            if r:
                txt += (f"; from the raw patch {_f3(r['r2_pooled'])}, "
                        f"{_f3(r.get('r2_within_mean_per_sequence'))} "
                        f"(Spearman {_f3(r.get('spearman_mean_per_sequence'))})")
            out.append(txt + ".")
    b = rec.get("baselines")
    if b:
        m = b["mean_per_sequence"]
        out.append(f"* **What the normalisation leaves**: min-eig of the normalised patch "
                   f"ranks the held-out candidates at AUC {_f3(m['auc_min_eig_normalised'])}, "
                   f"the raw patch's at {_f3(m['auc_min_eig_raw'])}.")
    ag = rec.get("agree")
    if ag:
        m = ag["mean_per_sequence"]
        out.append(f"* **Step 3, label noise**: two renders differing only in camera noise "
                   f"give the same label to {m['agreement']:.1%} of the candidates found in "
                   f"both (kappa {_f3(m['kappa'])}; {ag['matched_fraction']:.0%} of the "
                   f"candidates are re-detected); ceiling AUC {_f3(m['ceiling_auc'])}"
                   + (": the labels are repeatable, label noise does not cap the AUC near "
                      "0.75." if m["ceiling_auc"] > 0.85 else ": label noise caps the AUC."))
    inp = rec.get("inputs", {})
    if inp:
        best = max(inp, key=lambda k: inp[k]["mean_per_sequence"]["auc_cnn"])
        mb = inp[best]["mean_per_sequence"]
        out.append("* **Steps 4-5, inputs and teacher**: "
                   + ", ".join(f"{k} {_f3(v['mean_per_sequence']['auc_cnn'])}"
                               for k, v in inp.items())
                   + f" (min-eig {_f3(mb['auc_min_eig'])}). Best: {best}, "
                   + ("above" if mb["auc_cnn"] > mb["auc_min_eig"] else "below")
                   + " min-eig; the 0.75 target is "
                   + ("met." if mb["auc_cnn"] >= 0.75 and mb["auc_cnn"] > mb["auc_min_eig"]
                      else "not met."))
    cv = rec.get("curve", {})
    if cv:
        pts = sorted([(r["variant"], r["label_mult"], r["mean_per_sequence"]["auc_cnn"])
                      for r in cv.values()]
                     + [(k, 1.0, v["mean_per_sequence"]["auc_cnn"]) for k, v in inp.items()
                        if any(r["variant"] == k for r in cv.values())])
        out.append("* **Step 2, labels**: " + ", ".join(f"{v} {m:g}x {_f3(a)}"
                                                         for v, m, a in pts) + ".")
    for r in (real or {}).values():
        rp = r["replay"]
        d = rp.get("0.5") or next(iter(rp.values()))
        syn = r.get("scores_train_suite") or {}
        pr = r.get("checkerboard_blur_probe") or {}
        out.append(
            f"* **Step 6, real ({r['weights']}, {r['labels']} labels)**: median score "
            f"{_f3(r['scores_real']['median'])} on the real candidates against "
            f"{_f3(syn.get('median'))} on the train suite's; kept "
            f"{d['kept_per_frame']:.1f} of {d['candidates_per_frame']:.0f} per frame at "
            f"tau_min {d['tau_min']:g}, a measurement in {d['valid_fraction']:.0%} of frames; "
            f"AUC on real patches {_f3(r['auc_cnn'])} (min-eig {_f3(r['auc_min_eig'])}); a "
            f"synthetic checkerboard scores "
            + ", ".join(f"{v['median']:.2f} at blur {k} px" for k, v in pr.items()) + ".")
    if blur and blur.get("cv"):
        m = blur["cv"]["heldout"]["mean_per_sequence"]
        out.append(f"* **Defocused training copies (`ours_v2_blur`)**: held-out AUC on the "
                   f"synthetic flights {_f3(m['auc_cnn'])} (min-eig {_f3(m['auc_min_eig'])}; "
                   f"grouped 3-fold, its own record `weights/ours_v2_blur.json`).")
    return "\n".join(out) + "\n"


def update_card(card: Path, rec: dict[str, Any], shipped: dict[str, Any] | None) -> None:
    text = card.read_text()
    i, j = text.index(LADDER_BEGIN) + len(LADDER_BEGIN), text.index(LADDER_END)
    text = text[:i] + "\n" + markdown_table(rec, shipped) + text[j:]
    if REAL_JSON.is_file() and REAL_BEGIN in text:
        i, j = text.index(REAL_BEGIN) + len(REAL_BEGIN), text.index(REAL_END)
        text = text[:i] + "\n" + real_table(json.loads(REAL_JSON.read_text())) + text[j:]
    card.write_text(text)


def plot_curve(rec: dict[str, Any], path: Path) -> None:
    """Held-out AUC against training labels per fold (``curve`` records), min-eig flat."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    by: dict[str, list] = {}
    for r in rec.get("curve", {}).values():
        by.setdefault(r["variant"], []).append(r)
    for name, r in rec.get("inputs", {}).items():  # the 1x point of the same recipe
        if name in by and r["label_mult"] == 1 and r["seed"] == by[name][0]["seed"]:
            by[name].append(r)
    me = []
    for name, rs in sorted(by.items()):
        rs.sort(key=lambda r: r["label_mult"])
        n = [float(np.mean(r["train_samples"])) for r in rs]
        ax.plot(n, [r["mean_per_sequence"]["auc_cnn"] for r in rs], "o-", label=f"CNN, {name}")
        me += [r["mean_per_sequence"]["auc_min_eig"] for r in rs]
    if me:
        ax.axhline(float(np.mean(me)), color="k", ls="--", label="min-eig (no training)")
    ax.set_xscale("log")
    ax.set_xlabel("training labels per fold (balanced)")
    ax.set_ylabel("held-out AUC, mean per flight")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m methods.ours.ladder")
    ap.add_argument("step", choices=("labels", "baselines", "learn", "inputs", "curve",
                                         "table"))
    ap.add_argument("card", type=Path, nargs="?", help="table: model card to update")
    ap.add_argument("--figure", type=Path, help="table: the AUC-vs-labels plot to write")
    ap.add_argument("--doc", type=Path, help="table: docs page whose findings block to update")
    ap.add_argument("--variant", nargs="+", default=None,
                    help="learn: INPUT:TARGET pairs; inputs/curve: classifier variants")
    ap.add_argument("--mult", type=float, nargs="+", default=[1.0],
                    help="curve: label multiples of the shipped recipe's per-flight draw")
    ap.add_argument("--per-log", type=int, default=600,
                    help="learn: candidates drawn per training flight (uniformly)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    if a.step == "table":
        rec = load_record()
        v2 = LADDER_JSON.parent / "ours_v2.json"
        shipped = json.loads(v2.read_text()) if v2.is_file() else None
        if a.card:
            update_card(a.card, rec, shipped)
        else:
            print(markdown_table(rec, shipped), end="")
        if a.figure:
            plot_curve(rec, a.figure)
        real = json.loads(REAL_JSON.read_text()) if REAL_JSON.is_file() else None
        if a.doc:
            text = a.doc.read_text()
            i, j = text.index(DOC_BEGIN) + len(DOC_BEGIN), text.index(DOC_END)
            blur = json.loads(BLUR_JSON.read_text()) if BLUR_JSON.is_file() else None
            a.doc.write_text(text[:i] + "\n" + findings(rec, real, blur) + text[j:])
        return 0
    import torch

    torch.set_num_threads(a.threads)
    t = time.perf_counter()
    seqs = load_seqs()
    print(f"{len(seqs)} flights, {sum(len(s.labels) for s in seqs)} labels "
          f"({time.perf_counter() - t:.0f} s)", flush=True)
    rec = load_record()
    cmd = "python -m methods.ours.ladder " + " ".join(sys.argv[1:] if argv is None else argv)
    if a.step == "baselines":
        r = run_baselines(seqs)
        r["command"] = cmd
        rec = load_record()
        rec["baselines"] = r
        save_record(rec)
        print(json.dumps(r["mean_per_sequence"]), flush=True)
    elif a.step == "learn":
        pairs = [tuple(v.split(":")) for v in a.variant] if a.variant else REGRESSIONS
        for inp, tgt in pairs:
            r = run_regression(seqs, inp, tgt, seed=a.seed, epochs=a.epochs,
                               per_log=a.per_log)
            r["command"] = cmd
            rec = load_record()
            rec.setdefault("learn", {})[f"{inp}:{tgt}"] = r
            save_record(rec)
            print(f"{inp} -> {tgt}: held-out R^2 {r['r2_pooled']:.3f} pooled, "
                  f"{r['r2_within_mean_per_sequence']:.3f} within flight (mean), rho "
                  f"{r['spearman_mean_per_sequence']:.3f}", flush=True)
    elif a.step in ("inputs", "curve"):
        names = a.variant or list(CLASSIFIERS)
        mults = a.mult if a.step == "curve" else [1.0]
        for name in names:
            for m in mults:
                r = run_classifier(seqs, name, seed=a.seed, mult=m, epochs=a.epochs)
                r["command"] = cmd
                rec = load_record()
                k = name if a.step == "inputs" else f"{name}|x{m:g}"
                rec.setdefault(a.step, {})[k] = r
                save_record(rec)
                ms = r["mean_per_sequence"]
                print(f"{name} x{m:g}: held-out AUC {ms['auc_cnn']:.3f} (min-eig "
                      f"{ms['auc_min_eig']:.3f}, ORB {ms['auc_orb_response']:.3f})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
