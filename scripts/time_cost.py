"""Issue 14's cost table: every method and every bare stage it wraps, before and after.

Rows: ``process()`` of orb_lk / ours / superpoint on 640x400 frames of the default
circle log, and the bare calls they wrap (ORB detect, patch extraction, the patch CNN
in each runtime, LK, SuperPoint's dense net in each runtime). All rows are timed
round-robin in one process (one call of each row per round), so load drifts hit every
row alike; medians over rounds. Thread count pinned (``--threads``, default 2).

``--before REV`` also times the tree at git revision REV (a temporary worktree, imported
first through ``PYTHONPATH``), alternating child processes before / after / before ...,
and prints both columns (rows the old tree cannot run are ``n/a``)::

    python scripts/time_cost.py --before 32dbb1b --pairs 2 --rounds 15 [--json out.json]

``--doc FILE`` writes the table into FILE's ``<!-- bench:results cost -->`` block;
``--from-json J --doc FILE`` re-renders a stored measurement without measuring.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
LOG = ROOT / "datasets" / "cache" / "default" / "circle_0.5mps_normal"


def _frames(n: int) -> list:
    from bench.logio import open_log

    log = open_log(LOG)
    frames = []
    for f in log.iter_frames():
        frames.append(f)
        if len(frames) >= n:
            break
    return frames, log.calib.camera


def _onnx_bytes(module, example, dynamic: dict) -> bytes:
    import torch

    buf = io.BytesIO()
    outs = ["out0"] if not isinstance(module(example), tuple) else ["out0", "out1"]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (example,), buf, input_names=["x"], output_names=outs,
                          opset_version=17, dynamo=False, dynamic_axes=dynamic)
    return buf.getvalue()


def _ort(data: bytes, threads: int) -> Callable:
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.intra_op_num_threads, o.inter_op_num_threads = threads, 1
    o.add_session_config_entry("session.intra_op.allow_spinning", "0")
    s = ort.InferenceSession(data, o, providers=["CPUExecutionProvider"])
    return lambda x: s.run(None, {"x": x})


def _ov(data: bytes, threads: int, precision: str, shape=None) -> Callable | None:
    try:
        import openvino as ov
    except ImportError:
        return None
    core = ov.Core()
    if precision == "bf16" and "BF16" not in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        return None  # no bf16 hardware: the hint would silently run f32
    m = core.read_model(io.BytesIO(data))
    if shape is not None:
        m.reshape({"x": list(shape)})
    c = core.compile_model(m, "CPU", {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": "1",
                                      "INFERENCE_NUM_THREADS": str(threads),
                                      "INFERENCE_PRECISION_HINT": precision})
    r = c.create_infer_request()
    return lambda x: r.infer({0: x}, share_inputs=True)


def measure(threads: int, rounds: int, stat: str = "median") -> dict:
    """``{row: median ms}`` plus ``_info`` (identities), all rows interleaved."""
    from bench.machine import pin_threads

    pin_threads(threads)
    import cv2
    import torch

    from bench.registry import discover

    frames, cam = _frames(40)
    order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))  # ping-pong
    img0, img1 = frames[10].image, frames[11].image
    rows: dict[str, Callable] = {}
    info: dict = {"threads": threads, "load_before": os.getloadavg()}

    methods = discover()
    ests = {}
    try:  # the CPU class and what it offers (trees before issue 27 lack it)
        from bench import inference as inf

        info["cpu_class"] = inf.hardware_class()
        info["capabilities"] = inf.capabilities().as_dict()
        forced = [b for b in ("onnx", "openvino", "openvino_bf16", "openvino_int8",
                              "onnx_int8") if inf.unavailable_reason(b) is None]
    except (ImportError, AttributeError):
        forced = []
    variants = [("orb_lk", None), ("ours", None), ("superpoint", None)]
    variants += [("ours", b) for b in forced]
    variants += [("superpoint", b) for b in forced if b != "onnx"]
    for name, backend in variants:
        label = name if backend is None else f"{name} [{backend}]"
        try:
            est = methods[name].load()(None if backend is None else {"backend": backend})
            est.reset(cam)
            for k in range(3):
                est.process(frames[k])
        except Exception as exc:  # a backend this tree or CPU cannot run: reported, skipped
            info[label] = {"error": f"{type(exc).__name__}: {exc}"[:300]}
            continue
        ests[label] = est
        info[label] = {k: v for k, v in est.identity().items()
                       if not isinstance(v, dict)}

    def stream(est):
        k = [0]

        def step():
            est.process(frames[order[k[0] % len(order)]])
            k[0] += 1
        return step

    for name, est in ests.items():
        rows[f"{name} process()"] = stream(est)

    orb = cv2.ORB_create(nfeatures=1000, scaleFactor=1.4, nlevels=1, fastThreshold=10)
    kps = orb.detect(img0, None)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
    rows["ORB detect 1000"] = lambda: orb.detect(img0, None)
    from methods.ours.patches import extract_patches

    rows["extract_patches 500"] = lambda: extract_patches(img0, pts[:500])
    rows["extract_patches 1000"] = lambda: extract_patches(img0, pts[:1000])
    lk = {"winSize": (21, 21), "maxLevel": 3,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03),
          "minEigThreshold": 1e-4}
    for n in (100, 1000):
        p = pts[:n].reshape(-1, 1, 2)
        rows[f"LK 21/3 on {n} pts"] = (lambda p=p: cv2.calcOpticalFlowPyrLK(img0, img1, p, None,
                                                                            **lk))

    # the patch CNN, bare sessions on the shipped weights
    from methods.ours.model import DEFAULT_WEIGHTS, load_weights

    cnn, _ = load_weights(DEFAULT_WEIGHTS)
    cnn_onnx = _onnx_bytes(cnn.eval(), torch.zeros(2, 1, 32, 32), {"x": {0: "n"}})
    patches = np.ascontiguousarray(extract_patches(img0, pts[:1000])[:, None])
    for t in sorted({1, threads}):
        f = _ort(cnn_onnx, t)
        rows[f"CNN 1000 patches: ORT {t} thr"] = (lambda f=f: f(patches))
    for prec in ("f32", "bf16"):
        f = _ov(cnn_onnx, threads, prec)
        if f is not None:
            rows[f"CNN 1000 patches: OpenVINO {prec}"] = (lambda f=f: f(patches))
    for b in (x for x in forced if x.endswith("_int8")):  # quantised, calibrated on train
        from methods.ours.scoring import net_spec as cnn_spec

        f = inf.make_backend(cnn_spec(cnn), b, threads=threads)
        rows[f"CNN 1000 patches: {b}"] = (lambda f=f: f(patches))
    scorer = ests["ours"]._scorer
    rows["CNN 1000 patches: PatchScorer.score"] = lambda: scorer.score(patches[:, 0])

    # SuperPoint dense net at 640x400
    sp = ests["superpoint"]
    net = sp._net.eval()
    x = (img0.astype(np.float32) / 255.0)[None, None]
    sp_onnx = _onnx_bytes(net, torch.from_numpy(x), {})
    f = _ort(sp_onnx, threads)
    rows["SuperPoint net: ORT"] = (lambda f=f: f(x))
    for prec in ("f32", "bf16"):
        f = _ov(sp_onnx, threads, prec, x.shape)
        if f is not None:
            rows[f"SuperPoint net: OpenVINO {prec}"] = (lambda f=f: f(x))
    try:
        from methods.superpoint.model import HeatmapNet

        det = _onnx_bytes(HeatmapNet(net).eval(), torch.from_numpy(x), {})
        f = _ort(det, threads)
        rows["SuperPoint heatmap-only: ORT"] = (lambda f=f: f(x))
        for prec in ("f32", "bf16"):
            f = _ov(det, threads, prec, x.shape)
            if f is not None:
                rows[f"SuperPoint heatmap-only: OpenVINO {prec}"] = (lambda f=f: f(x))
    except ImportError:  # the old tree has no detector-only net
        pass
    if hasattr(sp, "_backend") and sp._backend is not None:
        w_in, h_in = getattr(sp, "_in_size", None) or (x.shape[3], x.shape[2])
        xs = np.ascontiguousarray(cv2.resize(x[0, 0], (w_in, h_in), interpolation=cv2.INTER_AREA))
        rows["SuperPoint its own backend call"] = (lambda b=sp._backend: b(xs))  # its size
    if forced:  # the default network input (input_scale 0.5): every runtime
        from methods.superpoint.onnx_backend import make_dense_backend

        h2, w2 = x.shape[2] // 2 // 8 * 8, x.shape[3] // 2 // 8 * 8
        x2 = np.ascontiguousarray(cv2.resize(x[0, 0], (w2, h2), interpolation=cv2.INTER_AREA))
        for b in forced:
            f = make_dense_backend(net, b, height=h2, width=w2, threads=threads,
                                   descriptors=False)
            rows[f"SuperPoint heatmap {w2}x{h2}: {b}"] = (lambda f=f: f(x2))

    times: dict[str, list[float]] = {k: [] for k in rows}
    for fn in rows.values():  # warm-up
        fn()
    for _ in range(rounds):
        for k, fn in rows.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
    # median: the typical call; min: the call least disturbed by other processes, the
    # better estimate of a call's own cost on a heavily loaded machine
    agg = np.min if stat == "min" else np.median
    out = {k: float(agg(v)) for k, v in times.items()}
    info["load_after"] = os.getloadavg()
    out["_info"] = info
    return out


def _ratios(r: dict) -> dict:
    def q(a, b):
        return r[a] / r[b] if a in r and b in r else None
    out = {"ours / orb_lk": q("ours process()", "orb_lk process()")}
    for k in r:  # every forced backend of ours
        if k.startswith("ours [") and k.endswith("process()"):
            out[f"{k[:-len(' process()')]} / orb_lk"] = q(k, "orb_lk process()")
    return {**out,
            "PatchScorer / bare ORT": q("CNN 1000 patches: PatchScorer.score",
                                        next((k for k in r if k.startswith("CNN 1000 patches: ORT")
                                              and k.endswith(f"{r['_info']['threads']} thr")),
                                             "")),
            "superpoint process / its backend call": q("superpoint process()",
                                                       "SuperPoint its own backend call")}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--stat", choices=("median", "min"), default="median",
                   help="per-row statistic over the rounds (min: on a loaded machine)")
    p.add_argument("--before", help="git revision to time as the 'before' column")
    p.add_argument("--pairs", type=int, default=2, help="before/after child pairs")
    p.add_argument("--json", type=Path)
    p.add_argument("--doc", type=Path, help="write the table into this doc's 'cost' block")
    p.add_argument("--from-json", type=Path, help="render a stored --json; measure nothing")
    p.add_argument("--store", action="store_true",
                   help="per CPU class: --json benchmarks/cost-<class>.json and --doc "
                   "docs/benchmarks.md's 'cost-<class>' block")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.from_json:
        stored = json.loads(a.from_json.read_text())
        table = render(stored)
        print(table)
        if a.doc or a.store:
            _write_doc(a.doc or ROOT / "docs" / "benchmarks.md", table,
                       _block(stored) if a.store else "cost")
        return
    if a.child:
        print("@@" + json.dumps(measure(a.threads, a.rounds, a.stat)))
        return
    trees = {"after": ROOT}
    tmp = None
    if a.before:
        tmp = Path(tempfile.mkdtemp(prefix="ofb-before-"))
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tmp / "t"),
                        a.before], check=True, capture_output=True)
        trees = {"before": tmp / "t", "after": ROOT}
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    try:
        for _ in range(a.pairs if a.before else 1):
            for label, tree in trees.items():
                env = {**os.environ, "PYTHONPATH": str(tree)}
                res = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child",
                                      "--threads", str(a.threads), "--rounds", str(a.rounds),
                                      "--stat", a.stat],
                                     cwd=tree, env=env, capture_output=True, text=True)
                line = next((x for x in res.stdout.splitlines() if x.startswith("@@")), None)
                if line is None:
                    raise SystemExit(f"{label} child failed:\n{res.stderr[-3000:]}")
                runs[label].append(json.loads(line[2:]))
    finally:
        if tmp is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(tmp / "t")], capture_output=True)
    merged = {}
    for label, rs in runs.items():
        keys = [k for k in rs[0] if k != "_info"]
        keys += [k for r in rs for k in r if k not in keys and k != "_info"]
        merged[label] = {k: float(np.median([r[k] for r in rs if k in r])) for k in keys}
        merged[label]["_info"] = rs[-1]["_info"]
        merged[label]["_ratios"] = _ratios(merged[label])
    sys.path.insert(0, str(ROOT))
    from bench.machine import cpu_model, git_commit

    merged["_meta"] = {"threads": a.threads, "rounds": a.rounds, "stat": a.stat,
                       "pairs": a.pairs if a.before else 1, "before": a.before,
                       "load_1min": round(os.getloadavg()[0], 2), "cpu": cpu_model(),
                       "commit": git_commit() or "unknown",
                       "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
    table = render(merged)
    print(table)
    if a.store:
        a.json = a.json or ROOT / "benchmarks" / f"{_block(merged)}.json"
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(merged, indent=1, default=str))
    if a.doc or a.store:
        _write_doc(a.doc or ROOT / "docs" / "benchmarks.md", table,
                   _block(merged) if a.store else "cost")


def render(merged: dict) -> str:
    """The cost table (Markdown) of a stored measurement (``--json``'s content)."""
    meta = merged.get("_meta", {})
    labels = [k for k in merged if not k.startswith("_")]
    keys = list(dict.fromkeys(k for x in labels for k in merged[x] if not k.startswith("_")))
    cls = merged[labels[-1]].get("_info", {}).get("cpu_class", "?")
    out = [f"**CPU class {cls}: {meta.get('cpu', '?')}.** "
           f"Measured {meta.get('date_utc', '?')} UTC at {meta.get('commit', '?')} on "
           f"{meta.get('cpu', '?')}, {meta.get('threads', '?')} threads, "
           f"{meta.get('rounds', '?')} rounds x {meta.get('pairs', '?')} child run(s) per "
           f"tree, load average {meta.get('load_1min', '?')} at the end; "
           f"{meta.get('stat', 'median')} ms per call.",
           "", "| row | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for k in keys:
        out.append(f"| {k} | " + " | ".join(
            f"{merged[x][k]:.2f}" if k in merged[x] else "n/a" for x in labels) + " |")
    for k in merged[labels[-1]]["_ratios"]:
        out.append(f"| **{k}** | " + " | ".join(
            f"{merged[x]['_ratios'][k]:.2f}x" if merged[x]["_ratios"].get(k) else "n/a"
            for x in labels) + " |")
    out.append("")
    out.append(_budget(merged[labels[-1]]))
    last = merged[labels[-1]]
    for k in (k for k in last if k.startswith("superpoint") and k.endswith("process()")):
        if isinstance(last[k], float) and last[k] > 0:
            out.append(f"- {k}: {last[k]:.2f} ms per 640x400 frame = {1e3 / last[k]:.0f} Hz")
    for x in labels:
        inf = merged[x]["_info"]
        ours, sp = inf.get("ours", {}), inf.get("superpoint", {})
        out.append(f"- {x}: ours backend {ours.get('backend')} "
                   f"({ours.get('precision', '?')}, threads {ours.get('threads', '?')}); "
                   f"superpoint backend {sp.get('backend')} ({sp.get('precision', '?')}, "
                   f"threads {sp.get('threads', '?')})")
    return "\n".join(out) + "\n"


def _budget(m: dict, n_cand: int = 1000, n_kept: int = 200) -> str:
    """Where pruning can pay: per-patch CNN cost against the per-point LK cost it saves,
    for the scorer ``auto`` chose and for every bare CNN runtime timed."""
    try:
        lk_us = (m["LK 21/3 on 1000 pts"] - m["LK 21/3 on 100 pts"]) / 900 * 1e3
        patch_us = m["extract_patches 1000"] / 1000 * 1e3
        orb = m["orb_lk process()"]
    except KeyError:
        return "- budget: rows missing"
    saved = (n_cand - n_kept) * lk_us * 1e-3
    lines = [f"- budget (last column): LK costs {lk_us:.1f} us per tracked point and patch "
             f"extraction {patch_us:.1f} us per candidate; pruning {n_cand} candidates to "
             f"{n_kept} saves {saved:.1f} ms of LK per frame; orb_lk takes {orb:.2f} ms. "
             "CNN cost per candidate and the floor of ours / orb_lk that follows "
             "((orb_lk - saved + added) / orb_lk, added = CNN + extraction):"]
    for k in m:
        if k.startswith("CNN 1000 patches:") and isinstance(m[k], float):
            cnn_us = m[k] / 1000 * 1e3
            added = n_cand * (cnn_us + patch_us) * 1e-3
            lines.append(f"  - {k.split(': ', 1)[1]}: {cnn_us:.1f} us per candidate, floor "
                         f"{(orb - saved + added) / orb:.2f}x")
    return "\n".join(lines)


def _block(merged: dict) -> str:
    """``cost-<CPU class>``: the block (and stored file) of a measurement's class."""
    labels = [k for k in merged if not k.startswith("_")]
    return f"cost-{merged[labels[-1]]['_info'].get('cpu_class', 'unknown')}"


def _write_doc(doc: Path, table: str, block: str = "cost") -> None:
    sys.path.insert(0, str(ROOT))
    from bench.report.snippet import replace_block

    replace_block(doc, block, table)
    print(f"wrote block '{block}' of {doc}")


if __name__ == "__main__":
    main()
