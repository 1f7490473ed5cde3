"""Shared building blocks for every model in jaxschur.

nn      layers as init_x(key, ...) -> params / x(params, ...) pure-function pairs
optim   hand-written AdamW, global-norm clipping, warmup-cosine schedule, make_optimizer
ckpt    pytree <-> safetensors checkpoints with config.json, atomic writes, strict loading
config  frozen-dataclass overrides from the command line, dict round trip, presets
"""
