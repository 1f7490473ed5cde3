"""jaxschur: SCHUR and the Humanoid-Union pipeline in JAX (text-to-motion for the Unitree G1).

Pipeline order (each stage a subpackage; see README's architecture section):
  robot/      G1 model, pure-JAX forward kinematics, 17 virtual keypoints, the 137-number frame,
              the robot-motion `.npz` file every stage reads and writes
  human/      human motion sources (synthesiser, mocap loaders, video) and captions
  retarget/   batched Gauss-Newton IK from human joints to the G1
  curate/     tracker rollouts in MJX: drop clips that cannot be tracked
  dataset/    shards, manifest, splits
  tokenizer/  FSQ / VQ-VAE over frames
  text/       frozen text encoder
  generate/   LLaMA-style decoder with a bidirectional text prefix
  evaluate/   evaluator and metrics
  core/       nn layers, optimiser, checkpoints, configs shared by all models

Dimension letters used in shape comments, einsums and docstrings:
  B batch, T frames, S tokens, D model width, F MLP width, H heads, K head dim, C channels,
  J joints (human), N keypoints, Q qpos size (36), V vocabulary, L layers, E frame features (137/35).
"""

__version__ = "0.1.0"
