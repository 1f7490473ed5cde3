"""Curation: the tracker rolled out on every clip in MJX (`rollout`), and what is kept (`select`)."""
