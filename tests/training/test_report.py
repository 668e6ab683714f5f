"""The results report renders a bundle's stored evaluations (tables with intervals, curves) and
refuses a bundle without them."""

from __future__ import annotations

import json

import pytest

from tests.backend.bundle_helpers import make_tiny_bundle
from training.cli.main import main as training_main
from training.report import write_report


def _store_evaluation(bundle, figures: dict, metrics: dict[str, list[dict]]) -> None:
    folder = bundle / "evaluation"
    (folder / "metrics").mkdir(parents=True, exist_ok=True)
    for name, value in figures.items():
        (folder / f"{name}.json").write_text(json.dumps(value))
    for stage, records in metrics.items():
        (folder / "metrics" / f"{stage}.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")


def test_the_report_renders_stored_figures_and_curves(tmp_path):
    bundle = make_tiny_bundle(tmp_path)
    t2m = {
        "settings": {
            "repeats": 5,
            "prompts": 256,
            "batch": 32,
            "guidance": 4.0,
            "iterations": 10,
            "attention": "causal",
        },
        "generated": {"top1": [0.4321, 0.0123], "top3": [0.8766, 0.01], "fid": [0.0456, 0.002]},
        "ground_truth": {"top1": [0.5, 0.01], "top3": [0.9, 0.01]},
        "shuffled_prompts": {"top3": [0.0612, 0.004]},
        "caption_checks": {
            "samples": 4,
            "single": {"n": 52, "generated": 0.5, "ground_truth": 1.0, "ranked": 0.75, "any_sample": 0.9},
            "composition": {"n": 0, "generated": None, "ground_truth": None},
        },
    }
    retrieval = {
        "pairs": 290,
        "full": {
            "t2m": {"R@1": 0.476, "R@2": 0.6, "R@3": 0.7, "R@5": 0.8, "R@10": 0.938, "MedR": 2.0},
            "m2t": {"R@1": 0.462, "R@2": 0.6, "R@3": 0.7, "R@5": 0.8, "R@10": 0.921, "MedR": 2.0},
        },
    }
    vq = {"mpjpe_mm": 26.95, "recon_l1": 0.1534, "codebook_usage": 0.924, "perplexity": 343.1}
    pipeline = {"steps": {"vq": {"seconds": 420.0}, "lamp": {"seconds": 3300.0}}}
    ablation = {
        "settings": {"steps": 1000, "preset": "small", "repeats": 3, "max_prompts": 256},
        "rows": [
            {
                "key": "bert",
                "name": "baseline (frozen BERT, mean-pooled)",
                "figures": {
                    "generated": {"top1": [0.3141, 0.02], "fid": [0.5, 0.01]},
                    "caption_checks": {
                        "single": {"n": 52, "generated": 0.25, "ground_truth": 1.0},
                        "composition": {"n": 0},
                    },
                },
            }
        ],
    }
    lamp_ablation = {
        "settings": {
            "lamp_steps": 200,
            "t2m_steps": 1000,
            "preset": "small",
            "repeats": 3,
            "max_prompts": 256,
            "note": "Measured on the previous Stage 1.",
        },
        "rows": [
            {
                "key": "contrastive",
                "name": "contrastive only",
                "figures": {"generated": {"top1": [0.2718, 0.03], "fid": [0.9, 0.1]}},
            }
        ],
    }
    benchmarks = {
        "machine": {"cpu": "Test CPU", "cores": 2},
        "measured": "2026-12-13",
        "benchmarks": {
            "t2m": {
                "command": "python benchmarks/bench_t2m.py",
                "returncode": 0,
                "output": "small: batch 1 120.0 ms | batch 32 / batch 1 = 7.0x",
            },
            "rig": {
                "command": "python benchmarks/bench_rig.py",
                "returncode": 0,
                "measured": "2026-12-01",
                "output": "apply: 53x",
            },
            "caption": {
                "command": "python benchmarks/bench_caption.py",
                "returncode": 0,
                "measured": "2026-12-02",
                "machine": {"cpu": "Other CPU", "cores": 2},
                "output": "greedy: 0.3 s",
            },
        },
    }
    guidance = {
        "guidance": 1.0,
        "criterion": "lowest FID (LaMP evaluator)",
        "split": "val",
        "repeats": 3,
        "prompts": 96,
        "rows": [
            {"guidance": 1.0, "fid": [0.0612, 0.003], "top3": [0.99, 0.0], "mm_dist": None},
            {"guidance": 4.0, "fid": [0.0701, 0.003], "top3": [0.98, 0.01], "mm_dist": None},
        ],
    }
    _store_evaluation(
        bundle,
        {
            "t2m": t2m,
            "t2m_guidance": guidance,
            "retrieval": retrieval,
            "vq": vq,
            "pipeline": pipeline,
            "ablation_t2m": ablation,
            "ablation_lamp": lamp_ablation,
            "benchmarks": benchmarks,
        },
        {
            "vq": [{"step": 25, "loss": 0.5, "steps_per_s": 2.0}, {"step": 50, "loss": 0.3, "steps_per_s": 1.0}],
            "lamp": [{"step": 1, "lr": 1.0}],
        },
    )

    out = tmp_path / "docs"
    text = write_report(bundle, out).read_text()
    assert "| LaMP-T2M (ours) | 0.432 ± 0.012 |" in text
    assert "0.877 ± 0.010" in text and "0.046 ± 0.002" in text
    assert "| full set | text to motion | 47.6 |" in text and "93.8" in text
    assert "26.9" in text or "27.0" in text
    assert (
        "held-out single prompts (n = 52): generated 50%, LaMP's pick of 4 samples 75% (one of the 4 passes "
        "on 90%), real clips 100%"
    ) in text
    assert "composition prompts" not in text  # n = 0 is not reported as a rate
    assert "| vq | 7.0 | 0.6 |" in text  # 25 steps at 2/s + 25 at 1/s = 37.5 s
    assert "| all | 62.0 | 0.6 |" in text
    assert (out / "plots" / "vq_loss.png").read_bytes()[:4] == b"\x89PNG"
    assert not (out / "plots" / "lamp_loss.png").exists()  # no loss logged, no plot
    assert "## Benchmarks" in text and "on Test CPU (2 cores)" in text and "batch 32 / batch 1 = 7.0x" in text
    # a benchmark rerun alone (run_all --only) carries its own date; the others the file's
    assert "`python benchmarks/bench_rig.py`, measured 2026-12-01:" in text
    assert "`python benchmarks/bench_t2m.py`:" in text
    # and one measured on another machine says which
    assert "`python benchmarks/bench_caption.py`, measured 2026-12-02 on Other CPU (2 cores):" in text
    assert "## Table 5" in text and "trains LaMP for 200 steps" in text
    assert "| contrastive only | 0.272 ± 0.030 | – | 0.900 ± 0.100 |" in text
    assert text.count("*Measured on the previous Stage 1.*") == 1  # Table 5's note; Table 6 has none
    assert "## Table 6" in text and "trains LaMP-T2M for 1000 steps" in text
    assert "| baseline (frozen BERT, mean-pooled) | 0.314 ± 0.020 | – | 0.500 ± 0.010 |" in text
    assert "| 25% (n 52) | – |" in text
    assert "| baseline: frozen BERT condition (1000 steps, Table 6) | 0.314 ± 0.020 |" in text
    assert "## Table 4" not in text and "Not in this bundle's evaluations: Table 4" in text
    assert "chosen on the val split" in text and "3 draws of 96 val prompts" in text
    assert "| 1 (chosen) | 0.061 ± 0.003 | 0.990 ± 0.000 | – |" in text and "| 4 | 0.070 ± 0.003 |" in text


def test_table_1_flags_a_baseline_kept_from_earlier_models(tmp_path):
    bundle = make_tiny_bundle(tmp_path)
    t2m = {
        "settings": {"repeats": 5, "prompts": 256, "batch": 32, "attention": "causal"},
        "generated": {"top1": [0.432, 0.012]},
        "ground_truth": {"top1": [0.5, 0.01]},
    }
    ablation = {
        "settings": {"steps": 1000, "note": "Measured on the previous Stage 1."},
        "rows": [
            {
                "key": "bert",
                "name": "baseline (frozen BERT, mean-pooled)",
                "figures": {"generated": {"top1": [0.3141, 0.02]}},
            }
        ],
    }
    _store_evaluation(bundle, {"t2m": t2m, "ablation_t2m": ablation}, {})
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert "| baseline: frozen BERT condition (1000 steps, Table 6; earlier models, see its note) | 0.314" in text


def test_a_bundle_without_evaluations_is_refused_clearly(tmp_path, capsys):
    bundle = make_tiny_bundle(tmp_path)
    assert training_main(["report", "--bundle", str(bundle), "--out", str(tmp_path / "docs")]) == 2
    assert "no evaluation/ folder" in capsys.readouterr().err
    with pytest.raises(ValueError):
        write_report(tmp_path / "nowhere", tmp_path / "docs")


def test_table_4_shows_plain_and_reranked_beams_and_the_real_clips_captions(tmp_path):
    bundle = make_tiny_bundle(tmp_path)
    row = {"bleu1": 68.0, "bleu4": 31.4, "rougeL": 53.5, "cider": 102.0, "bertscore": 77.2, "top1": 0.7, "top3": 0.97}
    m2t = {
        "settings": {"beams": 5, "beam_clips": 200, "clips": 290, "ground_truth_clips": 290},
        "greedy": row,
        "beam": row,
        "beam_rerank": {**row, "bleu4": 33.3},
        "ground_truth": row,
        "family_side": {
            "beam": {"rate": 0.5, "passed": 100, "n": 200},
            "beam_rerank": {
                "rate": 0.6,
                "passed": 120,
                "n": 200,
                "by_actions": {"1": {"rate": 1.0, "passed": 70, "n": 70}, "2": {"rate": 0.5, "passed": 50, "n": 100}},
            },
        },
        "real": [
            {
                "id": "CMU_07_01",
                "beam": "a person walks forward.",
                "greedy": "a person walks.",
                "references": ["a man walks forward slowly."],
            }
        ],
    }
    _store_evaluation(bundle, {"m2t": m2t}, {})
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert "| LaMP-M2T, beam 5, LaMP-reranked (shipped; n = 200) | 68.0 | 33.3 |" in text
    assert "| CMU_07_01 | a person walks forward. | a man walks forward slowly. |" in text
    assert "beam 50% (100/200), beam + LaMP rerank (shipped) 60% (120/200)" in text
    assert "by the number of actions in the clip: 1 action 100% (70/70), 2 actions 50% (50/100)." in text
    # with sampled captions among the candidates, the shipped row and its check say so
    m2t["settings"]["rerank_samples"] = 5
    _store_evaluation(bundle, {"m2t": m2t}, {})
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert "| LaMP-M2T, beam 5 + 5 samples, LaMP-reranked (shipped; n = 200) | 68.0 | 33.3 |" in text
    assert "beam + 5 samples + LaMP rerank (shipped) 60% (120/200)" in text


def test_a_diversity_not_following_the_reference_protocol_is_marked(tmp_path):
    bundle = make_tiny_bundle(tmp_path)
    settings = {
        "repeats": 2,
        "prompts": 64,
        "batch": 32,
        "diversity_pairs": 64,
        "diversity_comparable": False,
        "multimodality": {"computed": "once per evaluation", "texts": 64, "generations": 30, "pairs": 10},
    }
    t2m = {
        "settings": settings,
        "generated": {"diversity": [9.1234, 0.05], "multimodality": [1.5, 0.1]},
        "ground_truth": {"diversity": [9.5, 0.05]},
    }
    # an ablation stored before the record existed: judged by its prompt count (256: comparable)
    ablation = {
        "settings": {"steps": 1000},
        "rows": [
            {
                "key": "lamp",
                "name": "LaMP condition",
                "figures": {"generated": {"diversity": [8.0, 0.1]}, "settings": {"prompts": 256}},
            }
        ],
    }
    lamp_ablation = {
        "settings": {},
        "rows": [
            {
                "key": "all",
                "name": "all objectives",
                "figures": {"generated": {"diversity": [7.0, 0.1]}, "settings": {"prompts": 96}},
            }
        ],
    }
    _store_evaluation(bundle, {"t2m": t2m, "ablation_t2m": ablation, "ablation_lamp": lamp_ablation}, {})
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert "| 9.123 ± 0.050 † |" in text and "| 9.500 ± 0.050 † |" in text
    assert "- † Diversity from 64 pairs of 64 motions: not comparable with the paper's" in text
    assert "MModality is computed once per evaluation, not per repeat: 64 prompts x 30 generations" in text
    assert "| LaMP condition | – | – | – | – | 8.000 ± 0.100 |" in text  # comparable: no mark
    assert "| all objectives | – | – | – | – | 7.000 ± 0.100 † |" in text
    assert "- † Diversity from 96 motions: not comparable" in text


def _plausibility(sliding: float) -> dict:
    return {
        "foot_sliding": [sliding, 0.004],
        "foot_skating": [0.012, 0.003],
        "penetration_cm": [0.5, 0.1],
        "floating_cm": [1.25, 0.2],
        "jitter": [31.4, 2.0],
        "bone_cv": [0.00012, 0.00001],
    }


def test_table_1_shows_plausibility_for_real_and_generated_motion_and_the_foot_lock_effect(tmp_path):
    bundle = make_tiny_bundle(tmp_path)
    settings = {
        "repeats": 3,
        "prompts": 256,
        "batch": 32,
        "guidance": 4.0,
        "iterations": 10,
        "attention": "causal",
        "motion": {"foot_lock": True, "compare_foot_lock": True, "skeleton": "t2m"},
        "plausibility": {"repeat": 1, "clips": 256, "real_cmu": 10},
    }
    t2m = {
        "settings": settings,
        "ground_truth": {"top1": [0.5, 0.01], "top3": [0.9, 0.01], **_plausibility(0.045)},
        "real_cmu": _plausibility(0.041),
        "generated": {"top1": [0.4321, 0.0123], "top3": [0.8766, 0.01], "fid": [0.0456, 0.002], **_plausibility(0.05)},
        "generated_no_lock": {
            "top1": [0.44, 0.01],
            "top3": [0.88, 0.01],
            "fid": [0.0444, 0.002],
            **_plausibility(0.202),
        },
        "foot_lock_effect": {
            "fid": [0.0012, 0.0008],
            "top1": [-0.0079, 0.004],
            "top3": [-0.0034, 0.005],
            "fid_relative": 0.027,
            "passes": True,
            "criterion": "the issue's",
        },
    }
    _store_evaluation(bundle, {"t2m": t2m}, {})
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert "| LaMP-T2M (ours) | 0.432 ± 0.012 |" in text
    assert "| LaMP-T2M, fitted, no foot lock | 0.440 ± 0.010 |" in text
    assert (
        "| | foot sliding (m/s) | foot skating | penetration (cm) | floating (cm) | jitter (m/s³) | bone CV |" in text
    )
    assert (
        "| ground truth (test crops) | 0.045 ± 0.004 | 0.012 ± 0.003 | 0.50 ± 0.10 | 1.25 ± 0.20 | 31.4 ± 2.0 | "
        "0.0001 ± 0.0000 |" in text
    )
    assert "| real CMU clips | 0.041 ± 0.004 |" in text
    assert (
        "| LaMP-T2M (ours) | 0.050 ± 0.004 |" in text and "| LaMP-T2M, fitted, no foot lock | 0.202 ± 0.004 |" in text
    )
    assert "(n = 256, the real CMU clips whole (n = 10);" in text
    assert (
        "Foot lock on - off on the same generations, paired over the repeats: FID +0.0012 ± 0.0008, "
        "top-1 -0.0079 ± 0.0040, top-3 -0.0034 ± 0.0050 (FID +2.7%); within the criterion"
    ) in text
    assert "planted feet locked, and its features computed again" in text

    # evaluated with --no-foot-lock: the generated row says so; no comparison, no CMU row
    t2m = {
        "settings": {**settings, "motion": {"foot_lock": False}, "plausibility": {"clips": 256}},
        "ground_truth": t2m["ground_truth"],
        "generated": t2m["generated_no_lock"],
    }
    _store_evaluation(bundle, {"t2m": t2m}, {})
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert "| LaMP-T2M (ours), no foot lock | 0.440 ± 0.010 |" in text
    assert "| LaMP-T2M (ours), no foot lock | 0.202 ± 0.004 |" in text
    assert "real CMU" not in text and "Foot lock on - off" not in text and "(no foot lock)" in text


def test_an_evaluation_stored_before_plausibility_renders_as_before():
    from training.report import _t2m_table

    t2m = {
        "settings": {
            "repeats": 5,
            "prompts": 256,
            "batch": 32,
            "guidance": 4.0,
            "iterations": 10,
            "attention": "causal",
        },
        "generated": {"top1": [0.4321, 0.0123], "fid": [0.0456, 0.002]},
        "ground_truth": {"top1": [0.5, 0.01]},
        "shuffled_prompts": {"top3": [0.06, 0.01]},
        "train_subset": {"fid": [0.01, 0.001]},
        "caption_checks": {"samples": 1, "single": {"n": 5, "generated": 0.4, "ground_truth": 1.0}},
    }
    # the rendering of the report before Table 1 had plausibility columns and the foot lock, line for line
    assert _t2m_table(t2m) == [
        "Test split, LaMP as evaluator, 5 repeats x 256 prompts in batches of 32 (mean ± 95% interval over the "
        "repeats), guidance 4.0, 10 iterations, attention causal.",
        "",
        "| | top-1 | top-2 | top-3 | FID | MM-Dist | Diversity | MModality | LaMP-BertScore |",
        "|---|---|---|---|---|---|---|---|---|",
        "| ground truth | 0.500 ± 0.010 | – | – | – | – | – | – | – |",
        "| LaMP-T2M (ours) | 0.432 ± 0.012 | – | – | 0.046 ± 0.002 | – | – | – | – |",
        "| paper: ground truth (HumanML3D, its evaluator) | 0.511 | 0.703 | 0.797 | – | 2.974 | 9.503 | – | – |",
        "| paper: LaMP (HumanML3D, its evaluator) | 0.557 | 0.751 | 0.843 | 0.032 | 2.759 | 9.571 | – | – |",
        "",
        "- Generated motion scored against shuffled prompts: top-3 0.060 ± 0.010 (chance 0.094).",
        "- FID of a same-size random train subset against test: 0.010 ± 0.001.",
        "- Caption checkers on held-out single prompts (n = 5): generated 40%, real clips 100%.",
    ]
