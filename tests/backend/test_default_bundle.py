"""The committed default bundle (models/default) loads with the current code, its manifest matches
the code's configs, and it generates and captions: a model change that breaks the bundle fails
here instead of for users."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from backend.bundle import load_bundle
from backend.service.engine import Engine

pytestmark = pytest.mark.usefixtures("one_thread")

DEFAULT = Path(__file__).resolve().parents[2] / "models" / "default"


def _config_classes():
    from backend.models.lamp import LampConfig
    from backend.models.m2t import M2TConfig
    from backend.models.t2m import T2MConfig
    from backend.models.vqvae import VQVAEConfig

    return {"vq": VQVAEConfig, "lamp": LampConfig, "t2m": T2MConfig, "m2t": M2TConfig}


@pytest.fixture(scope="module")
def bundle():
    assert (DEFAULT / "manifest.json").is_file(), f"{DEFAULT} is committed with the repository"
    return load_bundle(DEFAULT)


def test_the_default_bundle_holds_every_stage_and_fits_the_size_rules(bundle):
    assert sorted(bundle.stages) == ["lamp", "m2t", "t2m", "vq"]
    assert bundle.skeleton == "t2m" and bundle.feature_dim == 263 and bundle.num_joints == 22
    files = [p for p in DEFAULT.rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) < 100 * 2**20
    assert max(p.stat().st_size for p in files) < 50 * 2**20
    # base weights are referenced, never copied
    assert "package" in bundle.bert_source
    assert not any(p.suffix == ".gguf" for p in files)


def test_every_stage_config_is_one_the_code_reads_unchanged(bundle):
    for name, config_class in _config_classes().items():
        stored = dict(bundle.stages[name].config)
        config = config_class.from_dict(stored)  # unknown fields are refused
        required = {
            f.name
            for f in dataclasses.fields(config_class)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        }
        assert required <= set(stored), f"{name}: the bundle lacks {sorted(required - set(stored))}"
        assert config_class.from_dict(config.to_dict()) == config


@pytest.mark.slow
def test_the_default_bundle_walks_and_jumps_when_asked_and_captions_it(bundle, tmp_path):
    """The family of the motion matches the prompt (the caption checkers on the action alone, as the
    main job's promise is; exact counts are the T2M evaluation's business) for 3 of 4 seeds at least."""
    from training.eval.caption_checks import check_caption

    engine = Engine(bundle, device="cpu", batching=False, llm_cache_dir=tmp_path / "cache")
    try:
        for prompt, family, words in (
            ("a person walks forward.", "a person walks forward.", ("walk",)),
            ("a person jumps twice.", "a person jumps.", ("jump", "hop")),
        ):
            samples = engine.generate([prompt], seconds=4.0, seed=0, samples=4)[0].joints()
            assert samples.shape == (4, 80, 22, 3) and np.all(np.isfinite(samples))
            passed = [check_caption(joints, family, "t2m").passed for joints in samples]
            assert sum(passed) >= 3, (prompt, passed)
            # the captioner names the family of the generated motions the checkers accepted (greedy)
            captions = engine.caption([joints for joints, ok in zip(samples, passed) if ok], beams=1)
            named = sum(any(word in caption for word in words) for caption in captions)
            assert named >= len(captions) - 1, (prompt, captions)
    finally:
        engine.close()
