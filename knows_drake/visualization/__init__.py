"""Seeing what the safety filter does: Meshcat views and recordings of episodes, episode videos
with overlays, and Table 1 as a figure."""

from knows_drake.visualization.episode import EpisodeVisualization, episode_stem

__all__ = ["EpisodeVisualization", "episode_stem"]
