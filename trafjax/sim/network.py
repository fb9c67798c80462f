"""Road structure: the static network shape and the traced road constants, and leader search.

``Network`` fixes shapes and branches (topology, number of slots and lanes) and is static under
``jit``. ``RoadParams`` holds numbers (lengths, speed limits, inflow, a replayed leader trajectory)
and is traced, so sweeping a ring length or an inflow rate does not recompile.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.sim.state import FREE_GAP, NO_LEADER, TrafficState
from trafjax.validation import (
    FINITE,
    FRACTION,
    NON_NEGATIVE,
    POSITIVE,
    Range,
    Validated,
    ValidationError,
    checked,
    fail,
)

Topology = Literal["ring", "open", "platoon"]
MAX_LENGTH = 50_000.0  # m: float32 positions keep 4 mm resolution up to here
MAX_INFLOW = 20_000.0  # veh/h per lane; road capacity is about 2000-2500
MAX_LANES = 16


@dataclasses.dataclass(frozen=True)
class Network:
    """Static road shape.

    - ``ring``: a closed single-lane loop of circumference ``RoadParams.length``; all slots active.
    - ``open``: a single-lane road [0, length] with an inflow at 0 and a free exit at ``length``.
    - ``platoon``: an unbounded single-lane road whose front vehicle (slot N-1) follows a virtual
      leader replaying ``RoadParams.leader_*``.

    Rings and open roads may have ``num_lanes`` > 1 (lane 0 the rightmost; where each lane begins
    and ends is ``RoadParams.lane_start`` / ``lane_end``, see ``trafjax.sim.lanes``). Single-lane
    slots stay in road order; multi-lane leaders come from a sort (``trafjax.sim.neighbours``).
    """

    topology: Topology
    num_slots: int
    num_lanes: int = 1

    def __post_init__(self):
        if self.topology not in ("ring", "open", "platoon"):
            raise fail("topology", self.topology, "ring, open or platoon")
        if not (isinstance(self.num_slots, int) and self.num_slots >= 1):
            raise fail("num_slots", self.num_slots, "an integer >= 1 (vehicle slots)")
        if not (isinstance(self.num_lanes, int) and 1 <= self.num_lanes <= MAX_LANES):
            raise fail("num_lanes", self.num_lanes, f"an integer in [1, {MAX_LANES}]")
        if self.topology == "platoon" and self.num_lanes != 1:
            raise fail("num_lanes", self.num_lanes, "1 on a platoon (a single-lane road)")


@struct.dataclass
class RoadParams(Validated):
    """Traced road constants. Unused fields (an inflow on a ring) are simply ignored."""

    length: float = checked(260.0, Range(0.0, MAX_LENGTH, low_open=True), "m")  # ring / road
    limit_starts: jnp.ndarray = checked(lambda: jnp.zeros(1), NON_NEGATIVE, "m")  # (K,) increasing
    limit_speeds: jnp.ndarray = checked(lambda: jnp.full(1, 30.0), POSITIVE, "m/s")  # (K,)
    inflow_rate: float = checked(0.0, Range(0.0, MAX_INFLOW), "veh/h")  # entering at x = 0;
    # multi-lane open roads: per lane (L,), each entering at its lane's start (``sim.inflow``)
    inflow_speed: float = checked(10.0, NON_NEGATIVE, "m/s")  # entry speed (per lane likewise)
    inflow_av_fraction: float = checked(0.0, FRACTION)  # share of inflow AVs, deterministic
    insert_min_gap: float = checked(2.0, NON_NEGATIVE, "m")  # entry needs gap >= this + h v_in
    insert_headway: float = checked(1.0, NON_NEGATIVE, "s")  # h
    leader_time: jnp.ndarray = checked(lambda: jnp.zeros(1), FINITE, "s")  # (M,) increasing
    leader_position: jnp.ndarray = checked(lambda: jnp.zeros(1), FINITE, "m")  # (M,)
    leader_speed: jnp.ndarray = checked(lambda: jnp.zeros(1), NON_NEGATIVE, "m/s")  # (M,)
    leader_length: float = checked(5.0, NON_NEGATIVE, "m")
    lane_start: jnp.ndarray = checked(lambda: jnp.zeros(1), NON_NEGATIVE, "m")  # (L,) per lane
    lane_end: jnp.ndarray = checked(lambda: jnp.full(1, MAX_LENGTH), POSITIVE, "m")  # (L,)
    lane_change_from: jnp.ndarray = checked(lambda: jnp.zeros(1), NON_NEGATIVE, "m")  # (L,):
    # open roads: changes into or out of lane k only at x >= this (a ramp beside the road
    # before it joins); rings ignore it

    def check(self):
        if self.limit_starts.shape != self.limit_speeds.shape:
            raise fail("limit_speeds", self.limit_speeds,
                       f"one speed per segment start ({self.limit_starts.shape[-1]})")
        if np.any(np.diff(np.asarray(self.limit_starts)) <= 0):
            raise fail("limit_starts", self.limit_starts, "increasing")
        if not self.leader_time.shape == self.leader_position.shape == self.leader_speed.shape:
            raise ValidationError("leader_time, leader_position and leader_speed must have "
                                  "the same length")
        if np.any(np.diff(np.asarray(self.leader_time)) <= 0):
            raise fail("leader_time", self.leader_time, "increasing")
        if self.lane_start.shape != self.lane_end.shape:
            raise fail("lane_end", self.lane_end,
                       f"one end per lane start ({self.lane_start.shape[-1]})")
        if np.any(np.asarray(self.lane_end) <= np.asarray(self.lane_start)):
            raise fail("lane_end", self.lane_end, "after each lane's start (a lane that ends "
                       "before it begins)")


def wrap(x, length):
    """``x`` mod ``length`` (m) for ``x`` in [-2 length, 2 length): a position or a difference of
    two positions around a ring of circumference ``length``. Bit for bit ``jnp.mod`` there (one
    exact subtraction, or one or two additions; an exact multiple of ``length`` gives +0, where
    ``jnp.mod`` gives -0 for a negative one), about 7x cheaper per element on XLA:CPU, which
    lowers ``jnp.mod`` of floats to a call of ``fmod`` per element. Outside that range the
    result is left partly reduced."""
    x = jnp.where(x >= length, x - length, x)
    x = jnp.where(x < 0.0, x + length, x)
    return jnp.where(x < 0.0, x + length, x)


def speed_limit_ahead(road: RoadParams, x, decel):
    """Speed limit at ``x`` (m), lowered ahead of slower segments so that a driver braking at
    ``decel`` reaches each downstream limit v_j by its start s_j:
    min(limit(x), min_j sqrt(v_j^2 + 2 decel (s_j - x))).
    """
    starts, speeds = road.limit_starts, road.limit_speeds
    x = jnp.asarray(x)
    if starts.shape[-1] == 1:  # one segment (a static shape): a constant limit
        return jnp.broadcast_to(speeds[..., 0:1], x.shape)
    xs = x[..., None]
    ends = jnp.concatenate([starts[..., 1:], jnp.full(starts.shape[:-1] + (1,), jnp.inf)], -1)
    in_segment = (xs >= starts) & (xs < ends)
    current = jnp.sum(jnp.where(in_segment, speeds, 0.0), axis=-1)
    current = jnp.where(xs[..., 0] < starts[..., 0], speeds[..., 0], current)
    dist = jnp.maximum(starts - xs, 0.0)
    reachable = jnp.sqrt(speeds**2 + 2.0 * jnp.asarray(decel)[..., None] * dist)
    ahead = jnp.min(jnp.where(starts > xs, reachable, jnp.inf), axis=-1)
    return jnp.minimum(current, ahead)


def virtual_leader(road: RoadParams, time):
    """Position (m) and speed (m/s) of the replayed leader at ``time`` (s), linear interpolation."""
    x = jnp.interp(time, road.leader_time, road.leader_position)
    v = jnp.interp(time, road.leader_time, road.leader_speed)
    return x, v


def find_leaders(network: Network, road: RoadParams, state: TrafficState):
    """Leader slot, gap (m) and leader speed (m/s) of every slot: arrays (N,).

    Single-lane slots are kept in road order, so the candidate leader of slot i is slot i + 1
    (cyclically). On a ring it always is; on an open road it is only if it is active and ahead
    (the front vehicle's successor is a free slot or the last vehicle, and it sees a free exit);
    in a platoon the front slot follows the replayed trajectory.
    """
    n = network.num_slots
    nxt = jnp.roll(jnp.arange(n), -1)
    x_next = jnp.roll(state.position, -1)
    v_next = jnp.roll(state.speed, -1)
    len_next = jnp.roll(state.length, -1)
    if network.topology == "ring":
        gap = wrap(x_next - state.position, road.length) - len_next
        gap = jnp.where(n == 1, road.length - state.length, gap)
        return nxt, gap, v_next
    if network.topology == "open":
        ahead = jnp.roll(state.active, -1) & (x_next > state.position) & state.active
        gap = jnp.where(ahead, x_next - len_next - state.position, FREE_GAP)
        return jnp.where(ahead, nxt, NO_LEADER), gap, jnp.where(ahead, v_next, state.speed)
    x_lead, v_lead = virtual_leader(road, state.time)
    front = jnp.arange(n) == n - 1
    gap = jnp.where(front, x_lead - road.leader_length, x_next - len_next) - state.position
    return jnp.where(front, NO_LEADER, nxt), gap, jnp.where(front, v_lead, v_next)
