"""The frozen text encoder (jaxschur.text): "mu" shapes and jit agreement, the pretrained MiniLM's
shapes, padding and batching invariances, paraphrase similarity (fails with random weights), the
cosine matrix sentence-transformers publishes for this model, truncation, the missing-model error,
the registry, the dataset text cache (build, reuse, rebuild on a caption change), the fixture
format, and parity with PyTorch when the fixture is present."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core.nn import count_params
from jaxschur.dataset import DatasetStore, Source, build
from jaxschur.text import (
    ENCODERS,
    ENV_VAR,
    MiniLMEncoder,
    MissingModelError,
    TextEncoderConfig,
    build_text_cache,
    dataset_text_key,
    load_text_cache,
    load_text_encoder,
    minilm,
    register_text_encoder,
)
from jaxschur.text.reference import DEFAULT_FIXTURE, compare_with_reference, load_reference, write_reference
from tests.test_dataset_store import fake_clip

TEXTS = [
    "a man walks forward",
    "someone jumps up and down twice, then sits",
    "wave",
    "the robot turns left",
    "a person runs in a circle while waving both arms above the head",
]


@pytest.fixture(scope="module")
def encoder() -> MiniLMEncoder:
    return load_text_encoder(TextEncoderConfig(name="minilm"))


def _close(a, b, tol):
    assert a.shape == b.shape, (a.shape, b.shape)
    err = float(np.abs(np.asarray(a) - np.asarray(b)).max(initial=0.0))
    assert err < tol, err


# ----------------------------------------------------------------------------- the model


def test_mu_shapes_jit_and_padding_zero(encoder):
    cfg = minilm.VARIANTS["mu"]
    shapes = jax.eval_shape(lambda k: minilm.init_bert(k, cfg), jax.random.key(0))
    # init_bert builds the layout the loader fills (same keys), at the "mu" sizes.
    assert jax.tree.structure(shapes) == jax.tree.structure(encoder.params)
    assert shapes["layers"]["attn"]["wq"].shape == (cfg.layers, cfg.width, cfg.heads, cfg.width // cfg.heads)
    rng = np.random.default_rng(0)  # numpy params: compiling threefry for a dozen tensors is slow on CPU
    params = jax.tree.map(lambda a: jnp.asarray(rng.normal(0.0, 0.3, a.shape), jnp.float32), shapes)
    ids = jnp.asarray(rng.integers(0, cfg.vocab_size, (2, 8)), jnp.int32)
    mask = jnp.asarray(np.arange(8)[None, :] < np.array([[8], [5]]))  # (2, 8)
    out = minilm.bert(params, ids, mask, eps=cfg.eps)
    assert out.shape == (2, 8, cfg.width) and out.dtype == jnp.float32
    _close(jax.jit(minilm.bert)(params, ids, mask), out, 1e-5)
    assert float(jnp.abs(out[1, 5:]).max()) == 0.0
    emb = minilm.mean_pool(out, mask)
    _close(jnp.linalg.norm(emb, axis=-1), jnp.ones(2), 1e-5)


def test_loaded_shapes(encoder):
    assert encoder.dim == 384 and encoder.max_len == 128 and encoder.bert_cfg.eps == 1e-12
    p = encoder.params
    assert p["embed"]["word"]["table"].shape == (30522, 384)
    assert p["layers"]["attn"]["wq"].shape == (6, 384, 12, 32) and p["layers"]["mlp_in"]["w"].shape == (6, 384, 1536)
    assert count_params(p) == 22_565_376  # the 22.7M of the file less the pooler (147,840)
    states, mask = encoder.encode(TEXTS[:2])
    assert states.shape == (2, 16, 384) and states.dtype == np.float32 and mask.dtype == bool
    assert mask.sum(1).tolist() == [len(r) for r in encoder.vocab.token_ids(TEXTS[:2])]
    assert np.all(states[~mask] == 0.0) and np.abs(states[mask]).min() > 0


def test_extra_padding_and_pad_ids_do_not_change_real_tokens(encoder):
    tok = encoder.vocab.tokenize([TEXTS[1]])
    n = int(tok.mask.sum())
    ref, ref_sent = encoder.forward(tok.ids, tok.mask)  # (1, 16, D)
    long = encoder.vocab.tokenize([TEXTS[1]], pad_to=48)
    junk = np.where(long.mask, long.ids, np.random.default_rng(0).integers(1000, 30000, long.ids.shape)).astype(
        np.int32
    )
    for ids in (long.ids, junk):  # more [PAD]s, or arbitrary ids under the mask
        out, sent = encoder.forward(ids, long.mask)
        _close(out[0, :n], ref[0, :n], 1e-5)
        _close(sent, ref_sent, 1e-5)
    # The mask is really used: without it the pads are attended to and the real tokens move.
    unmasked, _ = encoder.forward(long.ids, np.ones_like(long.mask))
    assert np.abs(unmasked[0, :n] - ref[0, :n]).max() > 1e-2


def test_batch_equals_one_at_a_time(encoder):
    small = MiniLMEncoder(
        dataclasses.replace(encoder.cfg, batch_size=2), encoder.files, encoder.params, encoder.bert_cfg, encoder.vocab
    )  # (5 texts -> chunks of 2, 2, 1)
    states, mask = small.encode(TEXTS)
    sent = small.embed(TEXTS)
    for i, t in enumerate(TEXTS):
        s1, m1 = encoder.encode([t])
        n = int(m1.sum())
        assert mask[i].sum() == n
        _close(states[i, :n], s1[0, :n], 1e-5)
        _close(sent[i], encoder.embed([t])[0], 1e-5)


def test_paraphrases_are_closer_than_unrelated(encoder):
    e = encoder.embed(
        [
            "a man walks forward",
            "a person is walking ahead",
            "the stock market fell",
            "someone jumps up and down",
            "a person hops in place repeatedly",
        ]
    )
    cos = e @ e.T
    assert cos[0, 1] > 0.5 > cos[0, 2] + 0.3, cos
    assert cos[3, 4] > cos[3, 2] + 0.3 and cos[3, 4] > cos[0, 2] + 0.3, cos


def test_reproduces_published_sentence_transformers_similarities(encoder):
    """sentence-transformers' quickstart (its README and docs) prints this cosine matrix for
    all-MiniLM-L6-v2, computed with PyTorch; it is printed to 4 decimals."""
    e = encoder.embed(["The weather is lovely today.", "It's so sunny outside!", "He drove to the stadium."])
    published = np.array([[1.0, 0.6660, 0.1046], [0.6660, 1.0, 0.1411], [0.1046, 0.1411, 1.0]], np.float32)
    _close(e @ e.T, published, 1e-4 + 5e-5)


def test_tokenizer_truncates_and_buckets(encoder):
    v = encoder.vocab
    ids = v.token_ids(["walk " * 300, "walk"])
    assert len(ids[0]) == 128 and ids[0][0] == 101 and ids[0][-1] == 102 and ids[1] == [101, 3328, 102]
    assert v.tokenize(["walk"]).ids.shape == (1, 16)
    assert v.tokenize(["walk " * 20]).ids.shape == (1, 32)
    assert v.tokenize(["walk " * 300]).ids.shape == (1, 128)
    with pytest.raises(TypeError):
        v.tokenize("walk")


# ----------------------------------------------------------------------------- loading and registry


def test_missing_model_dir_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "nowhere"))
    with pytest.raises(MissingModelError, match="make setup") as e:
        load_text_encoder(TextEncoderConfig())
    assert ENV_VAR in str(e.value) and "nowhere" in str(e.value)
    with pytest.raises(ValueError, match="unknown text encoder"):
        load_text_encoder(TextEncoderConfig(name="t5-xl"))


class _HashEncoder:
    """A stand-in encoder: one random vector per token from a hash, for the registry and cache tests."""

    name, dim, max_len, fingerprint = "hash", 8, 16, "hash-v1"

    def __init__(self, cfg=None):
        self.calls = 0

    def encode(self, texts):
        self.calls += 1
        words = [t.split()[: self.max_len] or [""] for t in texts]
        s = max(len(w) for w in words)
        states, mask = np.zeros((len(texts), s, self.dim), np.float32), np.zeros((len(texts), s), bool)
        for i, ws in enumerate(words):
            for j, w in enumerate(ws):
                states[i, j] = np.random.default_rng(abs(hash(w)) % 2**32).normal(size=self.dim)
                mask[i, j] = True
        return states, mask


def test_registry_swaps_in_another_encoder(monkeypatch):
    monkeypatch.setitem(ENCODERS, "hash", _HashEncoder)
    enc = load_text_encoder(TextEncoderConfig(name="hash"))
    assert isinstance(enc, _HashEncoder) and enc.dim == 8
    monkeypatch.delitem(ENCODERS, "hash")
    register_text_encoder("hash", _HashEncoder)
    assert isinstance(load_text_encoder(TextEncoderConfig(name="hash")), _HashEncoder)


# ----------------------------------------------------------------------------- dataset cache


def _store(tmp_path, n=6):
    d = tmp_path / "ds"
    build(
        d,
        Source("fake", f"fake:text:{n}", lambda start: (fake_clip(i, "text") for i in range(start, n)), {"n": n}),
        shard_frames=10_000,
    )
    return d


def test_cache_build_reuse_and_rebuild(tmp_path):
    d = _store(tmp_path)
    enc = _HashEncoder()
    with DatasetStore.open(d, write=True) as s:  # two captions for one clip, one caption shared by two clips
        s.update_clips(
            {
                "text-00000": {"captions": ["a person walks, clip 0", "walks slowly"]},
                "text-00001": {"captions": ["walks slowly"]},
            }
        )
    store = DatasetStore.open(d)
    path = tmp_path / "cache.safetensors"
    cache = build_text_cache(store, enc, path)
    assert enc.calls == 1 and len(cache) == 6 and cache.dataset_key == dataset_text_key(store)
    assert cache.rows("text-00000")[1] == cache.rows("text-00001")[0] == cache.row("walks slowly")
    states, mask = cache.batch(cache.rows("text-00000"))
    ref_states, ref_mask = _HashEncoder().encode(["a person walks, clip 0", "walks slowly"])
    assert states.shape == (2, 16, 8) and (mask[:, : ref_mask.shape[1]] == ref_mask).all() and not mask[:, 6:].any()
    _close(states[:, : ref_mask.shape[1]], ref_states, 2e-3)  # float16 storage
    assert states.dtype == np.float32 and np.all(states[~mask] == 0)

    mtime = path.stat().st_mtime_ns
    again = build_text_cache(store, enc, path)  # same captions, same encoder: reused
    assert enc.calls == 1 and path.stat().st_mtime_ns == mtime and again.texts == cache.texts

    with DatasetStore.open(d, write=True) as s:
        s.update_clip("text-00002", captions=["a person jumps"])
    store = DatasetStore.open(d)
    rebuilt = build_text_cache(store, enc, path)  # a caption changed: the dataset key changed
    assert enc.calls == 2 and rebuilt.dataset_key != cache.dataset_key
    assert rebuilt.texts[rebuilt.rows("text-00002")[0]] == "a person jumps"

    other = _HashEncoder()
    other.fingerprint = "hash-v2"
    build_text_cache(store, other, path)  # another encoder: rebuilt
    assert other.calls == 1 and load_text_cache(path).encoder == "hash-v2"


def test_cache_with_minilm_float32_is_exact(tmp_path, encoder):
    store = DatasetStore.open(_store(tmp_path, n=3))
    cache = build_text_cache(store, encoder, dtype="float32")
    assert cache.path.parent == store.root / "text_cache" and cache.dim == 384
    texts = [store.record(f"text-{i:05d}").captions[0] for i in range(3)]
    states, mask = encoder.encode(texts)
    got, got_mask = cache.batch([cache.rows(f"text-{i:05d}")[0] for i in range(3)], pad_to=states.shape[1])
    assert (got_mask == mask).all()
    _close(got, states, 1e-6)


# ----------------------------------------------------------------------------- PyTorch reference


def test_reference_file_round_trip(tmp_path, encoder):
    """The fixture format that experiments/probes/record_text_reference.py writes, filled with our own outputs."""
    tok = encoder.vocab.tokenize(TEXTS[:3])
    states, sent = encoder.forward(tok.ids, tok.mask)
    path = write_reference(
        tmp_path / "ref.npz", TEXTS[:3], tok.ids, tok.mask.astype(np.int64), states, sent, {"max_len": 128}
    )
    report = compare_with_reference(encoder, load_reference(path))
    assert report["ids_match"] and report["sentences"] == 3
    assert report["max_abs_diff"] < 1e-5 and report["max_abs_diff_sentence_embedding"] < 1e-5  # batch 3 vs 4 rows


@pytest.mark.skipif(
    not DEFAULT_FIXTURE.is_file(),
    reason=f"{DEFAULT_FIXTURE.name} not recorded yet: run experiments/probes/record_text_reference.py "
    "where torch + transformers are installed",
)
def test_parity_with_pytorch_fixture(encoder):
    ref = load_reference(DEFAULT_FIXTURE)
    report = compare_with_reference(encoder, ref)
    assert report["ids_match"], report["ids_mismatched"]
    assert report["max_abs_diff"] < 1e-4, report
    assert report["max_abs_diff_sentence_embedding"] < 1e-4, report
