"""The JSON of the motions the service answers with, written directly (joints as nested lists by one
printf of a cached template, or base64 float32): validating and encoding thousands of floats the
generic way would cost more than a small model's generation.
"""

from __future__ import annotations

import functools
import json
from typing import TYPE_CHECKING

from fastapi.responses import Response

from backend.service.limits import JOINT_DECIMALS, JOINTS_FORMATS, MAX_FRAMES

if TYPE_CHECKING:
    from types import SimpleNamespace

    from numpy.typing import ArrayLike

    from backend.generation import Generation, MotionSample
    from backend.service.engine import Engine


@functools.lru_cache(maxsize=64)
def _joints_template(frames: int, joints: int) -> str:
    """The printf template of the JSON text of (frames, joints, 3) numbers in units of 1e-5 m."""
    point = f"[%de-{JOINT_DECIMALS},%de-{JOINT_DECIMALS},%de-{JOINT_DECIMALS}]"
    frame = "[" + ",".join([point] * joints) + "]"
    return "[" + ",".join([frame] * frames) + "]"


def joints_json(joints: ArrayLike) -> str:
    """(T, J, 3) joints -> the JSON text of [T][J][3] numbers in metres, rounded to 0.01 mm.

    Written as integers in units of 1e-5 with an exponent ("-123e-5", valid JSON numbers), all of
    them by one printf-style format of a cached template: no Python loop over the numbers (float
    repr, or formatting point by point, would cost more than the rest of the HTTP exchange)."""
    import numpy as np

    units = np.round(np.asarray(joints, dtype=np.float64) * 10**JOINT_DECIMALS).astype(np.int64)
    units = units.reshape(len(units), -1, 3)
    frames, count = units.shape[0], units.shape[1]
    if frames <= MAX_FRAMES:
        return _joints_template(frames, count) % tuple(units.ravel().tolist())
    # Sequences and paths run to thousands of frames: a cached template of that size would be
    # megabytes per length, so long motions are written a frame at a time from the one-frame template.
    frame = _joints_template(1, count)[1:-1]
    return "[" + ",".join(frame % tuple(row) for row in units.reshape(frames, -1).tolist()) + "]"


def joints_base64(joints: ArrayLike) -> tuple[str, list[int]]:
    """(T, J, 3) joints -> (base64 of their little-endian float32 bytes in C order, [T, J, 3])."""
    import base64

    import numpy as np

    array = np.ascontiguousarray(joints, dtype="<f4")
    return base64.b64encode(array.tobytes()).decode("ascii"), list(array.shape)


def _sample_json(sample: MotionSample | SimpleNamespace, joints_format: str) -> str:
    extra = "" if sample.match is None else f',"match":{float(sample.match):.6f}'
    if sample.fit is not None:
        extra += ',"fit":' + json.dumps({k: round(float(v), 6) for k, v in sample.fit.items()})
    if joints_format == "base64":
        data, shape = joints_base64(sample.joints)
        return f'{{"seed":{int(sample.seed)},"joints":"{data}","shape":{json.dumps(shape)}{extra}}}'
    return f'{{"seed":{int(sample.seed)},"joints":{joints_json(sample.joints)}{extra}}}'


def _generation_response(
    engine: Engine, generation: Generation, joints_format: str = "list", count_hold: dict | None = None
) -> Response:
    if joints_format not in JOINTS_FORMATS:
        raise ValueError(f"joints_format must be one of {JOINTS_FORMATS}; got {joints_format!r}")
    head = json.dumps(
        {
            "fps": engine.bundle.fps,
            "frames": generation.frames,
            "text": generation.text,
            "guidance": generation.guidance,
            "iterations": generation.iterations,
            "foot_lock": generation.foot_lock,
            "joints_format": joints_format,
            "match_threshold": engine.calibration.match_threshold,
            **({"count_hold": count_hold} if count_hold is not None else {}),
        }
    )
    samples = ",".join(_sample_json(s, joints_format) for s in generation.samples)
    return Response(content=head[:-1] + f',"samples":[{samples}]}}', media_type="application/json")
