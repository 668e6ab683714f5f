"""The backend's command line, `python -m backend COMMAND` (dispatch: `backend.cli.main`)."""
