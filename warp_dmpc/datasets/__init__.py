"""Trajectory datasets: zarr v3 groups written episode by episode, shared as folders, zips or URLs.

    from warp_dmpc.datasets import DatasetWriter, open_dataset, pack

The format is documented in docs/dataset-format.md; `schema` names its fields and rules, `store`
writes and reads it.
"""

from warp_dmpc.datasets.schema import (
    DONE,
    FAILED,
    FIELDS,
    PENDING,
    REQUIRED_FIELDS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    DatasetError,
    DatasetExistsError,
    FieldSpec,
    choose_chunk_len,
    config_sha256,
    mjcf_sha256,
    transition_fields,
)
from warp_dmpc.datasets.splits import split_episodes
from warp_dmpc.datasets.store import (
    DatasetWriter,
    TrajectoryDataset,
    check_dataset_robot,
    open_dataset,
    pack,
    unpack,
    validate_dataset,
)

__all__ = [
    "check_dataset_robot",
    "DONE",
    "FAILED",
    "FIELDS",
    "PENDING",
    "REQUIRED_FIELDS",
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "DatasetError",
    "DatasetExistsError",
    "DatasetWriter",
    "FieldSpec",
    "TrajectoryDataset",
    "choose_chunk_len",
    "config_sha256",
    "mjcf_sha256",
    "open_dataset",
    "pack",
    "split_episodes",
    "transition_fields",
    "unpack",
    "validate_dataset",
]
