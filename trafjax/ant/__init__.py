"""Ant tasks of the HRL chapter on MuJoCo's MJX: Ant Maze, Ant Four Rooms and Ant Gather.

Needs MuJoCo and MJX (the ``ant`` extra, ``pip install -e ".[ant]"``); Brax only for its
alternative pipelines (``trafjax.ant.physics.BRAX_PIPELINES``), imported when one is chosen.
The envs are registered lazily in ``trafjax.envs.registry``, so ``trafjax`` imports without
either. ``docs/ant_physics.md`` says what comes from MJX, what from Brax and what is trafjax's.
"""

from trafjax.ant.envs import (
    AntFourRoomsEnv,
    AntGatherEnv,
    AntMazeEnv,
    AntNavigationEnv,
)
from trafjax.ant.physics import BRAX_PIPELINES, PIPELINES, AntPhysics, MjxState, PhysicsState

__all__ = ["BRAX_PIPELINES", "PIPELINES", "AntFourRoomsEnv", "AntGatherEnv", "AntMazeEnv",
           "AntNavigationEnv", "AntPhysics", "MjxState", "PhysicsState"]
