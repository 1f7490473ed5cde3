"""The Unitree G1 motion-tracking task in MJX (issue #8): constants, base, reference, tracking, randomize."""
