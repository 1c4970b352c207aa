"""``ours`` over training seeds: trial i loads entry i of ``weights_per_trial``, the
result's identity names the file, trial 0 stays the seed-0 result, and the selection
verdict says its spread is over seeds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from bench.cli import main
from bench.inference import state_sha256
from bench.logio import open_log
from bench.report.tables_extra import _verdict, ours_weights, verdict_tally
from methods.ours import CnnPrunedOrbEstimator
from methods.ours.estimator import SHIPPED_WEIGHTS, WEIGHTS_DIR, resolve_weights
from methods.ours.model import FeatureScoreNet, ModelError, file_sha256, load_weights, save_weights
from tests.conftest import make_tiny_log

SHIPPED_SEEDS = ("ours_v2", "ours_v2_s1", "ours_v2_s2")


def _nets(tmp_path: Path, n: int) -> list[Path]:
    out = []
    for i in range(n):
        torch.manual_seed(100 + i)
        out.append(tmp_path / f"w{i}.pt")
        save_weights(FeatureScoreNet().eval(), out[-1], {"schedule": {"seed": i}})
    return out


def _run(est: CnnPrunedOrbEstimator, path: Path, trial: int) -> list:
    """As the runner does it: construct, set the trial, then reset."""
    flight = open_log(path)
    est.trial = trial
    est.reset(flight.calib.camera)
    return [est.process(f) for f in flight.iter_frames()]


def test_trial_i_takes_entry_i_mod_len_and_identity_names_it(tmp_path: Path) -> None:
    files = _nets(tmp_path, 2)
    log = make_tiny_log(tmp_path, n_frames=3)
    conf = {"weights_per_trial": f" {files[0]}, {files[1]} ", "backend": "eager"}
    seen = []
    for trial in range(4):
        est = CnnPrunedOrbEstimator(conf)
        _run(est, log, trial)
        ident = est.identity()
        want = files[trial % 2]
        assert ident["weights"] == want.name
        assert ident["weights_sha256"] == file_sha256(want)
        assert ident["weights_state_sha256"] == state_sha256(load_weights(want)[0])
        assert ident["weights_seed"] == trial % 2
        seen.append(ident["weights_state_sha256"])
    assert seen[0] == seen[2] != seen[1] == seen[3]


def test_identity_before_reset_and_a_reused_instance_follow_the_trial(tmp_path: Path) -> None:
    files = _nets(tmp_path, 3)
    est = CnnPrunedOrbEstimator({"weights_per_trial": ",".join(map(str, files)),
                                 "backend": "eager"})
    est.trial = 2
    assert est.identity()["weights"] == "w2.pt"  # (conformance asks before any reset)
    log = make_tiny_log(tmp_path, n_frames=3)
    _run(est, log, 1)
    assert est.identity()["weights"] == "w1.pt"


def test_an_explicit_weights_file_wins_for_every_trial(tmp_path: Path) -> None:
    files = _nets(tmp_path, 2)
    est = CnnPrunedOrbEstimator({"weights": str(files[1]),
                                 "weights_per_trial": str(files[0])})
    assert [est.weights_for_trial(t) for t in range(3)] == [files[1]] * 3
    empty = CnnPrunedOrbEstimator({"weights_per_trial": ""})
    assert {empty.weights_for_trial(t) for t in range(3)} == {SHIPPED_WEIGHTS}


def test_entries_resolve_and_a_missing_one_is_one_clear_error(tmp_path: Path) -> None:
    assert resolve_weights("ours_v2_s1") == WEIGHTS_DIR / "ours_v2_s1.pt"
    assert resolve_weights("x/y.pt") == Path("x/y.pt")
    # constructing needs no weights (the trainer reads the deployed conf from one);
    # the trial that names a missing file fails with its name, the others run
    est = CnnPrunedOrbEstimator({"weights_per_trial": f"ours_v2,{tmp_path / 'nope.pt'}"})
    est.trial = 1
    with pytest.raises(ModelError, match="nope.pt"):
        est.identity()
    est.trial = 2
    assert est.identity()["weights"] == "ours_v2.pt"


def test_shipped_default_spreads_over_three_seeds_and_trial_0_is_seed_0(tmp_path: Path) -> None:
    est = CnnPrunedOrbEstimator()
    assert [p.stem for p in est.weights_choices()] == list(SHIPPED_SEEDS)
    metas = [load_weights(p) for p in est.weights_choices()]
    assert [m["schedule"]["seed"] for _, m in metas] == [0, 1, 2]
    assert len({state_sha256(net) for net, _ in metas}) == 3
    # every seed's .onnx carries its own state hash, so the ONNX backend can use it
    from bench.inference import _onnx_state_hash

    for p, (net, _) in zip(est.weights_choices(), metas, strict=True):
        assert _onnx_state_hash(p.with_suffix(".onnx")) == state_sha256(net)
    # trial 0 of the default is the single-weights run of ours_v2, measurement by measurement
    log = make_tiny_log(tmp_path, n_frames=6)
    fixed = {"backend": "eager", "n_target": 20, "alpha": 1e-3}
    a = _run(CnnPrunedOrbEstimator(fixed), log, 0)
    b = _run(CnnPrunedOrbEstimator({**fixed, "weights_per_trial": ""}), log, 0)
    for x, y in zip(a, b, strict=True):
        assert (x.valid, x.n_selected, x.n_tracked) == (y.valid, y.n_selected, y.n_tracked)
        if x.valid:
            np.testing.assert_array_equal(x.disp_px, y.disp_px)
    c = CnnPrunedOrbEstimator(fixed)
    c.trial = 1
    assert c.identity()["weights"] == "ours_v2_s1.pt"


def test_run_with_three_trials_stores_three_weights(tmp_path: Path) -> None:
    log = make_tiny_log(tmp_path, n_frames=4)
    out = tmp_path / "run"
    assert main(["run", "--methods", "ours", "--suite", str(log), "--out", str(out),
                 "--trials", "3", "--no-progress", "--warmup", "0", "--no-report",
                 "--set", "ours.backend=eager"]) == 0
    res = sorted((json.loads(p.read_text()) for p in (out / "results").glob("*.json")),
                 key=lambda r: r["trial"])
    assert [r["trial"] for r in res] == [0, 1, 2]
    assert [r["method"]["identity"]["weights"] for r in res] == \
           [f"{s}.pt" for s in SHIPPED_SEEDS]


def _rows(weights: list[str], vel: list[float]) -> list[dict]:
    return [{"log": "L", "method": "ours", "status": "ok", "vel_rmse_mps": v, "weights": w,
             "identity": json.dumps({"weights": w, "weights_state_sha256": w[::-1]})}
            for w, v in zip(weights, vel, strict=True)]


def _controls() -> list[dict]:
    return ([{"log": "L", "method": "sel_random", "status": "ok", "vel_rmse_mps": v,
              "weights": None, "identity": "{}"} for v in (0.20, 0.21, 0.22)]
            + [{"log": "L", "method": "sel_response", "status": "ok", "vel_rmse_mps": 0.30,
                "weights": None, "identity": "{}"}])


def test_verdict_says_the_spread_is_over_training_seeds_only_where_they_differ() -> None:
    seeds = pd.DataFrame(_rows(["ours_v2.pt", "ours_v2_s1.pt", "ours_v2_s2.pt"],
                               [0.10, 0.16, 0.13]) + _controls())
    assert ours_weights(seeds) == ["ours_v2", "ours_v2_s1", "ours_v2_s2"]
    v = _verdict(seeds, "vel_rmse_mps")
    assert "of Ours over its 3 training seeds (ours_v2, ours_v2_s1, ours_v2_s2)" in v
    assert "spread 0.0300 m/s" in v  # ours' std over seeds (0.03) > random's (0.01)
    assert "over its 3 training seeds" in verdict_tally(seeds, "vel_rmse_mps")
    same = pd.DataFrame(_rows(["ours_v2.pt"] * 3, [0.10] * 3) + _controls())
    assert ours_weights(same) == ["ours_v2"]
    v = _verdict(same, "vel_rmse_mps")
    assert "the larger sample std over trials of Random-k and Ours" in v
    assert "training seeds" not in v + verdict_tally(same, "vel_rmse_mps")


def test_the_model_card_blocks_are_what_the_records_render() -> None:
    from methods.ours.fit import BEGIN, END, SEEDS_BEGIN, SEEDS_END, markdown_tables, seeds_table

    card = (WEIGHTS_DIR.parent / "MODEL_CARD.md").read_text()
    records = {s: json.loads((WEIGHTS_DIR / f"{s}.json").read_text()) for s in SHIPPED_SEEDS}

    def block(begin: str, end: str) -> str:
        return card[card.index(begin) + len(begin):card.index(end)].lstrip("\n")

    assert block(BEGIN, END) == markdown_tables(records["ours_v2"])
    seeds = seeds_table(records)
    assert block(SEEDS_BEGIN, SEEDS_END) == seeds
    assert seeds.count("| yes |") == 3  # every seed trained on seed 0's labels
    for s, r in records.items():
        assert r["sha256"]["pt"] == file_sha256(WEIGHTS_DIR / f"{s}.pt")
