"""The traffic state: fixed-capacity vehicle slots with an ``active`` mask.

All per-vehicle arrays have shape (N,) for N slots. A slot is either an active vehicle or free;
open roads fill free slots from the inflow and free them at the outflow. Slots are kept in road
order on single-lane networks (the leader of slot i is slot i + 1, cyclically), which is what
makes leader search a shift instead of a sort (see ``network.find_leaders``).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

HUMAN = 0
AV = 1
NO_LEADER = -1
FREE_GAP = 1e4  # m, the gap reported when nothing is ahead (end of an open road)


@struct.dataclass
class PIState:
    """Memory of PI-with-saturation AVs: own-speed ring buffer (N, H) and last command (N,)."""

    history: jnp.ndarray  # (N, H) m/s
    count: jnp.ndarray  # () int, samples written so far
    v_cmd: jnp.ndarray  # (N,) m/s

    @classmethod
    def create(cls, num_slots: int, history_steps: int) -> PIState:
        return cls(
            history=jnp.zeros((num_slots, history_steps), jnp.float32),
            count=jnp.zeros((), jnp.int32),
            v_cmd=jnp.zeros((num_slots,), jnp.float32),
        )


@struct.dataclass
class TrafficState:
    """Positions are front bumpers, measured along the lane from its start (m)."""

    position: jnp.ndarray  # (N,) m
    speed: jnp.ndarray  # (N,) m/s
    accel: jnp.ndarray  # (N,) m/s^2, applied in the last step
    lane: jnp.ndarray  # (N,) int32
    active: jnp.ndarray  # (N,) bool
    kind: jnp.ndarray  # (N,) int32, HUMAN or AV
    controller: jnp.ndarray  # (N,) int32, the controller driving each slot: an index into
    # controllers.CONTROLLERS (human model, external action, FollowerStopper, PI)
    length: jnp.ndarray  # (N,) m, vehicle length
    driver: Any  # per-vehicle human-model params, each field (N,)
    leader: jnp.ndarray  # (N,) int32 slot of the leader, NO_LEADER for a free road / virtual leader
    gap: jnp.ndarray  # (N,) m, bumper-to-bumper gap to the leader (FREE_GAP if none)
    leader_speed: jnp.ndarray  # (N,) m/s
    collided: jnp.ndarray  # (N,) bool, gap < 0 after the last step
    pi: PIState
    time: jnp.ndarray  # () s
    num_collisions: jnp.ndarray  # () int32, vehicle-steps in collision so far
    invalid: jnp.ndarray  # () bool, sticky: an active vehicle's position or speed became
    # non-finite (numerically invalid; its collisions are then unknown, not zero)
    num_inserted: jnp.ndarray  # () int32, vehicles entered from the inflow
    num_exited: jnp.ndarray  # () int32, vehicles that left at the outflow
    inflow_credit: jnp.ndarray  # () float, vehicles owed by the inflow process
    insert_slot: jnp.ndarray  # () int32, the slot the next inflow vehicle takes
    lane_memory: Any = None  # multi-lane networks: lane_change.LaneMemory (permission, last
    # change, count); None on single-lane networks
    entry: Any = None  # multi-lane open roads: inflow.EntryQueue (per-lane arrivals waiting to
    # enter, capacity-full steps); None elsewhere
    position_order: Any = None  # multi-lane open roads: (N,) int32 slots, the active ones by
    # (position, slot), then the free ones, kept between steps (``trafjax.sim.order``); None
    # elsewhere (sorted afresh where needed)

    @property
    def num_slots(self) -> int:
        return self.position.shape[-1]
