"""The real-data evaluation: distinct-pair batches, rates, and one run of every figure on a tiny
bundle over a converted folder of takes the test writes itself."""

from __future__ import annotations

import numpy as np
import pytest

from training.eval.real_motion import _rate, distinct_pair_batches, evaluate_real, markdown, style_prompt


def test_batches_hold_distinct_pairs_and_use_each_clip_once():
    rng = np.random.default_rng(0)
    pairs = [("walk", s, None) for s in "abcdefgh" for _ in range(20)] + [
        ("wave", s, side) for s in "abcdefgh" for side in ("left", "right") for _ in range(5)
    ]
    batches = distinct_pair_batches(pairs, rng, batch=16)
    assert batches and all(len(b) == 16 and len({pairs[i] for i in b}) == 16 for b in batches)
    used = [i for b in batches for i in b]
    assert len(used) == len(set(used))
    # 24 distinct pairs: no batch of 32 can form
    assert distinct_pair_batches(pairs, rng, batch=32) == []


def test_rates_carry_their_wilson_interval_and_n():
    rate = _rate(45, 50)
    assert rate["rate"] == 0.9 and rate["n"] == 50 and rate["ci95"][0] < 0.9 < rate["ci95"][1]
    assert _rate(0, 0)["rate"] is None
    assert style_prompt("elderly", "walks") == "an elderly person walks forward"
    assert style_prompt("normal", "runs") == "a person runs forward"


@pytest.mark.slow
def test_every_figure_on_a_tiny_bundle(tmp_path):
    from backend.service.engine import Engine
    from tests.backend.bundle_helpers import make_tiny_full_bundle
    from tests.training.test_bandai_namco import TAKES, write_take
    from training.data.bandai_namco import SETS, convert

    source = tmp_path / "src"
    for name in SETS:
        (source / "dataset" / name / "data").mkdir(parents=True)
    seed = 0
    for label, (family, params) in TAKES.items():
        for style in ("normal", "elderly", "active"):
            for number in range(1, 6):
                write_take(source / "dataset" / SETS[1] / "data", 2, label, style, number, family, params, seed)
                seed += 1
    data = tmp_path / "real"
    convert(source, data, workers=1)
    bundle = make_tiny_full_bundle(tmp_path / "bundle", with_m2t=True)
    engine = Engine(bundle, device="cpu", batching=False)
    report = evaluate_real(engine, data, cmu_dir=None, repeats=2, speed_samples=2, beams=1)
    test_takes = sum(1 for line in (data / "test.txt").read_text().split() if not line.startswith("M"))
    assert report["test_takes"] == report["generation"]["n"] == test_takes
    assert np.isfinite(report["generation"]["fid"][0]) and np.isfinite(report["generation"]["fid_train_subset"][0])
    assert set(report["generation"]["plausibility"]["real"]) >= {"foot_sliding", "bone_cv"}
    assert report["generation"]["plausibility"]["real"]["bone_cv"][0] < 1e-4  # processed real takes are rigid
    assert set(report["style_speeds"]["walk"]["real_speed"]) <= {"normal", "elderly", "active"}
    assert report["captions"]["content"]["n"] == test_takes
    assert "Real test takes" in markdown(report)
    # the report renders it from the bundle's evaluations
    import json

    from training.report import write_report

    (bundle / "evaluation").mkdir(exist_ok=True)
    (bundle / "evaluation" / "real.json").write_text(json.dumps(report))
    results = write_report(bundle, tmp_path / "docs").read_text()
    assert "## Real motion: the held-out real takes" in results and f"Real test takes: {test_takes}" in results
    assert "procedural-only bundle on the same takes" not in results
    # a baseline bundle's figures on the same takes are shown beside them, under their own note
    baseline = dict(report, bundle_note="The bundle of commit abc1234", test_takes=test_takes + 1)
    (bundle / "evaluation" / "real_baseline.json").write_text(json.dumps(baseline))
    results = write_report(bundle, tmp_path / "docs").read_text()
    after = results.split("procedural-only bundle on the same takes", 1)[1]
    assert "The bundle of commit abc1234" in after and f"Real test takes: {test_takes + 1}" in after
