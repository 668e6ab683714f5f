"""The bundle's "may not know this motion" / "no close match" thresholds: the threshold chooser on
synthetic scores, the record in the bundle (read back, ignored when stale or damaged, outside the
bundle hash), every generated sample's match, and the service and the command line serving both."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from backend.calibration import (
    CALIBRATION_FILE,
    Calibration,
    choose_threshold,
    is_low,
    read_calibration,
    write_calibration,
)

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}


# -- the chooser ----------------------------------------------------------------------------------
def _rates(known, unknown, threshold):
    return np.mean(np.asarray(unknown) < threshold), np.mean(np.asarray(known) < threshold)


def test_disjoint_sets_are_split_halfway_between_them():
    choice = choose_threshold(known=[0.5, 0.6, 0.7], unknown=[0.1, 0.2, 0.3])
    assert choice.threshold == pytest.approx(0.4)
    assert (choice.unknown_warned, choice.known_warned) == (1.0, 0.0)
    assert (choice.unknown_n, choice.known_n) == (3, 3)


@pytest.mark.parametrize("seed", range(5))
def test_no_threshold_separates_better_within_the_false_alarm_cap(seed):
    rng = np.random.default_rng(seed)
    known, unknown = rng.normal(0.55, 0.06, 300), rng.normal(0.40, 0.07, 60)
    choice = choose_threshold(known, unknown, max_false_alarm=0.10)
    unknown_rate, known_rate = _rates(known, unknown, choice.threshold)
    assert (choice.unknown_warned, choice.known_warned) == pytest.approx((unknown_rate, known_rate))
    assert choice.known_warned <= 0.10
    for threshold in np.linspace(0.0, 1.0, 4001):  # brute force over a fine grid
        u, k = _rates(known, unknown, threshold)
        if k <= 0.10:
            assert u - k <= choice.unknown_warned - choice.known_warned + 1e-12, threshold


def test_the_false_alarm_cap_pulls_the_threshold_down():
    rng = np.random.default_rng(1)
    known, unknown = rng.normal(0.5, 0.1, 400), rng.normal(0.4, 0.1, 400)  # heavy overlap
    free = choose_threshold(known, unknown, max_false_alarm=1.0)
    capped = choose_threshold(known, unknown, max_false_alarm=0.05)
    assert free.known_warned > 0.05 >= capped.known_warned
    assert capped.threshold < free.threshold and capped.unknown_warned < free.unknown_warned


def test_the_cap_holds_within_every_group_of_known_scores():
    # group 1 (say, motions generated at 4 s) sits lower: the pooled cap would let it warn 40%
    known = [0.50, 0.52, 0.54, 0.56, 0.58, 0.60, 0.62, 0.64, 0.66, 0.68] + [
        0.41,
        0.42,
        0.43,
        0.44,
        0.6,
        0.6,
        0.6,
        0.6,
        0.6,
        0.6,
    ]
    groups = [0] * 10 + [1] * 10
    unknown = [0.2, 0.3, 0.35, 0.45, 0.46]
    pooled = choose_threshold(known, unknown, max_false_alarm=0.2)
    grouped = choose_threshold(known, unknown, max_false_alarm=0.2, known_groups=groups)
    assert pooled.threshold == pytest.approx(0.48) and pooled.known_warned == pytest.approx(0.2)
    assert grouped.threshold == pytest.approx(0.38) and grouped.unknown_warned == pytest.approx(0.6)
    assert np.mean(np.array(known[10:]) < grouped.threshold) <= 0.2
    with pytest.raises(ValueError, match="known_groups: 3 labels for 20 known scores"):
        choose_threshold(known, unknown, known_groups=[0, 1, 0])


def test_ties_go_to_fewer_false_alarms_then_to_the_wider_gap():
    # between 0.0 and 0.5 and between 0.6 and 1.0 both separate by 0.5; the first warns no known score
    choice = choose_threshold(known=[0.5, 1.0], unknown=[0.0, 0.6], max_false_alarm=1.0)
    assert choice.threshold == pytest.approx(0.25) and choice.known_warned == 0.0
    # sets that cannot be told apart: warning nobody (below every score) beats every other choice
    flat = choose_threshold(known=[0.3, 0.3], unknown=[0.3])
    assert flat.threshold < 0.3 and flat.unknown_warned == flat.known_warned == 0.0


@pytest.mark.parametrize(
    "known, unknown, cap, words",
    [
        ([], [0.1], 0.1, "known: no scores"),
        ([0.5], [], 0.1, "unknown: no scores"),
        ([0.5, float("nan")], [0.1], 0.1, "known: holds NaN"),
        ([0.5], [0.1], 1.5, "max_false_alarm must be in [0, 1]"),
    ],
)
def test_bad_scores_are_refused_naming_the_problem(known, unknown, cap, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        choose_threshold(known, unknown, cap)


def test_a_score_at_the_threshold_is_not_low():
    assert is_low(0.29, 0.3) and not is_low(0.3, 0.3) and not is_low(0.5, 0.3)
    assert not is_low(None, 0.3) and not is_low(0.1, None)


# -- the record in the bundle ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_bundles(tmp_path_factory):
    from tests.backend.bundle_helpers import make_tiny_full_bundle, write_tiny_humanml3d

    root = tmp_path_factory.mktemp("calibration")
    return make_tiny_full_bundle(root), write_tiny_humanml3d(root / "data", count=6)


def _record(bundle_hash: str, match=0.3, search=0.2) -> dict:
    return {
        "bundle_hash": bundle_hash,
        "match": {
            "threshold": match,
            "out_of_domain": {"n": 60, "warned": 0.9},
            "in_domain": {"n": 200, "warned": 0.05},
        },
        "search": {"threshold": search},
    }


def _copy(bundle: Path, target: Path) -> Path:
    import shutil

    shutil.copytree(bundle, target)
    return target


def test_a_written_record_is_read_back_and_leaves_the_bundle_verifiable(tiny_bundles, tmp_path):
    from backend.bundle import load_bundle
    from backend.service.engine import Engine

    bundle = load_bundle(_copy(tiny_bundles[0], tmp_path / "bundle"))
    missing = read_calibration(bundle)
    assert not missing.calibrated and "not calibrated" in missing.reason and "training calibrate" in missing.reason
    path = write_calibration(bundle.path, _record(bundle.hash))
    assert path == bundle.path / CALIBRATION_FILE and not list(path.parent.glob(".*"))  # no temporary left
    state = read_calibration(load_bundle(bundle.path))  # the bundle still verifies with the record in it
    assert (state.match_threshold, state.search_threshold, state.reason) == (0.3, 0.2, None)
    assert state.rates["match"]["out_of_domain"] == {"n": 60, "warned": 0.9}
    info = Engine(bundle.path, device="cpu").info()["calibration"]
    assert info["match_threshold"] == 0.3 and info["search_threshold"] == 0.2
    with pytest.raises(ValueError, match="bundle_hash"):
        write_calibration(bundle.path, {"match": {"threshold": 0.3}})


@pytest.mark.parametrize(
    "content, words",
    [
        (lambda h: {**_record("0" * 64), "format": 1}, "calibrated on another bundle"),
        (lambda h: "{not json", "cannot be read"),
        (lambda h: {**_record(h), "format": 99}, "not a calibration record"),
        (lambda h: {**_record(h, match="high"), "format": 1}, "match.threshold must be a finite number"),
    ],
)
def test_a_stale_or_damaged_record_gives_no_thresholds_and_says_why(tiny_bundles, tmp_path, content, words):
    from backend.bundle import load_bundle

    bundle = load_bundle(_copy(tiny_bundles[0], tmp_path / "bundle"))
    (bundle.path / "evaluation").mkdir(exist_ok=True)
    record = content(bundle.hash)
    (bundle.path / CALIBRATION_FILE).write_text(record if isinstance(record, str) else json.dumps(record))
    state = read_calibration(bundle)
    assert state == Calibration(reason=state.reason) and words in state.reason
    assert "python -m training calibrate" in state.reason


def test_a_record_without_a_match_threshold_keeps_its_reason(tiny_bundles, tmp_path):
    from backend.bundle import load_bundle

    bundle = load_bundle(_copy(tiny_bundles[0], tmp_path / "bundle"))
    write_calibration(
        bundle.path,
        {"bundle_hash": bundle.hash, "match": {"threshold": None, "reason": "too few"}, "search": {"threshold": 0.4}},
    )
    state = read_calibration(bundle)
    assert state.match_threshold is None and state.search_threshold == 0.4 and state.reason == "match: too few"


# -- every sample's match -------------------------------------------------------------------------
def test_every_generated_and_inpainted_sample_carries_its_match(tiny_bundles):
    from backend.service.engine import Engine

    engine = Engine(tiny_bundles[0], device="cpu", batching=False)
    generation = engine.generate("a man jumps", frames=32, seed=3, samples=3, iterations=2)[0]
    assert [s.seed for s in generation.samples] == [3, 4, 5]  # not reordered without rank
    text = engine.embed_text(["a man jumps"])[0]
    for sample in generation.samples:
        pooled = engine.embed_motion([sample.features], pooled=True)[0]
        assert sample.match == pytest.approx(float(pooled @ text), abs=1e-5)
    inpainted = engine.inpaint("a man jumps", generation.samples[0].joints, [(0, 16)], seed=1, samples=2, iterations=2)
    assert all(isinstance(s.match, float) for s in inpainted.samples)


# -- the service and the command line -------------------------------------------------------------
def _launch(bundle: Path, library_root: Path):
    from tests.backend.test_server import Client

    process = subprocess.Popen(
        [sys.executable, "-m", "backend", "serve", "--bundle", str(bundle), "--library-root", str(library_root)],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = process.stdout.readline()
    if not line:
        process.kill()
        raise AssertionError(f"no ready line; stderr: {process.stderr.read()}")
    ready = json.loads(line)
    client = Client(ready["port"], ready["token"])
    for _ in range(600):
        status, body = client.call("/v1/health")
        if body.get("status") != "loading":
            break
        time.sleep(0.1)
    assert body["status"] == "ready", body
    return process, client


@pytest.fixture(scope="module")
def calibrated(tiny_bundles, tmp_path_factory):
    """A calibrated copy of the tiny bundle, its engine, a library of the tiny clips, and a service
    on them. The search threshold lies between the best scores of two texts, so one finds a close
    match and the other does not."""
    from backend.library import build_from_humanml3d
    from backend.service.engine import Engine

    root = tmp_path_factory.mktemp("calibrated")
    bundle = _copy(tiny_bundles[0], root / "bundle")
    engine = Engine(bundle, device="cpu", batching=False)
    library = build_from_humanml3d(tiny_bundles[1], root / "libraries" / "clips", engine)
    best = {text: library.search_text(engine, text, k=1)[0].score for text in ("a person walks", "a man waves")}
    (low, _), (high, _) = sorted(best.items(), key=lambda item: item[1])
    assert best[high] > best[low]
    write_calibration(bundle, _record(engine.bundle.hash, match=2.0, search=(best[low] + best[high]) / 2))
    engine = Engine(bundle, device="cpu", batching=False)  # reads the record
    process, client = _launch(bundle, root / "libraries")
    yield {"bundle": bundle, "engine": engine, "client": client, "close": high, "far": low}
    process.terminate()
    process.wait(30)


def test_the_service_returns_every_samples_match_and_the_threshold(calibrated):
    client, engine = calibrated["client"], calibrated["engine"]
    status, health = client.call("/v1/health")
    assert status == 200 and health["bundle"]["calibration"]["match_threshold"] == 2.0
    status, body = client.call(
        "/v1/generate", {"text": "a person walks", "frames": 24, "seed": 5, "samples": 2, "iterations": 2}
    )
    assert status == 200, body
    assert body["match_threshold"] == 2.0
    expected = engine.generate("a person walks", frames=24, seed=5, samples=2, iterations=2)[0]
    assert [s["match"] for s in body["samples"]] == pytest.approx([s.match for s in expected.samples], abs=1e-5)
    joints = expected.samples[0].joints.tolist()
    status, body = client.call(
        "/v1/inpaint",
        {
            "text": "a person sits down",
            "joints": joints,
            "keep": [[0, 12]],
            "frames": 32,
            "iterations": 2,
            "joints_format": "base64",
        },
    )
    assert status == 200, body
    assert body["match_threshold"] == 2.0 and isinstance(body["samples"][0]["match"], float)


def test_the_service_says_when_a_text_search_has_no_close_match(calibrated):
    client = calibrated["client"]
    threshold = read_calibration(calibrated["engine"].bundle).search_threshold
    status, body = client.call("/v1/search", {"text": calibrated["close"], "library": "clips", "k": 2})
    assert status == 200 and body["close_match"] is True and body["score_threshold"] == pytest.approx(threshold)
    assert body["hits"][0]["score"] >= threshold
    status, body = client.call("/v1/search", {"text": calibrated["far"], "library": "clips", "k": 2})
    assert status == 200 and body["close_match"] is False and body["hits"][0]["score"] < threshold
    rng = np.random.default_rng(0)
    motion = (np.cumsum(rng.normal(0, 0.01, (30, 22, 3)), axis=0) + 1.0).tolist()
    status, body = client.call("/v1/search", {"joints": motion, "library": "clips", "k": 2})
    assert status == 200 and body["close_match"] is None and body["score_threshold"] is None  # another scale


def test_the_openapi_document_describes_the_match_and_the_thresholds(calibrated):
    status, document = calibrated["client"].call("/v1/openapi.json")
    schemas = document["components"]["schemas"]
    assert "match_threshold" in schemas["GenerateResponse"]["required"]
    assert "may not know" in schemas["GeneratedSample"]["properties"]["match"]["description"]
    assert {"score_threshold", "close_match"} <= set(schemas["SearchResponse"]["properties"])


def _backend(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "backend", *args], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=180
    )


def test_the_command_line_prints_the_matches_and_warns_below_the_threshold(calibrated, tiny_bundles, tmp_path):
    bundle = calibrated["bundle"]
    done = _backend(
        "generate",
        "a person walks",
        "--frames",
        "24",
        "--samples",
        "2",
        "--iterations",
        "2",
        "--bundle",
        str(bundle),
        "--out",
        str(tmp_path / "w.npy"),
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    expected = calibrated["engine"].generate("a person walks", frames=24, samples=2, iterations=2)[0]
    assert report["matches"] == pytest.approx([s.match for s in expected.samples], abs=1e-5)
    assert report["match_threshold"] == 2.0
    warnings = [line for line in done.stderr.splitlines() if line.startswith("warning: sample")]
    assert len(warnings) == 2 and all("the model may not know this motion" in line for line in warnings)
    plain = _backend(
        "generate",
        "a person walks",
        "--frames",
        "24",
        "--iterations",
        "2",
        "--bundle",
        str(tiny_bundles[0]),
        "--out",
        str(tmp_path / "p.npy"),
    )  # uncalibrated: no warning
    assert plain.returncode == 0 and json.loads(plain.stdout)["match_threshold"] is None
    assert "warning" not in plain.stderr
    library = str(Path(bundle).parent / "libraries" / "clips")
    far = _backend("search", calibrated["far"], "--library", library, "-k", "2", "--bundle", str(bundle))
    assert far.returncode == 0 and "no close match" in far.stderr
    close = _backend("search", calibrated["close"], "--library", library, "-k", "2", "--bundle", str(bundle))
    assert close.returncode == 0 and "no close match" not in close.stderr


def test_the_committed_bundle_is_calibrated_within_the_issues_rates():
    """Issue #38: the warning fires on at least 80% of the 30 out-of-domain prompts' samples and on at
    most 10% of the in-domain set; the record must be this bundle's (recalibrate after retraining)."""
    from backend.bundle import load_bundle
    from backend.service.engine import default_bundle_path

    bundle = load_bundle(default_bundle_path())
    state = read_calibration(bundle)
    assert state.match_threshold is not None and state.search_threshold is not None, state.reason
    record = json.loads((bundle.path / CALIBRATION_FILE).read_text())
    for rates in (record["match"], record["match"]["check"], record["search"]):
        assert rates["out_of_domain"]["warned"] >= 0.8 and rates["in_domain"]["warned"] <= 0.1
    assert all(cell["in_domain"]["warned"] <= 0.1 for cell in record["match"]["per_length"])
