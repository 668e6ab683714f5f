"""Stage 3 end to end on a tiny embedded corpus with a tiny VQ-VAE and LaMP built in-test: the loss
falls, a trained model predicts masked held-out tokens better than the best constant guess, the run
records what it builds on, the length estimator is trained and used, and motion comes out with the
skeleton's feature size (t2m 263, kit 251)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tests.lamp_helpers import make_tiny_bert

T2M_STEPS = 150
TINY_T2M = {
    "model.width": 32,
    "model.layers": 2,
    "model.heads": 4,
    "model.dropout": 0.0,
    "model.iterations": 4,
    "train.batch_size": 16,
    "train.lr": 2e-3,
    "train.warmup_steps": 10,
    "train.checkpoint_every": 50,
    "train.log_every": 10,
    "length.steps": 200,
    "length.hidden": 32,
    "compositions": 0,
    "retimed": 0,  # off here: compositions and retimed copies have tests of their own
}


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _build(root: Path, skeleton: str, t2m_steps: int, motions: int) -> dict:
    from training.corpus.writer import CorpusConfig, write_corpus
    from training.stages.lamp import LampRunRequest, train_lamp
    from training.stages.t2m import T2MRunRequest, train_t2m
    from training.stages.vq import VQRunRequest, train_vq

    data = root / "corpus"
    write_corpus(data, CorpusConfig(motions=motions, seed=0, workers=1, skeleton=skeleton))
    train_vq(
        VQRunRequest(
            data_dir=data,
            out_dir=root / "vq",
            max_steps=20,
            progress=False,
            overrides={
                "width": 32,
                "code_dim": 16,
                "num_codes": 32,
                "depth": 1,
                "train.batch_size": 8,
                "train.lr": 3e-3,
            },
        )
    )
    bert = make_tiny_bert(root / "bert")
    train_lamp(
        LampRunRequest(
            data_dir=data,
            vq_dir=root / "vq",
            out_dir=root / "lamp",
            max_steps=10,
            progress=False,
            overrides={
                "model.bert_path": str(bert),
                "model.num_layers": 0,
                "model.embed_dim": 32,
                "validate_every": 10,
                "train.batch_size": 16,
                "train.warmup_steps": 2,
                "train.lr": 1e-3,
                "train.checkpoint_every": 10,
            },
        )
    )
    result = train_t2m(
        T2MRunRequest(
            data_dir=data,
            vq_dir=root / "vq",
            lamp_dir=root / "lamp",
            out_dir=root / "t2m",
            max_steps=t2m_steps,
            progress=False,
            overrides=TINY_T2M,
        )
    )
    return {"root": root, "data": data, "vq": root / "vq", "lamp": root / "lamp", "run": root / "t2m", "result": result}


@pytest.fixture(scope="module")
def stage(tmp_path_factory, one_thread):
    return _build(tmp_path_factory.mktemp("t2m_stage"), "t2m", T2M_STEPS, motions=24)


def test_loss_falls_and_run_records_its_sources(stage):
    records = [json.loads(line) for line in (stage["run"] / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if "loss" in r]
    assert stage["result"].step == T2M_STEPS
    assert losses[-1] < 0.8 * losses[0], losses
    config = json.loads((stage["run"] / "config.json").read_text())
    assert config["stage"] == "t2m"
    assert Path(config["builds_on"]["vq"]) == stage["vq"].resolve()
    assert Path(config["builds_on"]["lamp"]) == stage["lamp"].resolve()
    assert len(config["builds_on"]["lamp_weights_sha256"]) == 64
    assert config["model"]["guidance"] == 4.0 and config["model"]["num_codes"] == 32


def _masked_accuracy(trained, reader, split: str) -> tuple[float, float]:
    """(model accuracy on masked tokens, accuracy of always guessing the most frequent train code)."""
    from backend.models.t2m import corrupt_codes
    from training.data import EvalTextMotionDataset, collate_text_motion

    def codes_of(split_name):
        dataset = EvalTextMotionDataset(reader, split_name, seed=0, normalizer=trained.lamp.normalizer)
        batch = collate_text_motion([dataset[i] for i in range(len(dataset))])
        return trained.lamp.encoder(batch["motion"], batch["lengths"]), batch["texts"]

    train_tokens, _ = codes_of("train")
    counts = torch.bincount(train_tokens.codes[train_tokens.codes >= 0], minlength=32)
    majority = int(counts.argmax())
    tokens, texts = codes_of(split)
    generator = torch.Generator().manual_seed(0)
    hits = total = base = 0
    model = trained.model
    with torch.no_grad():
        for _ in range(5):
            corruption = corrupt_codes(tokens.codes, tokens.lengths, model.config, generator)
            logits = model(corruption.inputs, tokens.lengths, trained.conditions(texts), attention="causal").logits
            targets = tokens.codes[corruption.masked]
            hits += int((logits[corruption.masked].argmax(-1) == targets).sum())
            base += int((targets == majority).sum())
            total += int(targets.numel())
    return hits / total, base / total


def test_trained_model_beats_the_best_constant_guess_on_held_out_clips(stage):
    from training.data import HumanML3DReader
    from training.stages.t2m import load_t2m_run

    trained = load_t2m_run(stage["run"])
    accuracy, baseline = _masked_accuracy(trained, HumanML3DReader(stage["data"]), "test")
    assert accuracy > baseline + 0.02, (accuracy, baseline)


def test_generation_from_the_run_and_the_length_estimator(stage):
    from training.stages.t2m import generate_motion, load_t2m_run

    trained = load_t2m_run(stage["run"])
    record = json.loads((stage["run"] / "length_estimator.json").read_text())
    assert trained.length_estimator is not None and record["train_captions"] > 0 and "mae_tokens" in record
    texts = ["a person walks forward", "a man jumps"]
    out = generate_motion(trained, texts, frames=[64, 40], seeds=[3, 4])
    assert out.motion.shape == (2, 64, 263) and out.frames.tolist() == [64, 40]
    assert bool(torch.isfinite(out.motion).all()) and float(out.motion[1, 40:].abs().max()) == 0.0
    again = generate_motion(trained, texts[1:], frames=[40], seeds=[4])
    assert torch.equal(again.codes[0], out.codes[1, :10])
    estimated = generate_motion(trained, texts, seeds=[0, 1])
    minimum = trained.length_estimator.config.min_tokens * 4
    assert all(minimum <= f <= 196 and f % 4 == 0 for f in estimated.frames.tolist())
    with pytest.raises(ValueError, match="multiples of 4"):
        generate_motion(trained, texts, frames=[62, 40])


def test_cli_refuses_to_overwrite_and_registers_the_command(stage, capsys):
    from training.cli.main import main

    code = main(
        [
            "t2m",
            "--data",
            str(stage["data"]),
            "--vq",
            str(stage["vq"]),
            "--lamp",
            str(stage["lamp"]),
            "--out",
            str(stage["run"]),
            "--max-steps",
            "1",
            "--no-progress",
        ]
    )
    assert code == 2 and "--resume" in capsys.readouterr().err
    code = main(
        [
            "t2m",
            "--data",
            str(stage["data"]),
            "--vq",
            str(stage["vq"]),
            "--lamp",
            str(stage["root"] / "nope"),
            "--out",
            str(stage["root"] / "other"),
            "--max-steps",
            "1",
            "--no-progress",
        ]
    )
    assert code == 2


def test_a_tiny_kit_run_generates_251_dim_motion(tmp_path):
    from training.stages.t2m import generate_motion, load_t2m_run

    built = _build(tmp_path, "kit", t2m_steps=3, motions=12)
    trained = load_t2m_run(built["run"])
    assert trained.model.config.guidance == 2.0
    out = generate_motion(trained, ["a person walks"], frames=[48], seeds=[0])
    assert out.motion.shape == (1, 48, 251)


def test_eval_t2m_writes_the_design_keys_as_mean_and_interval(stage, tmp_path, capsys):
    from training.cli.main import main

    out = tmp_path / "t2m.json"
    code = main(
        [
            "eval",
            "t2m",
            "--run",
            str(stage["run"]),
            "--data",
            str(stage["data"]),
            "--split",
            "train",
            "--repeats",
            "2",
            "--max-prompts",
            "32",
            "--mm-texts",
            "4",
            "--mm-generations",
            "3",
            "--mm-pairs",
            "2",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "| Real motion |" in printed and "| LaMP-T2M (ours) |" in printed
    figures = json.loads(out.read_text())
    plausibility = {"foot_sliding", "foot_skating", "penetration_cm", "floating_cm", "jitter", "bone_cv"}
    for key in ("generated", "ground_truth"):
        assert set(figures[key]) == {
            "top1",
            "top2",
            "top3",
            "fid",
            "mm_dist",
            "diversity",
            "multimodality",
            *plausibility,
        }
        for name in ("top1", "top2", "top3"):
            mean, half = figures[key][name]
            assert 0.0 <= mean <= 1.0 and half >= 0.0
        for name in plausibility:  # [mean, 95% half-width] over the first repeat's clips
            mean, half = figures[key][name]
            assert mean >= 0.0 and half >= 0.0
    # what users get: fitted onto the skeleton, so the bones hardly vary (the tiny model's raw output does)
    assert figures["generated"]["bone_cv"][0] < 1e-3
    assert figures["settings"]["motion"]["foot_lock"] is True and figures["settings"]["plausibility"]["repeat"] == 1
    assert figures["settings"]["plausibility"]["clips"] == 32
    assert "generated_no_lock" not in figures and "foot_lock_effect" not in figures
    if (Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cmu_kit14" / "test.txt").is_file():
        assert set(figures["real_cmu"]) == plausibility and figures["settings"]["plausibility"]["real_cmu"] == 10
    assert "| Plausibility |" in printed and "| Real motion |" in printed
    assert figures["generated"]["top1"][0] <= figures["generated"]["top3"][0]
    assert figures["ground_truth"]["multimodality"] is None and figures["generated"]["multimodality"][0] >= 0
    assert figures["settings"]["repeats"] == 2 and figures["settings"]["prompts"] == 32
    # MultiModality once for the evaluation, not per repeat; Diversity of 32 motions is not the reference's
    assert figures["settings"]["multimodality"] == {
        "computed": "once per evaluation",
        "texts": 4,
        "generations": 3,
        "pairs": 2,
        "interval": "over the texts",
    }
    assert figures["settings"]["diversity_pairs"] == 32 and figures["settings"]["diversity_comparable"] is False
    assert "† Diversity from 32 pairs of 32 motions" in printed


def test_eval_t2m_without_the_foot_lock_and_with_and_without_it(stage, tmp_path, capsys):
    from training.cli.main import main

    common = [
        "eval",
        "t2m",
        "--run",
        str(stage["run"]),
        "--data",
        str(stage["data"]),
        "--split",
        "train",
        "--repeats",
        "2",
        "--max-prompts",
        "32",
        "--mm-texts",
        "0",
        "--real",
        "none",
    ]
    assert main([*common, "--no-foot-lock", "--json", str(tmp_path / "fitted.json")]) == 0
    fitted = json.loads((tmp_path / "fitted.json").read_text())
    assert fitted["settings"]["motion"]["foot_lock"] is False and "real_cmu" not in fitted
    assert "no foot lock (--no-foot-lock)" in capsys.readouterr().out

    assert main([*common, "--compare-foot-lock", "--json", str(tmp_path / "both.json")]) == 0
    printed = capsys.readouterr().out
    both = json.loads((tmp_path / "both.json").read_text())
    assert both["settings"]["motion"] == {**both["settings"]["motion"], "foot_lock": True, "compare_foot_lock": True}
    for key in ("generated", "generated_no_lock"):
        assert {"fid", "top1", "top3", "foot_sliding", "bone_cv"} <= set(both[key])
    # the same generations (prompts, seeds) fitted only: the row of the --no-foot-lock evaluation
    for name in ("fid", "top1", "top3", "foot_sliding", "jitter"):
        assert both["generated_no_lock"][name] == pytest.approx(fitted["generated"][name], rel=1e-4, abs=1e-6)
    assert both["ground_truth"] == fitted["ground_truth"]
    effect = both["foot_lock_effect"]
    fids = [both["generated"]["fid"][0], both["generated_no_lock"]["fid"][0]]
    assert effect["fid"][0] == pytest.approx(fids[0] - fids[1], abs=1e-9) and effect["fid"][1] >= 0
    assert effect["fid_relative"] == pytest.approx(effect["fid"][0] / fids[1])
    assert {"top1", "top3", "passes", "criterion", "fid_not_worse", "top3_not_worse"} <= set(effect)
    assert "| LaMP-T2M, fitted, no foot lock |" in printed and "foot lock - no lock, paired over the repeats" in printed
    # a contradiction is refused before anything runs
    with pytest.raises(SystemExit):
        main([*common, "--no-foot-lock", "--compare-foot-lock"])


def test_finishing_keeps_the_lengths_and_gives_rigid_bones(stage):
    import numpy as np

    from backend.motion.features import bone_lengths, joints_from_features
    from backend.motion.skeleton import T2M
    from training.eval.t2m_metrics import finish_generated
    from training.stages.t2m import generate_motion, load_t2m_run

    trained = load_t2m_run(stage["run"])
    out = generate_motion(trained, ["a person walks forward", "a man jumps"], frames=[64, 40], seeds=[3, 4])
    normalizer = trained.lamp.normalizer
    for foot_lock in (True, False):
        finished = finish_generated(out, normalizer, "t2m", foot_lock=foot_lock)
        assert finished.motion.shape == out.motion.shape and finished.frames.tolist() == [64, 40]
        assert float(finished.motion[1, 40:].abs().max()) == 0.0  # nothing after the length, as decoded
        for row, frames in enumerate((64, 40)):
            joints = finished.joints[row]
            assert joints.shape == (frames, 22, 3) and finished.contacts[row].shape == (frames, 4)
            lengths = bone_lengths(joints)[:, 1:]
            assert np.ptp(lengths, axis=0).max() < 1e-3  # constant within 1 mm
            assert np.abs(lengths - np.asarray(T2M.bone_lengths)[1:]).max() < 1e-3
            # the features the evaluator embeds describe those joints: their bones too
            features = normalizer.denormalize(finished.motion[row, :frames].numpy().astype(np.float64))
            assert np.ptp(bone_lengths(joints_from_features(features))[:, 1:], axis=0).max() < 1e-3
        assert not torch.allclose(finished.motion, out.motion, atol=1e-3)  # the raw decoded bones vary
    raw = joints_from_features(normalizer.denormalize(out.motion[0, :64].numpy().astype(np.float64)))
    assert np.ptp(bone_lengths(raw)[:, 1:], axis=0).max() > 1e-3


def test_inpainting_keeps_the_input_codes_of_the_given_frames(stage):
    from training.data import EvalTextMotionDataset, HumanML3DReader
    from training.stages.t2m import inpaint_motion, load_t2m_run

    trained = load_t2m_run(stage["run"])
    dataset = EvalTextMotionDataset(HumanML3DReader(stage["data"]), "train", seed=0, normalizer=trained.lamp.normalizer)
    clip = dataset[0]["motion"][:48][None].repeat(3, 1, 1)
    source_codes, _ = trained.vqvae.encode(clip)
    ranges = [[(0, 16)], [(32, 48)], [(0, 8), (40, 48)]]
    out = inpaint_motion(trained, ["a person walks"] * 3, clip, ranges, seeds=[0, 1, 2])
    assert out.motion.shape == (3, 48, 263)
    assert torch.equal(out.codes[0, :4], source_codes[0, :4])
    assert torch.equal(out.codes[1, 8:], source_codes[1, 8:])
    assert torch.equal(out.codes[2, [0, 1, 10, 11]], source_codes[2, [0, 1, 10, 11]])


def test_caption_check_rates_judge_generated_and_real_motion(stage):
    from training.data import HumanML3DReader
    from training.eval.t2m_metrics import caption_check_rates
    from training.stages.t2m import load_t2m_run

    reader = HumanML3DReader(stage["data"])
    ids = reader.split_ids("train")[:6]
    rates = caption_check_rates(load_t2m_run(stage["run"]), reader, ids, iterations=2)
    judged = rates["single"]["n"] + rates["composition"]["n"] + rates["not_applicable"]
    assert judged == len(ids) and rates["missing"] == []
    for kind in ("single", "composition"):
        if rates[kind]["n"]:
            assert rates[kind]["ground_truth"] == 1.0  # the corpus's captions are true of its clips
            assert 0.0 <= rates[kind]["generated"] <= 1.0
    assert "ranked" not in rates["single"] and rates["samples"] == 1


def test_caption_check_rates_judge_lamps_pick_of_several_samples(stage):
    from training.data import HumanML3DReader
    from training.eval.t2m_metrics import caption_check_rates
    from training.stages.t2m import load_t2m_run

    reader = HumanML3DReader(stage["data"])
    ids = reader.split_ids("train")[:6]
    rates = caption_check_rates(load_t2m_run(stage["run"]), reader, ids, samples=3, iterations=2)
    assert rates["samples"] == 3
    for kind in ("single", "composition"):
        c = rates[kind]
        if c["n"]:
            # the pick is one of the samples, so one of them passes whenever the pick or the first does
            assert max(c["ranked"], c["generated"]) <= c["any_sample"] <= 1.0
            assert c["ground_truth"] == 1.0
    with pytest.raises(ValueError, match="samples"):
        caption_check_rates(load_t2m_run(stage["run"]), reader, ids, samples=0)


def test_resume_continues_bit_exactly(stage, tmp_path):
    from safetensors.torch import load_file

    from training.stages.t2m import T2MRunRequest, train_t2m

    def request(out, steps, resume=False):
        return T2MRunRequest(
            data_dir=stage["data"],
            vq_dir=stage["vq"],
            lamp_dir=stage["lamp"],
            out_dir=out,
            max_steps=steps,
            resume=resume,
            progress=False,
            # with dropout: its masks come from the generator the checkpoints keep
            overrides={**TINY_T2M, "model.dropout": 0.1, "train.checkpoint_every": 3, "length.steps": 5},
        )

    train_t2m(request(tmp_path / "straight", 6))
    train_t2m(request(tmp_path / "resumed", 3))
    train_t2m(request(tmp_path / "resumed", 6, resume=True))
    straight = load_file(str(tmp_path / "straight" / "model.safetensors"))
    resumed = load_file(str(tmp_path / "resumed" / "model.safetensors"))
    assert all(torch.equal(straight[name], resumed[name]) for name in straight)


def test_condition_sources_give_one_pooled_vector_or_the_queries(stage):
    from backend.generation import TextConditionEncoder
    from backend.models.lamp import load_bert, masked_mean
    from backend.models.t2m import T2MConfig
    from training.stages.t2m import load_t2m_run

    trained = load_t2m_run(stage["run"])
    lamp = trained.lamp.model
    texts = ["a person walks forward.", "someone jumps twice in place."]
    queries = TextConditionEncoder(lamp, T2MConfig(condition_source="lamp_queries"))(texts)
    text = TextConditionEncoder(lamp, T2MConfig(condition_source="lamp_text"))(texts)
    bert = TextConditionEncoder(lamp, T2MConfig(condition_source="bert"))(texts)
    hidden = lamp.bert_config.hidden_size
    assert queries.shape == (2, lamp.config.num_queries, hidden)
    assert text.shape == bert.shape == (2, 1, hidden)
    # the baseline is the pretrained BERT itself, mean-pooled over the real tokens
    model, tokenizer = load_bert(lamp.config.bert_path)
    batch = tokenizer(texts, padding=True, return_tensors="pt")
    with torch.no_grad():
        expected = masked_mean(model(**batch).last_hidden_state, batch["attention_mask"].bool())
    assert torch.allclose(bert[:, 0], expected, atol=1e-5)
    assert not torch.allclose(text, bert, atol=1e-3)  # LaMP's text transformer has trained away from BERT
    with pytest.raises(ValueError, match="condition_source"):
        T2MConfig(condition_source="clip")
    with pytest.raises(ValueError, match="queries"):
        T2MConfig(condition_mode="queries", condition_source="bert")


def test_ablation_trains_each_row_once_and_reports_it(stage, tmp_path, capsys):
    from training.cli.main import main

    shared = {k: v for k, v in TINY_T2M.items() if not k.startswith("length.")}
    from dataclasses import replace

    from training.ablation import T2MAblationRequest, run_t2m_ablation

    request = T2MAblationRequest(
        data_dir=stage["data"],
        vq_dir=stage["vq"],
        lamp_dir=stage["lamp"],
        work_dir=tmp_path / "work",
        steps=20,
        repeats=1,
        max_prompts=None,
        rows=("bert", "causal"),
        overrides={**shared, "length.steps": 5},
    )
    result = run_t2m_ablation(request)
    assert [row["key"] for row in result["rows"]] == ["bert", "causal"]
    for row in result["rows"]:
        assert row["steps"] == 20
        assert row["figures"]["generated"]["fid"][0] >= 0
        config = json.loads((tmp_path / "work" / row["key"] / "config.json").read_text())
        assert config["model"]["condition_source"] == row["overrides"]["model.condition_source"]
        assert config["model"]["training_attention"] == row["overrides"]["model.training_attention"]
    weights = tmp_path / "work" / "bert" / "model.safetensors"
    figures = tmp_path / "work" / "bert" / "ablation_figures.json"
    before = weights.stat().st_mtime_ns, figures.stat().st_mtime_ns
    again = run_t2m_ablation(request)  # continuing: finished rows are neither retrained nor re-evaluated
    assert (weights.stat().st_mtime_ns, figures.stat().st_mtime_ns) == before
    assert again["rows"] == result["rows"]
    run_t2m_ablation(replace(request, repeats=2, rows=("bert",)))  # other evaluation settings: evaluated anew
    assert figures.stat().st_mtime_ns != before[1] and weights.stat().st_mtime_ns == before[0]
    argv = [
        "ablation",
        "t2m",
        "--data",
        str(stage["data"]),
        "--vq",
        str(stage["vq"]),
        "--lamp",
        str(stage["lamp"]),
        "--work",
        str(tmp_path / "w2"),
        "--json",
        str(tmp_path / "a.json"),
    ]
    assert main(argv + ["--rows", "nope"]) == 2
    assert "unknown ablation rows" in capsys.readouterr().err
    # out of time before a row is trained: nothing trained, no table written, the same command continues
    assert main(argv + ["--max-minutes", "0"]) == 0
    assert "stopped at row 'bert'" in capsys.readouterr().out
    assert not (tmp_path / "a.json").exists() and not (tmp_path / "w2" / "bert" / "model.safetensors").exists()


def test_the_cli_sets_the_distance_to_the_end_and_the_schedule_and_the_small_preset_uses_it(
    stage, tmp_path, monkeypatch
):
    import training.stages.t2m as t2m_stage
    from training.cli.main import main

    assert t2m_stage.PRESETS["small"].model.positions_from_end
    assert not t2m_stage.PRESETS["paper"].model.positions_from_end  # the paper's model as published
    assert json.loads((stage["run"] / "config.json").read_text())["model"]["positions_from_end"]
    monkeypatch.setitem(t2m_stage.PRESETS, "small", t2m_stage.resolve_preset("small", TINY_T2M))
    out = tmp_path / "cli"
    assert (
        main(
            [
                "t2m",
                "--data",
                str(stage["data"]),
                "--vq",
                str(stage["vq"]),
                "--lamp",
                str(stage["lamp"]),
                "--out",
                str(out),
                "--positions-from-end",
                "off",
                "--total-steps",
                "40",
                "--max-steps",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    config = json.loads((out / "config.json").read_text())
    assert config["model"]["positions_from_end"] is False and config["train"]["total_steps"] == 40


def test_the_cli_gives_counts_as_values_and_the_run_generates_with_them(stage, tmp_path, monkeypatch):
    import training.stages.t2m as t2m_stage
    from training.cli.main import main
    from training.stages.t2m import generate_motion, load_t2m_run

    monkeypatch.setitem(t2m_stage.PRESETS, "small", t2m_stage.resolve_preset("small", TINY_T2M))
    out = tmp_path / "counts"
    assert (
        main(
            [
                "t2m",
                "--data",
                str(stage["data"]),
                "--vq",
                str(stage["vq"]),
                "--lamp",
                str(stage["lamp"]),
                "--out",
                str(out),
                "--count-tokens",
                "2",
                "--max-steps",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    assert json.loads((out / "config.json").read_text())["model"]["count_tokens"] == 2
    trained = load_t2m_run(out)
    assert trained.model.config.count_tokens == 2
    texts = ["a person claps five times", "a person claps three times"]
    conditions = trained.conditions(texts)
    assert conditions.shape[1] == trained.model.config.prefix_length
    assert torch.equal(conditions[0, :-2], conditions[1, :-2]) and not torch.equal(
        conditions[0, -2:], conditions[1, -2:]
    )
    motion = generate_motion(trained, texts, frames=[48, 48], seeds=[3, 3]).motion
    assert motion.shape == (2, 48, 263) and bool(torch.isfinite(motion).all())
    assert json.loads((stage["run"] / "config.json").read_text())["model"]["count_tokens"] == 0


def test_the_cli_adds_compositions_and_retimed_copies_to_the_training_set(stage, tmp_path, monkeypatch):
    import training.stages.t2m as t2m_stage
    from training.cli.main import main
    from training.data.compose import ComposedTextMotionDataset

    seen = {}
    original = ComposedTextMotionDataset.__init__

    def spy(self, *args, **kwargs):
        original(self, *args, **kwargs)
        seen["items"], seen["compositions"], seen["retimed"] = len(self), len(self.compositions), len(self.retimings)

    monkeypatch.setattr(ComposedTextMotionDataset, "__init__", spy)
    monkeypatch.setitem(t2m_stage.PRESETS, "small", t2m_stage.resolve_preset("small", TINY_T2M))
    out = tmp_path / "cli"
    assert (
        main(
            [
                "t2m",
                "--data",
                str(stage["data"]),
                "--vq",
                str(stage["vq"]),
                "--lamp",
                str(stage["lamp"]),
                "--out",
                str(out),
                "--compositions",
                "7",
                "--retimed",
                "5",
                "--max-steps",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    config = json.loads((out / "config.json").read_text())
    assert config["compositions"] == 7 and seen["compositions"] == 7
    assert config["retimed"] == 5 and config["max_tempo_change"] == 0.25 and seen["retimed"] == 5
    assert "compositions" not in json.loads((stage["run"] / "config.json").read_text())
    assert "retimed" not in json.loads((stage["run"] / "config.json").read_text())


def test_a_run_started_before_a_model_setting_existed_still_resumes(stage, tmp_path):
    from training.stages.t2m import T2MRunRequest, train_t2m

    def request(steps, resume=False, **extra):
        return T2MRunRequest(
            data_dir=stage["data"],
            vq_dir=stage["vq"],
            lamp_dir=stage["lamp"],
            out_dir=tmp_path / "run",
            max_steps=steps,
            resume=resume,
            progress=False,
            overrides={**TINY_T2M, "train.checkpoint_every": 3, "length.steps": 5, **extra},
        )

    train_t2m(request(3))
    config_path = tmp_path / "run" / "config.json"
    config = json.loads(config_path.read_text())
    del config["model"]["condition_source"]  # as written before the setting was added
    config_path.write_text(json.dumps(config))
    assert train_t2m(request(6, resume=True)).step == 6
    with pytest.raises(ValueError, match="'model' differs"):  # a real change of setting is still refused
        train_t2m(request(9, resume=True, **{"model.text_tokens": 0}))


def test_lamp_ablation_trains_lamp_and_t2m_per_row_and_judges_with_one_evaluator(stage, tmp_path):
    from training.ablation import LampAblationRequest, run_lamp_ablation

    bert = stage["root"] / "bert"
    lamp_sizes = {
        "model.bert_path": str(bert),
        "model.num_layers": 0,
        "model.embed_dim": 32,
        "validate_every": 3,
        "train.batch_size": 16,
        "train.warmup_steps": 1,
        "train.lr": 1e-3,
        "train.checkpoint_every": 3,
    }
    t2m_sizes = {**{k: v for k, v in TINY_T2M.items() if not k.startswith("length.")}, "length.steps": 5}
    request = LampAblationRequest(
        data_dir=stage["data"],
        vq_dir=stage["vq"],
        evaluator_dir=stage["lamp"],
        work_dir=tmp_path / "work",
        lamp_steps=3,
        t2m_steps=5,
        repeats=1,
        max_prompts=None,
        rows=("contrastive", "all"),
        lamp_overrides=lamp_sizes,
        t2m_overrides=t2m_sizes,
    )
    result = run_lamp_ablation(request)
    assert [row["key"] for row in result["rows"]] == ["contrastive", "all"]
    contrastive = json.loads((tmp_path / "work" / "contrastive" / "lamp" / "config.json").read_text())["model"]
    assert contrastive["contrastive_weight"] == 1.0
    assert contrastive["matching_weight"] == contrastive["motion_generation_weight"] == 0.0
    full = json.loads((tmp_path / "work" / "all" / "lamp" / "config.json").read_text())["model"]
    assert full["matching_weight"] == full["motion_generation_weight"] == 1.0
    for row in result["rows"]:
        assert row["lamp_steps"] == 3 and row["t2m_steps"] == 5
        t2m = json.loads((tmp_path / "work" / row["key"] / "t2m" / "config.json").read_text())
        assert Path(t2m["builds_on"]["lamp"]) == (tmp_path / "work" / row["key"] / "lamp").resolve()
        settings = row["figures"]["settings"]
        assert str(stage["lamp"]) in settings["evaluator"]  # judged by the fixed evaluator, not the row's LaMP
        assert row["figures"]["generated"]["fid"][0] >= 0


def test_a_run_conditioned_on_the_caption_token_states_trains_and_generates(stage, tmp_path):
    from training.stages.t2m import T2MRunRequest, generate_motion, load_t2m_run, train_t2m

    run = tmp_path / "t2m_words"
    train_t2m(
        T2MRunRequest(
            data_dir=stage["data"],
            vq_dir=stage["vq"],
            lamp_dir=stage["lamp"],
            out_dir=run,
            max_steps=30,
            progress=False,
            overrides={**TINY_T2M, "model.text_tokens": 8, "length.steps": 20},
        )
    )
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines() if '"loss"' in line]
    assert losses[-1] < losses[0]
    trained = load_t2m_run(run)
    assert trained.model.config.text_tokens == 8 and trained.model.config.prefix_length == 1 + 8
    out = generate_motion(
        trained,
        ["a person walks forward, then jumps", "a man jumps, then walks forward"],
        frames=[48, 48],
        seeds=[3, 3],
    )
    assert out.motion.shape == (2, 48, 263) and bool(torch.isfinite(out.motion).all())
    with pytest.raises(ValueError, match="max_text_tokens"):
        train_t2m(
            T2MRunRequest(
                data_dir=stage["data"],
                vq_dir=stage["vq"],
                lamp_dir=stage["lamp"],
                out_dir=tmp_path / "too_long",
                max_steps=1,
                progress=False,
                overrides={**TINY_T2M, "model.text_tokens": 10_000},
            )
        )


def test_guidance_within_the_best_ones_interval_ties_and_ties_go_to_the_smaller_value():
    from training.eval.guidance import pick_guidance

    # the small preset's T2M on val (5 repeats): a = 1 lowest, a = 0 inside its interval
    rows = [
        {"guidance": 0.0, "fid": [0.0459, 0.0010]},
        {"guidance": 1.0, "fid": [0.0446, 0.0023]},
        {"guidance": 2.0, "fid": [0.0446, 0.0020]},
        {"guidance": 4.0, "fid": [0.0463, 0.0029]},
    ]
    assert pick_guidance(rows) == 0.0
    rows[0]["fid"] = [0.0470, 0.0010]  # now outside: the lowest wins, and of equal ones the smaller
    assert pick_guidance(rows) == 1.0
    assert pick_guidance([{"guidance": 4.0, "fid": [0.05, 0.0]}, {"guidance": 2.0, "fid": [0.06, 0.0]}]) == 4.0
    with pytest.raises(ValueError, match="no guidance"):
        pick_guidance([])


def test_the_guidance_chosen_on_val_becomes_the_default_of_the_run_and_its_bundle(stage, tmp_path, capsys):
    import shutil

    from backend.bundle import BundleError
    from training.bundle_writer import write_bundle
    from training.cli.main import main
    from training.stages.t2m import generate_motion, load_t2m_run

    run = tmp_path / "t2m"
    shutil.copytree(stage["run"], run)
    common = ["--run", str(run), "--data", str(stage["data"]), "--repeats", "1"]
    assert main(["guidance", *common, "--values", "0,3", "--json", str(tmp_path / "figures.json")]) == 0
    assert "(chosen)" in capsys.readouterr().out
    record = json.loads((run / "guidance.json").read_text())
    fids = {row["guidance"]: row["fid"][0] for row in record["rows"]}
    assert set(fids) == {0.0, 3.0} and record["split"] == "val"
    from training.eval.guidance import pick_guidance

    assert record["guidance"] == pick_guidance(record["rows"])
    assert json.loads((tmp_path / "figures.json").read_text())["guidance"] == record["guidance"]

    # what it changes: the default of generation, which now equals asking for the chosen value
    other = 3.0 if record["guidance"] == 0.0 else 0.0
    record = {**record, "guidance": other}  # the choice made explicit, away from the config's 4
    (run / "guidance.json").write_text(json.dumps(record))
    trained = load_t2m_run(run)
    assert trained.model.config.guidance == other
    texts, frames = ["a person walks forward.", "a person jumps."], [32, 24]
    default = generate_motion(trained, texts, frames, [1, 2]).codes
    assert torch.equal(default, generate_motion(trained, texts, frames, [1, 2], guidance=other).codes)
    bundle = write_bundle(tmp_path / "bundle", vq_run=stage["vq"], lamp_run=stage["lamp"], t2m_run=run)
    assert bundle.generation_defaults()["guidance"] == other
    assert bundle.stages["t2m"].extra["defaults"]["guidance_choice"]["split"] == "val"

    # measured on other weights: loading falls back to the config's guidance; a bundle is refused
    (run / "guidance.json").write_text(json.dumps({**record, "weights_sha256": "0" * 64}))
    with pytest.warns(UserWarning, match="other weights"):
        assert load_t2m_run(run).model.config.guidance == 4.0
    with pytest.raises(BundleError, match="other weights"):
        write_bundle(tmp_path / "stale", vq_run=stage["vq"], lamp_run=stage["lamp"], t2m_run=run)
    (run / "guidance.json").write_text(json.dumps({**record, "guidance": -1}))
    with pytest.raises(BundleError, match="finite number >= 0"):
        write_bundle(tmp_path / "bad", vq_run=stage["vq"], lamp_run=stage["lamp"], t2m_run=run)

    # never chosen on the test split; bad values are named
    assert main(["guidance", *common, "--split", "test"]) == 2
    assert "tune the model on its own report" in capsys.readouterr().err
    assert main(["guidance", *common, "--values", "1,x"]) == 2
    assert "numbers separated by commas" in capsys.readouterr().err


def test_crop_codes_encode_each_crop_once_and_give_the_encoders_codes(stage):
    from training.data import HumanML3DReader, collate_text_motion
    from training.data.datasets import TextMotionDataset
    from training.stages.lamp import load_lamp_run
    from training.stages.t2m import CropCodes

    lamp = load_lamp_run(stage["lamp"], "cpu", vq_dir=str(stage["vq"]))
    encoded: list[int] = []

    class CountingEncoder:
        downsample = lamp.encoder.downsample

        def __call__(self, motion, lengths):
            encoded.append(motion.shape[0])
            return lamp.encoder(motion, lengths)

    reader = HumanML3DReader(stage["data"])
    dataset = TextMotionDataset(reader, "train", normalizer=lamp.normalizer, seed=0)
    items = [dataset[i] for i in range(6)]
    clip = dataset.clips[0]
    first = items[0]
    expected = lamp.normalizer.normalize(reader.features(clip)[first["offset"] : first["offset"] + first["length"]])
    assert torch.allclose(first["motion"][: first["length"]], torch.as_tensor(expected, dtype=torch.float32))

    crop_codes = CropCodes(CountingEncoder())
    batch = collate_text_motion(items)
    codes, lengths = crop_codes(batch)
    direct = lamp.encoder(batch["motion"], batch["lengths"])
    assert torch.equal(codes, direct.codes) and torch.equal(lengths, direct.lengths)
    assert encoded == [6] and len(crop_codes) == 6

    # The same crops in another order and padding, plus one crop of another epoch: only that one is encoded.
    dataset.set_epoch(1)
    moved = next(
        item
        for item in (dataset[i] for i in range(len(dataset)))
        if (item["id"], item["offset"], item["length"])
        not in {(old["id"], old["offset"], old["length"]) for old in items}
    )
    mixed = collate_text_motion([items[4], moved, items[1]])
    codes, lengths = crop_codes(mixed)
    assert encoded == [6, 1]
    direct = lamp.encoder(mixed["motion"], mixed["lengths"])
    assert torch.equal(codes, direct.codes) and torch.equal(lengths, direct.lengths)

    # A batch that does not name its crops is encoded whole, every time.
    del mixed["offsets"]
    crop_codes(mixed)
    crop_codes(mixed)
    assert encoded == [6, 1, 3, 3]


def test_eval_takes_a_bundle_for_every_stage(stage, tmp_path, capsys):
    """`eval {vq,retrieval,t2m} --bundle DIR`: the bundle's stages as users run them, without the
    runs it was written from (docs/design.md §8)."""
    from training.bundle_writer import write_bundle
    from training.cli.main import main

    bundle = write_bundle(tmp_path / "bundle", vq_run=stage["vq"], lamp_run=stage["lamp"], t2m_run=stage["run"])
    data = ["--data", str(stage["data"]), "--split", "train", "--device", "cpu"]
    for source in (["--run", str(stage["vq"])], ["--bundle", str(bundle.path)]):
        assert main(["eval", "vq", *source, *data, "--json", str(tmp_path / f"vq{source[0]}.json")]) == 0
    run_vq, bundle_vq = (json.loads((tmp_path / f"vq{flag}.json").read_text()) for flag in ("--run", "--bundle"))
    assert bundle_vq["mpjpe_mm"] == pytest.approx(run_vq["mpjpe_mm"], rel=1e-6)  # the VQ is stored in full
    assert main(["eval", "retrieval", "--bundle", str(bundle.path), *data]) == 0
    t2m_args = ["--repeats", "1", "--max-prompts", "32", "--mm-texts", "4", "--mm-generations", "3", "--mm-pairs", "2"]
    assert (
        main(["eval", "t2m", "--bundle", str(bundle.path), *data, *t2m_args, "--json", str(tmp_path / "t.json")]) == 0
    )
    figures = json.loads((tmp_path / "t.json").read_text())
    from training.infra.files import sha256_file

    assert figures["weights"] == str(bundle.stages["t2m"].weights) and 0 <= figures["generated"]["top3"][0] <= 1
    assert figures["weights_sha256"] == sha256_file(bundle.stages["t2m"].weights)  # which weights, by content
    capsys.readouterr()
    assert main(["eval", "t2m", "--bundle", str(bundle.path), "--vq", str(stage["vq"]), *data]) == 2
    assert "a bundle decodes with its own VQ" in capsys.readouterr().err
    assert main(["eval", "vq", "--bundle", str(stage["vq"]), *data]) == 2
    assert "not a bundle" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "vq", "--bundle", str(bundle.path), "--run", str(stage["vq"]), *data])  # one or the other


def test_a_warm_start_continues_from_the_trained_transformer_and_is_recorded(stage, tmp_path):
    from training.data import HumanML3DReader
    from training.stages.t2m import T2MRunRequest, load_t2m_run, train_t2m

    def three_steps(out, init_from, overrides, resume=False):
        request = T2MRunRequest(
            data_dir=stage["data"],
            vq_dir=stage["vq"],
            lamp_dir=stage["lamp"],
            out_dir=out,
            max_steps=3,
            resume=resume,
            progress=False,
            overrides=overrides,
            init_from=init_from,
        )
        train_t2m(request)
        return load_t2m_run(out)

    gentle = {**TINY_T2M, "train.lr": 1e-7, "length.steps": 5}  # the steps barely move it: what it starts from shows
    reader = HumanML3DReader(stage["data"])
    warm = three_steps(tmp_path / "warm", stage["run"], gentle)
    scratch = three_steps(tmp_path / "scratch", None, gentle)
    source_accuracy, _ = _masked_accuracy(load_t2m_run(stage["run"]), reader, "test")
    warm_accuracy, _ = _masked_accuracy(warm, reader, "test")
    scratch_accuracy, _ = _masked_accuracy(scratch, reader, "test")
    assert warm_accuracy > scratch_accuracy + 0.05, (warm_accuracy, scratch_accuracy)
    assert abs(warm_accuracy - source_accuracy) < 0.02, (warm_accuracy, source_accuracy)
    recorded = json.loads((tmp_path / "warm" / "config.json").read_text())["init_from"]
    assert Path(recorded["path"]) == stage["run"].resolve() and len(recorded["weights_sha256"]) == 64
    assert "init_from" not in json.loads((tmp_path / "scratch" / "config.json").read_text())

    with pytest.raises(ValueError, match="'init_from' differs"):  # resuming without the warm start
        three_steps(tmp_path / "warm", None, gentle, resume=True)
    with pytest.raises(ValueError, match="another shape: width 32 \\(this run: 48\\)"):
        three_steps(tmp_path / "wider", stage["run"], {**gentle, "model.width": 48})
    with pytest.raises(ValueError, match="--init-from .*not a run directory"):
        three_steps(tmp_path / "nowhere", tmp_path / "no-such-run", gentle)


def test_a_warm_start_needs_the_same_codes_not_the_same_decoder(stage):
    import copy

    from training.stages.t2m import _same_codes
    from training.stages.vq import load_vq_run

    vqvae = load_vq_run(stage["vq"]).model
    refined, recoded = copy.deepcopy(vqvae), copy.deepcopy(vqvae)
    with torch.no_grad():
        next(refined.decoder.parameters()).add_(0.1)
        recoded.quantizer.codebook.add_(0.1)
    assert _same_codes(refined, vqvae)
    assert not _same_codes(recoded, vqvae)
