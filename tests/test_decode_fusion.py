"""experiments/probes/decode_fusion.py's CPU smoke run: every fusion level samples (Pallas' interpreter), at the
model's depth and at fewer layers, and the MLP tilings that do not fit the model's shapes are skipped."""

import dataclasses
import json
import os

import experiments.bench.generator as BG
from experiments.probes import decode_fusion as DF
from jaxschur.generate import kernels as K


def test_decode_fusion_smoke(tmp_path, monkeypatch):
    table = tmp_path / "tilings.json"
    config = BG.model_config  # the layers unrolled, as the 343M preset has them: the prefill-as-a-loop row runs too
    monkeypatch.setattr(BG, "model_config", lambda *a, **k: dataclasses.replace(config(*a, **k), scan_unroll=2))
    run = DF.main(
        [
            "--size",
            "mu",
            "--codebook",
            "200",
            "--layers",
            "1",
            "--sample-len",
            "3",
            "--repeats",
            "1",
            "--no-record",
            "--profile",
            "--tilings-out",
            str(table),
            "--lens",
            "1",
            "--interleave",
            "2",
        ]
    )
    rows = run["rows"]
    full = [r for r in rows if r["layers"] == 2]
    assert [r["variant"] for r in full[:4]] == list(DF.LEVELS)
    assert {(r["variant"], r["layers"]) for r in rows if r["layers"] == 1} == {
        ("fused3", 1),
        ("fused5", 1),
        ("fused3/profile", 1),
    }
    tilings = [r for r in full if "mlp_tiling" in r]
    assert tilings and all(r["mlp_tiling"][1] <= 64 and r["mlp_tiling"][2] <= 64 for r in tilings)  # D = 64 only
    assert {r["variant"] for r in full if "loop" in r and "rounds" not in r} == {f"fused3/{k}" for k in DF.LOOPS}
    assert [r["variant"] for r in full if "prefill_unroll" in r] == ["fused3/prefill_scan"]
    inter = [r for r in full if r["variant"].startswith("fused3/interleaved/")]
    assert [r["variant"] for r in inter] == [f"fused3/interleaved/{k}" for k in ("default", *DF.LOOPS)]
    assert inter[0]["ratio_to_default"] == 1.0 and all(r["rounds"] == 2 and r["ratio_to_default"] > 0 for r in inter)
    (best,) = [r for r in full if r["variant"] == "fused3/best"]  # the fastest MLP and qkv tilings together
    assert best["mlp_tiling"] in [r["mlp_tiling"] for r in tilings] and "profile" in best
    assert best["qkv_tiling"] in [r.get("qkv_tiling") for r in full]
    assert [(r["variant"], r["tokens"]) for r in full if "tokens" in r] == [
        ("fused3/len1", 1),
        ("fused3/len1/profile", 1),
    ]
    assert all(64 % r["split"] == 0 for r in full if "split" in r) and any("split" in r for r in full)
    assert not any("error" in r for r in rows) and all(r["latency_ms"] > 0 for r in rows)
    profiled = [r for r in rows if r["variant"] == "fused3/profile"]
    assert [r["layers"] for r in profiled] == [2, 1]  # full depth and the first --layers
    assert all(0 < s["busy_us"] <= s["span_us"] and s["top"] for r in profiled for s in r["profile"].values())
    # the fastest tilings, as the file kernels.TILINGS_ENV names: the kernels' defaults follow it
    monkeypatch.setenv(K.TILINGS_ENV, str(table))
    model = BG.model_config("mu", 200, 384)
    assert list(K.default_mlp_tiling(model.ffn_dim, model.d_model).__dict__.values()) == best["mlp_tiling"]
    qkv = (3 * model.n_heads * model.head_dim, model.d_model)
    assert list(K.default_tiling(qkv).__dict__.values()) == best["qkv_tiling"]
    # a rewritten file is read again (the parsed table is cached per modification time)
    other = K.MlpTiling(2, 32, 32, 2)
    table.write_text(json.dumps(K.tilings_json({("mlp", model.ffn_dim, model.d_model): other})))
    st = os.stat(table)
    os.utime(table, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert K.default_mlp_tiling(model.ffn_dim, model.d_model) == other


def test_interleaved_rotates_and_pairs(monkeypatch):
    """Round-robin timing: every variant once a round, the order rotated each round, and each variant's
    ratio the median of its per-round ratios to the first variant's (a fake clock)."""
    clock, order = [0.0], []
    cost = {"a": 1.0, "b": 2.0, "c": 0.5}

    def fake_call(params, model, batch, text_len, n, scale, **kw):
        name = kw["name"]

        def call(seed):
            order.append(name)
            clock[0] += cost[name] * (1 + seed % 2)  # odd rounds twice as slow for all: the drift pairs cancel

        return call, 0.0

    monkeypatch.setattr(BG, "sample_call", fake_call)
    monkeypatch.setattr(DF.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(DF, "LEVELS", {"fused3": {}})
    args = type("A", (), {"text_len": 4, "sample_len": 3})()
    model = type("M", (), {"n_layers": 2})()
    rows = DF._interleaved(model, None, {k: {"name": k} for k in cost}, 4, args)
    assert order == ["a", "b", "c", "b", "c", "a", "c", "a", "b", "a", "b", "c"]
    assert [r["ratio_to_a"] for r in rows] == [1.0, 2.0, 0.5]
    assert [r["min_ms"] for r in rows] == [1000.0, 2000.0, 500.0]  # the fast (even-seed) rounds
    assert [r["latency_ms"] for r in rows] == [1500.0, 3000.0, 750.0]
