"""LaMP-BertScore in `eval t2m --m2t RUN` on tiny runs (random VQ, LaMP and T2M runs, a captioner
trained a few steps on a tiny random Llama): the motions captioned are the ones generated for the
prompts (and the prompts' real crops), the references are the prompt clips' captions, the figure is
[mean, ci95] under generated/ground_truth, printed as a column, and off without --m2t."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from tests.backend.bundle_helpers import write_tiny_runs, write_tiny_t2m_run
from tests.m2t_helpers import make_tiny_llm

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

TINY_M2T = {
    "train.batch_size": 8,
    "train.lr": 1e-5,
    "train.warmup_steps": 2,
    "train.checkpoint_every": 5,
    "train.log_every": 5,
    "model.max_new_tokens": 6,
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory, one_thread):
    from training.corpus.writer import CorpusConfig, write_corpus
    from training.stages.m2t import M2TRunRequest, train_m2t

    root = tmp_path_factory.mktemp("t2m_bertscore")
    data = root / "corpus"
    write_corpus(data, CorpusConfig(motions=24, seed=0, workers=1))
    vq_run, lamp_run = write_tiny_runs(root, num_queries=4)
    for name in ("mean.npy", "std.npy"):  # a LaMP run keeps the normalisation of its VQ run
        shutil.copy(vq_run / name, lamp_run / name)
    t2m_run = write_tiny_t2m_run(root, vq_run, lamp_run, seed=0)
    train_m2t(
        M2TRunRequest(
            data_dir=data,
            lamp_dir=lamp_run,
            out_dir=root / "m2t",
            llm=str(make_tiny_llm(root / "llm")),
            max_steps=2,
            progress=False,
            overrides=TINY_M2T,
        )
    )
    return {"root": root, "data": data, "t2m": t2m_run, "m2t": root / "m2t", "bert": root / "bert"}


def _eval(runs, out, *extra):
    from training.cli.main import main

    return main(
        [
            "eval",
            "t2m",
            "--run",
            str(runs["t2m"]),
            "--data",
            str(runs["data"]),
            "--split",
            "train",
            "--repeats",
            "2",
            "--max-prompts",
            "32",
            "--mm-texts",
            "0",
            "--device",
            "cpu",
            "--json",
            str(out),
            *extra,
        ]
    )


def test_eval_t2m_reports_lamp_bertscore_only_with_a_captioner(runs, tmp_path, capsys):
    with_m2t, without = tmp_path / "with.json", tmp_path / "without.json"
    assert _eval(runs, with_m2t, "--m2t", str(runs["m2t"]), "--bert", str(runs["bert"])) == 0
    printed = capsys.readouterr().out
    assert "LaMP-BertScore |" in printed and "LaMP-BertScore captions" in printed
    figures = json.loads(with_m2t.read_text())
    for key in ("generated", "ground_truth"):
        mean, half = figures[key]["bertscore"]
        assert 0.0 < mean <= 100.0 and half >= 0.0  # the barely trained captioner still says words
    settings = figures["settings"]["bertscore"]
    assert settings["prompts"] == 32 and settings["repeat"] == 1 and settings["same_lamp_as_evaluator"]
    assert settings["model"] == str(runs["bert"]) and len(settings["samples"]) == 10

    assert _eval(runs, without) == 0
    assert "LaMP-BertScore" not in capsys.readouterr().out
    plain = json.loads(without.read_text())
    assert "bertscore" not in plain["generated"] and "bertscore" not in plain["settings"]
    # captioning changes none of the other figures
    for key in ("generated", "ground_truth"):
        assert {k: v for k, v in figures[key].items() if k != "bertscore"} == plain[key]


def test_eval_t2m_refuses_bad_captioner_arguments(runs, tmp_path):
    out = tmp_path / "x.json"
    assert _eval(runs, out, "--bert", str(runs["bert"])) == 2  # --bert without --m2t
    assert _eval(runs, out, "--m2t", str(runs["t2m"])) == 2  # not an m2t run
    assert _eval(runs, out, "--m2t", str(tmp_path / "nowhere")) == 2
    assert not out.exists()


def test_the_captioned_motions_are_the_generations_for_the_prompts(runs):
    from training.data import EvalTextMotionDataset, HumanML3DReader, collate_text_motion
    from training.eval.t2m_metrics import draw, evaluate_t2m, finish_generated, generation_seeds
    from training.stages.t2m import generate_motion, load_t2m_run

    trained = load_t2m_run(runs["t2m"])
    reader = HumanML3DReader(runs["data"])
    dataset = EvalTextMotionDataset(reader, "train", seed=0, normalizer=trained.lamp.normalizer)
    calls = []

    class Scored:
        def __init__(self, count):
            self.scores = np.arange(count, dtype=float)
            self.captions = [f"caption {i}" for i in range(count)]

    def recorder(motion, frames, references):
        calls.append((motion.clone(), frames.clone(), references))
        return Scored(len(references))

    report = evaluate_t2m(
        trained,
        dataset,
        repeats=2,
        max_prompts=32,
        mm_texts=0,
        caption_scorer=recorder,
        caption_settings={"model": "recorder", "layer": 0},
    )
    assert len(calls) == 2  # one batch of 32 prompts, first repeat only: generated, then real motion
    (generated, gen_frames, gen_refs), (real, real_frames, real_refs) = calls
    batch = collate_text_motion(draw(dataset, 0, 32))
    captions_of = {clip.id: [c.text for c in clip.captions] for clip in dataset.clips}
    assert gen_refs == real_refs == [captions_of[clip_id] for clip_id in batch["ids"]]
    assert all(text in refs for text, refs in zip(batch["texts"], gen_refs))
    assert torch.equal(real, batch["motion"]) and torch.equal(real_frames, batch["lengths"])
    assert torch.equal(gen_frames, batch["lengths"])
    expected = generate_motion(trained, batch["texts"], batch["lengths"].tolist(), generation_seeds(0, 0, 32))
    # captioned as users get them: fitted, feet locked, features computed again from the final joints
    finished = finish_generated(expected, trained.lamp.normalizer, "t2m")
    assert torch.allclose(generated, finished.motion, atol=1e-4)
    assert not torch.allclose(generated[:, : real.shape[1]], real, atol=1e-2)
    # [mean, 1.96 std / sqrt(n)] over the prompts' scores
    scores = np.arange(32, dtype=float)
    assert report.figures["generated"]["bertscore"] == pytest.approx([scores.mean(), 1.96 * scores.std() / np.sqrt(32)])
    assert report.figures["settings"]["bertscore"]["samples"][0]["generated"] == "caption 0"


def test_a_split_smaller_than_one_batch_is_evaluated_without_r_precision(runs, tmp_path, capsys):
    out = tmp_path / "small.json"
    from training.cli.main import main

    assert (
        main(
            [
                "eval",
                "t2m",
                "--run",
                str(runs["t2m"]),
                "--data",
                str(runs["data"]),
                "--repeats",
                "2",
                "--mm-texts",
                "2",
                "--mm-generations",
                "2",
                "--mm-pairs",
                "1",
                "--device",
                "cpu",
                "--json",
                str(out),
                "--m2t",
                str(runs["m2t"]),
                "--bert",
                str(runs["bert"]),
            ]
        )
        == 0
    )
    assert "need batches of 32 prompts" in capsys.readouterr().out
    figures = json.loads(out.read_text())
    prompts = figures["settings"]["prompts"]
    assert 2 <= prompts < 32 and figures["settings"]["bertscore"]["prompts"] == prompts
    for key in ("generated", "ground_truth"):
        assert all(figures[key][name] is None for name in ("top1", "top2", "top3", "mm_dist"))
        assert figures[key]["fid"][0] >= 0.0 and figures[key]["diversity"][0] > 0.0
        assert figures[key]["bertscore"][0] > 0.0
    assert figures["generated"]["multimodality"][0] > 0.0 and "shuffled_prompts" not in figures
