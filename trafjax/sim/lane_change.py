"""Lane changes as pure functions: MOBIL, mandatory changes where a lane ends, conflicts.

Discretionary changes follow MOBIL (Kesting, Treiber and Helbing 2007, "General lane-changing
model MOBIL for car-following models"). A vehicle c considers the lane to its left and to its
right; with n its new follower there and o its old follower, and accelerations a (now) and a~
(after the change) from the human car-following model without noise:

    safety:    a~_n >= -b_safe                      (and positive gaps, see ``change_lanes``)
    incentive: a~_c - a_c + p (a~_n - a_n + a~_o - a_o) > a_th + bias   (left)
                                                       > a_th - bias   (right)

Defaults are highway-env's (p 0, a_th 0.2 m/s^2, b_safe 2 m/s^2, one decision per vehicle per
second, staggered; no keep-right term); the MOBIL paper uses p 0 to 0.5, a_th 0.1 to 0.2 m/s^2,
b_safe 4 m/s^2 and a keep-right bias a_bias of 0.2 to 0.3 m/s^2. A change is instantaneous.

Mandatory changes: a vehicle whose lane ends within ``mandatory_distance`` of it adds an urgency
``mandatory_gain (1 - d / mandatory_distance)`` to the incentive of moving towards a lane that
runs further, and may not move to a lane that ends sooner (a lane k changes from a continuing
one counts k times that distance: the outer lanes of a 4 -> 2 lane drop start twice as early,
and a move between two lanes that end together is progress when it nears a continuing lane).
On an open road a lane is open to changes only from ``RoadParams.lane_change_from`` on (an
on-ramp runs beside the road until it joins). The lane's end is a stopped leader,
so a vehicle that finds no safe gap slows and waits there.

Courtesy (``yield_to_mergers``): a vehicle follows a merger ahead in the lane beside it, one
that is deep in its mandatory zone, as if it were its leader, so that it can get in.

Conflicts: two vehicles that pick the same gap (same target lane, same leader there) in one step
would end up side by side; only the one with the larger incentive (ties: the higher slot) goes.
Per-vehicle permission (``LaneMemory.allowed``: the Ch. 5 AVs keep their lane) and a minimum
time between two changes of one vehicle complete the rule.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.sim import lanes, models, neighbours
from trafjax.sim.neighbours import OFFSETS, Neighbours, SortedLanes, find_neighbours, pick
from trafjax.sim.network import Network, speed_limit_ahead
from trafjax.sim.state import NO_LEADER, TrafficState
from trafjax.validation import FRACTION, NON_NEGATIVE, POSITIVE, Validated, checked

GOLDEN = 0.6180339887  # decision phases of slot i: frac(i * GOLDEN), evenly spread, no pattern
NEVER = -1e9  # s, the last-change time of a vehicle that has not changed lanes


@struct.dataclass
class LaneChangeParams(Validated):
    """Traced lane-change constants (defaults: highway-env's MOBIL; see the module docstring)."""

    politeness: float = checked(0.0, FRACTION)  # p
    threshold: float = checked(0.2, NON_NEGATIVE, "m/s^2")  # a_th
    safe_braking: float = checked(2.0, POSITIVE, "m/s^2")  # b_safe imposed on the new follower
    keep_right_bias: float = checked(0.0, NON_NEGATIVE, "m/s^2")  # a_bias, 0 = symmetric
    decision_period: float = checked(1.0, POSITIVE, "s")  # one decision per vehicle per period
    min_interval: float = checked(2.0, NON_NEGATIVE, "s")  # between two changes of one vehicle
    mandatory_distance: float = checked(200.0, POSITIVE, "m")  # lane end: urgency starts here
    mandatory_gain: float = checked(3.0, NON_NEGATIVE, "m/s^2")  # urgency at the lane end
    courtesy: float = checked(0.5, FRACTION)  # yield to a merger ahead whose end ratio is below


@struct.dataclass
class LaneMemory:
    """Per-slot lane-change memory: ``allowed`` (N,) bool, ``last_change`` (N,) s, and
    ``count`` () int32, the lane changes made so far."""

    allowed: jnp.ndarray
    last_change: jnp.ndarray
    count: jnp.ndarray

    @classmethod
    def create(cls, allowed) -> LaneMemory:
        allowed = jnp.asarray(allowed, bool)
        return cls(allowed, jnp.full(allowed.shape, NEVER, jnp.float32),
                   jnp.zeros((), jnp.int32))


def mobil(p: LaneChangeParams, gain_self, gain_new_follower, gain_old_follower,
          accel_new_follower, direction):
    """MOBIL for one candidate change (element-wise; accelerations in m/s^2).

    ``gain_*`` are a~ - a of the changer and its new and old followers, ``accel_new_follower`` is
    a~_n, ``direction`` +1 (left) or -1 (right). Returns (incentive margin (m/s^2), safe): the
    change is wanted when the margin is > 0 and allowed when ``safe``.
    """
    bias = p.keep_right_bias * jnp.sign(direction)
    margin = (gain_self + p.politeness * (gain_new_follower + gain_old_follower)
              - p.threshold - bias)
    return margin, accel_new_follower >= -p.safe_braking


def decision_phases(num_slots: int) -> np.ndarray:
    """(N,) float32: slot i's decision phase frac(i GOLDEN), in [0, 1). A NumPy constant: as a
    traced ``jnp.mod`` XLA:CPU recomputed it by one ``fmod`` call per slot in every step."""
    return np.fmod(np.arange(num_slots, dtype=np.float32) * np.float32(GOLDEN), np.float32(1.0))


def decision_due(p: LaneChangeParams, time, dt, num_slots: int):
    """(N,) bool: slots whose staggered decision instant falls in (time - dt, time]."""
    phase = decision_phases(num_slots)
    return jnp.floor(time / p.decision_period + phase) > jnp.floor(
        (time - dt) / p.decision_period + phase)


def decision_capacity(num_slots: int, dt: float, decision_period: float) -> int:
    """The most slots ``decision_due`` marks in one step of ``dt`` (s): the most of the phases
    frac(i GOLDEN) that fit in an arc of ``dt / decision_period`` of the circle (a slot is due
    when its phase plus time / period crosses an integer), with room for float32 rounding of the
    time; ``num_slots`` when ``dt`` >= the period (every slot decides every step)."""
    if not decision_period > 0.0 or dt / decision_period + 2e-3 >= 1.0:
        return num_slots  # (a bad period is refused by the params' own check)
    arc = dt / decision_period + 2e-3
    phase = np.sort(decision_phases(num_slots).astype(np.float64))
    ends = np.concatenate([phase, phase + 1.0])
    most = np.max(np.searchsorted(ends, phase + arc, side="right") - np.arange(num_slots))
    return int(min(num_slots, most + 1))


@struct.dataclass
class Deciders:
    """The vehicles whose decisions are evaluated: ``slot`` (K,) int32 (``num_slots`` marks an
    unused entry), and their ``lane``, ``position`` (m), ``speed`` (m/s) and ``length`` (m),
    (K,) each; every slot (K = N) when built with ``slot`` None."""

    slot: jnp.ndarray
    lane: jnp.ndarray
    position: jnp.ndarray
    speed: jnp.ndarray
    length: jnp.ndarray

    @classmethod
    def of(cls, state: TrafficState, slot=None) -> Deciders:
        me = jnp.arange(state.num_slots) if slot is None else slot
        return cls(me, *(pick(x, slot) for x in (state.lane, state.position, state.speed,
                                                 state.length)))


def _accel(accel_fn, driver, dt, who, v, v_lead, gap):
    """Noise-free model accelerations (m/s^2) of the vehicles in slots ``who`` (any shape;
    ``NO_LEADER`` gives 0), all in one call of the model."""
    d = jax.tree.map(lambda f: f[who], driver)
    return jnp.where(who != NO_LEADER, accel_fn(d, v, v_lead, gap, dt), 0.0)


def _ahead(network: Network, road, d: Deciders, nb: Neighbours, row: int):
    """Gap (m) and speed (m/s) of what lies ahead in the lane of row ``row``: its leader, or the
    lane's end where that is closer."""
    gap, v_lead = nb.leader_gap[row], nb.leader_speed[row]
    if network.topology == "open":
        lane = d.lane + OFFSETS[row]
        gap, v_lead = lanes.lane_end_obstacle(road, lane, d.position, gap, v_lead)
    return gap, v_lead


def _gains(accel_fn, network: Network, params, state: TrafficState, d: Deciders,
           nb: Neighbours):
    """MOBIL margins (2, K) and safety (2, K) of the deciders' moves right (row 0) and left
    (row 1), from the nine accelerations each candidate needs, evaluated in one batch."""
    road, dt, lc = params.road, params.dt, params.lane_change
    v0 = speed_limit_ahead(road, state.position, params.limit_decel)
    driver = state.driver.replace(v0=jnp.minimum(state.driver.v0, v0))
    v, me = d.speed, d.slot
    o, o_gap, v_o = nb.follower[1], nb.follower_gap[1], nb.follower_speed[1]
    own_gap, own_v = _ahead(network, road, d, nb, 1)
    ahead = [_ahead(network, road, d, nb, row) for row in (0, 2)]
    who, speed, lead_speed, gap = [me, o, o], [v, v_o, v_o], [own_v, v, nb.leader_speed[1]], [
        own_gap, o_gap, o_gap + d.length + nb.leader_gap[1]]
    for row, (lead_gap, v_lead) in zip((0, 2), ahead, strict=True):
        n, n_gap, v_n = nb.follower[row], nb.follower_gap[row], nb.follower_speed[row]
        who += [me, n, n]
        speed += [v, v_n, v_n]
        lead_speed += [v_lead, nb.leader_speed[row], v]
        gap += [lead_gap, n_gap + d.length + nb.leader_gap[row], n_gap]
    a = _accel(accel_fn, driver, dt, jnp.stack(who), jnp.stack(speed), jnp.stack(lead_speed),
               jnp.stack(gap))
    a_old_gain = a[2] - a[1]
    margins, safes = [], []
    for i, row in enumerate((0, 2)):
        a_self_new, a_n, a_n_new = a[3 + 3 * i], a[4 + 3 * i], a[5 + 3 * i]
        lead_gap, v_lead = ahead[i]
        n, n_gap, v_n = nb.follower[row], nb.follower_gap[row], nb.follower_speed[row]
        # the new follower brakes at most to a stop in one step: a stopped one (a follower
        # yielding to this merger) is never asked to brake, whatever its model says
        braking = jnp.maximum(a_n_new, -v_n / dt)
        margin, safe = mobil(lc, a_self_new - a[0], a_n_new - a_n, a_old_gain, braking,
                             OFFSETS[row])
        safe &= (lead_gap > 0.0) & (n_gap > 0.0)  # and neither can be forced into an overlap:
        safe &= v <= models.safe_velocity(v, v_lead, lead_gap, dt)
        safe &= (n == NO_LEADER) | (v_n <= models.safe_velocity(v_n, v, n_gap, dt))
        margins.append(margin)
        safes.append(safe & _lane_allows(network, road, lc, d, OFFSETS[row]))
    return jnp.stack(margins), jnp.stack(safes)


def _side_open(network: Network, road, lane, x, length, offset: int):
    """(K,) bool: the lane ``offset`` away exists beside a vehicle of ``lane`` whose front is at
    ``x`` (m) and of ``length`` (m); on an open road both lanes are open to changes there
    (``lanes.change_open_at``)."""
    target = lane + offset
    exists = (target >= 0) & (target < network.num_lanes)
    if network.topology != "open":
        return exists
    exists &= lanes.lane_open_at(road, target, x, x - length)
    return exists & lanes.change_open_at(road, lane, x) & lanes.change_open_at(road, target, x)


def _lane_allows(network: Network, road, lc: LaneChangeParams, d: Deciders, offset: int):
    """(K,) bool: ``_side_open``, and on an open road the target is not in its own mandatory
    zone (``_end_ratio`` < 1) unless it leads further than the vehicle's own lane (which, once
    the own lane is in its mandatory zone, is the only way allowed)."""
    exists = _side_open(network, road, d.lane, d.position, d.length, offset)
    if network.topology != "open":
        return exists
    x = d.position
    return exists & jnp.where(_end_ratio(road, lc, d.lane, x) < 1.0,
                              _leads_further(road, d, offset),
                              _end_ratio(road, lc, d.lane + offset, x) >= 1.0)


def _end_ratio(road, lc: LaneChangeParams, lane, x):
    """(N,) distance from ``x`` to the end of ``lane`` over the distance at which mandatory
    changes out of it begin, ``mandatory_distance`` x its ``lanes.hops_to_longer`` (a lane two
    changes from a continuing one starts twice as early); below 1 its vehicles must leave."""
    hops = lanes.hops_to_longer(road)[jnp.clip(lane, 0, road.lane_end.shape[-1] - 1)]
    return lanes.distance_to_end(road, lane, x) / (lc.mandatory_distance * hops)


def _leads_further(road, state: TrafficState | Deciders, offset: int):
    """(K,) bool: the lane ``offset`` away ends later than the own lane, or at the same place
    but fewer changes from a lane that runs further (``state``: any struct with the vehicles'
    ``position`` and ``lane``)."""
    x, own, target = state.position, state.lane, state.lane + offset
    hops = lanes.hops_to_longer(road)
    num_lanes = road.lane_end.shape[-1]
    own_end = lanes.distance_to_end(road, own, x)
    target_end = lanes.distance_to_end(road, target, x)
    fewer = hops[jnp.clip(target, 0, num_lanes - 1)] < hops[jnp.clip(own, 0, num_lanes - 1)]
    return (target_end > own_end) | ((target_end == own_end) & fewer)


def _urgency(network: Network, road, lc: LaneChangeParams, d: Deciders, offset: int):
    """(K,) m/s^2 added to the incentive of a move towards a lane that leads further than the
    vehicle's own (``_leads_further``): ``mandatory_gain (1 - _end_ratio)+`` (with one change to
    make, ``mandatory_gain (1 - d / mandatory_distance)+`` for the own lane ending ``d`` ahead)."""
    if network.topology != "open":
        return jnp.zeros_like(d.position)
    ratio = _end_ratio(road, lc, d.lane, d.position)
    urgency = lc.mandatory_gain * jnp.clip(1.0 - ratio, 0.0, 1.0)
    return jnp.where(_leads_further(road, d, offset), urgency, 0.0)


def change_lanes(accel_fn, network: Network, params, state: TrafficState,
                 capacity: int | None = None) -> TrafficState:
    """Make this step's lane changes (``params``: ``SimParams``; ``accel_fn``: the human model).

    Due vehicles (``decision_due``) that are allowed and whose last change is at least
    ``min_interval`` old pick the better of their safe, wanted candidates; conflicts over one
    gap are resolved by incentive. Positions and speeds are unchanged; ``state.lane`` and
    ``state.lane_memory`` are updated (own-lane leaders are recomputed by the caller).

    ``capacity`` (static; None: N): MOBIL is evaluated for the first ``capacity`` eligible
    slots only, gathered into arrays of that length (``decision_capacity`` is enough on a road
    where no lane ends early); in a step with more eligible slots, for all of them instead. The
    result is the same either way: the others' decisions are not due.
    """
    n = state.num_slots
    eligible = _eligible(network, params, state)
    s = neighbours.sort_lanes(network.num_lanes, state)
    if capacity is None or capacity >= n:
        lane, memory = _decide(accel_fn, network, params, state, s, eligible)
        return state.replace(lane=jax.lax.stop_gradient(lane), lane_memory=memory)
    slot = jnp.nonzero(eligible, size=capacity, fill_value=n)[0].astype(jnp.int32)
    few = _decide(accel_fn, network, params, state, s, eligible, slot)

    def everyone(carry):
        _, lane, memory = carry
        now = state.replace(lane=lane, lane_memory=memory)
        return (jnp.zeros((), bool), *_decide(
            accel_fn, network, params, now, neighbours.sort_lanes(network.num_lanes, now),
            _eligible(network, params, now)))

    # more eligible than capacity: every slot instead, in a loop of at most one pass (under
    # vmap a lax.cond would run both branches every step; the loop runs only when some road of
    # the batch needs it). Its inputs come in through the carry, so that XLA's loop-invariant
    # code motion cannot hoist the full evaluation out of the loop.
    over = jnp.sum(eligible) > capacity
    _, lane, memory = jax.lax.while_loop(lambda c: c[0], everyone,
                                         (over, state.lane, state.lane_memory))
    lane, memory = jax.tree.map(lambda full, part: jnp.where(over, full, part), (lane, memory),
                                few)
    return state.replace(lane=jax.lax.stop_gradient(lane), lane_memory=memory)


def _eligible(network: Network, params, state: TrafficState):
    """(N,) bool: active, allowed slots whose decision is due (``decision_due``, or every step
    in a mandatory zone) and whose last change is at least ``min_interval`` old; on an open
    road only those with a lane beside them open to a change (``_side_open``), the only ones
    whose decision could be a change."""
    road, lc, mem = params.road, params.lane_change, state.lane_memory
    due = decision_due(lc, state.time, params.dt, state.num_slots)
    if network.topology == "open":  # a vehicle that must leave its lane decides every step,
        due |= _end_ratio(road, lc, state.lane, state.position) < 1.0
        # and one with no lane open to a change beside it never (an on-ramp's closed stretch)
        x, lane, length = state.position, state.lane, state.length
        due &= (_side_open(network, road, lane, x, length, -1)
                | _side_open(network, road, lane, x, length, 1))
    return (state.active & mem.allowed & (state.time - mem.last_change >= lc.min_interval)
            & due)


def _decide(accel_fn, network: Network, params, state: TrafficState, s: SortedLanes, eligible,
            slot=None):
    """New lanes (N,) and ``LaneMemory`` after the decisions of the slots ``slot`` ((K,),
    ascending; ``num_slots`` marks an unused entry; None: every slot), which must include
    every ``eligible`` one; ``s``: ``sort_lanes`` of ``state``."""
    road, lc, mem, n = params.road, params.lane_change, state.lane_memory, state.num_slots
    d = Deciders.of(state, slot)
    nb = find_neighbours(network, road, state, slot, s)
    margin, ok = _gains(accel_fn, network, params, state, d, nb)
    margin = margin + jnp.stack([_urgency(network, road, lc, d, o) for o in (-1, 1)])
    eligible = pick(eligible, slot) & (d.slot < n)
    right_ok, left_ok = ok[0] & eligible & (margin[0] > 0.0), ok[1] & eligible & (margin[1] > 0.0)
    go_left = left_ok & (~right_ok | (margin[1] >= margin[0]))
    go = go_left | right_ok
    row = jnp.where(go_left, 2, 0)
    best = jnp.where(go_left, margin[1], margin[0])
    # the gap is named by its leader (a slot lies in one lane), or by the target lane if none
    leader = jnp.where(go_left, nb.leader[2], nb.leader[0])
    target = jnp.clip(d.lane + row - 1, 0, network.num_lanes - 1)
    gap_id = jnp.where(leader == NO_LEADER, n + target, leader)
    go = go & _wins(gap_id, best, go, n + network.num_lanes, d.slot)
    new_lane = (d.lane + row - 1).astype(state.lane.dtype)
    if slot is None:
        lane = jnp.where(go, new_lane, state.lane)
        last_change = jnp.where(go, state.time, mem.last_change)
    else:  # scatter the changes back; the other entries are dropped
        changed = jnp.where(go, d.slot, n)
        lane = state.lane.at[changed].set(new_lane, mode="drop")
        last_change = mem.last_change.at[changed].set(state.time, mode="drop")
    return lane, mem.replace(last_change=last_change,
                             count=mem.count + jnp.sum(go, dtype=jnp.int32))


def _wins(group, score, member, num_groups: int, slot):
    """(K,) bool: members with the highest ``score`` of their ``group`` (ties: highest
    ``slot``, the members' slots)."""
    score = jnp.where(member, score, -jnp.inf)
    best = jnp.full(num_groups, -jnp.inf).at[group].max(score)
    top = member & (score >= best[group])
    first = jnp.full(num_groups, -1).at[group].max(jnp.where(top, slot, -1))
    return top & (slot == first[group])


def yield_to_mergers(network: Network, params, state: TrafficState):
    """Gap (m) and leader speed (m/s) each vehicle drives by on an open multi-lane road: its
    own, or that of the nearest vehicle ahead in an adjacent lane that must merge into its lane
    (its lane leads less far, ``_leads_further``), may change there (``lanes.change_open_at``)
    and is deep in its mandatory zone (``_end_ratio`` < ``courtesy``), where that is closer:
    the follower opens a gap for it, as SUMO's junctions and Flow's zipper merges make the main
    road do; without it a merger that slowed at its lane's end would wait for a gap that the
    safe-braking rule never grants in dense traffic. (N,) each; ``params``: ``SimParams``."""
    road, lc = params.road, params.lane_change
    nb = find_neighbours(network, road, state)
    must = (_end_ratio(road, lc, state.lane, state.position) < lc.courtesy) & state.active
    must &= lanes.change_open_at(road, state.lane, state.position)
    gap, v_lead = state.gap, state.leader_speed
    for row in (0, 2):
        m = nb.leader[row]
        toward_me = _leads_further(road, state, -OFFSETS[row])  # (N,): the slot's move to me
        merger = (m != NO_LEADER) & must[m] & toward_me[m] & (nb.leader_gap[row] > 0.0)
        closer = merger & (nb.leader_gap[row] < gap)
        gap = jnp.where(closer, nb.leader_gap[row], gap)
        v_lead = jnp.where(closer, nb.leader_speed[row], v_lead)
    return gap, v_lead
