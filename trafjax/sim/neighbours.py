"""Leaders and followers of every vehicle in its own lane and the lanes beside it, by one sort.

Multi-lane slots are in no particular order, so each search starts from the active slots in
order of position alone (``trafjax.sim.order``: kept in the state and repaired each step on
open roads, a sort elsewhere; free slots last). Lanes then only need counting: a
running count of each lane's vehicles along that order places every vehicle in (lane, position)
order (``sort_lanes``, a counting sort: no second sort). In that order a vehicle's leader in its
own lane is the next entry of the same lane and its follower the previous one (wrapping within
the lane on a ring); in another lane k its leader is the first entry of lane k ahead of it, at
the count of lane-k vehicles at or behind its position (read from the running counts at the
first position-sorted entry ahead of it), and its follower the entry before that. Fixed shapes,
no loop over vehicles: O(N log N) per step for N slots and a small static number of lanes L.

The sort's key holds no lane, so a lane change leaves it valid: the lane-change step (before
the changes) and the leader search (after them) sort the same positions, and XLA computes that
sort once per step (common-subexpression elimination inside ``jit``; one ``sort`` per step in
the compiled step, ``tests/test_neighbour_sort.py``).

A neighbour at exactly the same position in another lane counts as a follower (its gap is then
negative: a change beside it is never safe). Where there is none, the slot is ``NO_LEADER``, the
gap ``FREE_GAP``, the leader's speed the vehicle's own and the follower's 0. Lane ends are not
applied here (``trafjax.sim.lanes.lane_end_obstacle``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.sim import order as position_order
from trafjax.sim.lanes import lane_end_obstacle
from trafjax.sim.network import Network, RoadParams, wrap
from trafjax.sim.state import FREE_GAP, NO_LEADER, TrafficState

OFFSETS = (-1, 0, 1)
"""Lane offsets of the ``Neighbours`` rows: the lane to the right, the own lane, the left one."""


@struct.dataclass
class SortedLanes:
    """Active slots in (lane, position) order: ``order`` (N,) slots, ``rank`` (N,) each slot's
    place in it, ``lane`` / ``position`` (N,) in that order (free slots carry lane L and go last),
    ``first`` (L + 1,) the rank where each lane begins (``first[L]`` = active vehicles);
    ``behind`` (N, P) the running counts of lanes 0 .. L along the position order, packed two
    lanes to a uint32 (``lanes_behind`` reads them: the vehicles of lane k among the first q),
    and ``upper`` (N,) per slot the length of the position order's prefix at or behind it (its
    count of vehicles in lane k at or behind it is ``lanes_behind(behind, upper, k)``)."""

    order: jnp.ndarray
    rank: jnp.ndarray
    lane: jnp.ndarray
    position: jnp.ndarray
    first: jnp.ndarray
    behind: jnp.ndarray
    upper: jnp.ndarray


@struct.dataclass
class Neighbours:
    """Per row (``OFFSETS``: right, own, left lane) and searched slot, arrays (3, K) (K = N
    when every slot is searched): the leader's and the follower's slot (``NO_LEADER`` if
    none), bumper-to-bumper gap (m) and speed (m/s)."""

    leader: jnp.ndarray
    leader_gap: jnp.ndarray
    leader_speed: jnp.ndarray
    follower: jnp.ndarray
    follower_gap: jnp.ndarray
    follower_speed: jnp.ndarray


def _at_or_behind(key):
    """(N,) per entry of sorted keys ``key`` the number of entries whose key is at most its own
    (N for a free entry, key inf): one past its run of equal keys, which is short (vehicles
    entering side by side), followed by a ``while_loop`` of one step per tie."""
    n = key.shape[0]
    finite = jnp.isfinite(key)

    def tied(u):
        return (u < n) & (key[jnp.minimum(u, n - 1)] == key) & finite

    u = jax.lax.while_loop(lambda u: jnp.any(tied(u)), lambda u: jnp.where(tied(u), u + 1, u),
                           jnp.arange(1, n + 1, dtype=jnp.int32))
    return jnp.where(finite, u, n).astype(jnp.int32)


def _packing(num_slots: int) -> tuple[int, int]:
    """(lanes per uint32 running count, bits each): two of 16 bits while a count fits."""
    return (2, 16) if num_slots < 2**16 else (1, 32)


def _word(lane, num_slots: int):
    """(packed count holding ``lane``, its bit offset there), bit operations on int32."""
    per, bits = _packing(num_slots)
    if per == 1:
        return lane, jnp.zeros_like(lane, jnp.uint32)
    return lane >> 1, ((lane & 1) * bits).astype(jnp.uint32)


def _unpack(word, shift, num_slots: int):
    """The count at bit offset ``shift`` of the packed uint32 ``word``, int32."""
    per, bits = _packing(num_slots)
    if per == 1:
        return word.astype(jnp.int32)
    return ((word >> shift) & jnp.uint32(2**bits - 1)).astype(jnp.int32)


def _split(words, num_slots: int):
    """(P,) packed counts -> (P x lanes per count,) int32 counts, lane order."""
    per, bits = _packing(num_slots)
    if per == 1:
        return words.astype(jnp.int32)
    low = (words & jnp.uint32(2**bits - 1)).astype(jnp.int32)
    return jnp.stack([low, (words >> bits).astype(jnp.int32)], axis=1).reshape(-1)


def _join(counts, num_words: int, num_slots: int):
    """(C,) int32 counts (< 2^bits) of lanes 0 .. C - 1 -> (``num_words``,) packed uint32 words
    (C <= ``num_words`` x lanes per word)."""
    per, bits = _packing(num_slots)
    c = jnp.pad(counts.astype(jnp.uint32), (0, num_words * per - counts.shape[0]))
    c = c.reshape(num_words, per)
    return c[:, 0] if per == 1 else c[:, 0] | (c[:, 1] << bits)


def lanes_behind(behind, q, lane):
    """The vehicles of ``lane`` (in [0, L)) among the first ``q`` (>= 1) entries of the position
    order, from ``SortedLanes.behind``; ``q`` and ``lane`` broadcast, int32."""
    column, shift = _word(lane, behind.shape[0])
    return _unpack(behind[q - 1, column], shift, behind.shape[0])


def sort_lanes(num_lanes: int, state: TrafficState) -> SortedLanes:
    """Order the slots by (lane, position), free slots last: the position order
    (``trafjax.sim.order``) counted per lane (a stable counting sort by lane, the free slots
    counted as lane L; two lanes share one uint32 running count, so the cumsum is half as
    wide)."""
    n = state.num_slots
    by_position, key = position_order.of(state)
    lane_p = jnp.where(state.active, state.lane, num_lanes).astype(jnp.int32)[by_position]
    column, shift = _word(lane_p, n)
    words = range(num_lanes // _packing(n)[0] + 1)  # lanes 0 .. L
    behind = jnp.cumsum(jnp.stack([jnp.where(column == w, jnp.uint32(1) << shift, jnp.uint32(0))
                                   for w in words], axis=1), axis=0, dtype=jnp.uint32)
    first = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(
        _split(behind[n - 1], n)[:num_lanes], dtype=jnp.int32)])
    # its place: its lane's first rank + the count of its lane up to it, less itself; the first
    # ranks are packed as the counts are (both < 2^bits), and the word picked by static selects
    # (no batched gather)
    base = _join(first, len(words), n)
    word = sum(jnp.where(column == w, behind[:, w] + base[w], jnp.uint32(0)) for w in words)
    rank_p = _unpack(word, shift, n) - 1
    rank = jnp.zeros(n, jnp.int32).at[by_position].set(rank_p)
    order = jnp.zeros(n, jnp.int32).at[rank_p].set(by_position)
    upper = jnp.zeros(n, jnp.int32).at[by_position].set(_at_or_behind(key))
    return SortedLanes(order, rank, jnp.where(state.active, state.lane, num_lanes)[order],
                       state.position[order], first, behind, upper)


def _resolve(network: Network, s: SortedLanes, lane, rank, lead: bool):
    """Slot at ``rank`` if it holds a vehicle of ``lane`` (an in-range lane index), else on a
    ring the lane's first (leader) or last (follower) vehicle, else ``NO_LEADER``."""
    lo, hi = s.first[lane], s.first[lane + 1]
    inside = (rank >= lo) & (rank < hi)
    if network.topology == "ring":
        rank = jnp.where(inside, rank, lo if lead else hi - 1)
        inside = hi > lo
    slot = s.order[jnp.clip(rank, 0, s.order.shape[0] - 1)]
    return jnp.where(inside, slot, NO_LEADER)


def pick(values, slot):
    """``values`` (N, ...) of the slots ``slot`` ((K,) indices, clamped to the last slot), or all
    of them when ``slot`` is None (then nothing is gathered)."""
    return values if slot is None else values[jnp.minimum(slot, values.shape[0] - 1)]


def _me(state: TrafficState, slot):
    """The slots searched: ``slot``, or all (N,) when None."""
    return jnp.arange(state.num_slots) if slot is None else slot


def _leader_gap(network: Network, road: RoadParams, state: TrafficState, leader, slot=None):
    """Gap (m) from the slots ``slot`` (None: all) to their ``leader`` (slots or
    ``NO_LEADER``) and its speed (m/s), (K,) each."""
    x, length = pick(state.position, slot), pick(state.length, slot)
    lx, ll = state.position[leader], state.length[leader]
    if network.topology == "ring":
        gap = jnp.where(leader == _me(state, slot), road.length - length,
                        wrap(lx - x, road.length) - ll)
    else:
        gap = lx - ll - x
    has = leader != NO_LEADER
    return (jnp.where(has, gap, FREE_GAP),
            jnp.where(has, state.speed[leader], pick(state.speed, slot)))


def _follower_gap(network: Network, road: RoadParams, state: TrafficState, follower, slot=None):
    """Gap (m) from ``follower`` (slots or ``NO_LEADER``) to the slots ``slot`` (None: all) and
    its speed (m/s), (K,) each."""
    x, length = pick(state.position, slot), pick(state.length, slot)
    fx = state.position[follower]
    if network.topology == "ring":
        gap = jnp.where(follower == _me(state, slot), road.length - length,
                        wrap(x - fx, road.length) - length)
    else:
        gap = x - length - fx
    has = follower != NO_LEADER
    return jnp.where(has, gap, FREE_GAP), jnp.where(has, state.speed[follower], 0.0)


def own_lane(network: Network, state: TrafficState, s: SortedLanes, slot=None):
    """Leader and follower slots in the own lane of the slots ``slot`` (None: all): (K,) each."""
    lane = jnp.clip(jnp.where(state.active, state.lane, 0), 0, network.num_lanes - 1)
    lane, rank = pick(lane, slot), pick(s.rank, slot)
    leader = _resolve(network, s, lane, rank + 1, lead=True)
    follower = _resolve(network, s, lane, rank - 1, lead=False)
    return leader, follower


def other_lane(network: Network, s: SortedLanes, state: TrafficState, offset: int, slot=None):
    """Leader and follower slots of the slots ``slot`` (None: all) in the lane ``offset`` to
    the left (+) / right (-): (K,) each, ``NO_LEADER`` where that lane does not exist."""
    target = pick(state.lane, slot) + offset
    valid = (target >= 0) & (target < network.num_lanes)
    k = jnp.clip(target, 0, network.num_lanes - 1)
    # the first of lane k ahead, in (lane, position) order
    j = s.first[k] + lanes_behind(s.behind, pick(s.upper, slot), k)
    leader = _resolve(network, s, k, j, lead=True)
    follower = _resolve(network, s, k, j - 1, lead=False)
    return jnp.where(valid, leader, NO_LEADER), jnp.where(valid, follower, NO_LEADER)


def find_neighbours(network: Network, road: RoadParams, state: TrafficState, slot=None,
                    sorted_lanes: SortedLanes | None = None) -> Neighbours:
    """Leaders and followers, in the lanes right of, at and left of their own, of the slots
    ``slot`` ((K,) indices; None: every slot, K = N); ``sorted_lanes``: ``sort_lanes`` of
    ``state`` where the caller has it already."""
    s = sort_lanes(network.num_lanes, state) if sorted_lanes is None else sorted_lanes
    rows = []
    for offset in OFFSETS:
        if offset == 0:
            leader, follower = own_lane(network, state, s, slot)
        else:
            leader, follower = other_lane(network, s, state, offset, slot)
        rows.append((leader, follower, *_leader_gap(network, road, state, leader, slot),
                     *_follower_gap(network, road, state, follower, slot)))
    leader, follower, lg, lv, fg, fv = (jnp.stack(r) for r in zip(*rows, strict=True))
    return Neighbours(leader, lg, lv, follower, fg, fv)


def find_leaders(network: Network, road: RoadParams, state: TrafficState):
    """Own-lane leader slot, gap (m) and leader speed (m/s) of every slot on a multi-lane network,
    arrays (N,); the end of a lane that stops before the exit is a stopped leader."""
    s = sort_lanes(network.num_lanes, state)
    lane = jnp.clip(jnp.where(state.active, state.lane, 0), 0, network.num_lanes - 1)
    leader = _resolve(network, s, lane, s.rank + 1, lead=True)
    gap, v_lead = _leader_gap(network, road, state, leader)
    if network.topology == "open":
        gap, v_lead = lane_end_obstacle(road, state.lane, state.position, gap, v_lead)
    return leader, gap, v_lead
