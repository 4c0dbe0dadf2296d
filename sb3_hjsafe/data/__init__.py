"""Trajectory datasets: collection with a reference controller plus noise (Minari), and loading for the world model."""

from sb3_hjsafe.common.actions import action_to_vector, vector_size
from sb3_hjsafe.data.collect import collect_dataset, noisy_action
from sb3_hjsafe.data.dataset import Episode, TrajectoryDataset, TrajectoryWindows, image_key, split_episodes

__all__ = [
    "Episode",
    "TrajectoryDataset",
    "TrajectoryWindows",
    "action_to_vector",
    "collect_dataset",
    "image_key",
    "noisy_action",
    "split_episodes",
    "vector_size",
]
