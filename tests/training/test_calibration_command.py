"""`python -m training calibrate` on a tiny random bundle and a tiny data folder: the record lands in
the bundle where the backend reads it, the threshold is the chooser's on the bundle's own matches,
an in-domain set too small to trust gives no match threshold and says why, and bad arguments are one
line with exit code 2. (The committed bundle's numbers are in docs/drafts/calibration.md.)"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from training.eval.out_of_domain import OUT_OF_DOMAIN_PROMPTS

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

CAPTIONS = (
    "a person walks forward",
    "a person jumps twice",
    "a man waves his right hand",
    "a person kicks with the left leg",
    "a person sits down",
    "a person does something odd",
)
READABLE = 5  # the last caption is one the checkers do not read: it is left out of the in-domain set


def _data(folder: Path) -> Path:
    (folder / "new_joint_vecs").mkdir(parents=True)
    (folder / "texts").mkdir()
    rng = np.random.default_rng(0)
    ids = [f"{i:06d}" for i in range(len(CAPTIONS))]
    for clip_id, caption in zip(ids, CAPTIONS):
        frames = int(rng.integers(48, 90))
        np.save(folder / "new_joint_vecs" / f"{clip_id}.npy", rng.normal(0, 1, (frames, 263)).astype(np.float32))
        (folder / "texts" / f"{clip_id}.txt").write_text(f"{caption}#x/X#0.0#0.0\n")
    (folder / "test.txt").write_text("\n".join(ids) + "\n")
    return folder


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from tests.backend.bundle_helpers import make_tiny_full_bundle

    root = tmp_path_factory.mktemp("calibrate")
    return make_tiny_full_bundle(root), _data(root / "data")


def _copy(bundle: Path, target: Path) -> Path:
    import shutil

    shutil.copytree(bundle, target)
    return target


def _calibrate(bundle: Path, data: Path, *extra: str) -> int:
    from training.cli.main import main

    return main(["calibrate", "--bundle", str(bundle), "--data", str(data), "--device", "cpu", *extra])


def test_too_few_known_motions_give_no_match_threshold_and_say_why(tiny, tmp_path, capsys):
    from backend.bundle import load_bundle
    from backend.calibration import CALIBRATION_FILE
    from backend.service.engine import Engine

    bundle = _copy(tiny[0], tmp_path / "bundle")
    copy = tmp_path / "copy.json"
    assert (
        _calibrate(
            bundle, tiny[1], "--samples", "1", "--check-samples", "0", "--lengths", "estimated", "--json", str(copy)
        )
        == 0
    )
    record = json.loads((bundle / CALIBRATION_FILE).read_text())
    assert copy.read_bytes() == (bundle / CALIBRATION_FILE).read_bytes()  # what the pipeline copies back
    assert record["bundle_hash"] == load_bundle(bundle).hash and record["in_domain_prompts"] == READABLE
    # 5 prompts x 1 sample can never reach the 10 known motions a threshold needs
    assert record["match"]["threshold"] is None and "only" in record["match"]["reason"]
    assert len(record["match"]["per_out_of_domain_prompt"]) == len(OUT_OF_DOMAIN_PROMPTS) == 30
    assert list(record["match"]["per_out_of_domain_prompt"][0]["matches"]) == ["estimated"]
    search = record["search"]
    assert search["out_of_domain"]["n"] == 30 and search["in_domain"]["n"] == READABLE
    info = Engine(bundle, device="cpu").info()["calibration"]
    assert info["match_threshold"] is None and info["search_threshold"] == pytest.approx(search["threshold"])
    assert "match: only" in info["reason"]
    assert "library search, best hit" in capsys.readouterr().out


def test_the_threshold_is_the_choosers_on_the_bundles_own_matches(tiny, tmp_path, monkeypatch):
    """The caption checkers are replaced by ones that pass every motion (random weights generate
    noise, which no real check passes): what is tested is what calibrate does with their verdicts."""
    import training.eval.caption_checks as checks
    from backend.calibration import choose_threshold, read_calibration
    from backend.service.engine import Engine

    monkeypatch.setattr(checks, "check_caption", lambda joints, text, skeleton, fps: SimpleNamespace(passed=True))
    bundle = _copy(tiny[0], tmp_path / "bundle")
    assert _calibrate(bundle, tiny[1], "--samples", "2", "--check-samples", "1", "--seed", "3") == 0
    engine = Engine(bundle, device="cpu", batching=False)
    state = read_calibration(engine.bundle)
    known, unknown, groups = [], [], []
    for group, seconds in enumerate((None, 4.0)):  # the default lengths: the estimate and the panel's 4 s
        for texts, scores in ((CAPTIONS[:READABLE], known), (OUT_OF_DOMAIN_PROMPTS, unknown)):
            scores += [
                s.match for g in engine.generate(list(texts), seconds=seconds, seed=3, samples=2) for s in g.samples
            ]
        groups += [group] * (READABLE * 2)
    expected = choose_threshold(known, unknown, 0.1, known_groups=groups)
    assert state.match_threshold == pytest.approx(expected.threshold, abs=1e-4)
    record = json.loads((bundle / "evaluation" / "calibration.json").read_text())
    match = record["match"]
    assert match["out_of_domain"] == {"n": 120, "warned": pytest.approx(expected.unknown_warned, abs=1e-6)}
    assert match["in_domain"] == {"n": 20, "warned": pytest.approx(expected.known_warned, abs=1e-6)}
    assert [cell["seconds"] for cell in match["per_length"]] == ["estimated", "4 s"]
    for cell, group in zip(match["per_length"], (0, 1)):  # no length warns more than the cap
        mine = np.array(known)[np.array(groups) == group]
        assert cell["in_domain"]["warned"] == pytest.approx(np.mean(mine < expected.threshold), abs=1e-6)
        assert cell["in_domain"]["warned"] <= 0.1
    check = match["check"]
    assert check["seeds"] == [1003] and check["out_of_domain"]["n"] == 60 and len(check["per_length"]) == 2


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda b, d: ["--bundle", str(d)], "not a bundle"),
        (lambda b, d: ["--data", str(b)], "not a HumanML3D-layout data folder"),
        (lambda b, d: ["--samples", "0"], "samples must be >= 1"),
        (lambda b, d: ["--split", "val"], "has no val.txt"),
        (lambda b, d: ["--max-false-alarm", "1.5"], "max_false_alarm must be in [0, 1)"),
        (lambda b, d: ["--lengths", "4,fast"], "'fast' is neither a number of seconds nor 'estimated'"),
        (lambda b, d: ["--lengths", "20"], "20.0 s is not in [0.2, 9.8]"),
    ],
)
def test_bad_arguments_exit_2_naming_the_problem(tiny, change, words, capsys):
    from training.cli.main import main

    bundle, data = tiny
    argv = {"--bundle": str(bundle), "--data": str(data), "--device": "cpu"}
    changed = change(bundle, data)
    argv.update(dict(zip(changed[::2], changed[1::2])))
    assert main(["calibrate", *[item for pair in argv.items() for item in pair]]) == 2
    assert words in capsys.readouterr().err
    assert not (Path(bundle) / "evaluation" / "calibration.json").exists()


def test_the_report_shows_the_thresholds_and_rates_only_for_this_bundle(tiny, tmp_path):
    from backend.bundle import load_bundle
    from backend.calibration import write_calibration
    from training.report import write_report

    bundle = _copy(tiny[0], tmp_path / "bundle")
    bundle_hash = load_bundle(bundle).hash
    rates = {"out_of_domain": {"n": 60, "warned": 0.95}, "in_domain": {"n": 276, "warned": 0.033}}
    record = {
        "bundle_hash": bundle_hash,
        "settings": {"split": "test", "samples": 2},
        "in_domain_prompts": 220,
        "match": {
            "threshold": 0.451,
            **rates,
            "every_in_domain": {"n": 440, "warned": 0.052},
            "out_of_domain_prompts": {"n": 30, "warned_every_sample": 28},
        },
        "search": {"threshold": 0.438, **rates},
    }
    write_calibration(bundle, record)
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert (
        "| generated motion to prompt | calibration, all lengths | 0.4510 | 95.0% of 60 | 3.3% of 276 | 5.2% of 440 |"
        in text
    )
    assert "| library search, best hit | text queries | 0.4380 |" in text
    assert "warned on every one of their samples: 28 of 30" in text
    write_calibration(bundle, {**record, "bundle_hash": "0" * 64})  # a record of the bundle before retraining
    text = write_report(bundle, tmp_path / "docs").read_text()
    assert "made for another bundle" in text and "0.4510" not in text
