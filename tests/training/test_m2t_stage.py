"""Stage 4 end to end on a tiny embedded corpus, a tiny random LaMP run and a tiny random Llama: the
loss falls, only the projections and the LoRA adapter are saved, the run records what it builds on,
a run loads back and captions deterministically, resume continues, and `eval m2t` writes the
docs/design.md §8 keys for the beam, greedy and ground-truth rows with the family/side check."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tests.backend.bundle_helpers import write_tiny_runs
from tests.m2t_helpers import make_tiny_llm

STEPS = 30
TINY = {
    "model.rerank_samples": 2,
    "train.batch_size": 8,
    "train.lr": 2e-2,
    "train.warmup_steps": 3,
    "train.checkpoint_every": 10,
    "train.log_every": 5,
    "model.max_new_tokens": 8,
    "compositions": 0,
}  # off here: compositions have tests of their own

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def stage(tmp_path_factory, one_thread):
    from training.corpus.writer import CorpusConfig, write_corpus
    from training.stages.m2t import M2TRunRequest, train_m2t

    root = tmp_path_factory.mktemp("m2t_stage")
    data = root / "corpus"
    write_corpus(data, CorpusConfig(motions=20, seed=0, workers=1, test_share=0.2))
    vq_run, lamp_run = write_tiny_runs(root, num_queries=4)
    for name in ("mean.npy", "std.npy"):  # a LaMP run keeps the normalisation of its VQ run
        shutil.copy(vq_run / name, lamp_run / name)
    llm = make_tiny_llm(root / "llm")
    request = M2TRunRequest(
        data_dir=data,
        lamp_dir=lamp_run,
        out_dir=root / "m2t",
        llm=str(llm),
        max_steps=STEPS,
        progress=False,
        overrides=TINY,
    )
    result = train_m2t(request)
    return {
        "root": root,
        "data": data,
        "vq": vq_run,
        "lamp": lamp_run,
        "llm": llm,
        "run": root / "m2t",
        "result": result,
        "request": request,
    }


def test_loss_falls_and_only_trained_tensors_are_saved(stage):
    from safetensors.torch import load_file

    from backend.models.m2t import is_trained_tensor

    records = [json.loads(line) for line in (stage["run"] / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if "loss" in r]
    assert stage["result"].step == STEPS
    assert losses[-1] < 0.8 * losses[0], losses
    saved = load_file(str(stage["run"] / "model.safetensors"))
    assert saved and all(is_trained_tensor(name) for name in saved)
    # the preset reads the VQ tokens too: their projection and pad are saved with the rest
    assert "motion_padding" in saved and any(name.startswith("motion_projection.") for name in saved)
    assert any(".lora_A." in name for name in saved) and any(".lora_B." in name for name in saved)
    checkpoint = next((stage["run"] / "checkpoints").iterdir())
    assert set(load_file(str(checkpoint / "model.safetensors"))) == set(saved)


def test_run_records_its_sources(stage):
    config = json.loads((stage["run"] / "config.json").read_text())
    assert config["stage"] == "m2t"
    assert Path(config["builds_on"]["lamp"]) == stage["lamp"].resolve()
    assert len(config["builds_on"]["lamp_weights_sha256"]) == 64
    assert config["llm"]["packaged"] is False and Path(config["llm"]["source"]) == stage["llm"].resolve()
    assert config["model"]["query_dim"] == 32 and config["model"]["num_queries"] == 4
    assert config["model"]["lora_rank"] == 16 and config["model"]["lora_targets"] == ["q_proj", "v_proj"]


def test_trained_run_loads_and_captions_deterministically(stage):
    import torch

    from backend.models.m2t import is_trained_tensor
    from training.data import HumanML3DReader
    from training.eval.caption_metrics import embed_clips
    from training.stages.m2t import clip_frames, load_m2t_run

    trained = load_m2t_run(stage["run"])
    base_ids = {name for name, p in trained.captioner.named_parameters() if not p.requires_grad}
    assert not any(is_trained_tensor(name) for name in base_ids)
    reader = HumanML3DReader(stage["data"])
    clips = list(reader.clips("test", captions=True))[:3]
    inputs, pooled = embed_clips(trained, reader, clips)
    assert inputs.queries.shape == (3, 4, 32) and pooled.shape[0] == 3
    # the widths come from the run's VQ: 196 frames / 4 = 49 tokens of the tiny VQ's code width, in windows of 2
    config = trained.captioner.config
    assert (config.motion_token_stride, config.max_motion_tokens, config.motion_dim) == (2, 49, 16)
    assert inputs.tokens.shape[2] == 16 and trained.captioner.prefix(inputs).shape[1] == 4 + 25
    frames = clip_frames(clips[0].length, trained.max_frames)
    motion = torch.from_numpy(trained.lamp.normalizer.normalize(reader.features(clips[0])[:frames]).astype("float32"))
    tokens = trained.lamp.encoder(motion[None], torch.tensor([frames]))
    with torch.no_grad():
        expected = trained.lamp.model.encode_motion(tokens.features, tokens.lengths).pooled[0]
    assert torch.allclose(torch.from_numpy(pooled[0]), expected, atol=1e-5)
    first = trained.captioner.caption(inputs, beams=1)
    assert first == trained.captioner.caption(inputs, beams=1) and len(first) == 3
    assert trained.captioner.caption(inputs, beams=2) == load_m2t_run(stage["run"]).captioner.caption(inputs, beams=2)
    # from VQ features, as the backend calls it: the same caption as from the cached inputs
    assert trained.captioner.caption(features=tokens.features, lengths=tokens.lengths, beams=1) == first[:1]


def test_resume_continues_and_existing_run_is_protected(stage, tmp_path):
    from dataclasses import replace

    from training.stages.m2t import train_m2t

    with pytest.raises(FileExistsError):
        train_m2t(stage["request"])
    out = tmp_path / "resumed"
    train_m2t(replace(stage["request"], out_dir=out, max_steps=10))
    config = json.loads((out / "config.json").read_text())
    del config["model"]["rerank"]  # as written before the setting existed
    (out / "config.json").write_text(json.dumps(config))
    result = train_m2t(replace(stage["request"], out_dir=out, max_steps=20, resume=True))
    assert result.step == 20
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps[-1] == 20


def test_long_captions_are_oversampled_by_their_length_over_the_median():
    import torch

    from backend.models.m2t import CaptionerInputs
    from training.stages.m2t import CaptionPairs, long_caption_repeats

    assert long_caption_repeats(["a b", "a b c d", "a b c d e f", "a " * 40, "a"]) == [1, 1, 2, 3, 1]
    inputs = CaptionerInputs(queries=torch.zeros(2, 3, 4))
    short, long = "a person jumps.", "a person walks forward, then claps twice, and then bows deeply once."
    assert len(CaptionPairs(inputs, [[short, short], [long]])) == 3  # uniform, as the paper
    pairs = CaptionPairs(inputs, [[short, short], [long]], oversample_long=True).pairs
    assert pairs.count((1, long)) == 3 and pairs.count((0, short)) == 2


def test_paper_preset_needs_an_llm_path():
    from training.stages.m2t import resolve_preset

    with pytest.raises(ValueError, match="OPT-2.7b"):
        resolve_preset("paper")
    assert resolve_preset("paper", llm="/models/opt-2.7b").model.llm == str(Path("/models/opt-2.7b").resolve())


def test_the_cli_passes_the_prefix_and_schedule_options_to_the_run(stage, tmp_path, monkeypatch):
    import training.stages.m2t as m2t_stage
    from training.cli.main import main

    monkeypatch.setitem(m2t_stage.PRESETS, "small", m2t_stage.resolve_preset("small", TINY, str(stage["llm"])))
    out = tmp_path / "cli"
    assert (
        main(
            [
                "m2t",
                "--data",
                str(stage["data"]),
                "--lamp",
                str(stage["lamp"]),
                "--out",
                str(out),
                "--motion-token-stride",
                "1",
                "--motion-projector-layers",
                "2",
                "--total-steps",
                "40",
                "--oversample-long-captions",
                "--max-steps",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    config = json.loads((out / "config.json").read_text())
    assert (config["model"]["motion_token_stride"], config["model"]["motion_projector_layers"]) == (1, 2)
    assert config["train"]["total_steps"] == 40 and config["oversample_long_captions"] is True
    assert (
        main(
            [
                "m2t",
                "--data",
                str(stage["data"]),
                "--lamp",
                str(stage["lamp"]),
                "--out",
                str(tmp_path / "bad"),
                "--motion-projector-layers",
                "0",
                "--max-steps",
                "1",
                "--no-progress",
            ]
        )
        == 2
    )


def test_compositions_add_two_joined_captions_each_and_are_recorded(stage, tmp_path):
    import training.stages.m2t as m2t_stage
    from training.cli.main import main

    out = tmp_path / "composed"
    request = m2t_stage.M2TRunRequest(
        data_dir=stage["data"],
        lamp_dir=stage["lamp"],
        out_dir=out,
        llm=str(stage["llm"]),
        max_steps=1,
        progress=False,
        overrides={**TINY, "compositions": 6},
    )
    result = m2t_stage.train_m2t(request)
    assert result.train_pairs == stage["result"].train_pairs + 6 * m2t_stage.COMPOSITION_CAPTIONS
    assert json.loads((out / "config.json").read_text())["compositions"] == 6
    # a run without them records nothing, so older runs resume
    assert "compositions" not in json.loads((stage["run"] / "config.json").read_text())
    assert (
        main(
            [
                "m2t",
                "--data",
                str(stage["data"]),
                "--lamp",
                str(stage["lamp"]),
                "--out",
                str(tmp_path / "bad"),
                "--llm",
                str(stage["llm"]),
                "--compositions",
                "-1",
                "--max-steps",
                "1",
                "--no-progress",
            ]
        )
        == 2
    )


def test_eval_m2t_writes_the_table_4_keys(stage, tmp_path, capsys):
    from training.cli.main import main

    out = tmp_path / "m2t.json"
    code = main(
        [
            "eval",
            "m2t",
            "--run",
            str(stage["run"]),
            "--data",
            str(stage["data"]),
            "--json",
            str(out),
            "--beam-clips",
            "4",
            "--beams",
            "2",
            "--bert",
            str(stage["root"] / "bert"),
            "--real",
            "none",
            "--device",
            "cpu",
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "| Method |" in printed and "Ground truth (leave-one-out" in printed
    figures = json.loads(out.read_text())
    for key in ("bleu1", "bleu4", "rougeL", "cider", "bertscore", "top1", "top3", "mm_dist"):
        assert key in figures and key in figures["greedy"] and key in figures["ground_truth"]
    assert figures["settings"]["beam_clips"] == 4
    # the shipped decoding reranks the beams and the preset's sampled captions together
    samples = figures["settings"]["rerank_samples"]
    assert samples == json.loads((stage["run"] / "config.json").read_text())["model"]["rerank_samples"] > 0
    assert figures["settings"]["sample_temperature"] == 1.0
    assert f"beam 2 + {samples} samples, LaMP-reranked (n = 4)" in printed
    for row in ("greedy", "beam", "ground_truth"):
        assert 0.0 <= figures[row]["bleu1"] <= 100.0
    checks = figures["family_side"]
    assert checks["beam"]["n"] == 4
    # the corpus's own captions name their generator key's families and sides
    assert checks["ground_truth"]["n"] > 0 and checks["ground_truth"]["rate"] >= 0.8
    # the same verdicts split by the number of actions in each clip
    for row in checks.values():
        parts = row["by_actions"].values()
        assert sum(p["n"] for p in parts) == row["n"] and sum(p["passed"] for p in parts) == row["passed"]
    assert main(["eval", "m2t", "--run", str(tmp_path / "none"), "--data", str(stage["data"])]) == 2


def test_eval_m2t_reads_a_bundle_as_well_as_a_run(stage, tmp_path, capsys):
    from training.bundle_writer import write_bundle
    from training.cli.main import main

    bundle = write_bundle(tmp_path / "bundle", vq_run=stage["vq"], lamp_run=stage["lamp"], m2t_run=stage["run"])
    out = tmp_path / "m2t.json"
    common = [
        "--data",
        str(stage["data"]),
        "--beam-clips",
        "3",
        "--beams",
        "2",
        "--bert",
        str(stage["root"] / "bert"),
        "--real",
        "none",
        "--device",
        "cpu",
    ]
    assert main(["eval", "m2t", "--run", str(bundle.path), "--json", str(out), *common]) == 0
    figures = json.loads(out.read_text())
    assert figures["weights"] == str(bundle.stages["m2t"].weights)
    assert figures["family_side"]["beam_rerank"]["n"] == 3 and figures["family_side"]["greedy"]["n"] > 3
    assert figures["settings"]["rerank_samples"] == TINY["model.rerank_samples"]  # the bundle keeps the setting
    capsys.readouterr()
    assert main(["eval", "m2t", "--run", str(bundle.path), "--lamp", str(stage["lamp"]), *common]) == 2
    assert "--lamp applies to an M2T run" in capsys.readouterr().err


def test_lamp_bertscore_of_motions_against_their_own_captions(stage):
    import numpy as np
    import torch

    from backend.motion.normalize import Normalizer
    from training.eval.caption_metrics import BertScorer, caption_motions, lamp_bertscore, motion_captioner_inputs
    from training.stages.m2t import load_m2t_run

    trained = load_m2t_run(stage["run"])
    bert = BertScorer(stage["root"] / "bert")
    motion = torch.randn(3, 48, 263, generator=torch.Generator().manual_seed(0))
    frames = torch.tensor([48, 40, 24])
    first = lamp_bertscore(trained, motion, frames, [["x"]] * 3, bert)
    captions = first.captions
    assert len(captions) == 3 and first.scores.shape == (3,)
    own = lamp_bertscore(trained, motion, frames, [[c] if c.strip() else ["x"] for c in captions], bert)
    assert own.captions == captions
    expected = [100.0 if c.strip() else 0.0 for c in captions]
    assert own.scores == pytest.approx(expected, abs=1e-3)
    assert own.mean == pytest.approx(sum(expected) / 3, abs=1e-3)
    # batching and padding past a motion's length do not change what the captioner sees
    queries = motion_captioner_inputs(trained, motion, frames).queries
    assert queries.shape == (3, 4, 32)
    padded = torch.cat([motion, torch.randn(3, 16, 263)], dim=1)
    assert torch.allclose(motion_captioner_inputs(trained, padded, frames, batch_size=2).queries, queries, atol=1e-5)
    assert caption_motions(trained, padded, frames, batch_size=2) == captions
    # motion normalised with other statistics is brought back into the captioner's LaMP statistics
    lamp_norm = trained.lamp.normalizer
    other = Normalizer(lamp_norm.mean + 0.5, lamp_norm.std * 2.0)
    renormalised = torch.from_numpy(other.normalize(lamp_norm.denormalize(motion.double().numpy()))).float()
    assert torch.allclose(
        motion_captioner_inputs(trained, renormalised, frames, source_normalizer=other).queries, queries, atol=1e-4
    )
    assert not torch.allclose(motion_captioner_inputs(trained, renormalised, frames).queries, queries, atol=1e-2)
    assert np.isnan(lamp_bertscore(trained, motion[:1], frames[:1], [[""]], bert).scores[0])
    with pytest.raises(ValueError, match="reference"):
        lamp_bertscore(trained, motion, frames, [["x"]] * 2, bert)


def test_beams_are_reranked_by_lamp_similarity_to_the_motion(stage):
    import torch

    from backend.models.m2t import rerank_by_lamp
    from training.data import HumanML3DReader
    from training.eval.caption_metrics import embed_clips
    from training.stages.m2t import load_m2t_run

    trained = load_m2t_run(stage["run"])
    captioner, lamp = trained.captioner, trained.lamp.model
    reader = HumanML3DReader(stage["data"])
    clips = list(reader.clips("test", captions=True))[:3]
    inputs = embed_clips(trained, reader, clips)[0]
    candidates = captioner.caption_candidates(inputs, beams=3)
    assert [len(options) for options in candidates] == [3, 3, 3]
    assert captioner.caption(inputs, beams=3, rerank=False) == [options[0] for options in candidates]
    reranked = captioner.caption(inputs, beams=3)  # the config's default: rerank
    # LaMP chooses among the beams and the config's sampled captions (TINY: 2)
    pool = captioner.with_samples(inputs, candidates)
    assert [options[:3] for options in pool] == candidates and all(len(options) == 5 for options in pool)
    motion = torch.nn.functional.normalize(lamp.query_projection(inputs.queries), dim=-1)
    for index, options in enumerate(pool):
        scores = [float((lamp.encode_text([text]) @ motion[index].T).max()) for text in options]
        best = max(range(len(options)), key=lambda i: (round(scores[i], 5), -i))
        assert reranked[index] == options[best]
    with pytest.raises(ValueError, match="candidate lists"):
        rerank_by_lamp(lamp, inputs, candidates[:2])


def test_the_papers_prefix_of_query_outputs_alone_trains_and_captions(stage, tmp_path):
    import torch
    from safetensors.torch import load_file

    from training.data import HumanML3DReader
    from training.eval.caption_metrics import embed_clips
    from training.stages.m2t import M2TRunRequest, clip_frames, load_m2t_run, train_m2t

    request = M2TRunRequest(
        data_dir=stage["data"],
        lamp_dir=stage["lamp"],
        out_dir=tmp_path / "m2t_queries",
        llm=str(stage["llm"]),
        max_steps=4,
        progress=False,
        overrides={**TINY, "model.motion_token_stride": 0},
    )
    assert train_m2t(request).step == 4
    saved = load_file(str(tmp_path / "m2t_queries" / "model.safetensors"))
    assert saved and all(name.startswith("projection.") or ".lora_" in name for name in saved)
    trained = load_m2t_run(tmp_path / "m2t_queries")
    reader = HumanML3DReader(stage["data"])
    clips = list(reader.clips("test", captions=True))[:3]
    inputs, _ = embed_clips(trained, reader, clips)
    assert inputs.tokens is None and trained.captioner.prefix(inputs).shape[1] == 4
    captions = trained.captioner.caption(inputs, beams=1)
    # from VQ features, as the backend calls it: the same caption as from the cached inputs
    frames = clip_frames(clips[0].length, trained.max_frames)
    motion = torch.from_numpy(trained.lamp.normalizer.normalize(reader.features(clips[0])[:frames]).astype("float32"))
    tokens = trained.lamp.encoder(motion[None], torch.tensor([frames]))
    assert trained.captioner.caption(features=tokens.features, lengths=tokens.lengths, beams=1) == captions[:1]
