"""A bundle says what it was trained on and under which terms."""

import json

from backend.bundle import load_bundle
from tests.backend.bundle_helpers import make_tiny_bundle
from training.bundle_terms import licence_text, terms_summary, training_data


def _folders(tmp_path):
    corpus, real, mix = tmp_path / "corpus", tmp_path / "bandai-namco", tmp_path / "mix"
    for folder in (corpus, real, mix):
        folder.mkdir()
    (corpus / "corpus.json").write_text("{}")
    (real / "bandai_namco.json").write_text("{}")
    (mix / "sources.json").write_text(
        json.dumps({"sources": [{"path": str(corpus), "weight": 2.0}, {"path": str(real), "weight": 1.0}]})
    )
    return corpus, real, mix


def test_the_procedural_corpus_alone_is_free_of_third_party_terms(tmp_path):
    corpus, _, _ = _folders(tmp_path)
    data = training_data([corpus])
    assert terms_summary(data) == "trained on LaMP for Blender's procedural corpus: free of third-party data terms"
    assert "non-commercial" not in licence_text(data, "MiniLM, Apache-2.0", None).split("Training data")[0]


def test_real_non_commercial_data_makes_the_bundle_non_commercial(tmp_path):
    _, _, mix = _folders(tmp_path)
    data = training_data([mix, mix])
    assert [d["name"] for d in data] == ["LaMP for Blender's procedural corpus", "Bandai Namco Research Motion Dataset"]
    summary = terms_summary(data)
    assert "non-commercial use only (CC BY-NC 4.0, with attribution)" in summary
    text = licence_text(data, "all-MiniLM-L6-v2, Apache-2.0", "SmolLM2-135M-Instruct, Apache-2.0")
    assert "arXiv 2306.08861" in text and "sampling weight 2" in text and "SmolLM2" in text
    # the summary line opens the licence with the data sets' names as they are written
    assert text.splitlines()[2] == f"T{summary[1:]}." and "Bandai Namco Research Motion Dataset" in text.splitlines()[2]


def test_a_written_bundle_carries_its_licence_and_says_its_terms(tmp_path):
    bundle = load_bundle(make_tiny_bundle(tmp_path))
    assert (bundle.path / "LICENSE").read_text().startswith("LaMP for Blender model bundle: terms")
    # the tiny runs' data folder is neither the corpus nor a known real set: said so, never assumed free
    assert bundle.info()["terms"].endswith("terms unknown, see each data set's licence")


def test_a_source_recorded_where_it_no_longer_resolves_is_known_by_its_carried_licence(tmp_path):
    corpus, _, _ = _folders(tmp_path)
    mix = tmp_path / "old-mix"
    (mix / "licences" / "bandai-namco").mkdir(parents=True)
    (mix / "licences" / "bandai-namco" / "LICENSE-Bandai-Namco-Research-Motiondataset-2").write_text("CC BY-NC 4.0")
    sources = [{"path": str(corpus), "weight": 2.0}, {"path": "runs/elsewhere/bandai-namco", "name": "bandai-namco"}]
    (mix / "sources.json").write_text(json.dumps({"sources": sources}))
    data = training_data([mix])
    assert [d["name"] for d in data] == ["LaMP for Blender's procedural corpus", "Bandai Namco Research Motion Dataset"]
    assert terms_summary(data).endswith("non-commercial use only (CC BY-NC 4.0, with attribution)")
    (mix / "licences" / "bandai-namco" / "LICENSE-Bandai-Namco-Research-Motiondataset-2").unlink()
    assert "terms unknown" in terms_summary(training_data([mix]))  # nothing says what it was: never assumed


def test_stages_that_weighted_a_source_differently_are_all_said(tmp_path):
    corpus, real, mix = _folders(tmp_path)
    other = tmp_path / "mix4"
    other.mkdir()
    (other / "sources.json").write_text(json.dumps({"sources": [{"path": str(corpus), "weight": 4.0}]}))
    data = training_data([other, mix])
    assert data[0]["weights"] == [4.0, 2.0] and "weights" not in data[1]
    assert "procedural corpus (sampling weights 4 and 2, by stage)" in licence_text(data, "MiniLM", None)
