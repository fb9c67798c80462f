"""Inflows of multi-lane open roads: arrivals per lane, an entry queue, insertion at a safe gap.

Lane k is fed at its start (``RoadParams.lane_start[k]``: x = 0 for the main line, part-way
along the road for an on-ramp lane) at ``RoadParams.inflow_rate[k]`` veh/h, evenly spaced in
time, entering at ``RoadParams.inflow_speed[k]`` m/s (both (L,), or one number for every lane);
the per-lane rates are the lane choice. An arriving vehicle joins its lane's queue
(``EntryQueue.waiting``) and enters, at most one per lane and step, when

- the gap from the lane's start to the rear of the last vehicle in that lane is at least
  ``insert_min_gap + insert_headway * v_in``, the entry speed is safe behind it
  (``models.safe_velocity``) and the human model would brake there no harder than the
  lane-change safety limit ``safe_braking`` (the MOBIL safety test, applied to entering), and
- a vehicle slot is free.

A waiting vehicle is never dropped: a step in which a lane had room but no slot was free is
counted (``EntryQueue.full_steps``), so a full road is reported. Vehicles in (arrived plus those
present at the start) = exited + present + waiting, on every network. Whether the k-th inserted
vehicle is an AV: ``inflow_is_av``; inserted AVs never change lanes (the Ch. 5 rule), humans may
after ``min_interval``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.sim import controllers, models
from trafjax.sim import order as position_order
from trafjax.sim.state import AV, HUMAN, TrafficState

AV_COUNT_SLACK = 1e-3  # vehicles: float32 rounding room in the every-k-th-vehicle AV rule


@struct.dataclass
class EntryQueue:
    """Per-lane inflow memory: ``credit`` (L,) the fraction of the next arrival owed,
    ``waiting`` (L,) int32 vehicles arrived but not yet entered, ``arrived`` () int32 all
    arrivals so far, ``full_steps`` () int32 steps in which a vehicle with room to enter found
    no free slot."""

    credit: jnp.ndarray
    waiting: jnp.ndarray
    arrived: jnp.ndarray
    full_steps: jnp.ndarray

    @classmethod
    def create(cls, num_lanes: int) -> EntryQueue:
        return cls(jnp.zeros(num_lanes, jnp.float32), jnp.zeros(num_lanes, jnp.int32),
                   jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def inflow_is_av(k, fraction):
    """Whether the k-th inflow vehicle (k = 1, 2, ...) is an AV for AV share ``fraction``: when
    floor(k p + eps) > floor((k - 1) p + eps), eps = ``AV_COUNT_SLACK``. For p = 1/m that is
    every m-th vehicle (1 in 25: k = 25, 50, ...); otherwise AVs are spread as evenly as
    possible, floor(k p) of the first k. The slack absorbs float32 rounding of k p (without it
    p = 1/41 made vehicle 42 the first AV)."""
    k = jnp.asarray(k, jnp.float32)
    return (jnp.floor(k * fraction + AV_COUNT_SLACK)
            > jnp.floor((k - 1.0) * fraction + AV_COUNT_SLACK))


def per_lane(value, num_lanes: int):
    """``value`` (a number or (L,)) as an (L,) float32 array."""
    return jnp.broadcast_to(jnp.asarray(value, jnp.float32), (num_lanes,))


def arrive(queue: EntryQueue, rate, dt) -> EntryQueue:
    """Add this step's arrivals: ``rate`` (L,) veh/h over ``dt`` s, evenly spaced."""
    credit = queue.credit + rate / 3600.0 * dt
    new = jnp.floor(credit).astype(jnp.int32)
    return queue.replace(credit=credit - new, waiting=queue.waiting + new,
                         arrived=queue.arrived + jnp.sum(new, dtype=jnp.int32))


def entry_room(accel_fn, params, state: TrafficState, v_in):
    """(L,) bool: a vehicle entering lane k at its start at ``v_in`` (L,) m/s is safe behind the
    last vehicle of that lane (see the module docstring); ``params``: ``SimParams``."""
    road, num_lanes = params.road, params.road.lane_start.shape[-1]
    mine = state.active[None, :] & (state.lane[None, :] == jnp.arange(num_lanes)[:, None])
    gaps = jnp.where(mine, (state.position - state.length)[None, :]
                     - road.lane_start[:, None], jnp.inf)  # (L, N)
    gap = jnp.min(gaps, axis=1)
    # the first slot at that minimum (argmin's, by two plain reductions: a variadic argmin
    # reduction is several times slower on CPU)
    last = state.num_slots - 1  # (where no slot matches, a NaN gap, ``has`` is False below)
    tail = jnp.min(jnp.where(gaps == gap[:, None], jnp.arange(state.num_slots), last), axis=1)
    has = jnp.isfinite(gap)
    gap = jnp.where(has, gap, 1e4)
    v_tail = jnp.where(has, state.speed[tail], v_in)
    spaced = gap >= road.insert_min_gap + road.insert_headway * v_in
    safe = v_in <= models.safe_velocity(v_in, v_tail, gap, params.dt)
    human = jax.tree.map(lambda f: per_lane(f, num_lanes), params.human)
    gentle = accel_fn(human, v_in, v_tail, gap, params.dt) >= -params.lane_change.safe_braking
    return spaced & safe & gentle


def apply_lane_inflow(accel_fn, params, state: TrafficState,
                      av_controller: int = controllers.HUMAN_DRIVEN) -> TrafficState:
    """Arrivals, then at most one insertion per lane into the free slots (lowest first).

    ``accel_fn``: the human model; ``params``: ``SimParams``; inflow AVs get controller
    ``av_controller``. New vehicles take the driver parameters ``params.human``.
    """
    road, n = params.road, state.num_slots
    num_lanes = road.lane_start.shape[-1]
    queue = arrive(state.entry, per_lane(road.inflow_rate, num_lanes), params.dt)
    v_in = per_lane(road.inflow_speed, num_lanes)
    want = (queue.waiting > 0) & entry_room(accel_fn, params, state, v_in)
    order = jnp.cumsum(want) - 1  # (L,) this lane's place among the lanes inserting now
    free = ~state.active
    go = want & (order < jnp.sum(free))
    free_slots = jnp.nonzero(free, size=num_lanes, fill_value=n)[0]
    slot = jnp.where(go, free_slots[jnp.clip(order, 0, num_lanes - 1)], n)  # n: dropped
    is_av = inflow_is_av(state.num_inserted + order + 1, road.inflow_av_fraction)
    kind = jnp.where(is_av, AV, HUMAN).astype(state.kind.dtype)
    controller = jnp.where(is_av, av_controller, controllers.HUMAN_DRIVEN)

    def put(old, new):
        return old.at[slot].set(jnp.broadcast_to(jnp.asarray(new, old.dtype), slot.shape),
                                mode="drop")

    memory = state.lane_memory
    memory = memory.replace(allowed=put(memory.allowed, ~is_av),
                            last_change=put(memory.last_change, state.time))
    by_position = state.position_order
    if by_position is not None:  # the entering vehicles take their places in it
        key = position_order.position_key(state)[by_position]
        by_position = position_order.insert(by_position, key, slot.astype(jnp.int32),
                                            road.lane_start, go)
    return state.replace(
        position=put(state.position, road.lane_start),
        speed=put(state.speed, v_in),
        accel=put(state.accel, 0.0),
        lane=put(state.lane, jnp.arange(num_lanes)),
        active=put(state.active, True),
        kind=put(state.kind, kind),
        controller=put(state.controller, controller),
        driver=jax.tree.map(put, state.driver, params.human),
        num_inserted=state.num_inserted + jnp.sum(go, dtype=jnp.int32),
        lane_memory=memory,
        position_order=by_position,
        entry=queue.replace(waiting=queue.waiting - go.astype(jnp.int32),
                            full_steps=queue.full_steps + jnp.any(want & ~go).astype(jnp.int32)),
    )
