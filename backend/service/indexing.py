"""Folders of BVH files indexed into libraries in the background (POST /v1/libraries/{name}/bvh): one
job per library name, each on its own thread, every take captioned and embedded by the engine (which
interleaves them with the requests it answers meanwhile); a cancelled one writes nothing."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from backend.service.jobs import BackgroundJob, JobRegistry
from backend.service.schemas import IndexJob

if TYPE_CHECKING:
    from collections.abc import Callable

    from backend.library import Library
    from backend.service.engine import Engine


class IndexingJob(BackgroundJob):
    """A BVH folder being indexed into library `key` (its name)."""

    def __init__(self, name: str, folder: str, mode: str):
        super().__init__(name)
        self.folder, self.mode = folder, mode  # mode: create, add or replace
        self.stage, self.done, self.total = "reading", 0, 0
        self.count: int | None = None
        self.added: int | None = None

    @property
    def name(self) -> str:
        return self.key

    def progress(self, done: int, total: int, stage: str) -> None:
        from backend.library import IndexingCancelled

        if self.cancel.is_set():
            raise IndexingCancelled()
        self.done, self.total, self.stage = done, total, stage

    def index(self, engine: Engine, path: Path, opened: Callable[[], Library]) -> None:
        """Index the folder into the library at `path`; `opened()` is the library as it stands (for
        the count an add adds)."""
        from backend.library import IndexingCancelled, LibraryError, index_bvh_folder

        def work() -> None:
            before = len(opened()) if self.mode == "add" else 0
            library = index_bvh_folder(self.folder, path, engine, mode=self.mode, progress=self.progress)
            self.count, self.added = len(library), len(library) - before
            self.stage = "done"

        self.run(work, cancelled=(IndexingCancelled,), plain=(LibraryError, ValueError, OSError))

    def state(self) -> dict:
        return IndexJob(
            name=self.name,
            folder=self.folder,
            status=self.status,
            stage=self.stage,
            done=self.done,
            total=self.total,
            count=self.count,
            added=self.added,
            error=self.error,
        ).model_dump()


def indexing_jobs() -> JobRegistry[IndexingJob]:
    """One job per library: a second while one runs is a 409; every finished one is kept (one per
    library name) for GET .../bvh to report."""
    return JobRegistry(
        unknown=lambda name: f"library: nothing was indexed into {name!r} since the service started",
        key_busy=lambda job: f"library: {job.name!r} is already indexing {job.folder}",
    )
