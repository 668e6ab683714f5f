""" "The model may not know this motion" and "no close match" in Blender: every generated action
keeps LaMP's match to its prompt ("lamp_match") and the bundle's calibrated threshold it was made
under; the panel warns below it, a text search below the search threshold says so, and the batch
summary warns too. Against a real backend on a tiny random bundle calibrated by hand: a match
threshold of 2.0 (above any cosine: every motion is warned about) and a search threshold between
the best scores of two texts."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

REPO = Path(__file__).resolve().parents[2]
WARNING = "The model may not know this motion"
TEXTS = ("a person walks", "a man waves")


class Layout:
    """Records the labels a panel draws; every other call is accepted and returns the recorder."""

    def __init__(self):
        self.labels = []

    def label(self, text="", **kwargs):
        self.labels.append(text)
        return self

    def __getattr__(self, name):
        return lambda *args, **kwargs: self


def _labels(bpy, panel_class) -> str:
    """The panel's labels as one text (a long one is wrapped over several labels)."""
    layout = Layout()
    panel_class.draw(SimpleNamespace(layout=layout), bpy.context)
    return " ".join(layout.labels)


@pytest.fixture(scope="module")
def calibrated(tiny_backend_files, tmp_path_factory):
    # (tiny_backend_files skips without torch: the tests without a backend still run under bpy 4.2)
    from backend.calibration import write_calibration
    from backend.library import build_from_humanml3d
    from backend.service.engine import Engine
    from lamp_blender.backend_process import BackendProcess
    from tests.backend.bundle_helpers import write_tiny_humanml3d
    from tests.lamp_blender.backend_helpers import backend_config

    root = tmp_path_factory.mktemp("calibrated_backend")
    bundle = Path(shutil.copytree(tiny_backend_files[0], root / "bundle"))
    engine = Engine(bundle, device="cpu")
    library = build_from_humanml3d(write_tiny_humanml3d(root / "data", count=6), root / "libraries" / "clips", engine)
    best = {text: library.search_text(engine, text, k=1)[0].score for text in TEXTS}
    far, close = sorted(TEXTS, key=best.get)
    assert best[close] > best[far]
    write_calibration(
        bundle,
        {
            "bundle_hash": engine.bundle.hash,
            "match": {"threshold": 2.0},
            "search": {"threshold": (best[far] + best[close]) / 2},
        },
    )
    process = BackendProcess(backend_config(bundle, root / "libraries"))
    process.start()
    yield SimpleNamespace(process=process, bundle=bundle, close=close, far=far)
    process.stop()


@pytest.fixture
def session(calibrated):
    from lamp_blender.session import SESSION

    SESSION.adopt(calibrated.process)
    yield calibrated
    SESSION.detach()


def test_generated_actions_keep_their_match_and_the_panel_warns_below_the_threshold(bpy, session):
    from lamp_blender import motions, panel

    settings = bpy.context.scene.lamp
    settings.prompt, settings.seconds, settings.samples, settings.seed = "a person walks", 1.6, 2, 4
    settings.rank_samples = False
    assert bpy.ops.lamp.generate() == {"FINISHED"}
    answer = session.process.client.generate("a person walks", seconds=1.6, seed=4, samples=2)
    assert answer["match_threshold"] == 2.0
    for sample in answer["samples"]:
        action = bpy.data.actions[f"a person walks #{sample['seed']}"]
        assert action["lamp_match"] == pytest.approx(sample["match"], abs=1e-5)
        assert action["lamp_match_threshold"] == 2.0
        assert motions.low_match(action) == (pytest.approx(sample["match"], abs=1e-5), 2.0)
    labels = _labels(bpy, panel.LAMP_PT_main)
    assert WARNING in labels and "below 2.00" in labels
    # an in-between keeps its answer's match but is not judged: the threshold is calibrated on whole
    # generations, and an edit's match also scores the kept frames its prompt does not describe
    settings.inbetween_first, settings.inbetween_last = 8, 20
    assert bpy.ops.lamp.inbetween() == {"FINISHED"}
    edited = bpy.context.active_object.animation_data.action
    assert isinstance(edited["lamp_match"], float) and "lamp_match_threshold" not in edited.keys()
    assert motions.low_match(edited) is None and WARNING not in _labels(bpy, panel.LAMP_PT_main)


def test_no_warning_at_or_above_the_threshold_nor_without_one(bpy):
    from lamp_blender import action_compat, motions, panel

    assert bpy.ops.lamp.create_armature() == {"FINISHED"}
    obj = bpy.context.active_object
    action = bpy.data.actions.new("made by hand")
    action_compat.assign(obj, action)
    assert motions.low_match(action) is None and WARNING not in _labels(bpy, panel.LAMP_PT_main)
    action["lamp_match"] = 0.30  # a bundle that was not calibrated: no threshold stored
    assert motions.low_match(action) is None and WARNING not in _labels(bpy, panel.LAMP_PT_main)
    action["lamp_match_threshold"] = 0.30  # at the threshold is not below it
    assert motions.low_match(action) is None and WARNING not in _labels(bpy, panel.LAMP_PT_main)
    action["lamp_match"] = 0.29
    assert motions.low_match(action) == (pytest.approx(0.29), pytest.approx(0.30))
    assert WARNING in _labels(bpy, panel.LAMP_PT_main)
    assert "may not know this motion" in motions.match_warning([action]) and motions.match_warning([]) is None


def test_answers_whose_matches_do_not_fit_are_refused(bpy):
    import numpy as np

    from lamp_blender import motions

    with pytest.raises(ValueError, match="not a number"):
        motions.sample_matches({"samples": [{"seed": 0, "match": "high"}]})
    assert motions.sample_matches({"samples": [{"seed": 0}, {"seed": 1, "match": 0.5}]}) == [None, 0.5]
    assert motions.match_threshold({"match_threshold": None}) is None
    joints = np.zeros((8, 22, 3))
    joints[:, :, 1] = np.linspace(0.0, 1.7, 22)
    with pytest.raises(ValueError, match="2 matches for 1 samples"):
        motions.apply_samples(bpy.context, None, [(0, joints)], "a person stands", {}, matches=[0.1, 0.2])
    assert not bpy.data.actions  # nothing was written


def test_a_text_search_without_a_close_match_says_so(bpy, session):
    from lamp_blender import panel

    settings = bpy.context.scene.lamp
    settings.library, settings.k = "clips", 3
    settings.search_text = session.far
    assert bpy.ops.lamp.search() == {"FINISHED"}
    assert settings.no_close_match and len(settings.hits) == 3
    assert "No close match in the library" in _labels(bpy, panel.LAMP_PT_library)
    settings.search_text = session.close
    assert bpy.ops.lamp.search() == {"FINISHED"}
    assert not settings.no_close_match and "No close match" not in _labels(bpy, panel.LAMP_PT_library)


def _batch(bundle: Path, tmp_path: Path, name: str) -> tuple[subprocess.CompletedProcess, dict]:
    summary = tmp_path / f"{name}.json"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "LAMP_BACKEND_PYTHON": sys.executable}
    completed = subprocess.run(
        [
            sys.executable,
            "-m",
            "lamp_blender.headless.batch",
            "--prompt",
            "a person walks",
            "--seconds",
            "1.6",
            "--samples",
            "2",
            "--bundle",
            str(bundle),
            "--out",
            str(tmp_path / f"{name}.blend"),
            "--summary",
            str(summary),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    return completed, json.loads(summary.read_text())


def test_the_batch_summary_warns_below_the_threshold_and_not_without_one(calibrated, tiny_backend_files, tmp_path):
    completed, summary = _batch(calibrated.bundle, tmp_path, "calibrated")
    assert [a["low_match"] for a in summary["actions"]] == [True, True]
    assert all(a["match_threshold"] == 2.0 and isinstance(a["match"], float) for a in summary["actions"])
    assert len(summary["warnings"]) == 2 and all("may not know this motion" in w for w in summary["warnings"])
    assert "warning: 2 of 2 action(s) below the bundle's match threshold" in completed.stdout
    completed, summary = _batch(tiny_backend_files[0], tmp_path, "plain")  # an uncalibrated bundle
    assert summary["warnings"] == [] and "warning" not in completed.stdout
    assert all(a["match_threshold"] is None and a["low_match"] is False for a in summary["actions"])
