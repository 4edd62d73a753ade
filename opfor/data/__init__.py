"""Datasets: record an authored behavior into sharded, checksummed, memory-mapped columns, and read them.

``record_dataset(behavior, out, ...)`` rolls a behavior out (in parallel, resumably) and
``load_dataset(path)`` opens the result as a :class:`Dataset` whose columns stay on disk until
indexed. The format is described in ``docs/datasets.md``.
"""

from opfor.data.analysis import dataset_info, declared_transitions, reloads_after_reload, split_dataset
from opfor.data.minari_export import export_minari
from opfor.data.record import SHARD_STEPS, ShardRecorder, record_dataset
from opfor.data.store import COLUMNS, STEP_COLUMNS, Column, Dataset, EpisodeRef, Shard, load_dataset

__all__ = [
    "COLUMNS",
    "SHARD_STEPS",
    "STEP_COLUMNS",
    "Column",
    "Dataset",
    "EpisodeRef",
    "Shard",
    "ShardRecorder",
    "dataset_info",
    "declared_transitions",
    "export_minari",
    "load_dataset",
    "record_dataset",
    "reloads_after_reload",
    "split_dataset",
]
