"""What the operator tests share when a fake client answers in place of the backend: the rig's own
skeleton (motion that is rigid on the default rig), a process that hands requests to the client, and
a recorder of every progress an operator's job reports."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np

from backend.motion.skeleton import T2M
from lamp_blender import skeleton_data

RIG_SKELETON = dataclasses.replace(  # t2m with the default rig's rest fans: motion that is rigid on the rig
    T2M,
    offset_directions=tuple(
        tuple(float(c) for c in (o / np.linalg.norm(o) if np.linalg.norm(o) > 0 else o))
        for o in skeleton_data.rig_rest_offsets()
    ),
)


class FakeProcess:
    """A running backend process whose calls go straight to `client`; `served_limits` as a backend's
    /v1/health serves them (None: a backend older than them, nothing checked)."""

    running = True

    def __init__(self, client, served_limits: dict | None = None):
        self.client, self.served_limits = client, served_limits

    def call(self, request):
        return request(self.client)


def install_fake_backend(monkeypatch, client, served_limits: dict | None = None) -> SimpleNamespace:
    """The session's backend answers through `client` and serves `served_limits`; replace `.client` or
    `.served_limits` of the returned holder to answer otherwise within a test."""
    from lamp_blender.session import SESSION

    holder = SimpleNamespace(client=client, served_limits=served_limits)
    monkeypatch.setattr(SESSION, "backend", lambda preferences=None: FakeProcess(holder.client, holder.served_limits))
    return holder


def recorded_jobs(monkeypatch) -> list:
    """[(job, message, fraction)] of every progress the operator's job reports (the job itself too:
    the worker may report before SESSION.job is set)."""
    from lamp_blender.jobs import Job

    seen, original = [], Job.set_progress

    def recording(self, fraction, message):
        original(self, fraction, message)
        seen.append((self, message, self.progress))

    monkeypatch.setattr(Job, "set_progress", recording)
    return seen
