"""`python -m training eval <target>`: evaluate a trained stage and print a markdown table.

Each target is one small function registered in TARGETS; `--json FILE` writes its figures
(docs/design.md §8 names the keys). Targets: vq (retrieval, t2m and m2t join as their stages land).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable

from training.cli.main import UserError


def _add_common(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", help="run directory of the stage to evaluate (or a bundle)")
    source.add_argument("--bundle", help="a bundle folder (e.g. models/default): its stage, as users run it")
    parser.add_argument("--data", required=True, help="data folder in the HumanML3D layout")
    parser.add_argument("--split", default="test", help="split to evaluate on (default: test)")
    parser.add_argument("--json", dest="json_path", default=None, help="also write the figures to this JSON file")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda", "mps"), default="auto")


def _provenance(weights) -> dict:
    """The evaluated weights, by path and by content: a path alone cannot tell a stale evaluation
    from a current one once the run is gone or retrained."""
    from training.infra.files import sha256_file

    return {"weights": str(weights), "weights_sha256": sha256_file(weights)}


def _write_json(path: str | None, figures: dict) -> None:
    if path is None:
        return
    from training.infra.files import atomic_write_json

    atomic_write_json(Path(path), figures)
    print(f"wrote {path}")


def open_eval_data(data: str, split: str, trained_skeleton: str):
    """The data folder's reader, checked to hold the run's skeleton and the split asked for."""
    from training.data import HumanML3DReader

    reader = HumanML3DReader(data)
    if reader.skeleton.name != trained_skeleton:
        raise ValueError(f"{data} holds {reader.skeleton.name} data; the run was trained on {trained_skeleton}")
    if split not in reader.available_splits():
        raise ValueError(f"{data} has no {split}.txt")
    return reader


def evaluate_vq_command(args: argparse.Namespace) -> int:
    from training.data import DataError, HumanML3DReader
    from training.eval.vq_metrics import evaluate_vq
    from training.infra import CheckpointError, resolve_device
    from training.stages.vq import MIN_CLIP_FRAMES, load_vq

    try:
        device = resolve_device(args.device)
        trained = load_vq(args.run, device)
        reader = HumanML3DReader(args.data)
        trained_skeleton = trained.config["data"]["skeleton"]
        if reader.skeleton.name != trained_skeleton:
            raise ValueError(
                f"{args.data} holds {reader.skeleton.name} data; the run was trained on {trained_skeleton}"
            )
        clips = [
            reader.features(clip)
            for clip in reader.clips(args.split, captions=False, min_frames=MIN_CLIP_FRAMES, max_frames=None)
        ]
        result = evaluate_vq(trained.model, clips, trained.normalizer, reader.skeleton, device=device, split=args.split)
    except (DataError, CheckpointError, ValueError) as error:
        raise UserError(str(error)) from None
    print(result.markdown())
    _write_json(
        args.json_path,
        {
            "mpjpe_mm": result.mpjpe_mm,
            "global_mpjpe_mm": result.global_mpjpe_mm,
            "recon_l1": result.recon_l1,
            "codebook_usage": result.codebook_usage,
            "perplexity": result.perplexity,
            "codes_used": result.codes_used,
            "num_codes": result.num_codes,
            "clips": result.clips,
            "frames": result.frames,
            "split": result.split,
            **_provenance(trained.weights),
        },
    )
    return 0


def _default_real_data() -> Path:
    """../shared/data/cmu_kit14 next to the repository (10 real captioned clips), when present."""
    return Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cmu_kit14"


def _add_retrieval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vq", default=None, help="VQ run to use instead of the one the LaMP run records")
    parser.add_argument("--repeats", type=int, default=20, help="draws of the test pairs for the evaluator figures")
    parser.add_argument(
        "--real",
        default=None,
        help="real clips in the HumanML3D layout with a test.txt (default: ../shared/data/cmu_kit14 "
        "when present; 'none' to skip)",
    )


def evaluate_retrieval_command(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from training.data import DataError, EvalTextMotionDataset, HumanML3DReader
    from training.eval.retrieval import evaluate_retrieval, read_generator_keys
    from training.infra import CheckpointError, resolve_device
    from training.stages.lamp import load_lamp

    if args.repeats < 1:
        raise UserError("--repeats must be at least 1")
    try:
        device = resolve_device(args.device)
        trained = load_lamp(args.run, device, vq_dir=args.vq)
        reader = open_eval_data(args.data, args.split, trained.config["data"]["skeleton"])
        max_frames = int(trained.config.get("max_frames", 196))
        base = EvalTextMotionDataset(reader, args.split, seed=0, normalizer=trained.normalizer, max_length=max_frames)

        def make_dataset(split: str, seed: int):
            return base.with_seed(seed)

        real_dataset = None
        real_dir = None if args.real == "none" else Path(args.real) if args.real else _default_real_data()
        if real_dir is not None and (real_dir / "test.txt").is_file() and reader.skeleton.name == "t2m":
            real_reader = HumanML3DReader(real_dir)
            real_dataset = EvalTextMotionDataset(
                real_reader, "test", seed=0, normalizer=trained.normalizer, max_length=max_frames
            )
        elif args.real not in (None, "none"):
            raise ValueError(f"{real_dir} has no test.txt")
        report = evaluate_retrieval(
            trained.model,
            trained.encoder,
            make_dataset,
            args.split,
            device,
            read_generator_keys(args.data),
            repeats=args.repeats,
            real_dataset=real_dataset,
        )
    except (DataError, CheckpointError, BertFolderError, ValueError) as error:
        raise UserError(str(error)) from None
    print(report.markdown())
    _write_json(args.json_path, {**report.figures, **_provenance(trained.weights)})
    return 0


def _add_t2m_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=20, help="draws of the test pairs (MoMask: 20)")
    parser.add_argument("--max-prompts", type=int, default=None, help="at most this many test prompts per repeat")
    parser.add_argument(
        "--attention",
        choices=("bidirectional", "causal"),
        default=None,
        help="attention at inference (default: the run's)",
    )
    parser.add_argument("--guidance", type=float, default=None, help="eq. 4's a (default: the run's)")
    parser.add_argument("--iterations", type=int, default=None, help="generation iterations (default: the run's)")
    # MultiModality, computed once per evaluation; the defaults (None) are evaluate_t2m's, the reference's
    parser.add_argument(
        "--mm-texts",
        type=int,
        default=None,
        help="prompts for MultiModality, once per evaluation (default 100; 0: leave it out)",
    )
    parser.add_argument(
        "--mm-generations", type=int, default=None, help="generations per prompt for MultiModality (default 30)"
    )
    parser.add_argument(
        "--mm-pairs",
        type=int,
        default=None,
        help="pairs of generations per prompt for MultiModality, fewer than --mm-generations (default 10)",
    )
    parser.add_argument(
        "--vq",
        default=None,
        metavar="RUN",
        help="decode with this VQ run instead of the recorded one (a decoder refinement of it)",
    )
    lock = parser.add_mutually_exclusive_group()
    lock.add_argument(
        "--no-foot-lock",
        dest="foot_lock",
        action="store_false",
        help="judge the generated motion fitted onto the skeleton only, its planted feet not locked "
        "(users get the lock by default)",
    )
    lock.add_argument(
        "--compare-foot-lock",
        action="store_true",
        help="judge the same generations both with the foot lock (generated) and without "
        "(generated_no_lock), with the paired differences of FID and R-Precision over the repeats",
    )
    parser.add_argument(
        "--real",
        default=None,
        help="real clips in the HumanML3D layout with a test.txt whose plausibility is the real_cmu "
        "row (default: ../shared/data/cmu_kit14 when present and the data is t2m; 'none' to skip)",
    )
    parser.add_argument(
        "--checks",
        action="store_true",
        help="also judge generations of the held-out prompts (heldout.json) with the caption checkers",
    )
    parser.add_argument(
        "--checks-samples",
        type=int,
        default=4,
        metavar="K",
        help="with --checks, also judge LaMP's pick of K samples per prompt, as generation with "
        "rank orders them (default 4; 1: the first sample only)",
    )
    parser.add_argument(
        "--m2t",
        default=None,
        metavar="RUN",
        help="LaMP-BertScore: caption the first repeat's generated and real motions with this M2T "
        "run or bundle (greedy) and BertScore them against the prompts' captions (default: off)",
    )
    parser.add_argument(
        "--bert", default=None, help="with --m2t: BertScore model folder (default: the packaged all-MiniLM-L6-v2)"
    )
    parser.add_argument("--bert-layer", type=int, default=None, help="with --m2t: BertScore layer (default: the last)")


def _lamp_bertscorer(args: argparse.Namespace, trained, device):
    """(caption_scorer, settings) for evaluate_t2m from --m2t, --bert and --bert-layer."""
    from training.eval.caption_metrics import BertScorer, lamp_bertscore
    from training.infra.files import sha256_file
    from training.stages.m2t import load_m2t

    captioner = load_m2t(args.m2t, device)
    skeleton = trained.config["data"]["skeleton"]
    if captioner.config["data"]["skeleton"] != skeleton:
        raise ValueError(
            f"the M2T run {args.m2t} was trained on {captioner.config['data']['skeleton']} data, "
            f"the T2M run on {skeleton}"
        )
    bert = BertScorer(args.bert, args.bert_layer, device=device)
    source = trained.lamp.normalizer

    def score(motion, frames, references):
        return lamp_bertscore(captioner, motion, frames, references, bert, source_normalizer=source)

    settings = {
        "m2t_run": str(Path(args.m2t).resolve()),
        "m2t_weights": str(captioner.weights),
        # the captioner's LaMP need not be the evaluator's; the figure is comparable across T2M runs
        # only for one captioner
        "same_lamp_as_evaluator": sha256_file(captioner.lamp.weights) == sha256_file(trained.lamp.weights),
        "model": str(bert.model_path),
        "layer": bert.layer,
    }
    return score, settings


def _real_plausibility_clips(real: str | None, skeleton: str) -> list | None:
    """The real clips whose plausibility `eval t2m` reports as real_cmu: each test clip of `real`
    (default ../shared/data/cmu_kit14 when present) whole, its joints (new_joints) and the contact
    channels of its features; None for 'none', for data of another skeleton than t2m (the clips are
    t2m) or when the default folder is absent."""
    from backend.motion.features import feature_layout
    from training.data import HumanML3DReader

    if real == "none":
        return None
    folder = Path(real) if real else _default_real_data()
    if not (folder / "test.txt").is_file():
        if real:
            raise ValueError(f"--real {folder}: no test.txt")
        return None
    if skeleton != "t2m":
        return None
    reader = HumanML3DReader(folder)
    if reader.skeleton.name != "t2m":
        raise ValueError(f"--real {folder} holds {reader.skeleton.name} data; real_cmu needs t2m clips")
    contacts = feature_layout("t2m").foot_contacts
    return [
        (reader.joints(clip), reader.features(clip)[:, contacts])
        for clip in reader.clips("test", captions=False, min_frames=2, max_frames=None)
    ]


def evaluate_t2m_command(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from backend.models.llm import LLMSourceError
    from training.data import DataError, EvalTextMotionDataset
    from training.eval.t2m_metrics import evaluate_t2m
    from training.infra import CheckpointError, resolve_device
    from training.stages.t2m import load_t2m

    if args.repeats < 1:
        raise UserError("--repeats must be at least 1")
    if args.checks_samples < 1:
        raise UserError("--checks-samples must be at least 1")
    if not args.m2t and (args.bert is not None or args.bert_layer is not None):
        raise UserError("--bert and --bert-layer set up LaMP-BertScore: they need --m2t RUN")
    try:
        device = resolve_device(args.device)
        trained = load_t2m(args.run, device, vq_dir=args.vq)
        reader = open_eval_data(args.data, args.split, trained.config["data"]["skeleton"])
        max_frames = int(trained.config.get("max_frames", 196))
        dataset = EvalTextMotionDataset(
            reader, args.split, seed=0, normalizer=trained.lamp.normalizer, max_length=max_frames
        )
        train_set = None
        if "train" in reader.available_splits() and args.split != "train":
            train_set = EvalTextMotionDataset(
                reader, "train", seed=0, normalizer=trained.lamp.normalizer, max_length=max_frames
            )
        caption_scorer, caption_settings = _lamp_bertscorer(args, trained, device) if args.m2t else (None, None)
        real_clips = _real_plausibility_clips(args.real, reader.skeleton.name)
        report = evaluate_t2m(
            trained,
            dataset,
            train_set,
            repeats=args.repeats,
            max_prompts=args.max_prompts,
            guidance=args.guidance,
            iterations=args.iterations,
            attention=args.attention,
            foot_lock=args.foot_lock,
            compare_foot_lock=args.compare_foot_lock,
            real_clips=real_clips,
            **{
                name: getattr(args, name)
                for name in ("mm_texts", "mm_generations", "mm_pairs")
                if getattr(args, name) is not None
            },
            caption_scorer=caption_scorer,
            caption_settings=caption_settings,
            progress=lambda message: print(message, flush=True),
        )
        if args.checks:
            from training.eval.t2m_metrics import caption_check_rates

            heldout = Path(args.data) / "heldout.json"
            if not heldout.is_file():
                raise ValueError(f"--checks needs {heldout}")
            ids = json.loads(heldout.read_text()).get("ids", [])
            report.figures["caption_checks"] = caption_check_rates(
                trained,
                reader,
                ids,
                samples=args.checks_samples,
                guidance=args.guidance,
                iterations=args.iterations,
                attention=args.attention,
            )
    except (DataError, CheckpointError, BertFolderError, LLMSourceError, ValueError) as error:
        raise UserError(str(error)) from None
    print(report.markdown())
    samples = report.figures["settings"].get("bertscore", {}).get("samples", [])
    if samples:
        print("\nLaMP-BertScore captions (generated | real motion | prompt):")
        for row in samples[:5]:
            print(f'- {row["id"]}: "{row["generated"]}" | "{row["ground_truth"]}" | "{row["prompt"]}"')
    checks = report.figures.get("caption_checks")
    if checks:
        for kind in ("single", "composition"):
            c = checks[kind]
            if c["n"]:
                ranked = (
                    f", LaMP's pick of {checks['samples']} {c['ranked']:.2f} (one of them passes: "
                    f"{c['any_sample']:.2f})"
                    if c.get("ranked") is not None
                    else ""
                )
                print(
                    f"caption checks on held-out {kind} prompts (n = {c['n']}): generated {c['generated']:.2f}"
                    f"{ranked}, real {c['ground_truth']:.2f}"
                )
    _write_json(args.json_path, {**report.figures, **_provenance(trained.weights)})
    return 0


def _add_m2t_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--beams", type=int, default=5, help="beam width of the beam-search row (default 5)")
    parser.add_argument("--beam-clips", type=int, default=200, help="clips captioned with beam search (default 200)")
    parser.add_argument("--max-clips", type=int, default=None, help="evaluate at most this many clips (default: all)")
    parser.add_argument("--batch-size", type=int, default=16, help="motions captioned at once (greedy)")
    parser.add_argument("--bert", default=None, help="BertScore model folder (default: the packaged all-MiniLM-L6-v2)")
    parser.add_argument("--bert-layer", type=int, default=None, help="BertScore layer (default: the model's last)")
    parser.add_argument("--lamp", default=None, help="LaMP run to use instead of the one the M2T run records")
    parser.add_argument(
        "--real",
        default=None,
        help="real clips with human captions in the HumanML3D layout with a test.txt (default: "
        "../shared/data/cmu_kit14 when present; 'none' to skip): captions beside references",
    )


def _real_captions(trained, real_dir: Path, beams: int) -> list[dict]:
    """Captions of the real clips' test split beside their human references (no threshold)."""
    from training.data import HumanML3DReader
    from training.eval.caption_metrics import embed_clips

    reader = HumanML3DReader(real_dir)
    clips = [clip for clip in reader.clips("test", captions=True) if clip.captions]
    if not clips:
        return []
    inputs, _ = embed_clips(trained, reader, clips)
    greedy = trained.captioner.caption(inputs, beams=1)
    beam = trained.captioner.caption(inputs, beams=beams) if beams > 1 else greedy
    return [
        {"id": clip.id, "greedy": g, "beam": b, "references": [c.text for c in clip.captions]}
        for clip, g, b in zip(clips, greedy, beam)
    ]


def evaluate_m2t_command(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from backend.models.llm import LLMSourceError
    from training.data import DataError
    from training.eval.caption_metrics import BertScorer, evaluate_m2t, read_key_actions
    from training.infra import CheckpointError, resolve_device
    from training.stages.m2t import load_m2t

    if args.beams < 1 or args.beam_clips < 1 or args.batch_size < 1:
        raise UserError("--beams, --beam-clips and --batch-size must be at least 1")
    try:
        device = resolve_device(args.device)
        trained = load_m2t(args.run, device, lamp_dir=args.lamp)
        reader = open_eval_data(args.data, args.split, trained.config["data"]["skeleton"])
        bert = BertScorer(args.bert, args.bert_layer, device=device)
        report = evaluate_m2t(
            trained,
            reader,
            args.split,
            keys=read_key_actions(args.data),
            beams=args.beams,
            beam_clips=args.beam_clips,
            batch_size=args.batch_size,
            bert=bert,
            max_clips=args.max_clips,
            progress=lambda message: print(message, flush=True),
        )
        real_dir = None if args.real == "none" else Path(args.real) if args.real else _default_real_data()
        real = []
        if real_dir is not None and (real_dir / "test.txt").is_file() and reader.skeleton.name == "t2m":
            real = _real_captions(trained, real_dir, args.beams)
        elif args.real not in (None, "none"):
            raise ValueError(f"{real_dir} has no test.txt")
    except (DataError, CheckpointError, BertFolderError, LLMSourceError, ValueError) as error:
        raise UserError(str(error)) from None
    print(report.markdown())
    for title, rows in (("Sample captions", report.samples), ("Real clips (human captions)", real)):
        if rows:
            print(f"\n{title}:")
            for row in rows:
                print(
                    f'- {row["id"]}: greedy "{row["greedy"]}" | beam "{row["beam"]}" | '
                    f'reference "{row["references"][0]}"'
                )
    headline = report.figures["beam"]
    _write_json(
        args.json_path,
        {**headline, **report.figures, "samples": report.samples, "real": real, **_provenance(trained.weights)},
    )
    return 0


def _add_real_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--cmu",
        default=None,
        help="the real CMU clips with human captions (default: ../shared/data/cmu_kit14 when present; 'none' to skip)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="generations of the test prompts (default 3)")
    parser.add_argument("--speed-samples", type=int, default=8, help="samples per style prompt (default 8)")
    parser.add_argument("--beams", type=int, default=None, help="caption beams (default: the bundle's)")
    parser.add_argument("--max-clips", type=int, default=None, help="evaluate a random subset of the test takes")
    parser.add_argument("--seed", type=int, default=0)


def evaluate_real_command(args: argparse.Namespace) -> int:
    from backend.service.engine import Engine
    from training.eval.real_motion import evaluate_real, markdown

    if args.run != getattr(args, "bundle", None):
        raise UserError("eval real takes --bundle (it runs the bundle as users do)")
    data = Path(args.data)
    if not (data / "keys").is_dir() or not (data / "test.txt").is_file():
        raise UserError(
            f"--data {data}: not a converted real data folder (keys/ and test.txt; "
            "see python -m training data bandai-namco)"
        )
    cmu = None if args.cmu == "none" else Path(args.cmu) if args.cmu else _default_real_data()
    try:
        engine = Engine(args.bundle, device=args.device, batching=False)
        report = evaluate_real(
            engine,
            data,
            cmu_dir=cmu,
            repeats=args.repeats,
            seed=args.seed,
            speed_samples=args.speed_samples,
            beams=args.beams,
            max_clips=args.max_clips,
            progress=lambda message: print(message, flush=True),
        )
    except (ValueError, OSError) as error:
        raise UserError(str(error)) from None
    print(markdown(report))
    _write_json(args.json_path, {**report, "bundle": str(args.bundle)})
    return 0


# target -> (help, evaluate function)
TARGETS: dict[str, tuple[str, Callable[[argparse.Namespace], int]]] = {
    "vq": ("reconstruction of a VQ-VAE run: MPJPE, feature L1, codebook usage, perplexity", evaluate_vq_command),
    "retrieval": (
        "motion-text retrieval of a LaMP run: R@1/2/3/5/10 and MedR (full set and batches of 32), "
        "LaMP-as-evaluator R-Precision and MM-Dist",
        evaluate_retrieval_command,
    ),
    "t2m": (
        "text-to-motion generation of a T2M run with LaMP as evaluator (MoMask's protocol): R-Precision "
        "top-1/2/3, FID, MM-Dist, Diversity, Multimodality, and with --m2t LaMP-BertScore",
        evaluate_t2m_command,
    ),
    "m2t": (
        "motion captioning of an M2T run (Table 4): BLEU@1/@4, ROUGE-L, CIDEr, BertScore, and R-Precision "
        "and MM-Dist of the captions with LaMP as evaluator; beam and greedy rows, ground truth leave-one-out",
        evaluate_m2t_command,
    ),
    "real": (
        "a bundle on held-out real motion capture (a converted Bandai Namco folder) and the real CMU clips: "
        "generation FID and R-Precision in batches of distinct pairs, plausibility, speeds by style, "
        "captions' content, side and style, retrieval",
        evaluate_real_command,
    ),
}
# target -> its own arguments, beyond the common ones
TARGET_ARGUMENTS: dict[str, Callable[[argparse.ArgumentParser], None]] = {
    "retrieval": _add_retrieval_arguments,
    "t2m": _add_t2m_arguments,
    "m2t": _add_m2t_arguments,
    "real": _add_real_arguments,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    targets = parser.add_subparsers(dest="target", required=True, metavar="TARGET")
    for name, (help_text, evaluate) in TARGETS.items():
        target_parser = targets.add_parser(name, help=help_text, description=help_text)
        _add_common(target_parser)
        if name in TARGET_ARGUMENTS:
            TARGET_ARGUMENTS[name](target_parser)
        target_parser.set_defaults(_evaluate=evaluate)


def _check_json_target(path: str | None) -> None:
    """Before the evaluation (minutes of compute): a --json FILE that could not be written."""
    from backend.files import unwritable_file_reason

    reason = None if path is None else unwritable_file_reason(path)
    if reason is not None:
        raise UserError(f"--json {path}: {reason}")


def run(args: argparse.Namespace) -> int:
    _check_json_target(getattr(args, "json_path", None))
    if getattr(args, "bundle", None):
        from backend.bundle import is_bundle_dir

        if not is_bundle_dir(args.bundle):
            raise UserError(f"--bundle {args.bundle}: not a bundle (no manifest.json)")
        args.run = args.bundle  # every loader takes a bundle where it takes a run
    return args._evaluate(args)
