"""Offline datasets: episodes, their readers and writers, and collecting them from an env."""

from unrest.data.collect import collect_episodes, policy_seed
from unrest.data.episode import (
    ActionSpec,
    DataError,
    Episode,
    EpisodeDataset,
    NormStats,
    action_spec_from_space,
    space_from_action_spec,
)
from unrest.data.io import DatasetNotFoundError, describe_dataset, load_dataset, save_dataset
from unrest.data.minari_io import minari_root
from unrest.data.validation import validate_dataset

__all__ = [
    "ActionSpec",
    "DataError",
    "DatasetNotFoundError",
    "Episode",
    "EpisodeDataset",
    "NormStats",
    "action_spec_from_space",
    "collect_episodes",
    "describe_dataset",
    "load_dataset",
    "minari_root",
    "policy_seed",
    "save_dataset",
    "space_from_action_spec",
    "validate_dataset",
]
