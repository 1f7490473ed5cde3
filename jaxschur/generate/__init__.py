"""Text-prefix motion-token generator (issue #7, the decoder): a LLaMA-style decoder whose prefix is
the frozen text encoder's word states.

  transformer.py  config, named sizes, init, teacher-forced apply with the prefix mask, KV-cache
                  prefill / decode step, exact FLOP count
  sample.py       batched sampling in one jitted while_loop: temperature / top-k / top-p, classifier-free
                  guidance, long-horizon "A, then B" prompts; `generate_tokens` is the CLI's entry point
  train.py        TokenSet (cached text states + tokenised clips), loss, data/FSDP-parallel jitted step,
                  resumable loop, checkpoints

Submodules are imported explicitly (`from jaxschur.generate import sample`).
"""
