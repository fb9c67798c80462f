"""Brax ant tasks of the HRL chapter: Ant Maze, Ant Four Rooms and Ant Gather.

Needs the ``ant`` extra (``pip install -e ".[ant]"``: Brax and MuJoCo). The envs are registered
lazily in ``trafjax.envs.registry``, so ``trafjax`` imports without Brax.
"""

from trafjax.ant.envs import (
    AntFourRoomsEnv,
    AntGatherEnv,
    AntMazeEnv,
    AntNavigationEnv,
)
from trafjax.ant.physics import PIPELINES, AntPhysics

__all__ = ["PIPELINES", "AntFourRoomsEnv", "AntGatherEnv", "AntMazeEnv", "AntNavigationEnv",
           "AntPhysics"]
