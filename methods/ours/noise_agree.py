"""Ladder step 3: how repeatable are the survival labels? (the label's ceiling)

Each train-suite flight is rendered again with only the camera's sensor-noise stream
changed (``--renders`` extra noise seeds; motion, scene, phenomena placement, IMU and
every other draw as in the suite), and labelled with the shipped recipe. A candidate of
one render is matched to the candidate of another render at the same start frame
within ``--match-px`` (ORB re-detects it on the other noise draw). Over the matched
candidates:

* agreement: the fraction with the same label in both renders, and Cohen's kappa;
* ceiling AUC: a candidate's survival frequency over the other renders, used as its
  score, against its label in the held-out render (mean per flight; each render in
  turn held out). No score computed from one render's patch can know that render's
  own noise draw, so a patch score's AUC is bounded by what the noise-free content
  predicts, which the survival frequency over noise draws estimates (with 1 other
  render it is a binary score and a lower bound of that ceiling).

Renders live under ``--work`` (outside the repository); the record goes into
``methods/ours/weights/ladder.json`` (key ``agree``).

    nice python -m methods.ours.noise_agree --renders 2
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

from methods.ours.ladder import LADDER_JSON, load_record, save_record
from methods.ours.train import DEFAULT_CACHE, SeqData, label_sequences, log_source, roc_auc


def render_with_noise_seed(spec: Any, path: Path, noise_seed: int) -> Path:
    """Generate ``spec`` into ``path`` with the camera's noise stream from ``noise_seed``
    (every other random draw unchanged)."""
    import bench.synth.generate as gen

    orig = gen.Renderer

    def renderer(*a: Any, **k: Any) -> Any:
        k["rng"] = np.random.default_rng([noise_seed, 0xCA7])
        return orig(*a, **k)

    gen.Renderer = renderer
    try:
        return gen.generate_log(spec, path)
    finally:
        gen.Renderer = orig


def match(a: SeqData, b: SeqData, tol_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` of candidates of ``a`` and ``b`` at the same start frame and
    within ``tol_px`` of each other (mutual nearest neighbours)."""
    from scipy.spatial import cKDTree

    ia, ib = [], []
    for w in np.intersect1d(np.unique(a.tracks.window), np.unique(b.tracks.window)):
        ma, mb = np.flatnonzero(a.tracks.window == w), np.flatnonzero(b.tracks.window == w)
        pa, pb = a.tracks.points_px[ma], b.tracks.points_px[mb]
        da, ja = cKDTree(pb).query(pa)
        _, jb = cKDTree(pa).query(pb)
        ok = (da <= tol_px) & (jb[ja] == np.arange(len(ma)))
        ia.append(ma[ok]), ib.append(mb[ja[ok]])
    return np.concatenate(ia), np.concatenate(ib)


def kappa(x: np.ndarray, y: np.ndarray) -> float:
    po = float(np.mean(x == y))
    pe = float(x.mean() * y.mean() + (1 - x.mean()) * (1 - y.mean()))
    return (po - pe) / (1 - pe) if pe < 1 else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m methods.ours.noise_agree",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--renders", type=int, default=2,
                    help="extra renders per flight (noise seeds 1..N; 0 = the suite's)")
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache" / "ofbench"
                    / "ours-noise-renders", help="folder for the extra renders")
    ap.add_argument("--match-px", type=float, default=0.5)
    ap.add_argument("--max-windows", type=int, default=40)
    a = ap.parse_args(argv)
    from bench.suites import suite_folder, suite_specs
    from methods.ours.labels import LabelConf

    conf = replace(LabelConf())
    specs = suite_specs("train")
    per_seq, t0 = {}, time.perf_counter()
    for spec in specs:
        folders = [suite_folder("train") / spec.name]
        if not (folders[0] / "meta.json").is_file():
            raise SystemExit(f"{folders[0]}: missing (run `bench datasets generate train`)")
        for k in range(1, a.renders + 1):
            f = a.work / f"{spec.name}__noise{k}"
            if not (f / "meta.json").is_file():
                render_with_noise_seed(spec, f, k)
            folders.append(f)
        seqs = label_sequences([log_source(f, "log") for f in folders], conf, DEFAULT_CACHE,
                               a.max_windows)
        # candidates present in every render (matched to render 0's)
        common = np.arange(len(seqs[0].labels))
        maps = []
        for s in seqs[1:]:
            i0, i1 = match(seqs[0], s, a.match_px)
            m = dict(zip(i0.tolist(), i1.tolist(), strict=True))
            common = np.array([c for c in common if c in m], int)
            maps.append(m)
        Y = np.stack([seqs[0].labels[common]]
                     + [s.labels[np.array([m[c] for c in common], int)]
                        for s, m in zip(seqs[1:], maps, strict=True)]).astype(float)
        agree = [float(np.mean(Y[0] == Y[r])) for r in range(1, len(Y))]
        kap = [kappa(Y[0], Y[r]) for r in range(1, len(Y))]
        ceil = [roc_auc(Y[r].astype(int), np.delete(Y, r, 0).mean(0)) for r in range(len(Y))]
        per_seq[spec.name] = {
            "candidates_render0": int(len(seqs[0].labels)), "matched": int(len(common)),
            "survival": float(Y.mean()), "agreement": float(np.mean(agree)),
            "kappa": float(np.nanmean(kap)), "ceiling_auc": float(np.nanmean(ceil))}
        d = per_seq[spec.name]
        print(f"{spec.name}: {d['matched']}/{d['candidates_render0']} matched, agreement "
              f"{d['agreement']:.3f}, kappa {d['kappa']:.3f}, ceiling AUC "
              f"{d['ceiling_auc']:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    vals = list(per_seq.values())
    out = {"renders": a.renders + 1, "match_px": a.match_px,
           "mean_per_sequence": {k: float(np.nanmean([v[k] for v in vals]))
                                 for k in ("agreement", "kappa", "ceiling_auc", "survival")},
           "matched_fraction": float(np.mean([v["matched"] / max(v["candidates_render0"], 1)
                                              for v in vals])),
           "per_sequence": per_seq,
           "command": "python -m methods.ours.noise_agree "
                      + " ".join(sys.argv[1:] if argv is None else argv)}
    rec = load_record(LADDER_JSON)
    rec["agree"] = out
    save_record(rec, LADDER_JSON)
    print(json.dumps(out["mean_per_sequence"]), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
