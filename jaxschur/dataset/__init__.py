"""The dataset store (shards, manifest, clip index, splits) and its builder; see store.py for the layout."""

from jaxschur.dataset.build import BuildReport, Source, build, file_source, make_source, synth_source
from jaxschur.dataset.store import (
    DEFAULT_SHARD_FRAMES,
    HUMAN,
    SCHEMA_VERSION,
    SPLITS,
    ClipRecord,
    DatasetStore,
    StoreError,
    StreamSpec,
    in_fraction,
    robot_spec,
    split_of,
    split_value,
)

__all__ = [
    "BuildReport",
    "ClipRecord",
    "DEFAULT_SHARD_FRAMES",
    "DatasetStore",
    "HUMAN",
    "SCHEMA_VERSION",
    "SPLITS",
    "Source",
    "StoreError",
    "StreamSpec",
    "build",
    "file_source",
    "in_fraction",
    "make_source",
    "robot_spec",
    "split_of",
    "split_value",
    "synth_source",
]
