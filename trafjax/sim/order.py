"""The position order of the vehicle slots, kept between steps so that no step sorts.

Multi-lane neighbour searches (``trafjax.sim.neighbours``) start from the slots ordered by
position: the active slots by (position, slot), then the free ones. A full sort of a thousand
slots is the largest single cost of a multi-lane step on CPU (XLA's comparator sort: about
0.1 ms per 1200 slots, ``docs/results.md``, "Multi-lane throughput"), yet from one step to the
next the order hardly changes: vehicles in different lanes pass each other by a few places,
vehicles leaving at the exit are the last of the active ones (they join the free ones where
they are), and at most one vehicle per lane enters. So on multi-lane open roads the state keeps
the order (``TrafficState.position_order``) and each step repairs it:

- ``repair`` (after the move and the outflow): odd-even transposition passes, each of which
  swaps every adjacent pair that is out of order, two unrolled and then as many as needed
  until the order is exact (a ``while_loop``; under ``vmap`` it runs until every road is
  sorted). Any order gets sorted this way (a state whose positions were set by hand too), only
  slower when it is far off.
- ``insert`` (in the inflow): the vehicles entering this step are merged into the active ones
  at their places, counted against the sorted keys (no sort, small (N, L) comparisons).

The free slots' order among themselves is left as it comes (no result reads it); the active
prefix equals that of a stable sort by position exactly. States without a stored order
(``position_order`` None: rings, single-lane roads, hand-made states) are sorted afresh
(``sort``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from trafjax.sim.state import TrafficState

UNROLLED_SWEEPS = 2  # even + odd pass pairs before the exactness check


def position_key(state: TrafficState):
    """(N,) sort key of each slot: its position (m), +inf for a free slot; no gradient."""
    return jax.lax.stop_gradient(jnp.where(state.active, state.position, jnp.inf))


def sort(state: TrafficState):
    """(N,) slots sorted by ``position_key`` (ties: lower slot first), and (N,) their keys."""
    key = position_key(state)
    return jax.lax.sort((key, jnp.arange(state.num_slots, dtype=jnp.int32)), num_keys=1)[::-1]


def of(state: TrafficState):
    """(slots, keys) in position order: the stored order where there is one, else ``sort``."""
    if state.position_order is None:
        return sort(state)
    return state.position_order, position_key(state)[state.position_order]


def _before(key_a, slot_a, key_b, slot_b):
    """Whether entry a comes before entry b: by key, then by slot (shapes broadcast)."""
    return (key_a < key_b) | ((key_a == key_b) & (slot_a < slot_b))


def _out_of_order(key, slot):
    """(N - 1,) bool: entry i must come after entry i + 1 (free entries, key inf, in any
    order)."""
    return _before(key[1:], slot[1:], key[:-1], slot[:-1]) & jnp.isfinite(key[1:])


def _pass(key, slot, parity: int):
    """One odd-even transposition pass over the pairs (i, i + 1) with i = ``parity`` mod 2."""
    pair = jnp.arange(key.shape[0] - 1) % 2 == parity
    swap = _out_of_order(key, slot) & pair
    no = jnp.zeros(1, bool)
    take_next, take_prev = jnp.concatenate([swap, no]), jnp.concatenate([no, swap])

    def move(a):
        nxt = jnp.concatenate([a[1:], a[-1:]])
        prv = jnp.concatenate([a[:1], a[:-1]])
        return jnp.where(take_next, nxt, jnp.where(take_prev, prv, a))

    return move(key), move(slot)


def _sweep(carry):
    key, slot = _pass(*carry, 0)
    return _pass(key, slot, 1)


def repair(state: TrafficState) -> TrafficState:
    """``state`` with its stored order sorted again for its positions (see the module
    docstring); unchanged where it has none."""
    if state.position_order is None or state.num_slots < 2:
        return state
    carry = (position_key(state)[state.position_order], state.position_order)
    for _ in range(UNROLLED_SWEEPS):
        carry = _sweep(carry)
    _, slot = jax.lax.while_loop(lambda c: jnp.any(_out_of_order(*c)), _sweep, carry)
    return state.replace(position_order=slot)


def insert(order, key, new_slot, new_key, new):
    """Merge entering vehicles into a position order.

    ``order`` (N,) slots with the active ones first, sorted, and ``key`` (N,) their keys (inf
    for the free ones); ``new_slot`` (M,) free slots that become active at positions
    ``new_key`` (M,) m where ``new`` (M,) bool. Returns the (N,) order with them in place."""
    n = order.shape[0]
    entry = jnp.arange(n)
    is_new = (order[:, None] == new_slot[None, :]) & new[None, :]  # (N, M)
    mover = jnp.any(is_new, axis=1)
    at = jnp.argmax(is_new, axis=0)  # (M,) where each new slot sits now (among the free)
    movers_behind = jnp.sum((at[None, :] < entry[:, None]) & new[None, :], axis=1)
    new_ahead = jnp.sum(_before(new_key[None, :], new_slot[None, :], key[:, None],
                                order[:, None]) & new[None, :], axis=1)
    out = jnp.where(mover, n, entry - movers_behind + new_ahead)
    old_ahead = jnp.sum(_before(key[:, None], order[:, None], new_key[None, :],
                                new_slot[None, :]), axis=0)
    others_ahead = jnp.sum(_before(new_key[:, None], new_slot[:, None], new_key[None, :],
                                   new_slot[None, :]) & new[:, None], axis=0)
    out_new = jnp.where(new, old_ahead + others_ahead, n)
    merged = jnp.zeros(n, order.dtype).at[out].set(order, mode="drop")
    return merged.at[out_new].set(new_slot.astype(order.dtype), mode="drop")
