"""Retargeting human motion to the G1: scale calibration, batched LM IK, post-processing."""
