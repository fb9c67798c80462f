"""Traffic metrics over recorded trajectories: arrays (T, N) with an ``active`` mask (T, N)."""

from __future__ import annotations

import jax.numpy as jnp


def _masked_mean(x, active, axis=None):
    w = active.astype(x.dtype)
    return jnp.sum(x * w, axis=axis) / jnp.maximum(jnp.sum(w, axis=axis), 1.0)


def mean_speed(speed, active):
    """Mean speed (m/s) over active vehicle-steps."""
    return _masked_mean(speed, active)


def mean_abs_accel(accel, active):
    """Mean |acceleration| (m/s^2) over active vehicle-steps."""
    return _masked_mean(jnp.abs(accel), active)


def speed_std(speed, active):
    """Wave measure (m/s): the standard deviation of speed across vehicles, averaged over time."""
    mean_t = _masked_mean(speed, active, axis=-1)
    var_t = _masked_mean((speed - mean_t[..., None]) ** 2, active, axis=-1)
    return jnp.mean(jnp.sqrt(var_t))


def throughput(position, active, x, dt, ring_length=None):
    """Vehicles per hour crossing position ``x`` (m) between consecutive frames.

    On a ring (``ring_length`` given) positions wrap, and a crossing is a step whose forward
    displacement carries the vehicle over ``x``.
    """
    prev, cur = position[:-1], position[1:]
    both = active[:-1] & active[1:]
    if ring_length is None:
        crossed = (prev < x) & (cur >= x)
    else:
        moved = jnp.mod(cur - prev, ring_length)
        crossed = jnp.mod(x - prev, ring_length) < jnp.maximum(moved, 1e-9)
        crossed &= moved > 0
    count = jnp.sum(crossed & both)
    return count / ((position.shape[0] - 1) * dt) * 3600.0


def lane_change_rate(lane, active, dt):
    """Lane changes per vehicle-hour: steps where an active slot's lane differs from the step
    before (the slot active in both), over the active vehicle-hours."""
    both = active[:-1] & active[1:]
    changes = jnp.sum((lane[1:] != lane[:-1]) & both)
    hours = jnp.sum(active) * dt / 3600.0
    return changes / jnp.maximum(hours, 1e-9)
