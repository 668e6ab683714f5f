"""`python -m training pipeline` end to end on a tiny corpus with tiny presets (the stage PRESETS'
"small" entries replaced by tiny configs on a tiny random BERT and Llama): every step runs as its
documented command and a loadable bundle comes out with the evaluations; `--resume` then skips every
step and leaves the bundle's files untouched, a re-written bundle with the same models is not swapped
in, and a work folder made with other model settings is refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.lamp_helpers import make_tiny_bert
from tests.m2t_helpers import make_tiny_llm

# 12 motions: the corpus writer's smallest size whose test split is not empty (6 gives none)
MOTIONS = 12
ALL_STEPS = (
    "corpus",
    "vq",
    "vq_refined",
    "lamp",
    "t2m",
    "m2t",
    "eval_vq",
    "eval_retrieval",
    "guidance_t2m",
    "eval_t2m",
    "eval_m2t",
    "bundle",
    "calibrate",
    "eval_real",
)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _tiny_train(batch_size: int, steps: int):
    from training.infra import TrainConfig

    return TrainConfig(
        batch_size=batch_size, lr=1e-3, total_steps=steps, warmup_steps=1, checkpoint_every=steps, log_every=1
    )


def _patch_tiny_presets(patch: pytest.MonkeyPatch, root: Path) -> None:
    from backend.models.lamp import LampConfig
    from backend.models.m2t import M2TConfig
    from backend.models.t2m import T2MConfig
    from training.stages import lamp, m2t, t2m, vq

    bert = make_tiny_bert(root / "bert")
    llm = make_tiny_llm(root / "llm")
    patch.setitem(
        vq.PRESETS,
        "small",
        vq.VQPreset(
            name="small",
            num_codes=32,
            code_dim=16,
            width=32,
            depth=1,
            down_layers=2,
            window=32,
            train=_tiny_train(8, 3),
            refine_steps=2,
        ),
    )
    patch.setitem(
        lamp.PRESETS,
        "small",
        lamp.LampPreset(
            name="small",
            model=LampConfig(
                bert_path=str(bert), num_layers=2, num_queries=49, embed_dim=16, max_text_tokens=16, text_pooling="mean"
            ),
            train=_tiny_train(8, 3),
            validate_every=3,
        ),
    )
    patch.setitem(
        t2m.PRESETS,
        "small",
        t2m.T2MPreset(
            name="small",
            model=T2MConfig(width=32, layers=1, heads=4, dropout=0.0, iterations=2),
            train=_tiny_train(8, 3),
            length=t2m.LengthTraining(steps=3, batch_size=8, hidden=16),
        ),
    )
    patch.setitem(
        m2t.PRESETS,
        "small",
        m2t.M2TPreset(name="small", model=M2TConfig(llm=str(llm), max_new_tokens=4, beams=2), train=_tiny_train(4, 2)),
    )


def _m2t_bundling_refused(root: Path) -> str | None:
    """The bundle writer's refusal to bundle a captioner, if this version refuses it (else None)."""
    from backend.bundle import BundleError
    from tests.backend.bundle_helpers import write_tiny_runs
    from training.bundle_writer import write_bundle

    vq_run, lamp_run = write_tiny_runs(root)
    try:
        write_bundle(root / "bundle", vq_run=vq_run, lamp_run=lamp_run, m2t_run=root / "no-such-m2t-run")
    except BundleError as error:
        return str(error) if "not supported" in str(error) else None
    return None


def _pipeline_argv(root: Path, *extra: str) -> list[str]:
    return [
        "pipeline",
        "--data",
        str(root / "data"),
        "--out",
        str(root / "bundle"),
        "--work",
        str(root / "work"),
        "--motions",
        str(MOTIONS),
        "--device",
        "cpu",
        *extra,
    ]


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {
        str(path.relative_to(folder)): (path.read_bytes(), path.stat().st_mtime_ns)
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory, one_thread):
    from training.cli.main import main

    root = tmp_path_factory.mktemp("pipeline")
    refusal = _m2t_bundling_refused(root / "probe")
    steps = ALL_STEPS if refusal is None else tuple(s for s in ALL_STEPS if s not in ("m2t", "eval_m2t"))
    with pytest.MonkeyPatch.context() as patch:
        _patch_tiny_presets(patch, root)
        only = [] if refusal is None else ["--only", *steps]
        assert main(_pipeline_argv(root, *only)) == 0
        yield {"root": root, "steps": steps, "refusal": refusal}


def test_pipeline_writes_a_loadable_bundle_with_its_evaluations(pipeline):
    from backend.bundle import load_bundle

    root = pipeline["root"]
    state = json.loads((root / "work" / "pipeline.json").read_text())
    assert set(state["steps"]) == set(pipeline["steps"])  # every step ran
    assert (root / "data" / "corpus.json").is_file()
    bundle = load_bundle(root / "bundle")
    assert {"vq", "lamp", "t2m"} <= set(bundle.stages)
    # the bundle decodes with the refined decoder and was trained on the pipeline's own runs
    assert Path(bundle.manifest["stages"]["vq"]["source_run"]) == (root / "work" / "vq_refined").resolve()
    evaluation = root / "bundle" / "evaluation"
    for name in ("vq", "retrieval", "t2m"):
        assert json.loads((evaluation / f"{name}.json").read_text())
    for name in ("vq", "vq_refined", "lamp", "t2m"):
        assert (evaluation / "metrics" / f"{name}.jsonl").is_file()
    # the record as it stood after the last step: a step after the bundle (eval_real) stores it again
    stored = json.loads((evaluation / "pipeline.json").read_text())["steps"]
    assert stored == state["steps"]
    t2m = json.loads((evaluation / "t2m.json").read_text())
    assert t2m["generated"]["fid"][0] >= 0.0 and "caption_checks" in t2m
    # the default guidance was chosen on the val split; the test figures and the bundle use it
    choice = json.loads((evaluation / "t2m_guidance.json").read_text())
    assert choice["split"] == "val" and [row["guidance"] for row in choice["rows"]] == [0.0, 1.0, 2.0, 4.0]
    assert bundle.generation_defaults()["guidance"] == choice["guidance"] == t2m["settings"]["guidance"]
    assert not list(root.glob(".bundle.*"))  # no staging folder left beside the bundle
    # calibrated after it was written: the record names this bundle, so the backend reads it
    from backend.calibration import read_calibration

    calibration = json.loads((evaluation / "calibration.json").read_text())
    assert calibration["bundle_hash"] == bundle.hash and calibration["search"]["out_of_domain"]["n"] == 30
    state = read_calibration(bundle)
    assert state.search_threshold == pytest.approx(calibration["search"]["threshold"])
    assert (state.match_threshold is None) == (calibration["match"]["threshold"] is None)


def test_the_captioner_is_trained_evaluated_and_bundled(pipeline):
    if pipeline["refusal"] is not None:
        pytest.skip(f"this backend does not bundle a captioner yet: {pipeline['refusal']}")
    from backend.bundle import load_bundle

    root = pipeline["root"]
    assert "m2t" in load_bundle(root / "bundle").stages
    evaluation = root / "bundle" / "evaluation"
    m2t = json.loads((evaluation / "m2t.json").read_text())
    assert {"bleu1", "bleu4", "rougeL", "cider", "bertscore", "top1", "top3", "mm_dist"} <= set(m2t)
    assert (evaluation / "metrics" / "m2t.jsonl").is_file()
    # eval t2m scores the generated motion with the trained captioner (LaMP-BertScore)
    t2m = json.loads((evaluation / "t2m.json").read_text())
    assert 0.0 <= t2m["generated"]["bertscore"][0] <= 100.0
    assert Path(t2m["settings"]["bertscore"]["m2t_run"]) == (root / "work" / "m2t").resolve()


def test_resume_skips_every_step_and_leaves_the_bundle_untouched(pipeline, monkeypatch, capsys):
    import training.cli.main as cli

    root = pipeline["root"]
    before, state_before = _snapshot(root / "bundle"), (root / "work" / "pipeline.json").read_text()
    capsys.readouterr()
    only = [] if pipeline["refusal"] is None else ["--only", *pipeline["steps"]]
    assert cli.main(_pipeline_argv(root, "--resume", *only)) == 0
    printed = capsys.readouterr().out
    assert printed.count("skipped") == len(pipeline["steps"]) and "python -m training" not in printed
    assert _snapshot(root / "bundle") == before
    assert (root / "work" / "pipeline.json").read_text() == state_before


def test_a_rewritten_bundle_with_the_same_models_is_not_swapped_in(pipeline, capsys):
    from training.cli.main import main

    root = pipeline["root"]
    state_path = root / "work" / "pipeline.json"
    state = json.loads(state_path.read_text())
    del state["steps"]["bundle"]  # as if the bundle step had been interrupted
    state_path.write_text(json.dumps(state))
    models = {k: v for k, v in _snapshot(root / "bundle").items() if not k.startswith("evaluation/")}
    assert main(_pipeline_argv(root, "--resume", "--only", "bundle")) == 0
    assert "bundle: finished" in capsys.readouterr().out
    after = _snapshot(root / "bundle")
    assert {k: v for k, v in after.items() if not k.startswith("evaluation/")} == models
    assert "bundle" in json.loads(state_path.read_text())["steps"]


def test_other_model_settings_or_a_missing_resume_are_refused(pipeline, capsys):
    from training.cli.main import main

    root = pipeline["root"]
    before = _snapshot(root / "bundle")
    capsys.readouterr()
    assert main(_pipeline_argv(root)) == 2  # an earlier pipeline's work folder, without --resume
    assert "--resume" in capsys.readouterr().err
    argv = _pipeline_argv(root, "--resume")
    argv[argv.index("--motions") + 1] = str(MOTIONS + 1)
    assert main(argv) == 2
    assert "motions" in capsys.readouterr().err
    assert main(_pipeline_argv(root, "--resume", "--seed", "1")) == 2
    assert "seed" in capsys.readouterr().err
    assert main(_pipeline_argv(root, "--resume", "--only", "nothing")) == 2
    assert _snapshot(root / "bundle") == before


def test_steps_to_redo_follow_what_reads_their_output():
    from training.pipeline import steps_to_redo

    assert steps_to_redo(("m2t",)) == ["m2t", "eval_t2m", "eval_m2t", "bundle", "calibrate", "eval_real"]
    assert steps_to_redo(("t2m",)) == ["t2m", "guidance_t2m", "eval_t2m", "bundle", "calibrate", "eval_real"]
    assert steps_to_redo(("bundle",)) == ["bundle", "calibrate", "eval_real"]  # a new bundle is recalibrated
    assert steps_to_redo(("vq",)) == [name for name in ALL_STEPS if name != "corpus"]


def test_redo_trains_a_step_again_and_keeps_the_earlier_run(pipeline, capsys):
    from training.cli.main import main

    root = pipeline["root"]
    if "m2t" not in pipeline["steps"]:
        pytest.skip(pipeline["refusal"])
    t2m_before = _snapshot(root / "work" / "t2m")
    capsys.readouterr()
    assert main(_pipeline_argv(root, "--redo", "m2t")) == 2  # only with --resume
    assert "--resume" in capsys.readouterr().err
    argv = _pipeline_argv(root, "--resume", "--redo", "m2t")
    argv[argv.index("--work") + 1] = str(root / "no-such-work")
    assert main(argv) == 2 and "no earlier pipeline" in capsys.readouterr().err
    assert main(_pipeline_argv(root, "--resume", "--redo", "m2t")) == 0
    printed = capsys.readouterr().out
    assert "to run again: m2t, eval_t2m, eval_m2t, bundle" in printed
    assert "t2m: done earlier" in printed and "m2t: finished" in printed and "bundle: finished" in printed
    kept = list((root / "work").glob("m2t.replaced-*"))
    assert len(kept) == 1 and (kept[0] / "model.safetensors").is_file()
    assert (root / "work" / "m2t" / "model.safetensors").is_file()
    assert _snapshot(root / "work" / "t2m") == t2m_before
    assert set(json.loads((root / "work" / "pipeline.json").read_text())["steps"]) == set(pipeline["steps"])


def test_an_interrupted_training_exits_130_and_is_not_recorded_as_done(tmp_path, monkeypatch, capsys):
    """Ctrl-C or SIGTERM during a stage: the trainer stops cleanly and saves, but the command exits
    130, so the pipeline fails that step instead of recording a partial run as finished."""
    import dataclasses

    from training.cli.main import main
    from training.stages import vq

    _patch_tiny_presets(monkeypatch, tmp_path)
    trained = vq.train_vq

    def stopped_by_a_signal(request):  # as the trainer reports a SIGTERM after its first step
        return dataclasses.replace(trained(dataclasses.replace(request, max_steps=1)), stop_reason="interrupted")

    monkeypatch.setattr(vq, "train_vq", stopped_by_a_signal)
    assert main(_pipeline_argv(tmp_path, "--only", "corpus", "vq")) == 130  # the pipeline is interrupted too
    assert "interrupted" in capsys.readouterr().err
    recorded = json.loads((tmp_path / "work" / "pipeline.json").read_text())["steps"]
    assert "corpus" in recorded and "vq" not in recorded
    monkeypatch.setattr(vq, "train_vq", trained)
    assert main(_pipeline_argv(tmp_path, "--resume", "--only", "corpus", "vq")) == 0  # continues from its checkpoint
    assert "vq" in json.loads((tmp_path / "work" / "pipeline.json").read_text())["steps"]


def test_an_out_folder_of_other_files_is_refused_before_any_work(tmp_path, capsys):
    """The bundle step swaps the bundle folder as a whole: a --out holding anything but a bundle
    (here a thesis) is refused at once, and nothing in it is touched."""
    from training.cli.main import main

    victim = tmp_path / "Documents"
    (victim / "sub").mkdir(parents=True)
    (victim / "thesis.txt").write_text("years of work")
    (victim / "sub" / "notes.txt").write_text("more")
    argv = ["pipeline", "--data", str(tmp_path / "data"), "--out", str(victim), "--work", str(tmp_path / "work")]
    assert main(argv) == 2
    assert "not a LaMP bundle" in capsys.readouterr().err
    assert (victim / "thesis.txt").read_text() == "years of work" and (victim / "sub" / "notes.txt").is_file()
    assert not (tmp_path / "data").exists() and not (tmp_path / "work").exists()  # refused before the corpus


def test_a_pipeline_preset_names_each_stages_preset_and_the_cli_offers_them_all():
    import argparse

    from training.cli.pipeline import add_arguments
    from training.pipeline import STAGE_PRESETS, STEPS, PipelineConfig, PipelineError, stage_preset

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    offered = next(action.choices for action in parser._actions if action.dest == "preset")
    assert set(offered) == set(STAGE_PRESETS)
    assert [stage_preset("mixed", s) for s in ("vq", "vq_refined", "lamp", "t2m", "m2t")] == [
        "session",
        "session",
        "small",
        "small",
        "session",
    ]
    assert {stage_preset("paper", s) for s in ("vq", "vq_refined", "lamp", "t2m", "m2t")} == {"paper"}
    with pytest.raises(PipelineError, match="unknown pipeline preset 'huge'"):
        stage_preset("huge", "vq")
    config = PipelineConfig(Path("d"), Path("b"), Path("w"), preset="mixed")
    argv = {step.name: step.argv(config) for step in STEPS if step.name in ("vq_refined", "lamp", "t2m", "m2t")}
    for name, expected in (("vq_refined", "session"), ("lamp", "small"), ("t2m", "small"), ("m2t", "session")):
        assert argv[name][argv[name].index("--preset") + 1] == expected, name
    assert all("--init-from" not in args for args in argv.values())


def test_lamp_init_reaches_the_lamp_step_only_and_is_a_model_setting(tmp_path):
    from training.pipeline import MODEL_SETTINGS, STEPS, PipelineConfig

    config = PipelineConfig(Path("d"), Path("b"), Path("w"), preset="mixed", lamp_init="/models/procedural")
    argv = {step.name: step.argv(config) for step in STEPS if step.argv is not None}
    assert argv["lamp"][argv["lamp"].index("--init-from") + 1] == "/models/procedural"
    assert [name for name, args in argv.items() if "--init-from" in args] == ["lamp"]
    assert "lamp_init" in MODEL_SETTINGS and config.to_dict()["lamp_init"] == "/models/procedural"
