"""Invariants of an open multi-lane road rollout that the simulator and junction tests share:
conservation of vehicles, no collision, finite states, no overlap in any lane."""

import jax.numpy as jnp
import numpy as np


def no_overlap(frames, ends) -> bool:
    """Every lane of every 10th frame: consecutive vehicles at least a length (5 m) apart, and
    no front past its lane's end."""
    x, lane, act = (np.asarray(a)[::10] for a in (frames.position, frames.lane, frames.active))
    for t in range(x.shape[0]):
        for k, end in enumerate(ends):
            pos = np.sort(x[t][act[t] & (lane[t] == k)])
            if np.any(np.diff(pos) < 5.0 - 1e-3) or np.any(pos > end + 1e-3):
                return False
    return True


def check_invariants(scenario, params, final, frames):
    """Assert that a rollout (``final`` state, ``frames`` of ``step.rollout``) kept every vehicle
    (arrived = out + present + waiting), never collided or overlapped, stayed finite."""
    entry = final.entry
    present, waiting = int(final.active.sum()), int(entry.waiting.sum())
    assert int(entry.arrived) == int(final.num_exited) + present + waiting  # in = out + ...
    assert int(final.num_inserted) == int(final.num_exited) + present
    assert int(final.num_collisions) == 0 and not bool(final.invalid)
    assert bool(jnp.all(jnp.isfinite(frames.position)) & jnp.all(frames.speed >= 0))
    lane_end = np.asarray(params.road.lane_end)
    ends = np.where(lane_end < float(params.road.length), lane_end, np.inf)
    assert no_overlap(frames, ends)
    assert np.asarray(frames.waiting)[-1] == waiting
