"""The service's limits: what a request may hold and ask for, and how long the process waits
(docs/design.md §3 lists them with where else each is enforced).
"""

from __future__ import annotations

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
LOOPBACK_HOST_NAMES = ("127.0.0.1", "localhost", "[::1]")  # as a Host header writes them
MAX_TEXT_CHARS = 300
MAX_FRAMES = 196  # 9.8 s at 20 fps
MIN_JOINT_FRAMES = 5  # LaMP's motion encoder needs 4 motion frames: 5 joint frames
MIN_FEATURE_FRAMES = 4
MAX_BODY_BYTES = 32 * 1024 * 1024
# What a body may hold, counted on its bytes before it is parsed (strings count the characters in
# them too): the largest requests, 16 motions of 196 frames, hold 207k numbers in 72k lists
MAX_BODY_VALUES = 300_000  # values (commas)
MAX_BODY_CONTAINERS = 100_000  # lists and objects
MAX_BODY_STRINGS = 5_000  # strings, object keys included (pairs of quotes)
INLINE_BODY_BYTES = 64 * 1024  # bodies up to this are parsed on the event loop (< 2 ms), larger ones off it
MAX_K = 100
MAX_SAMPLES = 16
MAX_SECONDS = MAX_FRAMES / 20.0
MAX_SEED = 2**32 - 1
MAX_ITERATIONS = 100
MAX_GUIDANCE = 50.0
MAX_KEEP_RANGES = 8
MAX_CAPTION_MOTIONS = 16
MAX_BEAMS = 8
MAX_CAPTION_TOKENS = 64
MAX_ADDED_MOTIONS = 16  # a request; the client sends more in several
MAX_STORED_TEXT_CHARS = 1000  # a caption or tag stored in a library
MAX_OPEN_LIBRARIES = 16  # libraries kept open (each maps its embeddings: one open file)
JOINT_DECIMALS = 5  # 0.01 mm: far below what a rig can show, and half the JSON of full floats
JOINTS_FORMATS = ("list", "base64")
LIBRARY_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$"
PARENT_POLL_SECONDS = 0.25
PARENT_EXIT_GRACE_SECONDS = 1.5  # after the parent's death: then the process exits, whatever runs
SHUTDOWN_GRACE_SECONDS = 2  # SIGTERM: requests in flight get this long, then are cancelled
MAX_COORDINATE = 1e4  # metres (joints) or feature units: far past any motion; keeps float32 and the JSON exact
MAX_REPORTED_ERRORS = 20  # of the problems found, the first 20 are listed
