"""BERT encoder in pure JAX, loaded with all-MiniLM-L6-v2's pretrained weights (frozen).

Follows Hugging Face `transformers.BertModel` (Devlin et al. 2019; MiniLM, Wang et al. 2020, is a
distilled BERT of the same layout): embeddings = word + absolute position + token type (always 0),
LayerNorm; then L post-norm blocks `x = LN(x + Attn(x)); x = LN(x + W2 gelu(W1 x))`, exact erf GELU,
LayerNorm eps from config.json (1e-12), padding keys masked out. The sentence embedding is
sentence-transformers' recipe for this model: mean of the last hidden states over real tokens, then
L2-normalised. Departures, none of which change real tokens' states:
  * hidden states at padding positions are set to 0 (BERT leaves values there that mean nothing);
  * the pooler (dense + tanh on [CLS]) is not loaded: neither the prefix nor the mean pooling uses it;
  * layers are stacked on a leading L axis and run under `lax.scan` (one compiled block).
Matmuls run at "highest" precision (true float32, no TF32 on GPUs) so outputs match the reference
to ~1e-5. Params are `/`-free nested dicts; the layer math reuses jaxschur.core.nn.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from safetensors import safe_open

from jaxschur.core import nn

Params = dict


@dataclasses.dataclass(frozen=True)
class BertConfig:
    """BERT sizes. D = width, L layers, H heads, F MLP width, V vocabulary, P max positions."""

    vocab_size: int = 30522
    width: int = 384
    layers: int = 6
    heads: int = 12
    mlp_width: int = 1536
    max_positions: int = 512
    type_vocab_size: int = 2
    eps: float = 1e-12

    @classmethod
    def from_json(cls, path: str | Path) -> BertConfig:
        """Read a Hugging Face BERT config.json (checks it is a BERT with exact GELU)."""
        d = json.loads(Path(path).read_text())
        if d.get("model_type") != "bert" or d.get("hidden_act") != "gelu":
            raise ValueError(
                f"{path}: expected a BERT config with hidden_act 'gelu', got "
                f"{d.get('model_type')!r} / {d.get('hidden_act')!r}"
            )
        if d.get("position_embedding_type", "absolute") != "absolute":
            raise ValueError(f"{path}: only absolute position embeddings are supported")
        return cls(
            vocab_size=d["vocab_size"],
            width=d["hidden_size"],
            layers=d["num_hidden_layers"],
            heads=d["num_attention_heads"],
            mlp_width=d["intermediate_size"],
            max_positions=d["max_position_embeddings"],
            type_vocab_size=d["type_vocab_size"],
            eps=float(d["layer_norm_eps"]),
        )


VARIANTS: dict[str, BertConfig] = {
    "mu": BertConfig(vocab_size=64, width=32, layers=2, heads=4, mlp_width=64, max_positions=32),
    "minilm-l6": BertConfig(),  # all-MiniLM-L6-v2
}


# ------------------------------------------------------------------------------- init and loading


def init_bert(key, cfg: BertConfig) -> Params:
    """Random params of the loaded layout (for shape tests; real use loads pretrained weights).
    Jit it with `static_argnums=1`: eagerly, each small op compiles on its own."""
    k_word, k_pos, k_type, k_layers = jax.random.split(key, 4)
    del key
    d = cfg.width
    acfg = nn.AttentionConfig(d_model=d, n_heads=cfg.heads, bias=True)

    def layer(k):
        k_att, k_in, k_out = jax.random.split(k, 3)
        return {
            "attn": nn.init_attention(k_att, acfg),
            "norm1": nn.init_layernorm(None, d),
            "mlp_in": nn.init_dense(k_in, d, cfg.mlp_width),
            "mlp_out": nn.init_dense(k_out, cfg.mlp_width, d),
            "norm2": nn.init_layernorm(None, d),
        }

    return {
        "embed": {
            "word": nn.init_embedding(k_word, cfg.vocab_size, d),
            "position": nn.init_embedding(k_pos, cfg.max_positions, d),
            "token_type": nn.init_embedding(k_type, cfg.type_vocab_size, d),
            "norm": nn.init_layernorm(None, d),
        },
        "layers": jax.vmap(layer)(jax.random.split(k_layers, cfg.layers)),  # each leaf (L, ...)
    }


def load_bert_params(model_dir: str | Path) -> tuple[Params, BertConfig]:
    """Hugging Face BERT `model.safetensors` + `config.json` -> (params, cfg), float32 on the host.

    Linear weights are stored (out, in) by PyTorch and transposed here to (in, out); q/k/v are split
    into heads as BERT's `view(B, S, H, K)` does: output feature h*K + k is head h, dim k.
    """
    model_dir = Path(model_dir)
    cfg = BertConfig.from_json(model_dir / "config.json")
    d, h, f = cfg.width, cfg.heads, cfg.mlp_width
    k = d // h
    with safe_open(str(model_dir / "model.safetensors"), framework="numpy") as st:
        names = set(st.keys())

        def get(name: str, shape: tuple[int, ...]) -> np.ndarray:
            if name not in names:
                raise KeyError(f"{model_dir / 'model.safetensors'}: no tensor {name!r}")
            a = st.get_tensor(name).astype(np.float32)
            if a.shape != shape:
                raise ValueError(f"{name}: shape {a.shape}, config.json implies {shape}")
            return a

        def norm(prefix):
            return {"scale": get(f"{prefix}.weight", (d,)), "bias": get(f"{prefix}.bias", (d,))}

        def block(i):
            p = f"encoder.layer.{i}."
            att = {}
            for ours, theirs in (("q", "query"), ("k", "key"), ("v", "value")):
                att[f"w{ours}"] = get(f"{p}attention.self.{theirs}.weight", (d, d)).T.reshape(d, h, k)  # (D, H, K)
                att[f"b{ours}"] = get(f"{p}attention.self.{theirs}.bias", (d,)).reshape(h, k)  # (H, K)
            att["wo"] = get(f"{p}attention.output.dense.weight", (d, d)).T.reshape(h, k, d)  # (H, K, D)
            att["bo"] = get(f"{p}attention.output.dense.bias", (d,))
            return {
                "attn": att,
                "norm1": norm(f"{p}attention.output.LayerNorm"),
                "mlp_in": {
                    "w": get(f"{p}intermediate.dense.weight", (f, d)).T,
                    "b": get(f"{p}intermediate.dense.bias", (f,)),
                },
                "mlp_out": {"w": get(f"{p}output.dense.weight", (d, f)).T, "b": get(f"{p}output.dense.bias", (d,))},
                "norm2": norm(f"{p}output.LayerNorm"),
            }

        layers = [block(i) for i in range(cfg.layers)]
        params = {
            "embed": {
                "word": {"table": get("embeddings.word_embeddings.weight", (cfg.vocab_size, d))},
                "position": {"table": get("embeddings.position_embeddings.weight", (cfg.max_positions, d))},
                "token_type": {"table": get("embeddings.token_type_embeddings.weight", (cfg.type_vocab_size, d))},
                "norm": norm("embeddings.LayerNorm"),
            },
            "layers": jax.tree.map(lambda *xs: np.ascontiguousarray(np.stack(xs)), *layers),  # each leaf (L, ...)
        }
    return params, cfg


# ------------------------------------------------------------------------------------ forward


def bert(params: Params, ids: jax.Array, mask: jax.Array, *, eps: float = 1e-12) -> jax.Array:
    """Last hidden states. ids (B, S) int, mask (B, S) bool (True = real token) -> (B, S, D) float32,
    exactly 0 at padding positions. Token types are all 0 (single sentences)."""
    b, s = ids.shape
    assert mask.shape == (b, s) and mask.dtype == jnp.bool_, (ids.shape, mask.shape, mask.dtype)
    emb = params["embed"]
    assert s <= emb["position"]["table"].shape[0], (s, emb["position"]["table"].shape)
    d = emb["word"]["table"].shape[1]
    x = nn.embedding(emb["word"], ids)  # (B, S, D)
    x = x + emb["position"]["table"][:s][None]  # (1, S, D)
    x = x + emb["token_type"]["table"][0].reshape(1, 1, d)  # (1, 1, D)
    x = nn.layernorm(emb["norm"], x, eps=eps)
    key_mask = mask[:, None, None, :]  # (B, 1, 1, S): every query attends to the real keys

    def block(x, p):
        x = nn.layernorm(p["norm1"], x + nn.attention(p["attn"], x, key_mask), eps=eps)
        h = nn.dense(p["mlp_out"], nn.gelu(nn.dense(p["mlp_in"], x), approximate=False))  # (B, S, D)
        return nn.layernorm(p["norm2"], x + h, eps=eps), None

    x, _ = jax.lax.scan(block, x, params["layers"])
    return jnp.where(mask[..., None], x, 0.0)  # (B, S, D)


def mean_pool(states: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean over real tokens then L2-normalised (sentence-transformers' Pooling + Normalize).
    states (B, S, D), mask (B, S) bool -> (B, D)."""
    assert states.shape[:2] == mask.shape, (states.shape, mask.shape)
    m = mask[..., None].astype(states.dtype)  # (B, S, 1)
    mean = jnp.sum(states * m, axis=1) / jnp.maximum(jnp.sum(m, axis=1), 1e-9)  # (B, D)
    return mean / jnp.maximum(jnp.linalg.norm(mean, axis=-1, keepdims=True), 1e-12)


def make_forward(cfg: BertConfig):
    """Jitted `(params, ids (B, S), mask (B, S)) -> (states (B, S, D), sentence (B, D))`, run at true
    float32 matmul precision. Callers pad B and S to buckets so it compiles once per bucket."""

    def states_and_sentence(params, ids, mask):
        states = bert(params, ids, mask, eps=cfg.eps)
        return states, mean_pool(states, mask)

    jitted = jax.jit(states_and_sentence)

    def forward(params, ids, mask):
        with jax.default_matmul_precision("highest"):
            return jitted(params, ids, mask)

    return forward
