"""Rewards shared by several traffic envs (one home; the envs import them from here)."""

from __future__ import annotations

import jax.numpy as jnp


def desired_velocity_reward(speed, active, v_des) -> jnp.ndarray:
    """Flow's desired-velocity reward (thesis eq. 3.3): max(||v_des 1|| - ||v - v_des||, 0) /
    ||v_des 1|| over the ``active`` (N,) vehicles' ``speed`` (N,) m/s; 0 with no vehicle."""
    k = jnp.sum(active)
    best = v_des * jnp.sqrt(k)
    miss = jnp.sqrt(jnp.sum(jnp.where(active, (speed - v_des) ** 2, 0.0)))
    return jnp.where(k > 0, jnp.maximum(best - miss, 0.0) / jnp.maximum(best, 1e-6), 0.0)
