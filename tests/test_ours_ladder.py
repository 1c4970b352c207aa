"""Tests of the ladder of issue 31 (methods/ours: ladder, noise_agree, real_eval)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from methods.ours import ladder as lad
from methods.ours.labels import Tracks
from methods.ours.model import N_PARAMS
from methods.ours.noise_agree import kappa, match
from methods.ours.train import SeqData, Source


def _seq(name: str, scene: str, n: int, surv: float, seed: int) -> SeqData:
    rng = np.random.default_rng(seed)
    tr = Tracks(rng.integers(0, 256, (n, 32, 32)).astype(np.uint8),
                rng.uniform(20, 200, (n, 2)).astype(np.float32), np.repeat(np.arange(n // 10), 10)
                .astype(np.int32)[:n], rng.uniform(0, 1, n).astype(np.float32),
                np.zeros((n, 5), np.float32), np.zeros((n, 5), np.float32),
                np.full(n, 6, np.int8), np.full(n, -1, np.int8), np.zeros(n, bool))
    src = Source(name, lambda i: np.zeros((8, 8), np.uint8), 10, name, "suite", scene=scene)
    y = (rng.uniform(size=n) < surv).astype(np.uint8)
    return SeqData(src, tr, y, np.zeros(n, np.int8), 0)


def test_the_thesis_variant_is_the_thesis_network_and_the_others_are_not() -> None:
    assert lad.n_params(lad.make_net(1, 1)) == N_PARAMS
    assert lad.n_params(lad.make_net(2, 1)) == N_PARAMS + 16 * 9  # one more input channel
    assert lad.n_params(lad.make_net(1, 2)) == N_PARAMS + 65  # one more output


@pytest.mark.parametrize("kind", list(lad.INPUTS))
def test_inputs_have_their_channels_and_only_raw_keeps_the_grey_levels(kind: str) -> None:
    p = np.random.default_rng(0).integers(0, 256, (6, 32, 32)).astype(np.uint8)
    x = lad.make_input(p, kind)
    assert x.shape == (6, lad.INPUTS[kind][0], 32, 32) and x.dtype == np.float32
    # contrast: a patch at half its contrast gives the same normalised channel
    half = (p // 2).astype(np.uint8)
    same = np.allclose(lad.make_input(half, kind)[:, 0], x[:, 0], atol=0.05)
    assert same == (kind != "raw")
    if kind == "norm+contrast":  # the second channel does see the contrast
        assert lad.make_input(half, kind)[:, 1].mean() < 0.6 * x[:, 1].mean()


def test_draw_balances_the_pool_and_caps_each_flight() -> None:
    seqs = [_seq("a", "A", 500, 0.9, 0), _seq("b", "B", 300, 0.5, 1)]
    parts = lad.draw(seqs, ["A", "B"], 100, 0)
    y = lad.take(seqs, parts, "labels")
    assert y.mean() == 0.5
    assert all(len(idx) <= 200 for _, idx in parts)
    assert lad.draw(seqs, ["A", "B"], 100, 0)[0][1].tolist() == parts[0][1].tolist()  # seeded
    unb = lad.draw(seqs, ["A"], 100, 0, balance=False)
    assert [len(idx) for _, idx in unb] == [200]


def test_folds_hold_every_scene_out_once_and_never_train_on_it() -> None:
    seqs = [_seq(f"s{i}", f"S{i}", 20, 0.5, i) for i in range(9)]
    folds = lad.folds_of(seqs)
    held = sorted(s for test, _, _ in folds for s in test)
    assert held == sorted(f"S{i}" for i in range(9))
    for test, tr, va in folds:
        assert not (set(test) & set(tr)) and not (set(test) & set(va)) and not set(tr) & set(va)


def test_regression_targets_and_r2() -> None:
    seqs = [_seq("a", "A", 50, 0.5, 0)]
    parts = [(0, np.arange(50))]
    me = lad.targets(seqs, parts, "mineig")
    assert me.shape == (50,) and np.all(np.isfinite(me))
    assert lad.r2(me, me) == 1.0 and lad.r2(me, np.full(50, me.mean())) == pytest.approx(0.0)
    with pytest.raises(ValueError):
        lad.targets(seqs, parts, "nonsense")


def test_noise_match_pairs_mutual_neighbours_in_the_same_frame_only() -> None:
    a, b = _seq("a", "A", 20, 0.5, 0), _seq("b", "A", 20, 0.5, 1)
    b.tracks.points_px[:] = a.tracks.points_px + 0.2
    b.tracks.points_px[3] += 5.0  # moved too far
    ia, ib = match(a, b, 0.5)
    assert 3 not in ia.tolist() and len(ia) == 19 and np.array_equal(ia, ib)
    y = np.array([1, 1, 0, 0, 1, 0])
    assert kappa(y, y) == 1.0 and kappa(y, 1 - y) < 0


def test_the_card_blocks_are_what_the_records_render() -> None:
    card = (Path(lad.__file__).parent / "MODEL_CARD.md").read_text()
    rec = lad.load_record()
    if not rec:
        pytest.skip("no ladder.json record")
    shipped = json.loads((lad.LADDER_JSON.parent / "ours_v2.json").read_text())
    i, j = card.index(lad.LADDER_BEGIN) + len(lad.LADDER_BEGIN), card.index(lad.LADDER_END)
    assert card[i:j].lstrip("\n") == lad.markdown_table(rec, shipped)
    if lad.REAL_JSON.is_file():
        i, j = card.index(lad.REAL_BEGIN) + len(lad.REAL_BEGIN), card.index(lad.REAL_END)
        assert card[i:j].lstrip("\n") == lad.real_table(json.loads(lad.REAL_JSON.read_text()))


def test_blurred_copy_keeps_the_flow_and_blurs_the_frames() -> None:
    from methods.ours.train import blurred

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 50)).astype(np.uint8)
    flow = object()
    src = Source("f", lambda i: img, 3, "fp", "suite", flow, "exact", scene="S")
    b = blurred(src, 1.5)
    assert (b.flow, b.ref, b.scene, b.n_frames) == (flow, "exact", "S", 3)
    assert b.fingerprint != src.fingerprint and "defocus" in b.phenomena
    assert b.read(0).shape == img.shape and b.read(0).std() < 0.5 * img.std()


def test_a_log_segment_is_named_and_an_eval_log_is_refused_for_training(tmp_path: Path) -> None:
    from bench.errors import DatasetError
    from methods.ours.train import log_source
    from tests.conftest import make_tiny_log

    log = make_tiny_log(tmp_path)
    meta = json.loads((log / "meta.json").read_text())
    meta.pop("split", None)
    (log / "meta.json").write_text(json.dumps(meta))
    (log / "truth.npz").unlink(missing_ok=True)
    seg = log_source(log, "log", (1, 3))
    assert seg.n_frames == 2 and seg.name.endswith("[1:3]") and seg.ref == ""
    assert np.array_equal(seg.read(0), log_source(log, "log").read(1))
    with pytest.raises(DatasetError, match="fewer than 2"):
        log_source(log, "log", (2, 3))
    meta["split"] = "eval"
    (log / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="evaluation-split"):
        log_source(log, "log")
    assert log_source(log, "log", allow_eval=True).n_frames > 0


def test_the_docs_findings_are_what_the_records_render() -> None:
    rec = lad.load_record()
    if not rec:
        pytest.skip("no ladder.json record")
    doc = (Path(lad.__file__).parents[2] / "docs" / "ours.md").read_text()
    real = json.loads(lad.REAL_JSON.read_text()) if lad.REAL_JSON.is_file() else None
    i, j = doc.index(lad.DOC_BEGIN) + len(lad.DOC_BEGIN), doc.index(lad.DOC_END)
    blur = json.loads(lad.BLUR_JSON.read_text()) if lad.BLUR_JSON.is_file() else None
    assert doc[i:j].lstrip("\n") == lad.findings(rec, real, blur)
