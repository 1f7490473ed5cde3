"""Text-motion evaluator and the generation metrics of Guo et al. 2022 (HumanML3D), issue #9.

  evaluator.py  text and motion transformer encoders into one 256-d latent (TMR / MotionStreamer's
                evaluator), symmetric InfoNCE, `Evaluator` (a trained one, loaded from its run
                directory), the dataset fingerprint and its version guard
  data.py       motion windows (first `max_len` canonical frames, padded + mask) and contrastive batches
  train.py      jitted donated train step, resumable loop, run directory
  metrics.py    R-precision, matching score, FID, diversity, multimodality (float64 numpy);
                `evaluate_motions` / `score_real` run the protocol with 20 repetitions and 95% intervals
  report.py     the markdown table and results/generation_eval.json
  cli.py        `python -m jaxschur evaluate [train] ...`

Submodules are imported explicitly (`from jaxschur.evaluate import metrics`) so importing the package
stays cheap.
"""
