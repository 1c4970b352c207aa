"""``bench train ours``: survival labels, grouped cross-validation, the shipped weights.

Data: the generator's training suite (``--suite train``), any training-split logs
(``--logs``: generated logs use their exact flow, imported ones forward-backward
labels, :mod:`methods.ours.labels`) and EuRoC-format sequences (``--euroc``). Logs of the
evaluation split are refused. Sequences are grouped by scene, so no scene is ever on
both sides of a split:

1. ``--folds K`` grouped K-fold cross-validation: for each fold, train on the other
   scenes (early stopping on a further held-out scene group), then score every
   candidate of the fold's scenes. This gives the held-out AUC of every scene and
   phenomenon (per candidate, and per frame: the ranking within one frame's candidates,
   which is what pruning uses), against the ORB response and the min-eigenvalue score.
2. The shipped model: the same recipe on all scenes, early stopping on a held-out
   scene group.

Recipe (thesis 2.6.4): BCE, Adam lr 1e-3, batch 64, dropout 0.2 (in the network),
classes balanced within each sequence, plus on-the-fly augmentation (kornia) and early
stopping on validation loss. Deterministic for a seed; a checkpoint per epoch and a
record per finished fold make an interrupted run resume.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import DatasetError
from methods.ours.labels import (
    DRIFT_MAX_PX,
    FB_MAX_PX,
    REASON_LK,
    LabelConf,
    Tracks,
    euroc_reader,
    labels_of,
    sequence_tracks,
)

log = logging.getLogger(__name__)

DEFAULT_OUT = Path(__file__).parent / "weights" / "ours_v2.pt"
DEFAULT_CACHE = Path.home() / ".cache" / "ofbench" / "ours-labels"


@dataclass
class Source:
    """One training sequence: ``read(i) -> (H, W) uint8`` for ``i < n_frames``."""

    name: str
    read: Callable[[int], np.ndarray]
    n_frames: int
    fingerprint: str  # changes when the sequence does (label cache key)
    kind: str  # "suite" | "log" | "euroc"
    flow: Any = None  # ExactFlow (or mocap GroundReprojector) or None
    ref: str = ""  # "exact" | "mocap" | "" (forward-backward labels)
    scene: str = ""  # group: no scene is on both sides of a split
    phenomena: tuple[str, ...] = ()
    speed_mps: float = float("nan")
    rate_hz: float = float("nan")
    lighting: str = ""
    info: dict = field(default_factory=dict)


def _reference_flow(flight) -> tuple[Any, str]:
    """Exact flow of a generated log, else None (forward-backward labels).

    Only where :mod:`bench.exactflow` itself is unavailable does a log with mocap fall
    back to the mocap ground plane (the gross check of the first labels).
    """
    try:
        from bench.exactflow import ExactFlow
    except ImportError:  # pragma: no cover - older core without exact flow
        from methods.ours.groundtruth import GroundReprojector

        return GroundReprojector(flight), "mocap"
    ef = ExactFlow.from_log(flight)
    return (ef, "exact") if ef is not None else (None, "")


def log_source(path: Path, kind: str, frames: tuple[int, int] | None = None, *,
               allow_eval: bool = False) -> Source:
    """A v1 log as a source; refuses logs of the evaluation split (unless
    ``allow_eval``: for scoring only, never training).

    ``frames``: ``(start, stop)``, only frames ``start .. stop-1`` of the log (a named
    segment of a recording).
    """
    from bench.logio import open_log

    flight = open_log(path)
    meta = flight.meta
    split = str(meta.get("split", "")).lower()
    if split in ("eval", "evaluation", "test") and not allow_eval:
        raise DatasetError(f"{path}: an evaluation-split log cannot be used for training")
    flow, ref = _reference_flow(flight)
    fp = json.dumps([str(Path(path).resolve()), meta.get("provenance"),
                     int(flight.frame_t_ns[0]), int(flight.frame_t_ns[-1]), len(flight), ref],
                    sort_keys=True, default=str)
    rate = meta.get("rates_hz", {}).get("camera", float("nan"))
    if frames is not None:
        lo, hi = max(0, frames[0]), min(len(flight), frames[1])
        if hi - lo < 2:
            raise DatasetError(f"{path}: frames {frames[0]}:{frames[1]} select fewer than "
                               f"2 of its {len(flight)} frames")
        if flow is not None:  # the reference flow maps log frame indices: not shifted
            raise DatasetError(f"{path}: --log-frames is for logs without exact flow")
        return Source(f"{flight.name}[{lo}:{hi}]", lambda i: flight.read_image(lo + i),
                      hi - lo, json.dumps([fp, lo, hi]), kind, None, "",
                      scene=str(meta.get("scene") or flight.name),
                      phenomena=tuple(meta.get("phenomena", ())),
                      speed_mps=float(meta.get("speed_mps") or float("nan")),  # None: imported
                      rate_hz=float(rate), lighting=str(meta.get("lighting", "")),
                      info={"frames": [lo, hi]})
    return Source(flight.name, flight.read_image, len(flight), fp, kind, flow, ref,
                  scene=str(meta.get("scene") or flight.name),
                  phenomena=tuple(meta.get("phenomena", ())),
                  speed_mps=float(meta.get("speed_mps") or float("nan")),  # None: imported
                  rate_hz=float(rate), lighting=str(meta.get("lighting", "")))


def euroc_source(path: Path) -> Source:
    read, n, name = euroc_reader(path)
    return Source(f"euroc:{name}", read, n, json.dumps([str(Path(path).resolve()), n]),
                  "euroc", scene=f"euroc:{name}")


def blurred(src: Source, sigma_px: float) -> Source:
    """A copy of ``src`` whose frames are Gaussian-blurred (``sigma_px``): defocus as a
    small real camera's lens gives it. Blur moves no pixel, so the exact flow of the
    sequence still holds and the copy is labelled by LK on the blurred frames."""
    import cv2

    def read(i: int) -> np.ndarray:
        return cv2.GaussianBlur(src.read(i), (0, 0), sigma_px)

    return replace(src, name=f"{src.name}+blur{sigma_px:g}", read=read,
                   fingerprint=f"{src.fingerprint}|blur{sigma_px:g}",
                   phenomena=(*src.phenomena, "defocus"),
                   info={**src.info, "blur_sigma_px": sigma_px})


def collect_sources(args: argparse.Namespace) -> list[Source]:
    sources: list[Source] = []
    if args.suite != "none":
        from bench.suites import suite_logs  # the generator builds the suite on first use

        sources += [log_source(Path(p), "suite") for p in suite_logs(args.suite)]
        sig = [float(v) for v in str(getattr(args, "blur_copies", "") or "").split(",") if v]
        if any(v <= 0 for v in sig):
            raise DatasetError(f"--blur-copies: sigmas must be > 0, got {args.blur_copies}")
        # one defocused copy per suite flight, the sigmas dealt round-robin
        sources += [blurred(s, sig[i % len(sig)]) for i, s in enumerate(sources)] if sig else []
    seg = None
    if getattr(args, "log_frames", None):
        try:
            seg = tuple(int(v) for v in args.log_frames.split(":"))
            assert len(seg) == 2
        except (ValueError, AssertionError):
            raise DatasetError(f"--log-frames: START:STOP expected, got "
                               f"{args.log_frames!r}") from None
    sources += [log_source(Path(p), "log", seg) for p in args.logs]
    sources += [euroc_source(Path(p)) for p in args.euroc]
    if len({s.scene for s in sources}) < 2:
        raise DatasetError(f"training needs at least 2 scenes (splits are by scene), got "
                           f"{len(sources)} sequence(s); add --euroc / --logs or use "
                           "--suite train")
    return sources


def cached_tracks(src: Source, conf: LabelConf, cache: Path | None,
                  max_windows: int) -> Tracks:
    """Tracks of one source, from ``cache`` if built before with the same parameters.

    The key holds the sequence and every tracking parameter, not the label thresholds
    (they are applied on reading, :func:`~methods.ours.labels.labels_of`).
    """
    key = hashlib.sha1(f"{src.fingerprint}|{conf.track_key()}|{max_windows}".encode())
    f = cache / f"{key.hexdigest()[:20]}.npz" if cache else None
    if f is not None and f.is_file():
        z = np.load(f, allow_pickle=False)  # a cache folder: data only, never code
        return Tracks(*(z[a] for a in Tracks.ARRAYS), ref=str(z["ref"]))
    tr = sequence_tracks(src.read, src.n_frames, conf, max_windows=max_windows,
                         flow=src.flow, ref=src.ref)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, ref=np.array(tr.ref),
                            **{a: getattr(tr, a) for a in Tracks.ARRAYS})
        tmp.replace(f)
    return tr


# ------------------------------------------------------------------------------ metrics
def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tie-averaged ranks); NaN if one class."""
    from scipy.stats import rankdata

    pos = labels == 1
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def frame_auc(labels: np.ndarray, scores: np.ndarray, frame: np.ndarray,
              min_per_class: int = 5) -> tuple[float, int]:
    """Mean over frames of the AUC among that frame's candidates, and the frames used.

    Only frames with at least ``min_per_class`` survivors and failures count: this is
    the ranking the per-frame pruning relies on.
    """
    aucs = []
    for f in np.unique(frame):
        m = frame == f
        y = labels[m]
        if min(int(y.sum()), int((1 - y).sum())) >= min_per_class:
            aucs.append(roc_auc(y, scores[m]))
    return (float(np.mean(aucs)) if aucs else float("nan")), len(aucs)


def min_eig_score(patches: np.ndarray) -> np.ndarray:
    """``(N, 32, 32)`` raw patches -> ``(N,)`` Shi-Tomasi minimum eigenvalue of the
    structure tensor over the central 21x21 (LK's window), grey levels^2 per pixel."""
    x = patches.astype(np.float32)
    gx = (x[:, 1:-1, 2:] - x[:, 1:-1, :-2]) / 2
    gy = (x[:, 2:, 1:-1] - x[:, :-2, 1:-1]) / 2
    c = slice(5, 26)  # 21 px around the keypoint (pixel 16 of the patch = 15 here)
    gx, gy = gx[:, c, c], gy[:, c, c]
    a, b, d = (gx * gx).mean((1, 2)), (gx * gy).mean((1, 2)), (gy * gy).mean((1, 2))
    return (a + d) / 2 - np.sqrt(((a - d) / 2) ** 2 + b * b)


# ------------------------------------------------------------------------------ data
@dataclass
class SeqData:
    """One sequence's labelled candidates (censored ones dropped)."""

    src: Source
    tracks: Tracks
    labels: np.ndarray
    reason: np.ndarray
    censored: int


def label_sequences(sources: list[Source], conf: LabelConf, cache: Path | None,
                    max_windows: int) -> list[SeqData]:
    out = []
    for i, src in enumerate(sources):
        t = time.perf_counter()
        tr = cached_tracks(src, conf, cache, max_windows)
        y, cen, reason = labels_of(tr, conf)
        keep = ~cen
        sd = SeqData(src, tr.subset(keep), y[keep], reason[keep], int(cen.sum()))
        out.append(sd)
        print(f"labels {i + 1}/{len(sources)} {src.name} [{src.ref or 'fb'}]: "
              f"{len(sd.labels)} candidates, {sd.labels.mean() if len(sd.labels) else 0:.1%} "
              f"survive, {sd.censored} censored ({time.perf_counter() - t:.0f} s)", flush=True)
    return out


def label_stats(seqs: list[SeqData]) -> dict[str, Any]:
    """Label statistics per sequence and per phenomenon (pooled over its sequences)."""
    per_seq = []
    for sd in seqs:
        n = len(sd.labels)
        fail = sd.labels == 0
        me = min_eig_score(sd.tracks.patches) if n else np.zeros(0)
        low = me < np.quantile(me, 0.2) if n else np.zeros(0, bool)
        per_seq.append({
            "name": sd.src.name, "scene": sd.src.scene, "reference": sd.src.ref or "fb",
            "phenomena": list(sd.src.phenomena), "speed_mps": sd.src.speed_mps,
            "rate_hz": sd.src.rate_hz, "lighting": sd.src.lighting,
            "candidates": n, "survived": int(sd.labels.sum()),
            "survival_rate": float(sd.labels.mean()) if n else float("nan"),
            "censored": sd.censored,
            "fail_lk_lost": int((fail & (sd.reason == REASON_LK)).sum()),
            "fail_drift": int((fail & (sd.reason != REASON_LK)).sum()),
            "on_box": int((sd.tracks.surface >= 0).sum()),
            "box_edge": int(sd.tracks.box_edge.sum()),
            "survival_box_edge": float(sd.labels[sd.tracks.box_edge].mean())
            if sd.tracks.box_edge.any() else None,
            "survival_low_texture": float(sd.labels[low].mean()) if low.any() else None,
            "survival_other": float(sd.labels[~low].mean()) if n else None,
        })
    phen: dict[str, dict[str, Any]] = {}
    for sd in seqs:
        for p in sd.src.phenomena or ("none",):
            d = phen.setdefault(p, {"sequences": 0, "candidates": 0, "survived": 0})
            d["sequences"] += 1
            d["candidates"] += len(sd.labels)
            d["survived"] += int(sd.labels.sum())
    for d in phen.values():
        d["survival_rate"] = d["survived"] / max(d["candidates"], 1)
    return {"per_sequence": per_seq, "per_phenomenon": dict(sorted(phen.items()))}


def balanced(sd: SeqData, per_log: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``per_log`` survivors and as many failures of one sequence.

    Balancing within each sequence, not over a pooled split, keeps the network from
    learning which scenes fail often instead of which patches fail.
    """
    pos, neg = np.flatnonzero(sd.labels == 1), np.flatnonzero(sd.labels == 0)
    n = min(len(pos), len(neg), per_log)
    return np.sort(np.concatenate([rng.choice(pos, n, replace=False),
                                   rng.choice(neg, n, replace=False)]))


def scene_folds(scenes: list[str], k: int, seed: int) -> list[list[str]]:
    """``k`` disjoint scene groups, a seeded shuffle dealt round-robin."""
    order = [scenes[i] for i in np.random.default_rng([seed, 7]).permutation(len(scenes))]
    return [sorted(order[i::k]) for i in range(k)]


def split_val(scenes: list[str], frac: float, seed: int) -> tuple[list[str], list[str]]:
    """``(train scenes, validation scenes)``: a seeded ``frac`` of the scenes (>= 1)."""
    order = [scenes[i] for i in np.random.default_rng([seed, 1]).permutation(len(scenes))]
    n_val = max(1, int(round(frac * len(order))))
    return sorted(order[n_val:]), sorted(order[:n_val])


def gather(seqs: list[SeqData], scenes: list[str], per_log: int, seed: int,
           balance: str = "pooled") -> tuple[np.ndarray, np.ndarray]:
    """Balanced ``(patches (N, 32, 32) uint8, labels (N,) uint8)`` of these scenes.

    ``balance="sequence"``: equal survivors and failures within each sequence (at most
    ``per_log`` each). ``"pooled"``: at most ``2 * per_log`` candidates drawn uniformly
    per sequence (every scene weighs the same, its failure causes keep their natural
    mix), then the majority class is subsampled to balance the pool.
    """
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for sd in seqs:
        if sd.src.scene in scenes:
            if balance == "sequence":
                idx = balanced(sd, per_log, rng)
            else:
                n = min(len(sd.labels), 2 * per_log)
                idx = np.sort(rng.choice(len(sd.labels), n, replace=False))
            xs.append(sd.tracks.patches[idx])
            ys.append(sd.labels[idx])
    if not xs or not sum(len(y) for y in ys):
        raise DatasetError(f"scenes {scenes}: no sequence with both survivors and failures")
    x, y = np.concatenate(xs), np.concatenate(ys)
    if balance != "sequence":
        pos, neg = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
        n = min(len(pos), len(neg))
        if n == 0:
            raise DatasetError(f"scenes {scenes}: no survivors or no failures")
        keep = np.sort(np.concatenate([rng.choice(pos, n, replace=False),
                                       rng.choice(neg, n, replace=False)]))
        x, y = x[keep], y[keep]
    return x, y


def eval_subset(sd: SeqData, max_frames: int) -> np.ndarray:
    """Candidates of at most ``max_frames`` evenly spaced whole frames of a sequence."""
    frames = np.unique(sd.tracks.window)
    if len(frames) > max_frames:
        frames = frames[np.linspace(0, len(frames) - 1, max_frames).round().astype(int)]
    return np.flatnonzero(np.isin(sd.tracks.window, frames))


# ------------------------------------------------------------------------------ CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench train ours", description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="train",
                   help="generator suite to train on: 'train' (default) or 'none'")
    p.add_argument("--euroc", action="append", default=[], metavar="DIR",
                   help="EuRoC-format sequence (mav0/cam0/data.csv + data/*.png); repeatable")
    p.add_argument("--logs", nargs="+", action="extend", default=[], metavar="DIR",
                   help="training-split log folders (format v1; imported logs get "
                        "forward-backward labels); repeatable")
    p.add_argument("--blur-copies", default="", metavar="SIGMA[,SIGMA...]",
                   help="add one Gaussian-defocused copy of each suite flight (sigma in px, "
                        "dealt round-robin), labelled on its blurred frames")
    p.add_argument("--log-frames", default="", metavar="START:STOP",
                   help="use only frames START..STOP-1 of each --logs log (a named segment "
                        "of a recording; the model card names it)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="weights file to write")
    p.add_argument("--folds", type=int, default=3,
                   help="grouped (by scene) cross-validation folds for the held-out report; "
                        "0 = none")
    p.add_argument("--epochs", type=int, default=10, help="maximum epochs per training")
    p.add_argument("--patience", type=int, default=2,
                   help="stop after this many epochs without a lower validation loss")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-frac", type=float, default=0.2,
                   help="fraction of the training scenes held out for early stopping")
    p.add_argument("--max-windows", type=int, default=40,
                   help="label windows (of L+1 frames) per sequence, evenly spaced")
    p.add_argument("--per-log", type=int, default=1200,
                   help="per sequence: at most 2x this many candidates (pooled balance) "
                        "or this many survivors and failures each (--balance sequence)")
    p.add_argument("--balance", choices=("pooled", "sequence"), default="pooled",
                   help="class balance over the pooled scenes (each capped) or within "
                        "each sequence")
    p.add_argument("--eval-frames", type=int, default=12,
                   help="whole frames per held-out sequence scored for the AUCs")
    p.add_argument("--no-augment", action="store_true", help="train without augmentation")
    p.add_argument("--drift-max-px", type=float, default=DRIFT_MAX_PX,
                   help="exact-flow drift bound (px over the L frames)")
    p.add_argument("--fb-max-px", type=float, default=FB_MAX_PX,
                   help="forward-backward bound per step (logs without exact flow)")
    p.add_argument("--horizon", type=int, default=5, help="L, frames")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="label cache folder")
    p.add_argument("--no-cache", action="store_true", help="rebuild labels, cache nothing")
    p.add_argument("--fresh", action="store_true", help="ignore existing checkpoints")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``bench train ours``; returns an exit code."""
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.epochs < 1 or args.batch < 1 or not 0 < args.val_frac < 1 or args.folds == 1 \
            or args.folds < 0:
        raise DatasetError("--epochs and --batch must be >= 1, --val-frac in (0, 1) and "
                           "--folds 0 or >= 2")
    conf = replace(LabelConf(), horizon=args.horizon, drift_max_px=args.drift_max_px,
                   fb_max_px=args.fb_max_px)
    sources = collect_sources(args)
    t0 = time.perf_counter()
    seqs = label_sequences(sources, conf, None if args.no_cache else args.cache,
                           args.max_windows)
    stats = {"label_conf": asdict(conf), "labels": label_stats(seqs),
             "label_time_s": round(time.perf_counter() - t0, 1)}
    from methods.ours.fit import run  # torch is imported only once there is data

    return run(seqs, stats, args)
