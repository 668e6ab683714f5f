"""The panel's Generate and the count hold, against a real backend process (tiny random bundle, whose
length estimator gives 6.0-6.2 s for these prompts): the panel always sends its Seconds, the backend
holds a counted prompt asked for longer than its estimate, and the action and the report say so."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="the backend needs torch")


def _generate(bpy, prompt: str, seconds: float, seed: int = 0):
    settings = bpy.context.scene.lamp
    settings.prompt, settings.seconds, settings.samples, settings.seed = prompt, seconds, 1, seed
    return bpy.ops.lamp.generate()


def _record_generate(monkeypatch) -> list[dict]:
    from lamp_blender.client import BackendClient

    calls, original = [], BackendClient.generate

    def recording(self, *args, **kwargs):
        calls.append(kwargs)
        answer = original(self, *args, **kwargs)
        calls[-1]["answer"] = answer
        return answer

    monkeypatch.setattr(BackendClient, "generate", recording)
    return calls


def test_a_count_longer_than_its_estimate_is_held_and_recorded(bpy, backend_session, monkeypatch):
    from lamp_blender import rig

    calls = _record_generate(monkeypatch)
    assert _generate(bpy, "a person jumps twice", 9.0, seed=2) == {"FINISHED"}
    (call,) = calls
    assert call["seconds"] == 9.0  # the Seconds the panel shows, sent
    hold = call["answer"]["count_hold"]
    assert hold["held"] is True and hold["segments"][1]["text"] == "a person stands still"
    action = bpy.context.active_object.animation_data.action
    assert bool(action["lamp_count_held"]) is True and action["lamp_count_hold"] == hold["reason"]
    assert action["lamp_estimated_seconds"] == pytest.approx(hold["estimated_seconds"])
    assert action["lamp_frames"] == 180 and action["lamp_seconds"] == pytest.approx(9.0)
    back = rig.read_joints(bpy.context.active_object, action)
    expected = np.asarray(call["answer"]["samples"][0]["joints"])
    assert back.shape == (180, 22, 3) and np.abs(back[:, 0] - expected[:, 0]).max() < 1e-4


def test_a_prompt_without_a_count_is_recorded_as_not_held(bpy, backend_session, monkeypatch):
    calls = _record_generate(monkeypatch)
    assert _generate(bpy, "a person walks", 9.0) == {"FINISHED"}
    assert calls[0]["seconds"] == 9.0
    action = bpy.context.active_object.animation_data.action
    assert bool(action["lamp_count_held"]) is False
    assert action["lamp_count_hold"] == "no count or end: the prompt fills the time"
