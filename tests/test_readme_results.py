"""docs/results.md's tables and README's headline table are generated from results/*.json and kept current."""

import pytest

from experiments import readme_results as RR


def test_readme_and_results_doc_are_current():
    assert RR.main(["--check"]) == 0, "run `python -m experiments.readme_results` after changing results/"


def test_block_changes_with_the_results(tmp_path, monkeypatch):
    import json
    import shutil

    res = tmp_path / "results"
    shutil.copytree(RR.RESULTS, res)
    monkeypatch.setattr(RR, "RESULTS", res)
    before = RR.render()
    doc = json.loads((res / "bench_tokenizer.json").read_text())
    doc["runs"][0]["ratio"] = 1.2  # below the 1.5x target
    (res / "bench_tokenizer.json").write_text(json.dumps(doc))
    after = RR.render()
    assert before != after and "1.2x (target 1.5x): not met" in after
    readme, doc = tmp_path / "README.md", tmp_path / "results.md"
    readme.write_text(f"intro\n{RR.HEAD_BEGIN}\nold\n{RR.HEAD_END}\nrest\n")
    doc.write_text(f"head\n{RR.BEGIN}\nold\n{RR.END}\ntail\n")
    monkeypatch.setattr(RR, "README", readme)
    monkeypatch.setattr(RR, "RESULTS_DOC", doc)
    assert RR.main(["--check"]) == 1
    assert RR.main([]) == 0 and RR.main(["--check"]) == 0
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("rest\n") and "old" not in text
    assert "| tokenizer training" not in text and "shipped tokenizer" in text  # README: the headline table only
    text = doc.read_text()
    assert text.startswith("head\n") and text.endswith("tail\n") and "1.2x (target 1.5x): not met" in text
    doc.write_text("no markers\n")
    with pytest.raises(SystemExit, match="no markers"):
        RR.main(["--check"])


def test_tagged_generator_rows_are_named_and_not_judged(tmp_path, monkeypatch):
    """A `bench_generator --tag` row (a side-by-side arm, e.g. the old head) is listed under its tag and
    gets no target verdict; the untagged 343M row keeps its verdicts."""
    import json
    import shutil

    res = tmp_path / "results"
    shutil.copytree(RR.RESULTS, res)
    monkeypatch.setattr(RR, "RESULTS", res)
    doc = json.loads((res / "bench_generator.json").read_text())
    base = next(r for r in doc["runs"] if r["preset"] == "343M")
    doc["runs"].append(dict(base, preset="343M oldhead", mfu=0.2))
    (res / "bench_generator.json").write_text(json.dumps(doc))
    lines = [ln for ln in RR.render().splitlines() if "generator 343M" in ln]
    (tagged,) = [ln for ln in lines if "[oldhead]" in ln]
    assert "20.0% MFU" in tagged and "met" not in tagged
    assert any("40% MFU:" in ln for ln in lines if "[oldhead]" not in ln)
