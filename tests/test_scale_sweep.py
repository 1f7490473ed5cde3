"""experiments.scale_sweep: the tiny grid end to end on CPU, resumed without redoing cells, outputs
made from the results file, cell keys."""

import copy
import json

import pytest

from experiments import scale_sweep
from tests.test_tokenizer_cli import store_dir  # noqa: F401 -- module fixture reused


def test_tiny_grid_runs_resumes_and_plots(store_dir, tmp_path, monkeypatch):  # noqa: F811
    tiny = copy.deepcopy(scale_sweep.PRESETS["tiny"])
    tiny["stage1"].update(steps=4, batch=4, window=16)
    tiny["stage2"].update(steps=4, batch=4, seconds=2.0)
    monkeypatch.setitem(scale_sweep.PRESETS, "tiny", tiny)
    res, runs = tmp_path / "res", tmp_path / "runs"
    argv = ["--data", str(store_dir), "--out", str(runs), "--results-dir", str(res), "--evaluator", ""]

    # a sweep that dies in stage 2 (a lost machine) has already recorded stage 1, stage 2 pending
    def lost(*a, **k):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(scale_sweep, "run_stage2", lost)
        with pytest.raises(KeyboardInterrupt):
            scale_sweep.main(argv)
    partial = json.loads((res / "results.json").read_text())["runs"][-1]
    assert [c["stage"] for c in partial["cells"]] == [1] and partial["pending"][0].startswith("s2-mu-")
    assert "Pending (rerun to continue): s2-mu-" in (res / "table.md").read_text()
    scale_sweep.main(argv)
    doc = json.loads((res / "results.json").read_text())
    cells = doc["runs"][-1]["cells"]
    assert [c["stage"] for c in cells] == [1, 2]
    assert cells[0]["quantizer"] == "fsq" and cells[0]["codebook"] == 240 and 0 < cells[0]["metrics"]["usage"] <= 1
    assert cells[1]["params"] > 0 and "eval_loss" in cells[1]["metrics"]
    for f in ("table.md", "stage1.png", "stage2.png"):
        assert (res / f).stat().st_size > 0
    # a second run finds every cell done: no checkpoint is rewritten, the same numbers come back
    stamps = {p: p.stat().st_mtime_ns for p in runs.rglob("*.safetensors")}
    scale_sweep.main(argv)
    assert {p: p.stat().st_mtime_ns for p in runs.rglob("*.safetensors")} == stamps
    again = json.loads((res / "results.json").read_text())["runs"][-1]["cells"]
    assert [c["metrics"] for c in again] == [c["metrics"] for c in cells]
    # a fresh machine (the run dirs gone with the last one) reads the finished cells back from the results
    # file instead of training them again
    import shutil

    shutil.rmtree(runs)
    scale_sweep.main(argv)
    assert not runs.exists() or not list(runs.rglob("*.safetensors"))
    moved = json.loads((res / "results.json").read_text())["runs"][-1]["cells"]
    assert [c["metrics"] for c in moved] == [c["metrics"] for c in cells] and all(c["recorded"] for c in moved)
    # a row another machine wrote, whose cells this run carries, is replaced by it (one row per sweep)
    doc = json.loads((res / "results.json").read_text())
    doc["runs"][-1]["device"] = "an earlier lease's GPU"
    (res / "results.json").write_text(json.dumps(doc))
    scale_sweep.main(argv)
    rows = [r for r in json.loads((res / "results.json").read_text())["runs"] if r["preset"] == "tiny"]
    assert len(rows) == 1 and rows[0]["device"] != "an earlier lease's GPU"
    # a store rebuilt at the same path from other data (another dataset version) trains its cells anew
    doc = json.loads((res / "results.json").read_text())
    doc["runs"][-1]["dataset"] = "another version"
    (res / "results.json").write_text(json.dumps(doc))
    shutil.rmtree(runs, ignore_errors=True)
    scale_sweep.main(argv)
    assert list(runs.rglob("*.safetensors"))
    rows = [r for r in json.loads((res / "results.json").read_text())["runs"] if r["preset"] == "tiny"]
    assert rows[-1]["dataset"] != "another version" and not any(c.get("recorded") for c in rows[-1]["cells"])
    assert rows[0]["dataset"] == "another version"  # the other version's results stay beside
    # a run dir made from another version of the store is refused, not reused
    (next(runs.glob("s1-*")) / "dataset.txt").write_text("another version\n")
    with pytest.raises(ValueError, match="made from another version"):
        scale_sweep.main(argv)
    # the outputs are made from the results file alone
    (res / "table.md").unlink()
    scale_sweep.main(["--plot-only", "--results-dir", str(res)])
    assert "| 2 | fsq | 240 | mu |" in (res / "table.md").read_text()


def test_early_stop_keeps_the_cells_keys(tmp_path):
    """A stage-2 cell made before the early stop keeps its key (its steps are the same); the steps do not."""
    p = scale_sweep.PRESETS["small"]
    names = lambda spec: [n for n, _, _ in scale_sweep.stage2_cells(spec, p["stage1"], "store", tmp_path)]  # noqa: E731
    assert p["stage2"]["patience"] > 0
    without = {k: v for k, v in p["stage2"].items() if k != "patience"}
    assert names(p["stage2"]) == names(without)
    assert names(p["stage2"]) != names(dict(without, steps=6000))
