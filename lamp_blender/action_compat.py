"""The one version shim for actions: Blender <= 4.3 keeps F-curves on the action (`action.fcurves`);
4.4+ (and 5.0, which removed `Action.fcurves`) keeps them in slotted actions
(action.slots / layers / strips / channelbag(slot)). Everything else in lamp_blender goes through here.
"""

from __future__ import annotations

import bpy

SLOTTED = bpy.app.version >= (4, 4, 0)


def new_action(name: str, id_name: str):
    """A new action with fake user (so it survives save unassigned), with a slot for an object on 4.4+."""
    action = bpy.data.actions.new(name)
    action.use_fake_user = True
    if SLOTTED:
        slot = action.slots.new(id_type="OBJECT", name=id_name)
        action.layers.new("Layer").strips.new(type="KEYFRAME").channelbag(slot, ensure=True)
    return action


def _slot(action, obj=None):
    if obj is not None and obj.animation_data is not None and obj.animation_data.action == action:
        slot = obj.animation_data.action_slot
        if slot is not None:
            return slot
    return action.slots[0] if len(action.slots) else None


def fcurves(action, obj=None):
    """The F-curve collection of `action` (for the slot `obj` uses, else the first); None if it has none."""
    if not SLOTTED:
        return action.fcurves
    slot = _slot(action, obj)
    if slot is None:
        return None
    for layer in action.layers:
        for strip in layer.strips:
            channelbag = strip.channelbag(slot)
            if channelbag is not None:
                return channelbag.fcurves
    return None


def new_fcurves(action, channels):
    """New F-curves on `action` (its first slot on 4.4+), one per (data_path, index, group) in
    `channels`, each in the channel group named `group`; returns them in order."""
    if not SLOTTED:
        return [action.fcurves.new(path, index=index, action_group=group) for path, index, group in channels]
    channelbag = action.layers[0].strips[0].channelbag(action.slots[0], ensure=True)
    groups = {g.name: g for g in channelbag.groups}
    created = []
    for path, index, group in channels:
        fcurve = channelbag.fcurves.new(path, index=index)
        if group not in groups:
            groups[group] = channelbag.groups.new(group)
        fcurve.group = groups[group]
        created.append(fcurve)
    return created


def assign(obj, action) -> None:
    """Make `action` the active action of `obj` (with its first slot on 4.4+)."""
    if obj.animation_data is None:
        obj.animation_data_create()
    obj.animation_data.action = action
    if SLOTTED and obj.animation_data.action_slot is None and len(action.slots):
        obj.animation_data.action_slot = action.slots[0]


def active_action(obj):
    return obj.animation_data.action if obj.animation_data is not None else None
