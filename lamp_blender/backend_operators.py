"""Operators that talk to the backend: generate, caption, search, apply a hit, add to a library
(the file's actions, or a folder of BVH files), continue and in-between, and starting / stopping
the backend.

Each one is prepared on the main thread (read and check everything in the file; any problem is
reported and nothing changes), then its request runs as a Job off the main thread, then the answer
is applied on the main thread. In the UI (invoke) a modal timer polls the job, so Blender stays
responsive, shows progress in the sidebar and cancels on Esc or the panel's Cancel button; under
`blender -b`, in the bpy module and from scripts (execute) the same job is waited for.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Callable

import bpy

from . import limits, motion_edit, motions, preferences, rig, skeleton_data
from .client import ADD_BATCH, BackendError
from .jobs import Job, JobState
from .session import SESSION

POLL_SECONDS = 0.1


@dataclass
class Prepared:
    """A checked request: `work(client)` runs on the worker thread (`work(client, job)` with
    `with_job`, for work that reports its progress and checks `job.cancelled`), `apply(context,
    result)` on the main thread and returns the report line. `asked`: the values the request carries
    that the backend bounds, checked against the limits the running backend serves before it is sent."""

    label: str
    work: Callable[..., Any]
    apply: Callable[[Any, Any], str]
    with_job: bool = False
    asked: tuple[limits.Asked, ...] = ()


class _BackendOperator:
    """Mix-in: subclasses define prepare(context) -> Prepared (raising RigError / ValueError /
    BackendError for a bad state)."""

    _job: Job | None = None
    _timer = None
    _escaped = False  # Esc came while this operator owned the job: its answer is dropped
    _drawn = None  # the progress the sidebar last showed

    @classmethod
    def poll(cls, context):
        if SESSION.busy:
            if hasattr(cls, "poll_message_set"):  # Blender 3.0+
                cls.poll_message_set("LaMP is busy with another request")
            return False
        return context.mode == "OBJECT"

    def _prepared_or_report(self, context) -> Prepared | None:
        try:
            return self.prepare(context)
        except (rig.RigError, ValueError, BackendError) as error:
            self.report({"ERROR"}, str(error))
            return None

    def _start(self, context, prepared: Prepared) -> Job:
        process = SESSION.backend(preferences.get_preferences(context))

        def work(job: Job):
            job.set_progress(0.1, "waiting for the backend" if process.running else "starting the backend")

            def request(client):
                # the backend's limits are known once it runs: a stricter one than the panel's bounds
                # is reported naming the value instead of answered by a 422
                limits.check_served(process.served_limits, prepared.asked)
                job.set_progress(0.3, "waiting for the answer")
                return prepared.work(client, job) if prepared.with_job else prepared.work(client)

            result = process.call(request)
            job.set_progress(0.9, "applying")
            return result

        job = Job(work, prepared.label).start()
        SESSION.job = job
        return job

    def execute(self, context):
        prepared = self._prepared_or_report(context)
        if prepared is None:
            return {"CANCELLED"}
        job = self._start(context, prepared)
        job.wait()
        return self._finish(context, job, prepared)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        prepared = self._prepared_or_report(context)
        if prepared is None:
            return {"CANCELLED"}
        return self._run_modal(context, prepared)

    def _run_modal(self, context, prepared: Prepared):
        """Start the job and poll it from a modal timer: Blender stays responsive."""
        self._prepared = prepared
        self._job = self._start(context, prepared)
        window_manager = context.window_manager
        self._timer = window_manager.event_timer_add(POLL_SECONDS, window=context.window)
        window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            # From the click until the answer is applied: also once the worker has the answer and
            # the next timer tick would apply it (Esc and that tick queue in the order they came)
            job.cancel()
            self._escaped = True
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        # Only when the line changes (a new stage, the next second): under software OpenGL every
        # sidebar redraw is a full window swap that competes with the backend for the CPU
        shown = (job.message, int(job.elapsed), round(job.progress, 2))
        if shown != self._drawn:
            self._drawn = shown
            _redraw_sidebars(context)
        if job.poll() is JobState.RUNNING and not self._escaped:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None
        return self._finish(context, job, self._prepared, dropped=self._escaped)

    def cancel(self, context):
        """Blender drops the modal handler (the add-on is disabled, the window closes): the timer
        goes with it, and the request's result will be thrown away."""
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if self._job is not None:
            self._job.cancel()
            if SESSION.job is self._job:
                SESSION.job = None

    def _finish(self, context, job: Job, prepared: Prepared, dropped: bool = False):
        if SESSION.job is job:
            SESSION.job = None
        state = job.poll()
        _redraw_sidebars(context)
        if state is JobState.CANCELLED or dropped:
            self.report({"WARNING"}, f"{prepared.label} cancelled; nothing changed")
            return {"CANCELLED"}
        if state is JobState.FAILED:
            error = job.error
            known = isinstance(error, (BackendError, rig.RigError, ValueError))
            self.report({"ERROR"}, str(error) if known else f"{prepared.label} failed: {type(error).__name__}: {error}")
            return {"CANCELLED"}
        try:
            message = prepared.apply(context, job.result)
        except (rig.RigError, ValueError, BackendError) as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        self.report({"INFO"}, message)
        return {"FINISHED"}


def _redraw_sidebars(context) -> None:
    """Redraw only the 3D views' sidebars (the progress line), not the whole viewports."""
    screen = getattr(context, "screen", None)
    for area in screen.areas if screen is not None else ():
        if area.type == "VIEW_3D":
            for region in area.regions:
                if region.type == "UI":
                    region.tag_redraw()


def _settings(context):
    return context.scene.lamp


def _generation_options(settings) -> dict:
    custom = not settings.use_bundle_defaults
    return {
        "guidance": float(settings.guidance) if custom else None,
        "iterations": int(settings.iterations) if custom else None,
        "foot_lock": bool(settings.foot_lock),
    }


def _seconds_to_frames(seconds: float) -> int:
    return int(round(seconds * skeleton_data.FPS))


class LAMP_OT_generate(_BackendOperator, bpy.types.Operator):
    """Generate motion from the prompt: one action per sample on the target armature (a new
    SMPL-style armature when there is none); the scene is set to 20 fps, the motion's own rate"""

    bl_idname = "lamp.generate"
    bl_label = "Generate from Text"
    bl_options = {"REGISTER", "UNDO"}

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        prompt = settings.prompt.strip()
        if not prompt:
            raise ValueError("the prompt is empty: describe the motion first")
        obj = motions.target_armature(context, settings.target)
        seconds = round(min(float(settings.seconds), limits.MAX_SECONDS), 2)
        seed, samples = int(settings.seed), int(settings.samples)
        rank = samples > 1 and bool(settings.rank_samples)
        options = _generation_options(settings)
        target_name = obj.name if obj is not None else None

        def work(client):
            return client.generate(prompt, seconds=seconds, seed=seed, samples=samples, rank=rank, **options)

        def apply(context, response):
            samples_out = motions.sample_joints(response)
            target = bpy.data.objects.get(target_name) if target_name else None
            if target_name and target is None:
                raise rig.RigError(f"the armature '{target_name}' was deleted while generating")
            hold = motions.count_hold(response)
            recorded = {
                "seconds": seconds,
                "guidance": response.get("guidance", options["guidance"]),
                "iterations": response.get("iterations", options["iterations"]),
                "samples": samples,
                "foot_lock": bool(response.get("foot_lock", options["foot_lock"])),
                **motions.count_hold_settings(hold),
            }
            armature, actions = motions.apply_samples(
                context,
                target,
                samples_out,
                prompt,
                recorded,
                matches=motions.sample_matches(response),
                threshold=motions.match_threshold(response),
            )
            warning = motions.match_warning(actions)
            held = f"; count held ({hold['reason']})" if hold is not None and hold["held"] else ""
            return (
                f"generated {len(actions)} action(s) on '{armature.name}': {motions.describe_actions(actions)} "
                f"(scene set to {int(skeleton_data.FPS)} fps){held}" + (f"; {warning}" if warning else "")
            )

        asked = limits.generate_asked(prompt, seconds, samples, options)
        return Prepared("Generating", work, apply, asked=tuple(asked))


class LAMP_OT_caption(_BackendOperator, bpy.types.Operator):
    """Describe the active armature's action in words (stored as the action's 'lamp_caption')"""

    bl_idname = "lamp.caption"
    bl_label = "Caption Selected Action"
    bl_options = {"REGISTER", "UNDO"}

    def prepare(self, context) -> Prepared:
        obj, action = motions.active_armature_action(context)
        joints = motions.action_joints(obj, action)
        action_name = action.name

        def work(client):
            return client.caption(joints)  # CaptioningUnavailable says why for a bundle without m2t

        def apply(context, response):
            captions = response.get("captions") if isinstance(response, dict) else None
            if not captions or not isinstance(captions[0], str):
                raise BackendError("the backend answered without a caption")
            target = bpy.data.actions.get(action_name)
            if target is None:
                raise rig.RigError(f"the action '{action_name}' was deleted while captioning")
            target["lamp_caption"] = captions[0]
            return f"'{action_name}': {captions[0]}"

        return Prepared("Captioning", work, apply, asked=tuple(limits.motion_asked(len(joints))))


def _fill_hits(context, library: str, response) -> str:
    hits = response.get("hits") if isinstance(response, dict) else None
    if hits is None:
        raise BackendError("the backend answered the search without hits")
    settings = _settings(context)
    settings.hits.clear()
    for hit in hits:
        item = settings.hits.add()
        item.motion_id, item.score = str(hit.get("id", "")), float(hit.get("score", 0.0))
        item.caption, item.library = str(hit.get("caption", "")), library
    settings.hit_index = 0
    # only a text search is judged (backend.calibration): by motion, close_match is null
    settings.no_close_match = response.get("close_match") is False
    best = f": best '{hits[0].get('id')}' ({hits[0].get('caption', '')})" if hits else ""
    note = ""
    if settings.no_close_match:
        note = (
            f"; no close match: the best score is below the bundle's calibrated "
            f"{float(response.get('score_threshold') or 0.0):.2f}"
        )
    return f"{len(hits)} motion(s) found in library '{library}'{best}{note}"


def _library_name(settings) -> str:
    name = settings.library.strip()
    if not name:
        raise ValueError("no library named: set the library in the LaMP panel")
    return name


class LAMP_OT_search(_BackendOperator, bpy.types.Operator):
    """Search the motion library for motions matching the search text"""

    bl_idname = "lamp.search"
    bl_label = "Search Library"
    bl_options = {"REGISTER", "UNDO"}  # it fills the scene's result list

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        text = settings.search_text.strip()
        if not text:
            raise ValueError("the search text is empty: describe the motion to look for")
        library, k = _library_name(settings), int(settings.k)
        return Prepared(
            "Searching",
            lambda client: client.search(library, text=text, k=k),
            lambda context, response: _fill_hits(context, library, response),
            asked=tuple(limits.search_asked(k, text=text)),
        )


class LAMP_OT_find_similar(_BackendOperator, bpy.types.Operator):
    """Search the motion library for motions like the active armature's action"""

    bl_idname = "lamp.find_similar"
    bl_label = "Find Similar Motions"
    bl_options = {"REGISTER", "UNDO"}  # it fills the scene's result list

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        obj, action = motions.active_armature_action(context)
        joints = motions.action_joints(obj, action)
        library, k = _library_name(settings), int(settings.k)
        return Prepared(
            "Searching",
            lambda client: client.search(library, joints=joints, k=k),
            lambda context, response: _fill_hits(context, library, response),
            asked=tuple(limits.search_asked(k, frames=len(joints))),
        )


class LAMP_OT_apply_hit(_BackendOperator, bpy.types.Operator):
    """Put the selected search result on the armature as a new action"""

    bl_idname = "lamp.apply_hit"
    bl_label = "Apply"
    bl_options = {"REGISTER", "UNDO"}

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        if not 0 <= settings.hit_index < len(settings.hits):
            raise ValueError("no search result selected: search first")
        hit = settings.hits[settings.hit_index]
        motion_id, library, caption = hit.motion_id, hit.library, hit.caption
        obj = motions.target_armature(context, settings.target)
        target_name = obj.name if obj is not None else None

        def work(client):
            try:
                return client.library_motion(library, motion_id)
            except BackendError as error:
                if error.status in (404, 405, 409):
                    raise BackendError(
                        f"the backend cannot send motion '{motion_id}' of library '{library}' ({error})", error.status
                    ) from None
                raise

        def apply(context, response):
            joints = motions.sample_joints({"samples": [{"seed": 0, "joints": response.get("joints")}]})
            target = bpy.data.objects.get(target_name) if target_name else None
            # named as a user reads the hit (its caption); the id stays on the action as lamp_library_id
            armature, actions = motions.apply_samples(
                context,
                target,
                [(None, joints[0][1])],
                motion_id,
                {"library": library, "library_id": motion_id, "caption": caption},
                name=caption.strip() or motion_id,
            )
            return f"applied '{motion_id}' to '{armature.name}' as '{actions[0].name}' (scene set to 20 fps)"

        return Prepared("Fetching", work, apply)


class LAMP_OT_add_to_library(_BackendOperator, bpy.types.Operator):
    """Index every action of this file that drives the active humanoid armature into the library
    (captions: the action's caption or prompt)"""

    bl_idname = "lamp.add_to_library"
    bl_label = "Add Actions to Library"

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        library = _library_name(settings)
        obj = context.active_object
        if obj is None or obj.type != "ARMATURE":
            raise rig.RigError("select the armature whose actions to add (the active object is not one)")
        rig.humanoid_bone_map(obj)
        entries, skipped = [], []
        for action in bpy.data.actions:
            try:
                joints = motions.action_joints(obj, action)
            except rig.RigError:
                skipped.append(action.name)
                continue
            captions = [
                str(action[key])
                for key in ("lamp_caption", "lamp_prompt")
                if key in action.keys() and str(action[key]).strip()
            ]
            entries.append(
                {"id": motions.library_id(action.name), "joints": joints, "captions": captions[:1], "tags": ["blender"]}
            )
        if not entries:
            raise rig.RigError(f"no action of this file can be read on '{obj.name}'")
        ids = [e["id"] for e in entries]
        if len(set(ids)) != len(ids):
            raise ValueError("two actions give the same library id: rename one of them")

        def work(client):
            if library not in client.libraries():
                client.create_library(library)
            return client.add_motions(library, entries)

        def apply(context, response):
            note = f" (skipped {len(skipped)} that do not fit this armature)" if skipped else ""
            return (
                f"added {len(entries)} action(s) to library '{library}', now {response.get('count', '?')} motions{note}"
            )

        asked = limits.library_asked(
            [len(e["joints"]) for e in entries],
            [c for e in entries for c in e["captions"]],
            min(len(entries), ADD_BATCH),
        )
        return Prepared("Adding to library", work, apply, asked=tuple(asked))


def _index_report(library: str, folder: str, state) -> str:
    if not isinstance(state, dict) or state.get("status") != "done":
        raise BackendError(f"indexing {folder} ended without a result ({state})")
    added, count = state.get("added", 0), state.get("count", "?")
    return (
        f"indexed {added} take(s) of {folder} into library '{library}', now {count} motions"
        if added
        else f"library '{library}' already holds every take of {folder} ({count} motions)"
    )


class LAMP_OT_add_bvh_folder(_BackendOperator, bpy.types.Operator):
    """Index a folder of BVH files (searched recursively) into the library: every take captioned by the
    backend's captioner and made searchable; the files stay where they are"""

    bl_idname = "lamp.add_bvh_folder"
    bl_label = "Add BVH Folder to Library"

    directory: bpy.props.StringProperty(
        name="Folder", subtype="DIR_PATH", description="The folder of .bvh files to index"
    )
    filter_folder: bpy.props.BoolProperty(default=True, options={"HIDDEN"})

    def prepare(self, context) -> Prepared:
        import os

        settings = _settings(context)
        library = _library_name(settings)
        folder = bpy.path.abspath(self.directory) if self.directory else ""
        if not folder:
            raise ValueError("no folder chosen: pick the folder of .bvh files to index")
        folder = os.path.abspath(folder)
        if not os.path.isdir(folder):
            raise ValueError(f"the folder {folder} does not exist")

        def work(client, job):
            def progress(state):
                total, done = int(state.get("total") or 0), int(state.get("done") or 0)
                stage = state.get("stage", "reading")
                fraction = done / total if total else 0.0
                share = {"reading": (0.30, 0.15), "captioning": (0.45, 0.35), "embedding": (0.80, 0.10)}
                start, width = share.get(stage, (0.9, 0.0))
                job.set_progress(start + width * fraction, f"{stage} {done} of {total}" if total else stage)

            return client.index_bvh_folder(library, folder, progress=progress, cancelled=lambda: job.cancelled)

        return Prepared(
            "Indexing BVH folder", work, lambda context, state: _index_report(library, folder, state), with_job=True
        )

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            _library_name(_settings(context))
        except ValueError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        context.window_manager.fileselect_add(self)  # execute() follows once a folder is picked
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if bpy.app.background or context.window is None:
            return super().execute(context)
        prepared = self._prepared_or_report(context)  # after the file browser: the UI stays responsive
        if prepared is None:
            return {"CANCELLED"}
        return self._run_modal(context, prepared)


def _inpaint_apply(obj_name: str, action_name: str, prompt: str, plan, joints, kind: str, seed: int, foot_lock: bool):
    def apply(context, response):
        (_, answer), *_ = motions.sample_joints(response)
        edited = motion_edit.splice(joints, plan, answer)
        obj = bpy.data.objects.get(obj_name)
        if obj is None:
            raise rig.RigError(f"the armature '{obj_name}' was deleted meanwhile")
        _, actions = motions.apply_samples(
            context,
            obj,
            [(seed, edited)],
            f"{action_name} {kind}",
            {"source_action": action_name, "edit": kind, "foot_lock": bool(response.get("foot_lock", foot_lock))},
            # kept without a threshold, so never warned about: the
            # threshold is calibrated on whole generations, and an
            # edit's match also scores the kept frames its prompt
            # does not describe
            matches=motions.sample_matches(response)[:1],
        )
        actions[0]["lamp_prompt"] = prompt
        return f"'{actions[0].name}': {len(joints)} -> {len(edited)} frames (scene set to 20 fps)"

    return apply


def _inpaint_prompt(settings, action) -> str:
    prompt = settings.prompt.strip() or str(action.get("lamp_prompt", "")).strip()
    if not prompt:
        raise ValueError("the prompt is empty: describe how the motion should go on")
    return prompt


class LAMP_OT_continue_action(_BackendOperator, bpy.types.Operator):
    """Extend the active action by the prompt's motion (a new action; the original stays)"""

    bl_idname = "lamp.continue_action"
    bl_label = "Continue Action"
    bl_options = {"REGISTER", "UNDO"}

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        obj, action = motions.active_armature_action(context)
        prompt = _inpaint_prompt(settings, action)
        joints = rig.read_joints(obj, action)
        plan = motion_edit.plan_continuation(joints, _seconds_to_frames(settings.continue_seconds))
        seed, options = int(settings.seed), _generation_options(settings)

        def work(client):
            return client.inpaint(prompt, plan.context, plan.keep, frames=plan.frames, seed=seed, **options)

        return Prepared(
            "Continuing",
            work,
            _inpaint_apply(obj.name, action.name, prompt, plan, joints, "continued", seed, options["foot_lock"]),
            asked=tuple(limits.inpaint_asked(prompt, len(plan.context), plan.frames, options)),
        )


class LAMP_OT_inbetween(_BackendOperator, bpy.types.Operator):
    """Regenerate the chosen frames of the active action from the prompt, keeping the frames around
    them (a new action; the original stays)"""

    bl_idname = "lamp.inbetween"
    bl_label = "In-between"
    bl_options = {"REGISTER", "UNDO"}

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        obj, action = motions.active_armature_action(context)
        prompt = _inpaint_prompt(settings, action)
        joints = rig.read_joints(obj, action)  # at 20 fps: the chosen scene frames are converted to its frames
        start = int(round(action.frame_range[0]))
        per_frame = skeleton_data.FPS / rig.source_fps(action, context.scene)
        first, last = (
            int(round((frame - start) * per_frame)) for frame in (settings.inbetween_first, settings.inbetween_last)
        )
        plan = motion_edit.plan_inbetween(joints, first, last)
        seed, options = int(settings.seed), _generation_options(settings)

        def work(client):
            return client.inpaint(prompt, plan.context, plan.keep, frames=plan.frames, seed=seed, **options)

        return Prepared(
            "In-betweening",
            work,
            _inpaint_apply(obj.name, action.name, prompt, plan, joints, "in-between", seed, options["foot_lock"]),
            asked=tuple(limits.inpaint_asked(prompt, len(plan.context), plan.frames, options)),
        )


class LAMP_OT_cancel(bpy.types.Operator):
    """Cancel the running LaMP request (its answer is dropped; nothing changes)"""

    bl_idname = "lamp.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return SESSION.busy

    def execute(self, context):
        SESSION.job.cancel()
        return {"FINISHED"}


class LAMP_OT_backend_start(bpy.types.Operator):
    """Start (or restart) the LaMP backend with the current preferences"""

    bl_idname = "lamp.backend_start"
    bl_label = "Start Backend"

    @classmethod
    def poll(cls, context):
        return not SESSION.busy

    _job: Job | None = None
    _timer = None

    @staticmethod
    def _start_job(context) -> Job:
        process = SESSION.backend(preferences.get_preferences(context))
        # Cancel stops the starting server (on a thread: stopping waits for the process to exit)
        job = Job(
            lambda job: process.start(),
            "Starting the backend",
            on_cancel=lambda: threading.Thread(target=process.stop, daemon=True).start(),
        ).start()
        SESSION.job = job
        return job

    def invoke(self, context, event):
        """From a button (the preferences' Start): a modal timer watches the start, so Esc in that
        window cancels it like any other LaMP job."""
        if bpy.app.background or context.window is None:
            return self.execute(context)
        self._job = self._start_job(context)
        self._timer = context.window_manager.event_timer_add(POLL_SECONDS, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        _redraw_sidebars(context)
        if job.poll() is JobState.RUNNING:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None
        if SESSION.job is job:
            SESSION.job = None
        state = job.poll()
        if state is JobState.CANCELLED:
            self.report({"WARNING"}, "backend start cancelled")
            return {"CANCELLED"}
        if state is JobState.FAILED:
            if SESSION.process is not None:
                SESSION.process.last_report = str(job.error)
            self.report({"ERROR"}, str(job.error))
            return {"CANCELLED"}
        process = SESSION.process
        self.report({"INFO"}, f"backend running (pid {process.pid})" if process is not None else "backend running")
        return {"FINISHED"}

    def cancel(self, context):
        """Blender drops the handler (a file is opened, the window closes): the start is cancelled."""
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if self._job is not None:
            self._job.cancel()
            if SESSION.job is self._job:
                SESSION.job = None

    def execute(self, context):
        job = self._start_job(context)
        process = SESSION.process
        if not bpy.app.background:  # a script in the UI: do not freeze while the models load; a timer clears the job
            bpy.app.timers.register(_backend_start_watcher(job), first_interval=POLL_SECONDS)
            self.report({"INFO"}, "starting the backend")
            return {"FINISHED"}
        state = job.wait()
        SESSION.job = None
        if state is not JobState.DONE:
            self.report({"ERROR"}, str(job.error))
            return {"CANCELLED"}
        self.report({"INFO"}, f"backend running (pid {process.pid}, port {process.client.port})")
        return {"FINISHED"}


def _backend_start_watcher(job: Job):
    def watch():
        for window in bpy.context.window_manager.windows:
            for area in window.screen.areas:
                area.tag_redraw()
        if job.poll() is JobState.RUNNING:
            return POLL_SECONDS
        if SESSION.job is job:
            SESSION.job = None
        if job.poll() is JobState.FAILED and SESSION.process is not None:
            SESSION.process.last_report = str(job.error)
        return None

    return watch


class LAMP_OT_backend_stop(bpy.types.Operator):
    """Stop the LaMP backend (it starts again on the next request)"""

    bl_idname = "lamp.backend_stop"
    bl_label = "Stop Backend"

    @classmethod
    def poll(cls, context):
        return not SESSION.busy and SESSION.process is not None and SESSION.process.running

    def execute(self, context):
        SESSION.process.stop()
        self.report({"INFO"}, "backend stopped")
        return {"FINISHED"}


CLASSES = (
    LAMP_OT_generate,
    LAMP_OT_caption,
    LAMP_OT_search,
    LAMP_OT_find_similar,
    LAMP_OT_apply_hit,
    LAMP_OT_add_to_library,
    LAMP_OT_add_bvh_folder,
    LAMP_OT_continue_action,
    LAMP_OT_inbetween,
    LAMP_OT_cancel,
    LAMP_OT_backend_start,
    LAMP_OT_backend_stop,
)
