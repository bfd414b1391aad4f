"""Episode store: keyframe discovery, one HDF5 file per episode, dataset folders with a manifest."""

from mgpp.data.dataset import (
    episode_entry,
    episode_path,
    format_summary,
    incomplete_writes,
    load_manifest,
    summarize,
    validate_dataset,
    write_manifest,
)
from mgpp.data.episode import (
    SCHEMA_VERSION,
    EpisodeError,
    EpisodeRecord,
    dense_from_observations,
    frame_observation,
    read_episode,
    validate_episode,
    write_episode,
)
from mgpp.data.keyframes import discover_keyframes, stored_frame_indices, waypoint_keyframes

__all__ = [
    "SCHEMA_VERSION",
    "EpisodeError",
    "EpisodeRecord",
    "dense_from_observations",
    "discover_keyframes",
    "episode_entry",
    "episode_path",
    "format_summary",
    "frame_observation",
    "incomplete_writes",
    "load_manifest",
    "read_episode",
    "stored_frame_indices",
    "summarize",
    "validate_dataset",
    "validate_episode",
    "waypoint_keyframes",
    "write_episode",
    "write_manifest",
]
