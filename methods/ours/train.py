"""``bench train ours``: build survival labels, train the patch CNN, ship the weights.

Data: the generator's training suite (``bench.suites.suite_logs("train")``), plus any
EuRoC-format sequences (``--euroc``) or training-split logs (``--logs``) given. Logs of
the evaluation split are refused. Train / validation split by sequence. Adam, lr 1e-3,
batch 64, BCE (eq. 8), a fixed number of epochs, one checkpoint per epoch (an
interrupted run resumes), deterministic for a given seed and data.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bench.errors import DatasetError
from methods.ours.labels import LabelConf, LabelSet, euroc_reader, sequence_labels

log = logging.getLogger(__name__)

DEFAULT_OUT = Path(__file__).parent / "weights" / "ours_v1.pt"
DEFAULT_CACHE = Path.home() / ".cache" / "ofbench" / "ours-labels"


@dataclass
class Source:
    """One training sequence: ``read(i) -> (H, W) uint8`` for ``i < n_frames``."""

    name: str
    read: Callable[[int], np.ndarray]
    n_frames: int
    fingerprint: str  # changes when the sequence does (label cache key)
    kind: str  # "suite" | "log" | "euroc"
    mapper: Callable[[int, int, np.ndarray], np.ndarray] | None = None  # ground truth


def log_source(path: Path, kind: str) -> Source:
    """A v1 log as a source; refuses logs of the evaluation split."""
    from bench.logio import open_log
    from methods.ours.groundtruth import GroundReprojector

    flight = open_log(path)
    split = str(flight.meta.get("split", "")).lower()
    if split in ("eval", "evaluation", "test"):
        raise DatasetError(f"{path}: an evaluation-split log cannot be used for training")
    fp = json.dumps([str(Path(path).resolve()), flight.meta.get("provenance"),
                     int(flight.frame_t_ns[0]), int(flight.frame_t_ns[-1]), len(flight)],
                    sort_keys=True, default=str)
    return Source(flight.name, flight.read_image, len(flight), fp, kind,
                  GroundReprojector(flight).map)


def euroc_source(path: Path) -> Source:
    read, n, name = euroc_reader(path)
    return Source(f"euroc:{name}", read, n, json.dumps([str(Path(path).resolve()), n]), "euroc")


def collect_sources(args: argparse.Namespace) -> list[Source]:
    sources: list[Source] = []
    if args.suite != "none":
        from bench.suites import suite_logs  # the generator builds the suite on first use

        sources += [log_source(Path(p), "suite") for p in suite_logs(args.suite)]
    sources += [log_source(Path(p), "log") for p in args.logs]
    sources += [euroc_source(Path(p)) for p in args.euroc]
    if len(sources) < 2:
        raise DatasetError(f"training needs at least 2 sequences (a split by log), got "
                           f"{len(sources)}; add --euroc / --logs or use --suite train")
    return sources


def cached_labels(src: Source, conf: LabelConf, cache: Path | None,
                  max_windows: int) -> LabelSet:
    """Labels of one source, from ``cache`` if built before with the same parameters."""
    key = hashlib.sha1(f"{src.fingerprint}|{conf.key()}|{max_windows}".encode()).hexdigest()
    f = cache / f"{key[:20]}.npz" if cache else None
    if f is not None and f.is_file():
        z = np.load(f)
        return LabelSet(z["patches"], z["labels"], int(z["censored"]), z["points_px"])
    ls = sequence_labels(src.read, src.n_frames, conf, max_windows=max_windows,
                         mapper=src.mapper)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, patches=ls.patches, labels=ls.labels, censored=ls.censored,
                            points_px=ls.points_px)
        tmp.replace(f)
    return ls


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tie-averaged ranks)."""
    from scipy.stats import rankdata

    pos = labels == 1
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench train ours", description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="train",
                   help="generator suite to train on: 'train' (default) or 'none'")
    p.add_argument("--euroc", action="append", default=[], metavar="DIR",
                   help="EuRoC-format sequence (mav0/cam0/data.csv + data/*.png); repeatable")
    p.add_argument("--logs", action="append", default=[], metavar="DIR",
                   help="extra training-split log folder (format v1); repeatable")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="weights file to write")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-frac", type=float, default=0.2,
                   help="fraction of sequences held out for validation")
    p.add_argument("--max-windows", type=int, default=70,
                   help="label windows (of L+1 frames) per sequence, evenly spaced")
    p.add_argument("--per-log", type=int, default=3000,
                   help="at most this many survivors and as many failures per sequence")
    p.add_argument("--fb-max-px", type=float, default=LabelConf.fb_max_px,
                   help="forward-backward error bound per LK step")
    p.add_argument("--reproj-max-px", type=float, default=LabelConf.reproj_max_px,
                   help="ground-truth reprojection bound (logs with ground truth)")
    p.add_argument("--horizon", type=int, default=LabelConf.horizon, help="L, frames")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="label cache folder")
    p.add_argument("--no-cache", action="store_true", help="rebuild labels, cache nothing")
    p.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``bench train ours``; returns an exit code."""
    args = build_parser().parse_args(argv)
    if args.epochs < 1 or args.batch < 1 or not 0 < args.val_frac < 1:
        raise DatasetError("--epochs and --batch must be >= 1 and --val-frac in (0, 1)")
    conf = LabelConf(horizon=args.horizon, fb_max_px=args.fb_max_px,
                     reproj_max_px=args.reproj_max_px)
    sources = collect_sources(args)
    cache = None if args.no_cache else args.cache
    t0 = time.perf_counter()
    # The split depends only on the seed and the list of sequences.
    order = np.random.default_rng([args.seed, 1]).permutation(len(sources))
    n_val = max(1, int(round(args.val_frac * len(sources))))
    split = {"val": sorted(order[:n_val].tolist()), "train": sorted(order[n_val:].tolist())}
    print("validation sequences: " + ", ".join(sources[i].name for i in split["val"]),
          flush=True)
    rng = np.random.default_rng(args.seed)
    sets, per_source = [], []
    for i, src in enumerate(sources):
        ls = cached_labels(src, conf, cache, args.max_windows)
        per_source.append({"name": src.name, "candidates": int(len(ls.labels)),
                           "survived": int(ls.labels.sum()), "censored": ls.censored})
        print(f"labels {i + 1}/{len(sources)} {src.name}: {len(ls.labels)} candidates, "
              f"{ls.labels.mean() if len(ls.labels) else 0:.1%} survive", flush=True)
        # Balanced within each sequence: equal survivors and failures, at most
        # --per-log of each. Balancing over a pooled split instead would let the
        # network learn which scenes fail often rather than which patches fail.
        pos, neg = np.flatnonzero(ls.labels == 1), np.flatnonzero(ls.labels == 0)
        n = min(len(pos), len(neg), args.per_log)
        keep = np.sort(np.concatenate([rng.choice(pos, n, replace=False),
                                       rng.choice(neg, n, replace=False)]))
        sets.append(LabelSet(ls.patches[keep], ls.labels[keep], ls.censored))
    data, stats = {}, {"label_conf": asdict(conf), "per_source": per_source}
    for part, idx in split.items():
        patches = np.concatenate([sets[i].patches for i in idx])
        labels = np.concatenate([sets[i].labels for i in idx])
        groups = np.concatenate([np.full(len(sets[i].labels), i) for i in idx])
        sel = np.arange(len(labels))
        if len(sel) == 0:
            raise DatasetError(f"the {part} split has no sequence with both survivors and "
                               "failures: labels cannot be balanced")
        data[part] = (patches[sel], labels[sel], groups[sel])
        cand = sum(per_source[i]["candidates"] for i in idx)
        surv = sum(per_source[i]["survived"] for i in idx)
        stats[part] = {"sequences": [sources[i].name for i in idx], "candidates": cand,
                       "survived": surv, "survival_rate": surv / max(cand, 1),
                       "censored": int(sum(sets[i].censored for i in idx)),
                       "balanced_samples": int(len(sel))}
    stats["label_time_s"] = round(time.perf_counter() - t0, 1)
    from methods.ours.fit import fit  # torch is imported only once there is data

    return fit(data, stats, sources, args)
