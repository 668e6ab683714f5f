"""The backend operators end to end: bpy.ops.lamp.* in the bpy module against a real backend process
(tiny random bundle: the motions are noise, so the tests check where they land, not what they show).
In the bpy module an operator that reports an error raises RuntimeError carrying the report; the
tests check that message and that the file did not change."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

from lamp_blender.backend_process import BackendConfig, BackendProcess
from lamp_blender.client import NOT_RUNNING
from tests.lamp_blender.backend_helpers import backend_config

pytest.importorskip("torch", reason="the backend needs torch")


def _snapshot(bpy):
    scene = bpy.context.scene
    return (
        sorted(bpy.data.objects.keys()),
        sorted(bpy.data.actions.keys()),
        sorted(bpy.data.armatures.keys()),
        scene.render.fps,
        scene.frame_end,
        [
            o.animation_data.action.name if o.animation_data and o.animation_data.action else None
            for o in bpy.data.objects
        ],
        {a.name: sorted(a.keys()) for a in bpy.data.actions},
    )


def _generate(bpy, prompt="a person walks forward", seconds=2.0, samples=1, seed=0, rank=False):
    settings = bpy.context.scene.lamp
    settings.prompt, settings.seconds, settings.samples, settings.seed = prompt, seconds, samples, seed
    settings.rank_samples = rank
    return bpy.ops.lamp.generate()


def _read_joints(obj, action=None):
    from lamp_blender import rig

    return rig.read_joints(obj, action)


def test_generate_makes_an_armature_and_one_action_per_sample(bpy, backend_session):
    bpy.context.scene.render.fps = 24
    assert _generate(bpy, samples=2, seed=5) == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.type == "ARMATURE" and obj.name.startswith("LaMP_SMPL")
    names = ["a person walks forward #5", "a person walks forward #6"]
    assert all(n in bpy.data.actions for n in names)
    first = bpy.data.actions[names[0]]
    assert first.use_fake_user and obj.animation_data.action == first
    assert first["lamp_prompt"] == "a person walks forward" and first["lamp_seed"] == 5
    assert first["lamp_seconds"] == pytest.approx(2.0) and first["lamp_frames"] == 40
    assert "lamp_guidance" in first.keys() and "lamp_iterations" in first.keys()
    scene = bpy.context.scene
    assert (scene.render.fps, scene.frame_start, scene.frame_end) == (20, 1, 40)
    # the motion on the rig is the backend's: its root path is carried exactly
    answer = backend_session.client.generate("a person walks forward", seconds=2.0, seed=5, samples=2)
    for sample, name in zip(answer["samples"], names):
        expected = np.asarray(sample["joints"])
        back = _read_joints(obj, bpy.data.actions[name])
        assert back.shape == expected.shape == (40, 22, 3)
        assert np.abs(back[:, 0] - expected[:, 0]).max() < 1e-4


def test_generate_puts_the_best_matching_sample_first(bpy, backend_session):
    assert bpy.context.scene.lamp.bl_rna.properties["rank_samples"].default is True  # on for users
    assert _generate(bpy, prompt="a man jumps", samples=3, seed=2, rank=True) == {"FINISHED"}
    answer = backend_session.client.generate("a man jumps", seconds=2.0, seed=2, samples=3, rank=True)
    matches = [sample["match"] for sample in answer["samples"]]
    assert matches == sorted(matches, reverse=True)
    ranked = [sample["seed"] for sample in answer["samples"]]
    assert sorted(ranked) == [2, 3, 4]
    obj = bpy.context.active_object
    assert obj.animation_data.action.name == f"a man jumps #{ranked[0]}"
    assert all(f"a man jumps #{seed}" in bpy.data.actions for seed in ranked)


def _record_calls(monkeypatch, name: str) -> list[dict]:
    """The keyword arguments of every BackendClient.<name> call (the call itself still goes through)."""
    from lamp_blender.client import BackendClient

    calls, original = [], getattr(BackendClient, name)

    def recording(self, *args, **kwargs):
        calls.append(kwargs)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(BackendClient, name, recording)
    return calls


def test_foot_lock_is_a_setting_sent_with_every_request_and_recorded_on_the_action(bpy, backend_session, monkeypatch):
    settings = bpy.context.scene.lamp
    prop = settings.bl_rna.properties["foot_lock"]
    assert prop.name == "Foot Lock" and prop.default is True and settings.foot_lock is True  # on for users
    generated, inpainted = _record_calls(monkeypatch, "generate"), _record_calls(monkeypatch, "inpaint")
    assert _generate(bpy, prompt="a person walks", seconds=2.0) == {"FINISHED"}
    obj = bpy.context.active_object
    locked = obj.animation_data.action
    assert generated[-1]["foot_lock"] is True and bool(locked["lamp_foot_lock"]) is True
    settings.foot_lock = False
    assert _generate(bpy, prompt="a person walks", seconds=2.0, seed=1) == {"FINISHED"}
    unlocked = obj.animation_data.action
    assert unlocked != locked and generated[-1]["foot_lock"] is False and bool(unlocked["lamp_foot_lock"]) is False
    # the backend's answer is the unlocked motion of that seed
    answer = backend_session.client.generate("a person walks", seconds=2.0, seed=1, foot_lock=False)
    assert answer["foot_lock"] is False
    expected = np.asarray(answer["samples"][0]["joints"])
    assert np.abs(_read_joints(obj, unlocked)[:, 0] - expected[:, 0]).max() < 1e-4
    settings.prompt, settings.continue_seconds = "a person sits down", 1.0
    assert bpy.ops.lamp.continue_action() == {"FINISHED"}
    continued = obj.animation_data.action
    assert inpainted[-1]["foot_lock"] is False and bool(continued["lamp_foot_lock"]) is False
    settings.foot_lock = True
    bpy.context.scene.lamp.inbetween_first, bpy.context.scene.lamp.inbetween_last = 10, 20
    assert bpy.ops.lamp.inbetween() == {"FINISHED"}
    assert inpainted[-1]["foot_lock"] is True and bool(obj.animation_data.action["lamp_foot_lock"]) is True


def test_the_text_to_motion_panel_shows_foot_lock_beside_the_generation_settings(bpy):
    from types import SimpleNamespace

    from lamp_blender import panel

    class Layout:  # records the properties a panel draws; every other call is accepted
        def __init__(self):
            self.props = []

        def prop(self, data, name, **kwargs):
            self.props.append(name)
            return self

        def __getattr__(self, name):
            return lambda *args, **kwargs: self

    layout = Layout()
    panel.LAMP_PT_main.draw(SimpleNamespace(layout=layout), bpy.context)
    assert "foot_lock" in layout.props
    assert layout.props.index("seed") < layout.props.index("foot_lock") < layout.props.index("use_bundle_defaults")


def test_generate_onto_the_chosen_armature(bpy, backend_session):
    bpy.ops.lamp.create_armature()
    chosen = bpy.context.active_object
    bpy.ops.lamp.create_armature()  # now active, but not the target
    bpy.context.scene.lamp.target = chosen
    bpy.context.scene.lamp.use_bundle_defaults = False
    bpy.context.scene.lamp.guidance, bpy.context.scene.lamp.iterations = 1.5, 3
    assert _generate(bpy, prompt="someone jumps", seconds=1.2) == {"FINISHED"}
    assert chosen.animation_data.action.name == "someone jumps"
    assert len([o for o in bpy.data.objects if o.type == "ARMATURE"]) == 2
    action = chosen.animation_data.action
    assert action["lamp_guidance"] == pytest.approx(1.5) and action["lamp_iterations"] == 3
    assert action["lamp_frames"] == 24


def test_empty_prompt_is_reported(bpy, backend_session):
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="prompt is empty"):
        _generate(bpy, prompt="   ")
    assert _snapshot(bpy) == before


def test_non_humanoid_armature_is_reported(bpy, backend_session):
    arm = bpy.data.armatures.new("crane")
    obj = bpy.data.objects.new("crane", arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    arm.edit_bones.new("boom").tail = (0, 0, 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="not a humanoid"):
        _generate(bpy)
    with pytest.raises(RuntimeError, match="not a humanoid"):
        bpy.ops.lamp.caption()
    assert _snapshot(bpy) == before


def test_no_backend_is_reported(bpy):
    from lamp_blender.session import SESSION

    SESSION.configure(BackendConfig(python=""))
    try:
        before = _snapshot(bpy)
        with pytest.raises(RuntimeError, match=NOT_RUNNING):
            _generate(bpy)
        assert _snapshot(bpy) == before
    finally:
        SESSION.shutdown()
        SESSION.configure(None)


@pytest.mark.parametrize("operator", ["caption", "find_similar", "continue_action", "inbetween"])
def test_no_armature_selected_is_reported(bpy, backend_session, operator):
    mesh = bpy.data.meshes.new("cube")
    cube = bpy.data.objects.new("cube", mesh)
    bpy.context.scene.collection.objects.link(cube)
    bpy.context.view_layer.objects.active = cube
    bpy.context.scene.lamp.prompt = "a person sits down"
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="select an armature"):
        getattr(bpy.ops.lamp, operator)()
    assert _snapshot(bpy) == before


def test_backend_crash_mid_request_is_reported_and_changes_nothing(bpy, tiny_backend_files):
    from lamp_blender.session import SESSION

    process = BackendProcess(backend_config(*tiny_backend_files))
    process.start()
    SESSION.adopt(process)
    try:
        bpy.ops.lamp.create_armature()
        before = _snapshot(bpy)
        pid = process.pid
        os.kill(pid, signal.SIGSTOP)  # the request waits in the frozen server ...
        killer = threading.Timer(1.0, os.kill, (pid, signal.SIGKILL))  # ... which then dies
        killer.start()
        with pytest.raises(RuntimeError, match=r"backend stopped \(exit code -9.*restarted"):
            _generate(bpy)
        killer.join()
        assert _snapshot(bpy) == before
        assert _generate(bpy) == {"FINISHED"}  # the restarted backend serves the next request
    finally:
        SESSION.shutdown()
        SESSION.configure(None)
    assert not process.running


def test_caption_without_a_captioning_stage_is_reported(bpy, backend_session):
    _generate(bpy)
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="no captioning stage"):
        bpy.ops.lamp.caption()
    assert _snapshot(bpy) == before
    assert "lamp_caption" not in bpy.context.active_object.animation_data.action.keys()


def test_search_by_text_and_by_action_fill_the_results(bpy, backend_session):
    settings = bpy.context.scene.lamp
    settings.library, settings.k, settings.search_text = "clips", 4, "a person walks"
    assert bpy.ops.lamp.search() == {"FINISHED"}
    hits = [(h.motion_id, h.score, h.caption, h.library) for h in settings.hits]
    assert len(hits) == 4 and all(library == "clips" for *_, library in hits)
    assert [h[1] for h in hits] == sorted((h[1] for h in hits), reverse=True)
    assert {h[0] for h in hits} <= {f"{i:06d}" for i in range(6)}
    direct = backend_session.client.search("clips", text="a person walks", k=4)["hits"]
    assert [h[0] for h in hits] == [h["id"] for h in direct]

    _generate(bpy, seconds=3.0)
    settings.k = 6
    assert bpy.ops.lamp.find_similar() == {"FINISHED"}
    assert len(settings.hits) == 6

    settings.library = "missing"
    with pytest.raises(RuntimeError, match="no library named"):
        bpy.ops.lamp.search()
    settings.search_text = ""
    with pytest.raises(RuntimeError, match="search text is empty"):
        bpy.ops.lamp.search()


def test_apply_a_search_result(bpy, backend_session):
    settings = bpy.context.scene.lamp
    settings.library, settings.k, settings.search_text = "clips", 3, "someone moves"
    bpy.ops.lamp.search()
    settings.hit_index = 1
    chosen, caption = settings.hits[1].motion_id, settings.hits[1].caption
    assert caption.strip()  # the library's clips are captioned
    assert bpy.ops.lamp.apply_hit() == {"FINISHED"}
    obj = bpy.context.active_object
    action = obj.animation_data.action
    from lamp_blender import motions

    # named from the caption a user read in the list (the id is kept on the action)
    assert action.name == motions.action_name(caption) and action["lamp_library_id"] == chosen
    assert action["lamp_library"] == "clips" and action.use_fake_user
    assert bpy.ops.lamp.apply_hit() == {"FINISHED"}  # the same hit again: a name of its own, no ".001"
    assert obj.animation_data.action.name == f"{motions.action_name(caption)} (2)"
    assert "lamp_seed" not in action.keys()
    sent = np.asarray(backend_session.client.library_motion("clips", chosen)["joints"])
    back = _read_joints(obj, action)
    assert back.shape == sent.shape and np.abs(back[:, 0] - sent[:, 0]).max() < 1e-4  # root path exact

    settings.hits[1].motion_id = "not_there"
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="cannot send motion 'not_there'"):
        bpy.ops.lamp.apply_hit()
    assert _snapshot(bpy) == before


def test_add_actions_to_a_new_library_then_find_them(bpy, backend_session):
    _generate(bpy, prompt="a person waves", samples=2, seed=1)
    settings = bpy.context.scene.lamp
    settings.library = "from_blender"
    assert bpy.ops.lamp.add_to_library() == {"FINISHED"}
    assert "from_blender" in backend_session.client.libraries()
    settings.search_text, settings.k = "a person waves", 5
    assert bpy.ops.lamp.search() == {"FINISHED"}
    assert {h.motion_id for h in settings.hits} == {"a_person_waves_1", "a_person_waves_2"}
    assert {h.caption for h in settings.hits} == {"a person waves"}


def test_continue_and_inbetween_keep_the_frames_they_do_not_regenerate(bpy, backend_session):
    _generate(bpy, prompt="a person walks", seconds=4.0)
    obj = bpy.context.active_object
    source = obj.animation_data.action
    original = _read_joints(obj, source)
    settings = bpy.context.scene.lamp
    settings.prompt, settings.continue_seconds = "a person sits down", 2.0
    assert bpy.ops.lamp.continue_action() == {"FINISHED"}
    continued = obj.animation_data.action
    assert continued != source and continued["lamp_source_action"] == source.name
    longer = _read_joints(obj, continued)
    assert len(longer) == 120 and bpy.context.scene.frame_end == 120
    assert np.abs(longer[:79] - original[:79]).max() < 1e-4  # the kept frames (T - 1 of them)

    action_compat = __import__("lamp_blender.action_compat", fromlist=["assign"])
    action_compat.assign(obj, source)
    settings.inbetween_first, settings.inbetween_last = 21, 40  # scene frames; the action starts at 1
    assert bpy.ops.lamp.inbetween() == {"FINISHED"}
    edited = _read_joints(obj, obj.animation_data.action)
    assert len(edited) == len(original)
    assert np.abs(edited[:20] - original[:20]).max() < 1e-4
    assert np.abs(edited[40:] - original[40:]).max() < 1e-4
    assert np.abs(edited[20:40] - original[20:40]).max() > 1e-3  # regenerated (random model: differs)

    settings.inbetween_first, settings.inbetween_last = 1, 10
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="at least 4 frames on either side"):
        bpy.ops.lamp.inbetween()
    assert _snapshot(bpy) == before


def test_unregister_stops_the_backend(bpy, tiny_backend_files):
    import lamp_blender
    from lamp_blender.session import SESSION

    process = BackendProcess(backend_config(*tiny_backend_files))
    process.start()
    SESSION.adopt(process)
    lamp_blender.unregister()
    try:
        assert not process.running and SESSION.process is None
    finally:
        lamp_blender.register()
    assert hasattr(bpy.types.Scene, "lamp")  # registered again for the other tests


def test_opening_a_file_cancels_the_request_in_flight(bpy, backend_session):
    from lamp_blender.jobs import Job, JobState
    from lamp_blender.session import SESSION

    pid = backend_session.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        job = Job(lambda job: backend_session.call(lambda c: c.generate("a person waves", frames=24)), "gen").start()
        SESSION.job = job
        bpy.ops.wm.read_homefile(use_empty=True)
        assert job.poll() is JobState.CANCELLED and not SESSION.busy
        import lamp_blender

        assert lamp_blender._cancel_job_on_load in bpy.app.handlers.load_pre  # kept for the next load
    finally:
        os.kill(pid, signal.SIGCONT)
        SESSION.job = None
    job.wait(60)


# -- a folder of BVH files into a library (issue #36 item 7) -------------------------------------------------
def _bvh_folder(folder, frames=(60, 40)):
    from backend.motion.bvh import write_bvh
    from backend.motion.synthetic import random_motion

    folder.mkdir(parents=True, exist_ok=True)
    for index, count in enumerate(frames):
        write_bvh(folder / f"take{index}.bvh", random_motion("t2m", count, seed=index), position_channels="root")
    return folder


def test_add_a_bvh_folder_to_a_library_then_find_its_takes(bpy, backend_session, tmp_path, monkeypatch):
    folder = _bvh_folder(tmp_path / "mocap")
    settings = bpy.context.scene.lamp
    settings.library = "bvh_takes"
    states = []
    from lamp_blender.client import BackendClient

    original = BackendClient.index_bvh_folder

    def recording(self, library, folder, progress=None, **kwargs):
        return original(self, library, folder, progress=lambda s: (states.append(s), progress(s)), **kwargs)

    monkeypatch.setattr(BackendClient, "index_bvh_folder", recording)
    before = _snapshot(bpy)
    assert bpy.ops.lamp.add_bvh_folder(directory=str(folder)) == {"FINISHED"}
    assert _snapshot(bpy) == before  # the file is not touched: the takes go to the backend's library
    assert states[-1]["status"] == "done" and states[-1]["added"] == 2
    assert "bvh_takes" in backend_session.client.libraries()
    settings.search_text, settings.k = "a person walks", 5
    assert bpy.ops.lamp.search() == {"FINISHED"}
    assert {h.motion_id for h in settings.hits} == {"take0", "take1"}
    settings.hit_index = [h.motion_id for h in settings.hits].index("take1")
    assert bpy.ops.lamp.apply_hit() == {"FINISHED"}  # a take of the folder onto an armature, read in place
    assert bpy.context.active_object.animation_data.action.name == "take1"
    # again: nothing new in the folder, nothing added
    assert bpy.ops.lamp.add_bvh_folder(directory=str(folder)) == {"FINISHED"}
    assert states[-1]["added"] == 0 and states[-1]["count"] == 2


def test_a_bvh_of_an_unknown_skeleton_is_reported_naming_the_file_and_the_joints_it_lacks(
    bpy, backend_session, tmp_path
):
    folder = _bvh_folder(tmp_path / "odd")
    (folder / "take1.bvh").write_text((folder / "take1.bvh").read_text().replace("L_Elbow", "ElbowOfSorts"))
    bpy.context.scene.lamp.library = "odd_takes"
    with pytest.raises(RuntimeError, match=r"take1\.bvh: matches no known skeleton: .*t2m lacks L_Elbow"):
        bpy.ops.lamp.add_bvh_folder(directory=str(folder))
    assert "odd_takes" not in backend_session.client.libraries()


def test_the_bvh_folder_operator_needs_a_library_and_an_existing_folder(bpy, backend_session, tmp_path):
    settings = bpy.context.scene.lamp
    settings.library = "  "
    with pytest.raises(RuntimeError, match="no library named"):
        bpy.ops.lamp.add_bvh_folder(directory=str(tmp_path))
    settings.library = "x"
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.lamp.add_bvh_folder(directory=str(tmp_path / "nowhere"))
    with pytest.raises(RuntimeError, match="no folder chosen"):
        bpy.ops.lamp.add_bvh_folder(directory="")
    with pytest.raises(RuntimeError, match=r"no \.bvh files found"):
        bpy.ops.lamp.add_bvh_folder(directory=str(tmp_path))


def test_cancelling_the_bvh_folder_job_cancels_the_backends_indexing(bpy, backend_session, tmp_path):
    from lamp_blender.jobs import Job, JobState

    folder = _bvh_folder(tmp_path / "many", frames=tuple([196] * 24))
    job = Job(
        lambda job: backend_session.call(
            lambda client: client.index_bvh_folder("cancelled_takes", str(folder), cancelled=lambda: job.cancelled)
        ),
        "Indexing",
    ).start()
    job.cancel()
    job.wait(120)
    assert job.poll() is JobState.CANCELLED and not job.worker_alive
    state = backend_session.client.bvh_folder_state("cancelled_takes")
    assert state["status"] == "cancelled", state  # cancelled before its first poll: the backend had not finished
    assert "cancelled_takes" not in backend_session.client.libraries()


def test_the_motion_library_panel_has_the_bvh_folder_button(bpy):
    from types import SimpleNamespace

    from lamp_blender import panel

    class Layout:
        def __init__(self):
            self.operators = []

        def operator(self, name, **kwargs):
            self.operators.append(name)
            return self

        def __getattr__(self, name):
            return lambda *args, **kwargs: self

    layout = Layout()
    panel.LAMP_PT_library.draw(SimpleNamespace(layout=layout), bpy.context)
    assert layout.operators.index("lamp.add_to_library") < layout.operators.index("lamp.add_bvh_folder")


# -- the add-on's keep ranges against the service's contract (issue #37 item 7) -------------------------------
@pytest.mark.parametrize("frames", [10, 41, 120, 196, 300])
def test_continue_and_inbetween_send_keep_ranges_the_service_documents_and_accepts(backend_session, frames):
    """The contract: ranges [start, end) within the input's first T - 1 frames ([[0, T - 1]] continues
    a T-frame input; an end of T is refused)."""
    from lamp_blender import motion_edit

    rng = np.random.default_rng(frames)
    joints = np.cumsum(rng.normal(0, 0.01, size=(frames, 22, 3)), axis=0) + np.linspace(0, 1.5, 22)[None, :, None]
    document = backend_session.client.request("GET", "/openapi.json")
    keep_schema = document["components"]["schemas"]["InpaintRequest"]["properties"]["keep"]
    assert "[[0, T - 1]] continues" in keep_schema["description"]
    plans = [motion_edit.plan_continuation(joints, 40)]
    if frames <= 196 and frames > 12:
        plans.append(motion_edit.plan_inbetween(joints, 4, min(frames - 7, 30)))
    for plan in plans:
        length = len(plan.context)
        for start, end in plan.keep:
            assert 0 <= start < end <= length - 1 and end <= keep_schema["items"]["items"]["maximum"], (
                plan.keep,
                length,
            )
        answer = backend_session.client.inpaint("a person walks", plan.context, plan.keep, frames=plan.frames)
        assert np.asarray(answer["samples"][0]["joints"]).shape == (plan.frames, 22, 3)
    with pytest.raises(Exception, match="T - 1"):  # the end the old description promised is refused, saying why
        backend_session.client.inpaint("a person walks", joints[:30], [(0, 30)], frames=60)
