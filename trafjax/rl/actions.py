"""Bounded action (and goal) boxes: learners work in [-1, 1] and map to the box only at its edge.

``box_bounds(space)`` -> (low, high) float32 arrays of the space's shape; ``scale_action`` maps
[-1, 1] to [low, high] (clipping first), ``unscale_action`` maps back (clipped to [-1, 1]).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def box_bounds(space) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of a ``Box``-like ``space`` as float32 arrays of its shape (scalar bounds are
    broadcast)."""
    ones = np.ones(space.shape, np.float32)
    return np.asarray(space.low, np.float32) * ones, np.asarray(space.high, np.float32) * ones


def scale_action(action, low, high):
    """Map [-1, 1] to [low, high] (clipping first)."""
    action = jnp.clip(action, -1.0, 1.0)
    return low + 0.5 * (action + 1.0) * (high - low)


def unscale_action(x, low, high):
    """Inverse of ``scale_action``: [low, high] -> [-1, 1] (clipped)."""
    return jnp.clip(2.0 * (x - low) / (high - low) - 1.0, -1.0, 1.0)
