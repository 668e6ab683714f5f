"""Stage 2 end to end on a tiny embedded corpus: training lifts retrieval well above chance, the
frozen VQ-VAE is the Stage 1 run's, the best checkpoint is kept, and `eval retrieval` reports."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tests.lamp_helpers import make_tiny_bert

STEPS = 60


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def stage(tmp_path_factory, one_thread):
    from training.corpus.writer import CorpusConfig, write_corpus
    from training.stages.lamp import LampRunRequest, train_lamp
    from training.stages.vq import VQRunRequest, train_vq

    root = tmp_path_factory.mktemp("lamp_stage")
    data = root / "corpus"
    write_corpus(data, CorpusConfig(motions=24, seed=0, workers=1))
    train_vq(
        VQRunRequest(
            data_dir=data,
            out_dir=root / "vq",
            max_steps=3,
            progress=False,
            overrides={"width": 32, "code_dim": 16, "num_codes": 32, "depth": 1, "train.batch_size": 8},
        )
    )
    bert = make_tiny_bert(root / "bert")
    overrides = {
        "model.bert_path": str(bert),
        "model.num_layers": 0,
        "model.embed_dim": 32,
        "validate_every": 20,
        "train.batch_size": 16,
        "train.warmup_steps": 4,
        "train.lr": 1e-3,
        "train.checkpoint_every": 20,
        "train.log_every": 5,
        "model.matching_warmup_steps": 5,
    }
    result = train_lamp(
        LampRunRequest(
            data_dir=data,
            vq_dir=root / "vq",
            out_dir=root / "lamp",
            max_steps=STEPS,
            progress=False,
            overrides=overrides,
        )
    )
    return {
        "root": root,
        "data": data,
        "vq": root / "vq",
        "run": root / "lamp",
        "result": result,
        "overrides": overrides,
    }


def _train_pair_figures(model, encoder, normalizer, data):
    from training.data import EvalTextMotionDataset, HumanML3DReader
    from training.eval.retrieval import embed_pairs, read_generator_keys, retrieval_figures

    reader = HumanML3DReader(data)
    dataset = EvalTextMotionDataset(reader, "train", seed=0, normalizer=normalizer)
    pairs = embed_pairs(model, encoder, dataset, torch.device("cpu"), keys=read_generator_keys(data))
    return retrieval_figures(pairs, "max", by_key=True), len(pairs.ids)


def test_training_lifts_retrieval_well_above_chance(stage):
    from backend.models.lamp import LampConfig, LampModel
    from training.stages.lamp import load_lamp_run

    trained = load_lamp_run(stage["run"], which="last")
    torch.manual_seed(0)
    untrained = LampModel.from_bert(LampConfig.from_dict(trained.config["model"])).eval()
    before, n = _train_pair_figures(untrained, trained.encoder, trained.normalizer, stage["data"])
    after, _ = _train_pair_figures(trained.model, trained.encoder, trained.normalizer, stage["data"])
    chance = 1.0 / n
    for direction in ("t2m", "m2t"):
        assert after["full"][direction]["R@1"] >= 6 * chance, (direction, after, n)
        assert after["full"][direction]["R@1"] > before["full"][direction]["R@1"] + 0.1, (before, after)
    assert stage["result"].step == STEPS and stage["result"].steps_per_s > 0


def test_run_records_and_uses_the_stage1_vq_weights_unchanged(stage):
    from training.stages.lamp import load_lamp_run

    config = json.loads((stage["run"] / "config.json").read_text())
    assert config["stage"] == "lamp" and Path(config["builds_on"]["vq"]) == stage["vq"].resolve()
    source = load_file(str(stage["vq"] / "model.safetensors"))
    trained = load_lamp_run(stage["run"])
    for name, value in trained.encoder.vqvae.state_dict().items():
        assert torch.equal(value, source[name]), name
    assert config["model"]["code_dim"] == 16 and config["model"]["num_codes"] == 32  # from the VQ run
    best = json.loads((stage["run"] / "best.json").read_text())
    assert best["step"] in (20, 40, 60) and (stage["run"] / "best.safetensors").is_file()
    metrics = [json.loads(line) for line in (stage["run"] / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics if "val_score" in m] == [20, 40, 60]
    assert best["score"] == max(m["val_score"] for m in metrics if "val_score" in m)
    assert any("loss_matching" in m and "loss_motion_generation" in m for m in metrics)


def test_the_matching_warmup_trains_matching_alone_then_all_four(stage):
    metrics = [json.loads(line) for line in (stage["run"] / "metrics.jsonl").read_text().splitlines()]
    losses = {m["step"]: {k for k in m if k.startswith("loss_")} for m in metrics if "loss" in m}
    assert losses[5] == {"loss_matching"}  # steps 1-5: the warm-up
    assert losses[10] == {
        "loss_contrastive",
        "loss_pooled_contrastive",
        "loss_matching",
        "loss_text_generation",
        "loss_motion_generation",
    }


def test_eval_retrieval_command_writes_the_contract_json(stage, tmp_path, capsys):
    from training.cli.main import main

    out = tmp_path / "retrieval.json"
    code = main(
        [
            "eval",
            "retrieval",
            "--run",
            str(stage["run"]),
            "--data",
            str(stage["data"]),
            "--json",
            str(out),
            "--repeats",
            "2",
            "--real",
            "none",
            "--device",
            "cpu",
        ]
    )
    assert code == 0
    figures = json.loads(out.read_text())
    for protocol in ("full", "b32"):
        for direction in ("t2m", "m2t"):
            block = figures[protocol][direction]
            assert set(block) == {"R@1", "R@2", "R@3", "R@5", "R@10", "MedR"}
            assert 0.0 <= block["R@1"] <= block["R@2"] <= block["R@3"] <= block["R@5"] <= block["R@10"] <= 1.0
    assert figures["by_key"]["full"]["t2m"]["R@1"] >= figures["full"]["t2m"]["R@1"]  # a looser hit rule
    assert figures["shipped_similarity"] in ("max", "pooled")
    assert set(figures["evaluator"]) >= {"top1", "top2", "top3", "mm_dist"}
    assert len(figures["evaluator"]["top1"]) == 2
    # Unit vectors: a pairwise distance lies in [0, 2]. The small preset's pooled term keeps the
    # pooled motion embeddings about as spread as the text ones (a collapse gives a few percent).
    spread = figures["spread"]
    assert 0.0 < spread["text"] <= 2.0 and 0.0 <= spread["motion_pooled"] <= 2.0
    assert spread["motion_pooled"] >= 0.5 * spread["text"], spread
    printed = capsys.readouterr().out
    assert "| full |" in printed and "| b32 |" in printed


def test_eval_retrieval_on_real_clips_when_present(stage, tmp_path):
    real = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cmu_kit14"
    if not (real / "test.txt").is_file():
        pytest.skip("../shared/data/cmu_kit14 is not present")
    from training.cli.main import main

    out = tmp_path / "retrieval.json"
    assert (
        main(
            [
                "eval",
                "retrieval",
                "--run",
                str(stage["run"]),
                "--data",
                str(stage["data"]),
                "--json",
                str(out),
                "--repeats",
                "1",
                "--real",
                str(real),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    figures = json.loads(out.read_text())["cmu_kit14"]
    assert figures["pairs"] == 10 and figures["chance"] == pytest.approx(0.1)
    assert figures["full"]["t2m"]["R@10"] == 1.0  # 10 candidates: the pair is always within 10


def test_resume_continues_from_the_last_checkpoint(stage):
    from training.stages.lamp import LampRunRequest, train_lamp

    result = train_lamp(
        LampRunRequest(
            data_dir=stage["data"],
            vq_dir=stage["vq"],
            out_dir=stage["run"],
            max_steps=STEPS + 2,
            resume=True,
            progress=False,
            overrides=stage["overrides"],
        )
    )
    assert result.step == STEPS + 2


def test_cli_errors_are_one_line_with_exit_code_2(stage, tmp_path, capsys):
    from training.cli.main import main

    code = main(
        [
            "lamp",
            "--data",
            str(stage["data"]),
            "--vq",
            str(stage["vq"]),
            "--out",
            str(tmp_path / "p"),
            "--preset",
            "paper",
        ]
    )
    assert code == 2 and "--bert" in capsys.readouterr().err
    code = main(["lamp", "--data", str(stage["data"]), "--vq", str(tmp_path / "missing"), "--out", str(tmp_path / "q")])
    assert code == 2 and "missing" in capsys.readouterr().err
    code = main(["lamp", "--data", str(stage["data"]), "--vq", str(stage["vq"]), "--out", str(stage["run"])])
    assert code == 2 and "--resume" in capsys.readouterr().err
    code = main(
        [
            "lamp",
            "--data",
            str(stage["data"]),
            "--vq",
            str(stage["vq"]),
            "--out",
            str(tmp_path / "r"),
            "--losses",
            "contrastive,nonsense",
        ]
    )
    assert code == 2 and "nonsense" in capsys.readouterr().err


def test_losses_option_switches_objectives_off():
    from backend.models.lamp import LOSS_NAMES
    from training.cli import lamp as cli

    assert cli.LOSS_NAMES == LOSS_NAMES
    assert cli.losses_overrides("contrastive") == {
        "model.matching_weight": 0.0,
        "model.text_generation_weight": 0.0,
        "model.motion_generation_weight": 0.0,
        "model.matching_warmup_steps": 0,
    }
    assert cli.losses_overrides(",".join(LOSS_NAMES)) == {}
    assert cli.losses_overrides("contrastive,text_generation")["model.matching_warmup_steps"] == 0  # none to warm


def test_matching_warmup_option():
    import argparse

    from training.cli import lamp as cli
    from training.cli.main import UserError

    def overrides(losses, warmup):
        return cli.training_overrides(argparse.Namespace(losses=losses, matching_warmup=warmup))

    everything = ",".join(cli.LOSS_NAMES)
    assert overrides(everything, None) == {}  # the preset's
    assert overrides(everything, 60) == {"model.matching_warmup_steps": 60}
    with pytest.raises(UserError, match="needs the matching objective"):
        overrides("contrastive", 60)
    with pytest.raises(UserError, match=">= 0"):
        overrides(everything, -1)


def test_a_resume_validates_what_the_uninterrupted_run_did_and_the_best_record_is_in_its_weights(stage, tmp_path):
    """Killed while validating the step-20 checkpoint (here: its validation taken out of the
    record), the resumed run validates step 20 before going on; a --max-minutes stop off the
    schedule validates nothing; best.safetensors carries its own record."""
    import shutil

    from safetensors import safe_open

    from training.stages.lamp import LampRunRequest, train_lamp

    run = tmp_path / "lamp"
    request = dict(
        data_dir=stage["data"], vq_dir=stage["vq"], out_dir=run, progress=False, overrides=stage["overrides"]
    )
    train_lamp(LampRunRequest(max_steps=20, **request))
    lines = (run / "metrics.jsonl").read_text().splitlines()
    (run / "metrics.jsonl").write_text("".join(line + "\n" for line in lines if "val_score" not in line))
    for name in ("best.safetensors", "best.json"):
        (run / name).unlink()
    train_lamp(LampRunRequest(max_steps=40, resume=True, **request))
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics if "val_score" in m] == [20, 40]
    with safe_open(str(run / "best.safetensors"), framework="pt") as handle:
        assert json.loads(handle.metadata()["lamp_best"]) == json.loads((run / "best.json").read_text())

    early = tmp_path / "early"
    shutil.copytree(run, early)
    train_lamp(LampRunRequest(**{**request, "out_dir": early}, max_steps=60, resume=True, max_minutes=1e-4))
    metrics = [json.loads(line) for line in (early / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics if "val_score" in m] == [20, 40]  # stopped off the schedule: no validation


def test_a_warm_start_continues_from_the_trained_lamp_and_is_recorded(stage, tmp_path):
    from training.stages.lamp import LampRunRequest, load_lamp_run, train_lamp

    def five_steps(out, init_from, overrides):
        request = LampRunRequest(
            data_dir=stage["data"],
            vq_dir=stage["vq"],
            out_dir=out,
            max_steps=5,
            progress=False,
            overrides=overrides,
            init_from=init_from,
        )
        train_lamp(request)
        return load_lamp_run(out, which="last")

    gentle = {**stage["overrides"], "train.lr": 1e-7}  # the steps barely move it: what it starts from shows
    warm, scratch = five_steps(tmp_path / "warm", stage["run"], gentle), five_steps(tmp_path / "scratch", None, gentle)
    source = load_lamp_run(stage["run"])
    warm_figures, _ = _train_pair_figures(warm.model, warm.encoder, warm.normalizer, stage["data"])
    scratch_figures, _ = _train_pair_figures(scratch.model, scratch.encoder, scratch.normalizer, stage["data"])
    source_figures, _ = _train_pair_figures(source.model, source.encoder, source.normalizer, stage["data"])
    for direction in ("t2m", "m2t"):
        r1 = {name: f["full"][direction]["R@1"] for name, f in (("warm", warm_figures), ("scratch", scratch_figures))}
        assert r1["warm"] > r1["scratch"] + 0.1, (direction, r1, source_figures["full"])
        assert r1["warm"] >= source_figures["full"][direction]["R@1"] - 0.15, (direction, r1, source_figures)
    recorded = json.loads((tmp_path / "warm" / "config.json").read_text())["init_from"]
    assert Path(recorded["path"]) == stage["run"].resolve() and len(recorded["weights_sha256"]) == 64
    assert "init_from" not in json.loads((tmp_path / "scratch" / "config.json").read_text())

    with pytest.raises(ValueError, match="'init_from' differs"):  # resuming without the warm start
        train_lamp(
            LampRunRequest(
                stage["data"],
                stage["vq"],
                tmp_path / "warm",
                max_steps=6,
                resume=True,
                progress=False,
                overrides=gentle,
            )
        )
    wider = {**gentle, "model.embed_dim": 48}
    with pytest.raises(ValueError, match="another shape: embed_dim 32 \\(this run: 48\\)"):
        five_steps(tmp_path / "wider", stage["run"], wider)
    with pytest.raises(ValueError, match="--init-from .*not a run directory"):
        five_steps(tmp_path / "nowhere", tmp_path / "no-such-run", gentle)
