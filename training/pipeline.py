"""The end-to-end pipeline: corpus -> four stages -> evaluations -> bundle -> its calibration,
resumable stage by stage.

    run_pipeline(PipelineConfig(data_dir, bundle_dir, work_dir, resume=True))

Every step is one of the documented commands (`python -m training corpus|vq|lamp|t2m|m2t|guidance|eval`,
then the bundle writer), run in this process with the same arguments a user would type, so a
bundle made by the pipeline is exactly what the stage commands make. The work folder holds one
run directory per stage, the evaluation JSON files and `pipeline.json`, the record of the finished
steps (with their time): `--resume` skips those and continues an interrupted step from its last
checkpoint, so the pipeline can run in parts.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

from backend.files import atomic_write_json

STATE_FILE = "pipeline.json"


class PipelineError(RuntimeError):
    """A step failed or the work folder does not belong to this invocation."""


@dataclass(frozen=True)
class PipelineConfig:
    data_dir: Path
    bundle_dir: Path
    work_dir: Path
    resume: bool = False
    seed: int = 0
    motions: int = 1000  # corpus size when the data folder has to be created
    skeleton: str = "t2m"
    preset: str = "small"
    device: str = "auto"
    llm: str | None = None  # the captioner's base LLM (default: the packaged SmolLM2)
    eval_repeats: int = 5  # MoMask uses 20; 5 keeps the CPU pipeline within its budget
    eval_prompts: int = 256
    progress: bool = False
    # Several data folders, each "DIR" or "DIR:WEIGHT": converted where they are a published real
    # data set (Bandai Namco), generated where empty (the corpus), then merged into data_dir.
    sources: tuple[str, ...] = ()
    # A bundle or LaMP run whose LaMP the lamp step starts from (`lamp --init-from`): real data added
    # to what a procedural bundle learned keeps that bundle's text side (its counts, say).
    lamp_init: str | None = None

    def to_dict(self) -> dict:
        return {
            k: str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
            for k, v in asdict(self).items()
        }


# A pipeline preset names each training stage's preset. Besides the stages' own (small, session,
# paper: the same in every stage), `mixed` spends a session's CPU where it measured to matter on real
# and procedural data together (docs/experiments.md): the session VQ-VAE and captioner, the small
# schedules of LaMP (whose validation was still rising at the session's 250 steps) and of T2M (5,000
# steps at lr 1e-3 passed 69% of held-out procedural singles, 2,000 steps far fewer).
STAGE_PRESETS: dict[str, dict[str, str]] = {
    **{name: {stage: name for stage in ("vq", "lamp", "t2m", "m2t")} for name in ("small", "session", "paper")},
    "mixed": {"vq": "session", "lamp": "small", "t2m": "small", "m2t": "session"},
}


def stage_preset(pipeline_preset: str, stage: str) -> str:
    """The preset `stage` (vq, vq_refined, lamp, t2m, m2t) trains with under a pipeline preset."""
    if pipeline_preset not in STAGE_PRESETS:
        raise PipelineError(f"unknown pipeline preset {pipeline_preset!r}; choose from {', '.join(STAGE_PRESETS)}")
    return STAGE_PRESETS[pipeline_preset]["vq" if stage == "vq_refined" else stage]


# Settings that change the models: a work folder made with other values is refused on --resume.
MODEL_SETTINGS = ("seed", "motions", "skeleton", "preset", "llm", "sources", "lamp_init")


@dataclass(frozen=True)
class Step:
    name: str
    argv: Callable[[PipelineConfig], list[str]] | None  # a `python -m training` command line
    action: Callable[[PipelineConfig], None] | None = None  # or work done here
    needs: tuple[str, ...] = ()  # steps whose output this one reads (what `redo` follows)


def _runs(config: PipelineConfig) -> dict[str, Path]:
    work = Path(config.work_dir)
    return {name: work / name for name in ("vq", "vq_refined", "lamp", "t2m", "m2t")}


def _eval_json(config: PipelineConfig, target: str) -> Path:
    return Path(config.work_dir) / "eval" / f"{target}.json"


def _training_argv(stage: str, builds_on: dict[str, str]) -> Callable[[PipelineConfig], list[str]]:
    def argv(config: PipelineConfig) -> list[str]:
        runs = _runs(config)
        out = runs[stage]
        args = [
            stage if stage != "vq_refined" else "vq",
            "--data",
            str(config.data_dir),
            "--out",
            str(out),
            "--preset",
            stage_preset(config.preset, stage),
            "--seed",
            str(config.seed),
            "--device",
            config.device,
        ]
        for flag, run in builds_on.items():
            args += [flag, str(runs[run])]
        if stage == "m2t" and config.llm:
            args += ["--llm", config.llm]
        if stage == "lamp" and config.lamp_init:
            args += ["--init-from", config.lamp_init]
        if not config.progress:
            args.append("--no-progress")
        if (out / "config.json").is_file():
            args.append("--resume")  # an interrupted step continues from its last checkpoint
        return args

    return argv


def _eval_argv(target: str, run: str, extra: Callable[[PipelineConfig], list[str]] = lambda c: []):
    def argv(config: PipelineConfig) -> list[str]:
        path = _eval_json(config, target)
        path.parent.mkdir(parents=True, exist_ok=True)
        return [
            "eval",
            target,
            "--run",
            str(_runs(config)[run]),
            "--data",
            str(config.data_dir),
            "--device",
            config.device,
            "--json",
            str(path),
            *extra(config),
        ]

    return argv


def _make_corpus_in(data: Path, config: PipelineConfig) -> None:
    if (data / "corpus.json").is_file() or (data / "train.txt").is_file():
        return  # an existing corpus, or a real dataset (HumanML3D, KIT-ML) in the same layout
    from training.corpus.writer import CorpusConfig, write_corpus

    corpus = CorpusConfig(motions=config.motions, seed=config.seed, skeleton=config.skeleton)
    corpus.validate()
    write_corpus(data, corpus, progress=config.progress)


def _prepared_source(path: Path, config: PipelineConfig) -> Path:
    """The HumanML3D-layout folder of one --data source: converted, generated, or as it is."""
    from training.data.bandai_namco import MANIFEST, SETS, convert

    if (path / "dataset" / SETS[0]).is_dir():
        converted = Path(config.work_dir) / "sources" / "bandai-namco"
        if not (converted / MANIFEST).is_file():
            convert(path, converted, seed=config.seed, progress=config.progress)
        return converted
    _make_corpus_in(path, config)
    return path


def _make_corpus(config: PipelineConfig) -> None:
    if not config.sources:
        _make_corpus_in(Path(config.data_dir), config)
        return
    from training.data.mix import Source, parse_source, write_mix

    sources = [parse_source(spec) for spec in config.sources]
    write_mix([Source(_prepared_source(s.path, config), s.weight) for s in sources], config.data_dir)


def _write_bundle(config: PipelineConfig) -> None:
    """Write the bundle beside the target and swap it in only when the models differ, so an
    unchanged re-run leaves the committed bundle's files untouched."""
    from backend.bundle import load_bundle
    from training.bundle_writer import write_bundle

    runs = _runs(config)
    target = Path(config.bundle_dir)
    check_bundle_target(target)
    fresh = target.parent / f".{target.name}.new"
    shutil.rmtree(fresh, ignore_errors=True)
    bundle = write_bundle(
        fresh,
        vq_run=runs["vq_refined"],
        lamp_run=runs["lamp"],
        t2m_run=runs["t2m"],
        m2t_run=runs["m2t"] if (runs["m2t"] / "config.json").is_file() else None,
    )
    _store_evaluation(config, fresh)
    if target.is_dir() and any(target.iterdir()):
        try:
            current = load_bundle(target).manifest
            # the hash covers the files; the generation defaults (a guidance chosen anew) are the manifest's
            unchanged = current.get("bundle_hash") == bundle.manifest.get("bundle_hash") and _t2m_defaults(
                current
            ) == _t2m_defaults(bundle.manifest)
        except ValueError:
            unchanged = False
        if unchanged:
            _store_evaluation(config, target)
            shutil.rmtree(fresh)
            return
        old = target.parent / f".{target.name}.old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
        os.replace(fresh, target)
        shutil.rmtree(old)
    else:
        if target.is_dir():
            target.rmdir()
        os.replace(fresh, target)


def _holds_other_files(target: Path) -> bool:
    """Whether `target` holds files that are not a LaMP bundle (so the pipeline must not replace
    it). A bundle is recognised by its manifest even when this code could not load it any more."""
    if not target.is_dir() or not any(target.iterdir()):
        return False
    try:
        manifest = json.loads((target / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return True
    return not (isinstance(manifest, dict) and "format_version" in manifest and "stages" in manifest)


def check_bundle_target(target: Path) -> None:
    """PipelineError when the bundle would replace a folder of other files (checked before any
    training, and again just before the swap)."""
    if target.exists() and not target.is_dir():
        raise PipelineError(f"--out {target} is a file, not a folder for the bundle")
    if _holds_other_files(target):
        raise PipelineError(
            f"--out {target} holds files that are not a LaMP bundle; the pipeline replaces the "
            "bundle folder as a whole, so choose a new or empty folder (or an existing bundle)"
        )


def _t2m_defaults(manifest: dict) -> dict | None:
    return manifest.get("stages", {}).get("t2m", {}).get("defaults")


def _store_evaluation(config: PipelineConfig, bundle_dir: Path) -> None:
    """Copy the evaluation JSON files, the pipeline's record and each stage's training metrics into
    the bundle's evaluation/ folder (small files), from which `python -m training report` renders."""
    work = Path(config.work_dir)
    staging = bundle_dir / ".evaluation.partial"
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "metrics").mkdir(parents=True)
    for path in sorted((work / "eval").glob("*.json")):
        shutil.copyfile(path, staging / path.name)
    if (work / STATE_FILE).is_file():
        shutil.copyfile(work / STATE_FILE, staging / STATE_FILE)
    for name, run in _runs(config).items():
        if (run / "metrics.jsonl").is_file():
            shutil.copyfile(run / "metrics.jsonl", staging / "metrics" / f"{name}.jsonl")
    final = bundle_dir / "evaluation"
    old = bundle_dir / ".evaluation.old"
    if final.exists():
        os.replace(final, old)
    os.replace(staging, final)
    shutil.rmtree(old, ignore_errors=True)


def _t2m_eval_extra(config: PipelineConfig) -> list[str]:
    # decoded as the bundle decodes: with the refined decoder; LaMP-BertScore once the captioner is trained
    runs = _runs(config)
    extra = [
        "--repeats",
        str(config.eval_repeats),
        "--max-prompts",
        str(config.eval_prompts),
        "--checks",
        "--vq",
        str(runs["vq_refined"]),
    ]
    if (runs["m2t"] / "model.safetensors").is_file():
        extra += ["--m2t", str(runs["m2t"])]
    return extra


def _guidance_argv(config: PipelineConfig) -> list[str]:
    runs = _runs(config)
    path = _eval_json(config, "t2m_guidance")
    path.parent.mkdir(parents=True, exist_ok=True)
    return [
        "guidance",
        "--run",
        str(runs["t2m"]),
        "--data",
        str(config.data_dir),
        "--vq",
        str(runs["vq_refined"]),
        "--repeats",
        str(config.eval_repeats),
        "--max-prompts",
        str(config.eval_prompts),
        "--device",
        config.device,
        "--json",
        str(path),
    ]


def _calibrate_argv(config: PipelineConfig) -> list[str]:
    # the record also goes to the work folder's eval/, from which every later step restores the
    # bundle's evaluation/; a record of an earlier bundle there names another bundle hash, so the
    # backend ignores it until this step has run on the new bundle
    path = _eval_json(config, "calibration")
    path.parent.mkdir(parents=True, exist_ok=True)
    return [
        "calibrate",
        "--bundle",
        str(config.bundle_dir),
        "--data",
        str(config.data_dir),
        "--device",
        config.device,
        "--seed",
        str(config.seed),
        "--json",
        str(path),
    ]


def _real_data_dir(config: PipelineConfig) -> Path | None:
    """The converted real data set among the sources (its held-out takes judge the bundle), if any."""
    from training.data.bandai_namco import MANIFEST

    converted = Path(config.work_dir) / "sources" / "bandai-namco"
    return converted if config.sources and (converted / MANIFEST).is_file() else None


def _evaluate_on_real_data(config: PipelineConfig) -> None:
    """`eval real` on the written bundle (as users run it), stored with the bundle's evaluations."""
    from training.cli.main import main as training_main

    real = _real_data_dir(config)
    if real is None:
        return  # trained on no converted real data set: nothing held out to judge it by
    path = _eval_json(config, "real")
    code = training_main(
        [
            "eval",
            "real",
            "--bundle",
            str(config.bundle_dir),
            "--data",
            str(real),
            "--device",
            config.device,
            "--json",
            str(path),
        ]
    )
    if code != 0:
        raise PipelineError(f"step eval_real failed (exit code {code}); fix the cause and run again with --resume")


STEPS: tuple[Step, ...] = (
    Step("corpus", None, _make_corpus),
    Step("vq", _training_argv("vq", {}), needs=("corpus",)),
    # Stage 1's decoder trains on while its encoder and codes stay fixed (`vq --refine`).
    Step("vq_refined", _training_argv("vq_refined", {"--refine": "vq"}), needs=("vq",)),
    Step("lamp", _training_argv("lamp", {"--vq": "vq"}), needs=("vq",)),
    Step("t2m", _training_argv("t2m", {"--vq": "vq", "--lamp": "lamp"}), needs=("vq", "lamp")),
    Step("m2t", _training_argv("m2t", {"--lamp": "lamp"}), needs=("lamp",)),
    Step("eval_vq", _eval_argv("vq", "vq_refined"), needs=("vq_refined",)),
    Step("eval_retrieval", _eval_argv("retrieval", "lamp"), needs=("lamp",)),
    # the default guidance is chosen on the val split, decoded as the bundle decodes
    Step("guidance_t2m", _guidance_argv, needs=("t2m", "vq_refined")),
    Step("eval_t2m", _eval_argv("t2m", "t2m", _t2m_eval_extra), needs=("t2m", "vq_refined", "m2t", "guidance_t2m")),
    Step("eval_m2t", _eval_argv("m2t", "m2t"), needs=("m2t",)),
    Step(
        "bundle",
        None,
        _write_bundle,
        needs=("vq_refined", "lamp", "t2m", "m2t", "eval_vq", "eval_retrieval", "guidance_t2m", "eval_t2m", "eval_m2t"),
    ),
    # the bundle's warning thresholds, chosen anew for every bundle written (backend.calibration)
    Step("calibrate", _calibrate_argv, needs=("bundle",)),
    Step("eval_real", None, _evaluate_on_real_data, needs=("bundle",)),
)


def steps_to_redo(names: tuple[str, ...]) -> list[str]:
    """The named steps and every step that reads their output, directly or not, in pipeline order."""
    chosen = set(names)
    for step in STEPS:  # STEPS is in dependency order, so one pass closes the set
        if chosen & set(step.needs):
            chosen.add(step.name)
    return [step.name for step in STEPS if step.name in chosen]


def forget_steps(config: PipelineConfig, names: tuple[str, ...], log: Callable[[str], None] = print) -> list[str]:
    """Mark the named steps and their dependents unfinished, so the next run trains and evaluates
    them again (after a preset change, say). A training step's run folder is kept, renamed to
    <name>.replaced-<time>, never deleted. Returns the forgotten steps."""
    state_path = Path(config.work_dir) / STATE_FILE
    if not state_path.is_file():
        raise PipelineError(f"{config.work_dir}: no earlier pipeline there to redo steps of")
    _load_state(config)  # the same checks as a run: --resume given, the same model settings
    redo = steps_to_redo(names)
    runs = _runs(config)
    stamp = time.strftime("%Y%m%d-%H%M%S")

    def forget(current: dict) -> None:
        for name in redo:
            if name in runs and runs[name].exists():
                kept = runs[name].with_name(f"{name}.replaced-{stamp}")
                os.replace(runs[name], kept)
                log(f"[pipeline] {name}: earlier run kept as {kept}")
            current["steps"].pop(name, None)

    _update_state(state_path, None, forget)
    log(f"[pipeline] to run again: {', '.join(redo)}")
    return redo


def _load_state(config: PipelineConfig) -> dict:
    path = Path(config.work_dir) / STATE_FILE
    if not path.is_file():
        return {"config": config.to_dict(), "steps": {}}
    if not config.resume:
        raise PipelineError(
            f"{config.work_dir} holds an earlier pipeline; pass --resume to continue it or choose another work folder"
        )
    state = json.loads(path.read_text())
    for key in MODEL_SETTINGS:
        was, now = state["config"].get(key), config.to_dict().get(key)
        if key == "sources":  # records older than several sources had none
            was, now = list(was or []), list(now or [])
        if was != now:
            raise PipelineError(
                f"{path}: {key} was {state['config'].get(key)!r}, now {config.to_dict().get(key)!r}; "
                "resume with the same settings or use another work folder"
            )
    return state


def _update_state(state_path: Path, state: dict | None, change: Callable[[dict], None]) -> dict:
    """Apply `change` to the record on disk (else to `state`) under a file lock and write it back,
    so that `--only` runs of other steps at the same time keep what they recorded meanwhile."""
    import fcntl

    with open(state_path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        current = json.loads(state_path.read_text()) if state_path.is_file() else state
        change(current)
        atomic_write_json(state_path, current)
    return current


def _record_step(state_path: Path, state: dict, name: str, record: dict) -> dict:
    """Add a finished step to the record on disk, merged with what others recorded meanwhile."""

    def add(current: dict) -> None:
        current["steps"][name] = record

    return _update_state(state_path, state, add)


def run_pipeline(
    config: PipelineConfig, only: tuple[str, ...] | None = None, log: Callable[[str], None] = print
) -> dict:
    """Run the steps not yet finished (all, or those in `only`); returns the state record."""
    from training.cli.main import INTERRUPTED_EXIT_CODE
    from training.cli.main import main as training_main

    if only is None or "bundle" in only:
        check_bundle_target(Path(config.bundle_dir))  # hours before the bundle step would find out
    Path(config.work_dir).mkdir(parents=True, exist_ok=True)
    state = _load_state(config)
    state_path = Path(config.work_dir) / STATE_FILE
    for step in STEPS:
        if only is not None and step.name not in only:
            continue
        if step.name in state["steps"]:
            log(f"[pipeline] {step.name}: done earlier ({state['steps'][step.name]['seconds']:.0f} s), skipped")
            continue
        start = time.monotonic()
        if step.argv is not None:
            argv = step.argv(config)
            log(f"[pipeline] {step.name}: python -m training {' '.join(argv)}")
            code = training_main(argv)
            if code == INTERRUPTED_EXIT_CODE:  # Ctrl-C in the step: the pipeline stops as interrupted too
                raise KeyboardInterrupt
            if code != 0:
                raise PipelineError(
                    f"step {step.name} failed (exit code {code}); fix the cause and run again "
                    "with --resume to continue from there"
                )
        else:
            log(f"[pipeline] {step.name}")
            step.action(config)
        seconds = time.monotonic() - start
        record = {"seconds": round(seconds, 1), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
        state = _record_step(state_path, state, step.name, record)
        if "bundle" in step.needs:  # a step after the bundle: its evaluation and record join the bundle's
            _store_evaluation(config, Path(config.bundle_dir))
        log(f"[pipeline] {step.name}: finished in {seconds / 60:.1f} min")
    return state
