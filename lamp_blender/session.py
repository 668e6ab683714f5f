"""What the add-on holds between operator calls: the backend process and the one UI job in flight.

Blender makes a new operator instance for every call, so this state has to live outside them; it is
one Session object created with the add-on (register) and shut down with it (unregister), the only
module-level state of lamp_blender. The backend configuration comes from the add-on preferences, or
from `configure()` where no preferences exist (the bpy module, the batch script, tests).
"""

from __future__ import annotations

from pathlib import Path

from .backend_process import BackendConfig, BackendProcess, checkout_from_python, venv_python
from .jobs import Job, JobState

PACKAGE_ROOT = Path(__file__).resolve().parent


def default_config() -> BackendConfig:
    """The checkout this package sits in (legacy add-on or bpy module): its .venv and libraries/."""
    checkout = PACKAGE_ROOT.parent
    python = venv_python(checkout)
    if not python.is_file() or checkout_from_python(python) is None:
        return BackendConfig(python="")
    return BackendConfig(python=str(python), library_root=str(checkout / "libraries"))


def config_from_preferences(preferences) -> BackendConfig:
    python = preferences.backend_python
    checkout = preferences.checkout or (str(checkout_from_python(python) or "") if python else "")
    library_root = preferences.library_root or (str(Path(checkout) / "libraries") if checkout else "")
    return BackendConfig(
        python=python,
        bundle=preferences.bundle,
        library_root=library_root,
        checkout=checkout,
        port=preferences.port,
        device=preferences.device,
        precision=preferences.precision,
    )


class Session:
    def __init__(self):
        self._override: BackendConfig | None = None
        self._process: BackendProcess | None = None
        self.job: Job | None = None

    def configure(self, config: BackendConfig | None) -> None:
        """Use `config` instead of the preferences (None: back to the preferences)."""
        self._override = config

    def adopt(self, process: BackendProcess) -> None:
        """Use an already made process manager (the batch script, tests) and its configuration."""
        if self._process is not None and self._process is not process:
            self._process.stop()
        self._override, self._process = process.config, process

    def detach(self) -> BackendProcess | None:
        """Forget the process manager without stopping it (its owner stops it); back to the preferences."""
        process, self._process, self._override = self._process, None, None
        return process

    def config(self, preferences=None) -> BackendConfig:
        if self._override is not None:
            return self._override
        if preferences is not None:
            return config_from_preferences(preferences)
        return default_config()

    def backend(self, preferences=None) -> BackendProcess:
        """The process manager for the current configuration (a changed one replaces the old)."""
        config = self.config(preferences)
        if self._process is None or self._process.config != config:
            if self._process is not None:
                self._process.stop()
            self._process = BackendProcess(config)
        return self._process

    @property
    def process(self) -> BackendProcess | None:
        return self._process

    @property
    def busy(self) -> bool:
        return self.job is not None and self.job.poll() is JobState.RUNNING

    def shutdown(self) -> None:
        if self.job is not None:
            self.job.cancel()
            self.job = None
        if self._process is not None:
            self._process.stop()
            self._process = None


SESSION = Session()
