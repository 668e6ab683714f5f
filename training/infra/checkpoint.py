"""Checkpoints: safetensors for tensors, JSON for everything else; never unpickled.

Layout: <dir>/step_<STEP>/ holding model.safetensors, optimizer.safetensors and state.json (step,
epoch, loader position, RNG states, optimizer scalars, and the size and SHA-256 of each tensor
file). A checkpoint is written into a temporary directory that is renamed into place only when
complete, so a kill at any moment leaves either the new checkpoint or none; older ones are
deleted only after the new one exists, so the last good checkpoint always survives.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from training.infra.files import atomic_write_json, sha256_file

MODEL_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"
_PREFIX = "step_"


class CheckpointError(Exception):
    """A checkpoint that cannot be read; the message names the file."""


@dataclass
class Checkpoint:
    path: Path
    step: int
    model: dict[str, torch.Tensor]
    optimizer: dict[str, Any] | None  # a torch optimizer state_dict, rebuilt
    state: dict[str, Any]  # the JSON state (epoch, loader position, rng, extra)


def flatten_optimizer_state(state_dict: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """A torch optimizer state_dict -> (tensors for safetensors, JSON-able remainder)."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for param_id, param_state in state_dict["state"].items():
        for key, value in param_state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{param_id}.{key}"] = value.detach().contiguous().cpu()
            else:
                scalars.setdefault(str(param_id), {})[key] = value
    return tensors, {"param_groups": state_dict["param_groups"], "scalars": scalars}


def unflatten_optimizer_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        _, param_id, key = name.split(".", 2)
        state.setdefault(int(param_id), {})[key] = value
    for param_id, values in meta.get("scalars", {}).items():
        state.setdefault(int(param_id), {}).update(values)
    groups = []
    for group in meta["param_groups"]:
        group = dict(group)
        if isinstance(group.get("betas"), list):
            group["betas"] = tuple(group["betas"])
        groups.append(group)
    return {"state": state, "param_groups": groups}


def checkpoint_path(directory: str | os.PathLike, step: int) -> Path:
    """Where the checkpoint of `step` lives (or would)."""
    return Path(directory) / f"{_PREFIX}{step:08d}"


def checkpoint_dirs(directory: str | os.PathLike) -> list[Path]:
    """Complete-looking checkpoint directories, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for entry in directory.iterdir():
        if entry.is_dir() and entry.name.startswith(_PREFIX) and entry.name[len(_PREFIX) :].isdigit():
            found.append((int(entry.name[len(_PREFIX) :]), entry))
    return [path for _, path in sorted(found)]


def remove_stale_temporaries(directory: str | os.PathLike) -> None:
    """Delete half-written checkpoints left by a killed process."""
    directory = Path(directory)
    if directory.is_dir():
        for entry in directory.iterdir():
            if entry.name.startswith(".tmp-") or entry.name.startswith(".old-"):
                shutil.rmtree(entry, ignore_errors=True)


def save_checkpoint(
    directory: str | os.PathLike,
    step: int,
    model_state: dict[str, torch.Tensor],
    optimizer_state: dict[str, Any] | None,
    state: dict[str, Any],
    keep_last: int = 2,
) -> Path:
    """Write step_<step>/ atomically and keep only the newest `keep_last` checkpoints."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    final = checkpoint_path(directory, step)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}-", dir=directory))
    try:
        tensors = {k: v.detach().contiguous().cpu() for k, v in model_state.items()}
        save_file(tensors, str(tmp / MODEL_FILE))
        files = [MODEL_FILE]
        record = dict(state, step=step)
        if optimizer_state is not None:
            opt_tensors, opt_meta = flatten_optimizer_state(optimizer_state)
            save_file(opt_tensors, str(tmp / OPTIMIZER_FILE))
            files.append(OPTIMIZER_FILE)
            record["optimizer"] = opt_meta
        record["files"] = {
            name: {"bytes": (tmp / name).stat().st_size, "sha256": sha256_file(tmp / name)} for name in files
        }
        for name in files:
            with open(tmp / name, "rb") as handle:
                os.fsync(handle.fileno())
        atomic_write_json(tmp / STATE_FILE, record)
        if final.exists():
            # Same step written again (e.g. a resumed run stopped at once): swap it out.
            trash = directory / f".old-{final.name}"
            shutil.rmtree(trash, ignore_errors=True)
            os.replace(final, trash)
            os.replace(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in checkpoint_dirs(directory)[:-keep_last] if keep_last > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _verified_tensors(path: Path, expected: dict[str, Any] | None) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} is missing")
    if expected is not None:
        size = path.stat().st_size
        if size != expected["bytes"]:
            raise CheckpointError(
                f"checkpoint file {path} is truncated or altered ({size} bytes, expected {expected['bytes']})"
            )
        if sha256_file(path) != expected["sha256"]:
            raise CheckpointError(f"checkpoint file {path} is corrupt (SHA-256 does not match {STATE_FILE})")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"checkpoint file {path} cannot be read as safetensors: {error}") from None


def load_checkpoint(path: str | os.PathLike, with_optimizer: bool = True) -> Checkpoint:
    """Read and verify one checkpoint directory; any damage raises CheckpointError naming the file."""
    path = Path(path)
    state_path = path / STATE_FILE
    try:
        state = json.loads(state_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint file {state_path} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"checkpoint file {state_path} is corrupt ({error})") from None
    if not isinstance(state, dict) or "step" not in state or "files" not in state:
        raise CheckpointError(f"checkpoint file {state_path} lacks 'step' or 'files'")
    files = state["files"]
    model = _verified_tensors(path / MODEL_FILE, files.get(MODEL_FILE))
    optimizer = None
    if with_optimizer and OPTIMIZER_FILE in files:
        tensors = _verified_tensors(path / OPTIMIZER_FILE, files[OPTIMIZER_FILE])
        optimizer = unflatten_optimizer_state(tensors, state["optimizer"])
    return Checkpoint(path=path, step=int(state["step"]), model=model, optimizer=optimizer, state=state)


def load_latest_checkpoint(
    directory: str | os.PathLike, with_optimizer: bool = True
) -> tuple[Checkpoint | None, list[str]]:
    """The newest readable checkpoint (None if there is none) and the errors of newer damaged ones.

    Raises CheckpointError if checkpoints exist but none can be read.
    """
    errors: list[str] = []
    candidates = checkpoint_dirs(directory)
    for path in reversed(candidates):
        try:
            return load_checkpoint(path, with_optimizer=with_optimizer), errors
        except CheckpointError as error:
            errors.append(str(error))
    if candidates:
        raise CheckpointError(
            "no readable checkpoint in "
            + str(directory)
            + ": "
            + "; ".join(errors)
            + ". Delete the damaged step_* directories to start again from scratch."
        )
    return None, errors
