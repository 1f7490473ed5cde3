"""The whole-body tracker: Brax PPO on the MJX tracking env (`jaxschur.envs.g1`), resumable chunks (`train`),
the saved policy (`policy`) and its held-out and sim-to-sim scores (`evaluate`)."""

from pathlib import Path

# the shipped policy (`tracker export`'s default destination; `tracker evaluate` and `curate` read it by
# default), by this checkout's path, so the commands find it from any working directory
ASSET_DIR = Path(__file__).resolve().parents[2] / "assets" / "tracker"
