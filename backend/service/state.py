"""What the service holds between requests: the engine (loaded in the background), the opened
libraries (the most recently used MAX_OPEN_LIBRARIES of them) and the BVH folders being indexed."""

from __future__ import annotations

import re
import threading
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING

from fastapi import HTTPException
from fastapi.exceptions import RequestValidationError

from backend.service.indexing import IndexingJob, indexing_jobs
from backend.service.limits import LIBRARY_NAME, MAX_OPEN_LIBRARIES

if TYPE_CHECKING:
    from backend.library import Library
    from backend.service.engine import Engine


class ServiceState:
    """The engine (loaded in the background), the opened libraries (the most recently used
    MAX_OPEN_LIBRARIES of them: each keeps its embeddings' file mapped) and the indexing jobs."""

    def __init__(
        self,
        bundle: str | None,
        library_root: str | None,
        batching: bool = True,
        precision: str = "fp32",
        max_open_libraries: int = MAX_OPEN_LIBRARIES,
    ):
        self.bundle_arg = bundle
        self.batching = batching
        self.precision = precision
        self.library_root = Path(library_root) if library_root else None
        self.engine = None
        self.status = "loading"
        self.error: str | None = None
        self.max_open_libraries = max_open_libraries
        self._libraries: OrderedDict[str, tuple[int, object]] = OrderedDict()
        self.indexing = indexing_jobs()
        self._lock = threading.Lock()  # library writes and the cache

    def load(self) -> None:
        from backend.service.engine import Engine, default_bundle_path

        try:
            engine = Engine(self.bundle_arg or default_bundle_path(), batching=self.batching, precision=self.precision)
            engine.warm_up()
            self.engine, self.status = engine, "ready"
        except Exception as error:  # reported through /v1/health; the service stays up to say so
            self.status, self.error = "error", f"{type(error).__name__}: {error}"

    def ready_engine(self) -> Engine:
        if self.engine is None:
            raise HTTPException(503, detail=f"the models are {self.status}" + (f": {self.error}" if self.error else ""))
        return self.engine

    def ready_t2m_engine(self) -> Engine:
        """The engine, when its bundle has a usable t2m stage (409 otherwise): checked before a
        sequence or a path starts, not when its first segment is made."""
        from backend.service.engine import StageMissingError

        engine = self.ready_engine()
        try:
            engine.generation_defaults()
        except StageMissingError as error:
            raise HTTPException(409, detail=f"t2m: {error}") from None
        return engine

    def library_path(self, name: str) -> Path:
        if self.library_root is None:
            raise HTTPException(404, detail="library: this service was started without --library-root")
        if not re.match(LIBRARY_NAME, name):
            raise HTTPException(404, detail=f"library: no library named {name!r}")
        return self.library_root / name

    def library(self, name: str) -> Library:
        from backend.library import MANIFEST, LibraryError, open_library

        engine = self.ready_engine()
        path = self.library_path(name)
        try:
            stamp = (path / MANIFEST).stat().st_mtime_ns if (path / MANIFEST).is_file() else None
        except OSError:
            stamp = None
        if stamp is None:
            raise HTTPException(404, detail=f"library: no library named {name!r}")
        with self._lock:
            cached = self._libraries.get(name)
            if cached is None or cached[0] != stamp:
                try:
                    library = open_library(path, engine)
                    cached = ((path / MANIFEST).stat().st_mtime_ns, library)
                except (LibraryError, OSError) as error:
                    self._libraries.pop(name, None)
                    raise HTTPException(409, detail=f"library: {error}") from None
                self._libraries[name] = cached
            self._libraries.move_to_end(name)
            while len(self._libraries) > self.max_open_libraries:
                # the least recently used goes; its map closes with the last request still using it
                self._libraries.popitem(last=False)
            return cached[1]

    def forget(self, name: str) -> None:
        with self._lock:
            self._libraries.pop(name, None)

    @property
    def open_libraries(self) -> list[str]:
        return list(self._libraries)

    def library_names(self) -> list[str]:
        from backend.library import MANIFEST

        if self.library_root is None or not self.library_root.is_dir():
            return []
        return sorted(
            p.name for p in self.library_root.iterdir() if re.match(LIBRARY_NAME, p.name) and (p / MANIFEST).is_file()
        )

    # -- indexing folders of BVH files ----------------------------------------------------------
    def start_indexing(self, name: str, folder: str, replace: bool) -> IndexingJob:
        """Index `folder` into library `name` on a thread of its own: the request that asks for it
        and every other one are answered meanwhile (the engine interleaves them with its batches)."""
        from backend.library import MANIFEST

        engine = self.ready_engine()
        path = self.library_path(name)

        def make(key: str) -> IndexingJob:
            if not Path(folder).is_dir():
                raise RequestValidationError(
                    [{"loc": ("body", "folder"), "msg": f"{folder} is not a folder", "type": "value_error"}]
                )
            with self._lock:  # (the manifest is written under it)
                mode = "replace" if replace else ("add" if (path / MANIFEST).is_file() else "create")
            return IndexingJob(key, folder, mode)

        def index(job: IndexingJob) -> None:
            try:
                job.index(engine, path, lambda: self.library(job.name))
            finally:
                self.forget(job.name)

        return self.indexing.start(make, index, thread_name=lambda key: f"index-{key}", key=name)
