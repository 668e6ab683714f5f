"""The default classifier-free guidance of a trained T2M run, chosen on a validation split.

The paper generates with eq. 4's a = 4 on HumanML3D (2 on KIT-ML): a value tuned for its data and
model size. `python -m training guidance` measures a few values of a on a split the model was not
trained on (FID under the run's LaMP evaluator, the same prompts and seeds for every value) and
writes the choice into the run as guidance.json. Loading the run and writing a bundle take the
default guidance from that file; a run without one keeps its config's `guidance`.

The file names the SHA-256 of the weights it was measured on, so a choice never outlives the model
it was made for: after more training it no longer applies (`StaleGuidanceChoice`).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from backend.files import sha256_file

GUIDANCE_FILE = "guidance.json"


class StaleGuidanceChoice(ValueError):
    """guidance.json was measured on other weights than the run's current ones."""


@dataclass(frozen=True)
class GuidanceChoice:
    guidance: float
    split: str
    criterion: str

    def summary(self) -> dict:
        """What a bundle manifest records of the choice."""
        return {"guidance": self.guidance, "split": self.split, "criterion": self.criterion}


def read_guidance_choice(run_dir: str | os.PathLike, weights: str | os.PathLike) -> GuidanceChoice | None:
    """The run's guidance.json, or None when it has none (then `weights` is not even read). Raises
    ValueError when the file is malformed, StaleGuidanceChoice when it was measured on other weights."""
    path = Path(run_dir) / GUIDANCE_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a JSON file ({error})") from None
    if not isinstance(record, dict):
        raise ValueError(f"{path}: expected a JSON object")
    guidance = record.get("guidance")
    if (
        isinstance(guidance, bool)
        or not isinstance(guidance, (int, float))
        or not math.isfinite(guidance)
        or guidance < 0
    ):
        raise ValueError(f"{path}: 'guidance' must be a finite number >= 0; got {guidance!r}")
    recorded = record.get("weights_sha256")
    if not isinstance(recorded, str):
        raise ValueError(f"{path}: 'weights_sha256' (the weights the choice was measured on) is missing")
    if recorded != sha256_file(Path(weights)):
        raise StaleGuidanceChoice(
            f"{path} was measured on other weights than the run's current ones: run "
            f"`python -m training guidance --run {Path(run_dir)} ...` again"
        )
    return GuidanceChoice(
        guidance=float(guidance), split=str(record.get("split", "?")), criterion=str(record.get("criterion", "?"))
    )
