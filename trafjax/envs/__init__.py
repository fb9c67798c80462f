"""Environments over the simulator: the functional API, wrappers and a Gymnasium adapter."""

from trafjax.envs.base import AutoReset, Box, Env, EpisodeStats, FrameStack, Vmap, Wrapper
from trafjax.envs.registry import make, registered

__all__ = ["AutoReset", "Box", "Env", "EpisodeStats", "FrameStack", "Vmap", "Wrapper", "make",
           "registered"]
