"""The local HTTP service: `python -m backend serve [--host 127.0.0.1] [--port 0] [--bundle DIR]`.

FastAPI on uvicorn, bound to loopback only, one random bearer token per launch. When it is ready to
accept connections it prints exactly one JSON line `{"port": ..., "token": ...}` on stdout (the
models keep loading in the background; /v1/health says when they are ready, other endpoints answer
503 until then). It stops cleanly on SIGTERM, and within 3 s of its parent process's (Blender's)
death whatever it is running.

Guards, outermost first: a Host header that is not a loopback name or address is refused (403: a
second guard against DNS rebinding, behind the token); a request without the launch token is
answered 401 before its body is read; bodies over 32 MB are 413; a body over 64 KB is parsed and
validated off the event loop (health answers while a large body is checked); a body is refused
before it is parsed when it holds more than 300,000 values, 100,000 lists and objects or 5,000
strings (no request needs as many), and each coordinate array is read straight into numpy: its
first bad value ends its check. Connections that
have not sent their headers within 5 s are closed, open connections are capped, the open-file limit
is raised to its hard limit at start, and a repeated error is logged once with a count
(`backend.service.connections`).

Errors: 401 without or with a wrong token; 403 for a Host that is not loopback; 422 for any invalid
request (a missing field, a wrong type, empty or over-long text, joints of the wrong shape, too many
frames or seconds, too many samples, NaN, non-JSON), with `detail` listing each problem found (at
most one per field: a field's check stops at its first bad value), `errors` how many, and `error`
one line naming the fields; 404 for an unknown library or id; 409 for generate / inpaint when the
bundle has no usable t2m stage and for caption when it has no usable m2t stage (missing, damaged, or
a captioner that cannot load: the other stages still serve), and for a library that cannot be read
(naming the file); 413 for bodies over 32 MB; 503 while loading.

Captions: POST /v1/caption {joints: (T, 22, 3) | [(T, 22, 3), ...]} or {features: (T, 263) | [...]},
optional beams (1 = greedy; default the bundle's) and max_new_tokens -> {captions: [one per motion],
beams, max_new_tokens}; at most 16 motions of 5 to 196 frames each (4 to 196 feature frames).

Generation: POST /v1/generate {text, seconds | frames, seed, guidance, iterations, samples, rank,
foot_lock} -> {fps, frames, text, guidance, iterations, foot_lock, match_threshold, samples: [{seed,
joints: [T][22][3], match, fit}]}: "match" is LaMP's text-motion cosine of the sample to the prompt,
below the bundle's calibrated "match_threshold" (null when uncalibrated) the model may not know the
motion ("rank": true puts the samples best first by it); POST /v1/inpaint adds {joints, keep: [[start,
end], ...]}: frame ranges [start, end) of the input to keep, within its first T - 1 frames (T joint
frames are T - 1 motion frames): [[0, T - 1]] continues the input, [[0, a], [b, T - 1]] fills in
between; the kept frames come back exactly as sent. Every motion is fitted onto the bundle's skeleton
(rigid bones; each sample's "fit" says how far that moved its hands and feet, metres) and its planted
feet are locked unless "foot_lock": false.
With "joints_format": "list" (the default) joints are nested lists rounded to 0.01 mm (written as
e.g. -0.01234); with "base64" each sample's joints are the base64 of its little-endian float32
(T, J, 3) bytes, unrounded, with "shape": [T, J, 3] beside them: about a third of the bytes and no
number parsing on the client.

Search: POST /v1/search {library, text | joints, k} -> {hits: [{id, score, caption}], score_threshold,
close_match}: for a text query of a calibrated bundle, close_match is false when the best hit is below
the bundle's calibrated search score ("no close match"); both are null for a search by motion.

Sequences: POST /v1/sequence {segments: [{text, seconds}, ...], seed, guidance, iterations, foot_lock,
joints_format} -> one continuous motion of the segments in order (up to 64 segments, 300 s in all), in
the generate answer's format with "segments": [{text, seconds, start, end}]; POST /v1/sequence/jobs
makes it in the background (202), GET /v1/sequence/jobs/{id} says how many segments are done (and
gives the result when done), DELETE cancels (backend.service.sequences).

Counts: asked for seconds or frames longer than the length estimator's estimate, a /v1/generate prompt
with a count or an end ("jumps twice", "sits down") is made at its estimate and continued in its end
state to the length asked for (backend.held_generation); the answer's "count_hold" {held, reason,
estimated_seconds, requested_seconds, segments} says whether and why (null without a length).

Paths: POST /v1/path {text, points: [[x, z] | [x, y, z], ...], seed, guidance, iterations, foot_lock,
joints_format} -> locomotion along the polyline (Y up, metres; up to 4,096 points and 1,000 m, and
what the prompt covers in 300 s of motion), in the generate answer's format with path_length, speed,
seconds and reached_end; POST /v1/path/jobs, GET and DELETE /v1/path/jobs/{id} as for sequences
(backend.service.paths).

Libraries: GET|POST /v1/libraries, DELETE /v1/libraries/{name} (its own copies of motions go with it;
indexed files stay), POST /v1/libraries/{name}/motions (copied into the library; a retried add of
motions the library already holds identically succeeds), GET|DELETE .../motions/{id}, and
POST /v1/libraries/{name}/bvh {folder} (202: indexes a folder of BVH files in the background, every
take captioned and embedded; the folder becomes the library's indexed root, or must lie in it when
the library has one) with GET .../bvh (progress) and DELETE .../bvh (cancel: nothing is written).

The package: `app` (create_app, service_app) and `routes/` (one module per concern); `schemas`,
`fields` and `limits` (the bodies, their validated fields, the limits); `bodies` (reading them),
`guards` (Host, token, size), `errors` (what errors become), `answers` (the motions' JSON); `state`
(engine, libraries), `jobs` (the one background-job registry) with `indexing`, `sequences` and
`paths`; `engine` (one loaded bundle), `process` (serve: loopback, launch line, parent watch) and
`connections` (connection-level guards). Nothing here is imported by lamp_blender.
"""
