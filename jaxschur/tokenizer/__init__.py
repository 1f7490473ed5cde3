"""Motion tokenizer: a 1-D convolutional auto-encoder over frames with an FSQ or VQ bottleneck.

  fsq.py   finite scalar quantisation (Mentzer et al. 2023): bound, round (straight-through),
           codes <-> indices as a mixed-radix number
  vq.py    VQ-VAE baseline (van den Oord et al. 2017) with T2M-GPT's EMA codebook and dead-code reset
  conv.py  encoder / decoder (T2M-GPT layout) and the full tokenizer: config, presets, init, apply, loss

Submodules are imported explicitly (`from jaxschur.tokenizer import conv`), so importing the package
stays cheap and does not pull in the data pipeline.
"""
