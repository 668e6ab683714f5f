"""The HTTP API fuzzed from its own OpenAPI document (schemathesis) against a live service: a
`python -m backend serve` subprocess on loopback, on a tiny random full bundle (t2m and m2t) with a
library root. Every operation gets valid and invalid requests; each answer goes through every
schemathesis check except those the schema cannot express:

- positive_data_acceptance (a request the schema allows must succeed), not for the operations that
  take motions or files, whose validators look further than a JSON schema can: a motion's bones
  must have a length (all-zero joints, the fuzzer's first example, cannot be turned into features),
  in-painting's kept ranges must lie within the input's frames (a relation between two fields),
  captioned features must be as wide as the bundle's (263 for t2m, known once it is loaded), a
  folder of BVH files must exist on this machine, a sequence's segments may last 300 s in all (a
  sum over the items), and at most two sequence jobs run at once (a 409 beyond: state); a path must
  not need more than 300 s of the prompt's motion (its speed is measured on a probe clip), and at most
  two path jobs run at once;
- use_after_free, ensure_resource_availability, object_level_authorization: stateful checks that
  follow links between operations; the document declares none (and the service has one user).

At least 2,000 requests; none may be a server error or break the schema. LAMP_FUZZ_ONLY=/v1/sequence
fuzzes only the operations whose path starts so (and drops the counts' floor)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import CHECKS, load_all_checks

from tests.backend.bundle_helpers import make_tiny_full_bundle

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
EXAMPLES = int(os.environ.get("LAMP_FUZZ_EXAMPLES", "80"))  # per operation and mode; the checks add requests
STATEFUL = {"use_after_free", "ensure_resource_availability", "object_level_authorization"}
# operations whose validators the schema cannot fully express (see the module docstring)
BEYOND_THE_SCHEMA = {
    ("/v1/search", "POST"),
    ("/v1/embed", "POST"),
    ("/v1/caption", "POST"),
    ("/v1/inpaint", "POST"),
    ("/v1/libraries/{name}/motions", "POST"),
    ("/v1/libraries/{name}/bvh", "POST"),
    ("/v1/sequence", "POST"),
    ("/v1/sequence/jobs", "POST"),
    ("/v1/path", "POST"),
    ("/v1/path/jobs", "POST"),
}
if os.environ.get("LAMP_FUZZ_ALL"):  # to see what the exclusion hides
    BEYOND_THE_SCHEMA = set()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    bundle = make_tiny_full_bundle(root, with_m2t=True)
    (root / "libraries").mkdir()
    process = subprocess.Popen(
        [sys.executable, "-m", "backend", "serve", "--bundle", str(bundle), "--library-root", str(root / "libraries")],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready = json.loads(process.stdout.readline())
    base, headers = f"http://127.0.0.1:{ready['port']}", {"Authorization": f"Bearer {ready['token']}"}
    for _ in range(600):
        request = urllib.request.Request(base + "/v1/health", headers=headers)
        with urllib.request.urlopen(request, timeout=30) as response:
            if json.loads(response.read())["status"] != "loading":
                break
        time.sleep(0.1)
    request = urllib.request.Request(
        base + "/v1/libraries",
        data=json.dumps({"name": "clips"}).encode(),
        headers={**headers, "Content-Type": "application/json"},
    )
    urllib.request.urlopen(request, timeout=60).read()
    schema = schemathesis.openapi.from_url(base + "/v1/openapi.json", headers=headers)
    yield schema, headers
    process.terminate()
    process.wait(30)


def _checks(operation: tuple[str, str]) -> list:
    load_all_checks()
    excluded = STATEFUL | ({"positive_data_acceptance"} if operation in BEYOND_THE_SCHEMA else set())
    return [CHECKS.get_one(name) for name in CHECKS.get_all_names() if name not in excluded]


def test_the_live_service_answers_2000_fuzzed_requests_without_a_server_error_or_a_schema_violation(live):
    schema, headers = live
    only = os.environ.get("LAMP_FUZZ_ONLY")
    operations = [
        (path, method.upper()) for path in schema for method in schema[path] if only is None or path.startswith(only)
    ]
    assert len(operations) >= (1 if only else 16), operations
    sent, failures = [0], []

    for path, method in operations:
        operation = schema[path][method]
        checks = _checks((path, method))
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

            @settings(
                max_examples=EXAMPLES,
                deadline=None,
                database=None,
                suppress_health_check=list(HealthCheck),
                derandomize=True,
            )
            @given(case=operation.as_strategy(mode))
            def fuzz(case):
                response = case.call(headers=headers, timeout=120)
                sent[0] += 1
                try:
                    case.validate_response(response, checks=checks, headers=headers)
                except Exception as error:  # every distinct failure is reported at the end, not just the first
                    failures.append(f"{method} {path} ({mode.value}): {str(error)[:1500]}")

            fuzz()
    assert not failures, f"{len(failures)} failures of {sent[0]} requests:\n\n" + "\n\n".join(failures[:10])
    assert only or sent[0] >= 2000, sent[0]
    print(f"{sent[0]} fuzzed requests (and the checks' own), no failure")
