"""The JSON of the motions the service answers with, written directly (joints as nested lists written
by orjson from the array, or base64 float32): validating and encoding thousands of floats the
generic way would cost more than a small model's generation.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

from fastapi.responses import Response

from backend.service.limits import JOINT_DECIMALS, JOINTS_FORMATS

if TYPE_CHECKING:
    from types import SimpleNamespace

    from numpy.typing import ArrayLike

    from backend.generation import Generation, MotionSample
    from backend.service.engine import Engine


def joints_json(joints: ArrayLike) -> str:
    """(T, J, 3) joints -> the JSON text of [T][J][3] numbers in metres, rounded to 0.01 mm.

    orjson writes the array's numbers in C, each in its shortest decimal form ("-0.01234"): no Python
    loop over the numbers, and a form the client's json.loads reads about 1.5x faster than integers
    with an exponent ("-1234e-5"), which is most of what the list format costs over base64."""
    import numpy as np
    import orjson

    array = np.round(np.asarray(joints, dtype=np.float64), JOINT_DECIMALS)
    array = np.ascontiguousarray(array.reshape(len(array), -1, 3))
    if not np.isfinite(array).all():
        raise ValueError("joints hold non-finite numbers, which JSON cannot carry")
    return orjson.dumps(array, option=orjson.OPT_SERIALIZE_NUMPY).decode("ascii")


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
