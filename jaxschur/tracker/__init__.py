"""The whole-body tracker: Brax PPO on the MJX tracking env (`envs.g1`), resumable chunks (`train`),
the saved policy (`policy`) and its held-out and sim-to-sim scores (`evaluate`)."""
