"""experiments.probes.matvec on the CPU (interpreted kernels, --smoke): every product gets XLA's row
and kernel rows that agree with it, and the tilings table it writes is what kernels.py then uses."""

import json

from experiments.probes import matvec as MP
from jaxschur.generate import kernels as K


def test_smoke_rows_and_tilings_table(tmp_path, monkeypatch):
    out, table = tmp_path / "m.json", tmp_path / "t.json"
    MP.main(["--size", "mu", "--smoke", "--out", str(out), "--tilings-out", str(table)])
    run = json.loads(out.read_text())["runs"][0]
    prods = MP.products("mu")
    assert set(prods) == {"wqkv", "wo", "w_in", "w_out"}
    for name, spec in prods.items():
        rows = [r for r in run["variants"] if r["product"] == name]
        assert rows[0]["variant"] == "xla" and len(rows) == 1 + len(MP.tilings(spec["n"], spec["d"], smoke=True))
        for r in rows:
            assert r["status"] == "ok" and r["us_per_call"] > 0 and r["rel_err"] < 1e-4, r
    chosen = json.loads(table.read_text())
    assert set(chosen) == {f"{s['n']}x{s['d']}" for s in prods.values()}
    monkeypatch.setenv(K.TILINGS_ENV, str(table))
    for key, fields in chosen.items():
        n, d = map(int, key.split("x"))
        assert K.default_tiling((n, d)) == K.Tiling(**fields)  # the table overrides the heuristic
    assert K.default_tiling((96, 48)) == K.Tiling(4, 16)  # shapes it does not list keep the heuristic


def test_measured_tilings_fit_the_343M_products(monkeypatch):
    from jaxschur.generate.transformer import PRESETS

    monkeypatch.delenv(K.TILINGS_ENV, raising=False)
    m = PRESETS["343M"]
    hk = m.n_heads * m.head_dim
    shapes = {(3 * hk, m.d_model), (m.d_model, hk), (2 * m.ffn_dim, m.d_model), (m.d_model, m.ffn_dim)}
    assert shapes == set(K.MEASURED_TILINGS)  # the table follows the preset's shapes
    for shape, t in K.MEASURED_TILINGS.items():
        assert t.fits(shape) and K.default_tiling(shape) == t
    mlp = K.MEASURED_MLP_TILINGS[(m.ffn_dim, m.d_model)]  # the MLP kernel's measured tiling, the default for it
    assert set(K.MEASURED_MLP_TILINGS) == {(m.ffn_dim, m.d_model)} and mlp.fits(m.ffn_dim, m.d_model)
    assert K.default_mlp_tiling(m.ffn_dim, m.d_model) == mlp
