"""MuJoCo / MJX environments (mujoco_playground's file split: constants, base, task, randomize)."""
