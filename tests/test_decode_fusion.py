"""experiments/decode_fusion.py's CPU smoke run: every fusion level samples (Pallas' interpreter), at the
model's depth and at fewer layers, and the MLP tilings that do not fit the model's shapes are skipped."""

from experiments import decode_fusion as DF


def test_decode_fusion_smoke():
    run = DF.main(["--size", "mu", "--codebook", "200", "--layers", "1", "--sample-len", "3", "--repeats", "1",
                   "--no-record"])
    rows = run["rows"]
    full = [r for r in rows if r["layers"] == 2]
    assert [r["variant"] for r in full[:4]] == list(DF.LEVELS)
    assert {(r["variant"], r["layers"]) for r in rows if r["layers"] == 1} == {("fused3", 1), ("fused5", 1)}
    tilings = [r for r in full if "/" in r["variant"]]
    assert tilings and all(r["mlp_tiling"][1] <= 64 and r["mlp_tiling"][2] <= 64 for r in tilings)  # D = 64 only
    assert all(r["latency_ms"] > 0 for r in rows)
