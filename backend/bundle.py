"""Model bundles: the trained stages in one self-checking directory, read and verified.

    load_bundle(path) -> Bundle   (checks everything; raises BundleError naming what is wrong)
    load_bundle(path, allow_broken_stages=True)   (what the engine does: a damaged t2m or m2t stage is
                                  left out and listed in Bundle.broken; only what needs it fails)
    load_vq_model / load_lamp_model / load_t2m_model / load_length_estimator(bundle, device)
    load_m2t_model(bundle, lamp_model=None, device="cpu", cache_dir=None) -> Captioner

Layout (format version 1):

    manifest.json   format version, skeleton, fps, dims, normalisation files, per stage its config,
                    weights file and SHA-256, the base BERT's source, the code version, the bundle hash
    mean.npy std.npy  the normalisation the models were trained with (effective std)
    vq/   config.json model.safetensors
    lamp/ config.json model.safetensors   (without the frozen word embeddings: they are referenced
                                          from the BERT, whose tensor hash the manifest records);
          stored as float16 (loaded back as float32) when the writer's probe finds the retrieval
          embeddings within the writer's FP16_MAX_COSINE_LOSS of float32 (manifest: dtype, fp16_probe),
          else float32
    t2m/  config.json model.safetensors        (optional) the masked token transformer, plus
          length_estimator.safetensors length_estimator.json when the run trained one; the manifest
          lists every file with its SHA-256 and the generation defaults (guidance, iterations)
    m2t/  config.json model.safetensors        (optional) the captioner's projection + LoRA adapter only;
          the base LLM is referenced by the manifest's stages.m2t.llm (package name + version for the
          packaged SmolLM2, else a path) with its SHA-256 (of the file, or of a folder's files), never
          copied. The m2t run must have been trained on this bundle's LaMP weights.
    evaluation/  (optional) the pipeline's evaluations and calibration.json, the warning thresholds
          (backend.calibration): not covered by the bundle hash, rewritten whenever the bundle is
          evaluated or calibrated again without its models changing

Bundles are written from training's run folders by training/bundle_writer.py (`python -m training
bundle`): the backend only reads bundles, never runs. Only safetensors and .npy (allow_pickle=False)
are read: nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.files import read_json, sha256_file
from backend.motion.normalize import Normalizer
from backend.motion.skeleton import get_skeleton

if TYPE_CHECKING:
    import torch

    from backend.models.lamp import LampModel
    from backend.models.length_estimator import LengthEstimator
    from backend.models.m2t import Captioner
    from backend.models.t2m import MaskedTokenTransformer
    from backend.models.vqvae import VQVAE

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CONFIG = "config.json"
WEIGHTS = "model.safetensors"
MEAN = "mean.npy"
STD = "std.npy"
REQUIRED_STAGES = ("vq", "lamp")
OPTIONAL_STAGES = ("t2m", "m2t")
LENGTH_WEIGHTS = "length_estimator.safetensors"
LENGTH_CONFIG = "length_estimator.json"


class BundleError(ValueError):
    """A bundle (or a run it is written from) is missing a file or does not match itself."""


# -- small file helpers -------------------------------------------------------------------------
def is_bundle_dir(path: str | os.PathLike) -> bool:
    """Whether `path` is a bundle folder (it has a manifest), as opposed to a stage run."""
    return (Path(path) / MANIFEST).is_file()


def tensor_sha256(tensor: torch.Tensor) -> str:
    """Hash of a tensor's float32 values (shape included), independent of device and layout."""
    array = tensor.detach().to("cpu").float().contiguous().numpy()
    digest = hashlib.sha256(repr(array.shape).encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


# -- the loaded bundle --------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    name: str
    config: dict  # the stage's model config (config.json)
    weights: Path
    sha256: str
    extra: dict  # stage-specific manifest fields (e.g. lamp: max_frames, referenced tensors)
    files: dict[str, Path] = None  # further verified files of the stage by role (t2m: length estimator)

    def file(self, role: str) -> Path | None:
        return (self.files or {}).get(role)


@dataclass(frozen=True)
class Bundle:
    path: Path
    manifest: dict
    stages: dict[str, Stage]
    broken: dict[str, str] = field(default_factory=dict)  # optional stages listed but unusable: why

    @property
    def hash(self) -> str:
        return self.manifest["bundle_hash"]

    @property
    def skeleton(self) -> str:
        return self.manifest["skeleton"]

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @property
    def feature_dim(self) -> int:
        return int(self.manifest["dims"]["features"])

    @property
    def num_joints(self) -> int:
        return int(self.manifest["dims"]["joints"])

    def generation_defaults(self) -> dict:
        """{guidance, iterations, max_frames} of the t2m stage (from the run it was written from)."""
        stage = self.stages["t2m"]
        defaults = stage.extra.get("defaults", {})
        return {
            "guidance": float(defaults.get("guidance", stage.config.get("guidance", 4.0))),
            "iterations": int(defaults.get("iterations", stage.config.get("iterations", 10))),
            "max_frames": int(stage.extra.get("max_frames", 196)),
        }

    def stage_run_config(self, name: str) -> dict:
        """Stage `name` described as its run's config.json would be (stage, model config, skeleton,
        max_frames) plus the bundle it came from, for the code that evaluates stage runs."""
        stage = self.stages[name]
        return {
            "stage": name,
            "model": stage.config,
            "max_frames": int(stage.extra.get("max_frames", 196)),
            "data": {"skeleton": self.skeleton},
            "bundle": str(self.path),
            "bundle_hash": self.hash,
        }

    @property
    def bert_source(self) -> dict:
        return self.manifest["bert"]

    def has_stage(self, name: str) -> bool:
        return name in self.stages

    def normalizer(self) -> Normalizer:
        files = self.manifest["normalization"]
        return Normalizer.from_files(self.path / files["mean"]["file"], self.path / files["std"]["file"], self.skeleton)

    def info(self) -> dict:
        """What the bundle holds, for `info` and /v1/health."""
        return {
            "path": str(self.path),
            "format_version": self.manifest["format_version"],
            "bundle_hash": self.hash,
            "skeleton": self.skeleton,
            "fps": self.fps,
            "dims": self.manifest["dims"],
            "stages": sorted(self.stages),
            "missing_stages": [s for s in OPTIONAL_STAGES if s not in self.stages and s not in self.broken],
            "broken_stages": dict(self.broken),
            "bert": self.bert_source,
            **({"llm": self.stages["m2t"].extra.get("llm")} if "m2t" in self.stages else {}),
            "code_version": self.manifest.get("code_version"),
            "terms": self.manifest.get("training_data", {}).get(
                "summary", "not recorded (a bundle written before its terms were): see its LICENSE, if any"
            ),
        }


def stage_digest(entry: dict) -> str:
    """What the bundle hash covers of one stage: weights, config and any further files."""
    digest = entry["sha256"] + ":" + entry["config_sha256"]
    for role, file in sorted(entry.get("files", {}).items()):
        digest += f":{role}={file['sha256']}"
    if "llm" in entry:  # a captioner is only what it is on its base LLM
        digest += f":llm={entry['llm'].get('sha256')}"
    return digest


def bundle_hash(stage_hashes: dict[str, str], normalization_hashes: dict[str, str]) -> str:
    """One hash over every content file: stage weights, stage configs and normalisation."""
    digest = hashlib.sha256()
    for key, value in sorted(
        {
            **{f"stage:{k}": v for k, v in stage_hashes.items()},
            **{f"norm:{k}": v for k, v in normalization_hashes.items()},
        }.items()
    ):
        digest.update(f"{key}={value}\n".encode())
    return digest.hexdigest()


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def load_bundle(path: str | os.PathLike, allow_broken_stages: bool = False) -> Bundle:
    """Read and verify a bundle: format version, every file present, hashes and dims consistent.
    With `allow_broken_stages` (the engine's way: the service and the command line) an optional
    stage (t2m, m2t) that fails its checks is left out and listed in `Bundle.broken` with the reason,
    so that only what needs it fails; otherwise any failing stage is a BundleError."""
    path = Path(path)
    if not path.is_dir():
        raise BundleError(f"bundle folder not found: {path}")
    manifest = read_json(path / MANIFEST, BundleError, require_object=True)
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise BundleError(f"{path / MANIFEST}: unknown format_version {version!r} (this code reads {FORMAT_VERSION})")
    for key in ("skeleton", "fps", "dims", "normalization", "stages", "bert", "bundle_hash"):
        if key not in manifest:
            raise BundleError(f"{path / MANIFEST}: missing field '{key}'")
    try:
        skeleton = get_skeleton(manifest["skeleton"])
    except (KeyError, ValueError) as error:
        raise BundleError(f"{path / MANIFEST}: unknown skeleton {manifest['skeleton']!r} ({error})") from None
    dims = manifest["dims"]
    if dims.get("features") != skeleton.feature_dim or dims.get("joints") != skeleton.num_joints:
        raise BundleError(
            f"{path / MANIFEST}: dims {dims} do not match skeleton {skeleton.name!r} "
            f"(features {skeleton.feature_dim}, joints {skeleton.num_joints})"
        )

    normalization_hashes = {}
    for role in ("mean", "std"):
        entry = manifest["normalization"].get(role)
        if not isinstance(entry, dict) or "file" not in entry or "sha256" not in entry:
            raise BundleError(f"{path / MANIFEST}: normalization.{role} must name a file and its sha256")
        file = _verified_file(
            path / entry["file"],
            entry["sha256"],
            missing="normalisation file missing",
            mismatch="hash mismatch (the file changed after the bundle was written)",
        )
        array = np.load(file, allow_pickle=False)
        if array.shape != (skeleton.feature_dim,):
            raise BundleError(f"{file}: shape {array.shape}, expected ({skeleton.feature_dim},) (dims mismatch)")
        normalization_hashes[role] = entry["sha256"]

    stages: dict[str, Stage] = {}
    broken: dict[str, str] = {}
    for name in REQUIRED_STAGES:
        if name not in manifest["stages"]:
            raise BundleError(f"{path / MANIFEST}: required stage '{name}' missing")
    for name, entry in manifest["stages"].items():
        if name not in REQUIRED_STAGES + OPTIONAL_STAGES:
            raise BundleError(f"{path / MANIFEST}: unknown stage '{name}'")
        try:
            stages[name] = _verified_stage(path, name, entry)
        except BundleError as error:
            if name in REQUIRED_STAGES or not allow_broken_stages:  # everything needs vq and lamp
                raise
            broken[name] = str(error)  # only what needs this stage is refused (Engine.require_stage)

    vq, lamp = stages["vq"].config, stages["lamp"].config
    if vq.get("input_dim") != skeleton.feature_dim:
        raise BundleError(
            f"{path / 'vq' / CONFIG}: input_dim {vq.get('input_dim')} != features {skeleton.feature_dim} (dims mismatch)"
        )
    for key in ("code_dim", "num_codes"):
        if lamp.get(key) != vq.get(key):
            raise BundleError(
                f"{path / 'lamp' / CONFIG}: {key} {lamp.get(key)} != VQ {key} {vq.get(key)} (dims mismatch)"
            )

    for name, check in (("t2m", _check_t2m), ("m2t", _check_m2t)):
        if name in stages:
            try:
                check(path, stages[name], vq, lamp)
            except BundleError as error:
                if not allow_broken_stages:
                    raise
                broken[name] = str(error)
                del stages[name]
    try:
        digests = {n: stage_digest(manifest["stages"][n]) for n in manifest["stages"]}
    except (KeyError, TypeError) as error:
        raise BundleError(f"{path / MANIFEST}: a stage entry lacks its hashes ({error})") from None
    # over every stage the manifest lists, usable or not: the hash names the bundle as it was written
    expected = bundle_hash(digests, normalization_hashes)
    if expected != manifest["bundle_hash"]:
        raise BundleError(f"{path / MANIFEST}: bundle_hash does not match the bundle's files")
    return Bundle(path=path.resolve(), manifest=manifest, stages=stages, broken=broken)


def _verified_file(file: Path, sha256: str | None, missing: str, mismatch: str) -> Path:
    """`file`, once it is found to exist and to hold the content the manifest lists for it (its
    SHA-256); otherwise BundleError "{file}: {missing}" or "{file}: {mismatch}"."""
    if not file.is_file():
        raise BundleError(f"{file}: {missing}")
    if sha256_file(file) != sha256:
        raise BundleError(f"{file}: {mismatch}")
    return file


def _verified_stage(path: Path, name: str, entry: Any) -> Stage:
    """One stage's entry, its files present and their hashes right; BundleError otherwise."""
    if not isinstance(entry, dict):
        raise BundleError(f"{path / MANIFEST}: stages.{name} must be an object")
    config_file, weights_file = path / name / CONFIG, path / entry.get("file", f"{name}/{WEIGHTS}")
    if not config_file.is_file():
        raise BundleError(f"{config_file}: stage '{name}' file missing")
    try:
        _verified_file(
            weights_file,
            entry.get("sha256"),
            missing=f"stage '{name}' file missing",
            mismatch=f"hash mismatch for stage '{name}'",
        )
        config = read_json(config_file, BundleError, require_object=True)
    except OSError as error:
        raise BundleError(f"{weights_file}: stage '{name}' cannot be read ({error})") from None
    if config_hash(config) != entry.get("config_sha256"):
        raise BundleError(f"{config_file}: hash mismatch for stage '{name}' config")
    files = {}
    for role, listed in entry.get("files", {}).items():
        if not isinstance(listed, dict) or "file" not in listed or "sha256" not in listed:
            raise BundleError(f"{path / MANIFEST}: stages.{name}.files.{role} must name a file and its sha256")
        files[role] = _verified_file(
            path / listed["file"],
            listed["sha256"],
            missing=f"stage '{name}' file ({role}) missing",
            mismatch=f"hash mismatch for stage '{name}' ({role})",
        )
    extra = {k: v for k, v in entry.items() if k not in ("file", "sha256", "config_sha256", "files")}
    return Stage(name=name, config=config, weights=weights_file, sha256=entry["sha256"], extra=extra, files=files)


def _check_t2m(path: Path, stage: Stage, vq: dict, lamp: dict) -> None:
    t2m = stage.config
    if t2m.get("num_codes") != vq.get("num_codes"):
        raise BundleError(
            f"{path / 't2m' / CONFIG}: num_codes {t2m.get('num_codes')} != VQ num_codes "
            f"{vq.get('num_codes')} (dims mismatch)"
        )


def _check_m2t(path: Path, stage: Stage, vq: dict, lamp: dict) -> None:
    if stage.config.get("num_queries") != lamp.get("num_queries"):
        raise BundleError(
            f"{path / 'm2t' / CONFIG}: num_queries {stage.config.get('num_queries')} != LaMP "
            f"num_queries {lamp.get('num_queries')} (dims mismatch)"
        )
    llm = stage.extra.get("llm")
    if not isinstance(llm, dict) or "sha256" not in llm or not ("package" in llm or "path" in llm):
        raise BundleError(f"{path / MANIFEST}: stages.m2t.llm must name the base LLM (package or path) and its sha256")


# -- loading the models -------------------------------------------------------------------------
def load_safetensors(path: Path) -> dict:
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as error:  # safetensors raises several types for damaged files
        raise BundleError(f"{path} cannot be read as safetensors: {error}") from None


def bert_path_for(bundle: Bundle) -> str:
    """The LampConfig.bert_path that reaches the bundle's BERT ("" = the packaged MiniLM)."""
    source = bundle.bert_source
    if "package" in source:
        try:
            installed = importlib.metadata.version(source["package"])
        except importlib.metadata.PackageNotFoundError:
            raise BundleError(
                f"the bundle's BERT comes from package {source['package']}=={source['version']}, which is not installed"
            ) from None
        if installed != source["version"]:
            raise BundleError(
                f"the bundle's BERT is {source['package']}=={source['version']}, but {installed} is installed"
            )
        return ""
    bert = Path(source["path"])
    if not bert.is_dir():
        raise BundleError(f"the bundle's BERT folder is missing: {bert}")
    return str(bert)


def load_vq_model(bundle: Bundle, device: torch.device | str = "cpu") -> VQVAE:
    from backend.models.vqvae import VQVAE, VQVAEConfig

    stage = bundle.stages["vq"]
    model = VQVAE(VQVAEConfig.from_dict(stage.config))
    try:
        model.load_state_dict(load_safetensors(stage.weights))
    except RuntimeError as error:
        raise BundleError(f"{stage.weights}: weights do not match vq/config.json ({error})") from None
    return model.to(device).eval()


def load_lamp_model(bundle: Bundle, device: torch.device | str = "cpu") -> LampModel:
    from backend.models.lamp import LampConfig, LampModel

    stage = bundle.stages["lamp"]
    config = LampConfig.from_dict({**stage.config, "bert_path": bert_path_for(bundle)})
    model = LampModel.from_bert(config)
    # float16 storage (stage.extra["dtype"]) halves the file; the model always computes in float32
    state = {k: v.float() if v.is_floating_point() else v for k, v in load_safetensors(stage.weights).items()}
    try:
        model.load_bundle_state_dict(state)
    except (RuntimeError, ValueError) as error:
        raise BundleError(f"{stage.weights}: weights do not match lamp/config.json ({error})") from None
    state = model.state_dict()
    for name, digest in stage.extra.get("referenced", {}).items():
        if tensor_sha256(state[name]) != digest:
            raise BundleError(f"the BERT's {name} differs from the one the LaMP stage was trained with")
    return model.to(device).eval()


def load_t2m_model(bundle: Bundle, device: torch.device | str = "cpu") -> MaskedTokenTransformer:
    from backend.models.t2m import MaskedTokenTransformer, T2MConfig

    stage = bundle.stages["t2m"]
    try:
        model = MaskedTokenTransformer(T2MConfig.from_dict(stage.config))
    except (TypeError, ValueError) as error:
        raise BundleError(f"{bundle.path / 't2m' / CONFIG}: {error}") from None
    try:
        model.load_state_dict(load_safetensors(stage.weights))
    except RuntimeError as error:
        raise BundleError(f"{stage.weights}: weights do not match t2m/config.json ({error})") from None
    return model.to(device).eval()


def load_length_estimator(bundle: Bundle, device: torch.device | str = "cpu") -> LengthEstimator | None:
    """The t2m stage's length estimator, or None when the run trained none."""
    from backend.models.length_estimator import LengthEstimator, LengthEstimatorConfig

    stage = bundle.stages["t2m"]
    weights, config_file = stage.file("length_estimator"), stage.file("length_estimator_config")
    if weights is None or config_file is None:
        return None
    try:
        record = read_json(config_file, BundleError, require_object=True)
        estimator = LengthEstimator(LengthEstimatorConfig.from_dict(record["config"]))
        estimator.load_state_dict(load_safetensors(weights))
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise BundleError(f"{weights}: the length estimator does not load ({error})") from None
    return estimator.to(device).eval()


# -- the captioner's base LLM --------------------------------------------------------------------
def folder_sha256(folder: Path) -> str:
    """One hash over a folder's files (relative names and contents; hidden files skipped)."""
    digest = hashlib.sha256()
    for file in sorted(p for p in Path(folder).rglob("*") if p.is_file()):
        relative = file.relative_to(folder)
        if any(part.startswith(".") for part in relative.parts):
            continue
        digest.update(f"{relative.as_posix()}={sha256_file(file)}\n".encode())
    return digest.hexdigest()


def llm_file_sha256(path: Path) -> str:
    return folder_sha256(path) if path.is_dir() else sha256_file(path)


def packaged_llm_file() -> Path:
    from backend.models.llm import LLMSourceError, default_gguf_path

    try:
        return default_gguf_path()
    except LLMSourceError as error:
        raise BundleError(str(error)) from None


def llm_source_for(bundle: Bundle) -> str:
    """The M2TConfig.llm that reaches the bundle's base LLM ("" = the packaged SmolLM2), after
    checking that it is the very LLM the captioner was trained on (version and SHA-256)."""
    source = bundle.stages["m2t"].extra["llm"]
    if "package" in source:
        try:
            installed = importlib.metadata.version(source["package"])
        except importlib.metadata.PackageNotFoundError:
            raise BundleError(
                f"the bundle's captioner LLM comes from package {source['package']}=="
                f"{source.get('version')}, which is not installed"
            ) from None
        if installed != source.get("version"):
            raise BundleError(
                f"the bundle's captioner LLM is {source['package']}=={source.get('version')}, "
                f"but {installed} is installed"
            )
        file = packaged_llm_file()
        if sha256_file(file) != source["sha256"]:
            raise BundleError(
                f"{file}: the packaged LLM differs from the one the captioner was trained on (SHA-256 differs)"
            )
        return ""
    path = Path(source["path"])
    if not path.exists():
        raise BundleError(f"the bundle's captioner LLM is missing: {path}")
    if llm_file_sha256(path) != source["sha256"]:
        raise BundleError(f"{path}: the LLM differs from the one the captioner was trained on (SHA-256 differs)")
    return str(path)


def load_m2t_model(
    bundle: Bundle,
    lamp_model: LampModel | None = None,
    device: torch.device | str = "cpu",
    cache_dir: str | os.PathLike | None = None,
) -> Captioner:
    """The m2t stage's Captioner on the bundle's base LLM (checked), in eval mode; with `lamp_model`
    (the bundle's LaMP) it captions VQ features directly."""
    from backend.models.llm import LLMSourceError
    from backend.models.m2t import M2TConfig, load_captioner

    stage = bundle.stages["m2t"]
    try:
        config = M2TConfig.from_dict({**stage.config, "llm": llm_source_for(bundle)})
    except (TypeError, ValueError) as error:
        if isinstance(error, BundleError):
            raise
        raise BundleError(f"{bundle.path / 'm2t' / CONFIG}: {error}") from None
    try:
        return load_captioner(config, stage.weights, lamp_model=lamp_model, device=device, cache_dir=cache_dir)
    except LLMSourceError as error:
        raise BundleError(f"the captioner's LLM does not load: {error}") from None
    except ValueError as error:
        raise BundleError(f"{stage.weights}: the captioner does not load ({error})") from None
