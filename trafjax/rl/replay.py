"""A uniform replay buffer as fixed-size arrays inside the training state.

The buffer holds any pytree of arrays (flat transitions, whole HRL meta-periods, ...): every leaf
gets a leading ``capacity`` axis. Writes are circular; sampling is uniform over the filled part.
All functions are pure, so the buffer lives in the jitted training state; jit the function that
updates it with ``donate_argnums`` so XLA writes in place instead of copying ``capacity`` rows.

    buffer = replay.init(example, capacity)          # example: one item, no batch axis
    buffer = replay.add_batch(buffer, items)         # items: the same pytree with a leading (N,)
    batch = replay.sample(buffer, key, batch_size)   # the same pytree with a leading (batch_size,)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayBuffer:
    data: Any  # pytree; every leaf (capacity, ...)
    position: jnp.ndarray  # () int32, the slot the next item is written to
    size: jnp.ndarray  # () int32, number of filled slots, <= capacity

    @property
    def capacity(self) -> int:
        """Number of slots (static: the leading axis of the leaves)."""
        return jax.tree.leaves(self.data)[0].shape[0]


def init(example, capacity: int) -> ReplayBuffer:
    """An empty buffer of ``capacity`` slots shaped and typed like ``example`` (one item)."""
    if capacity < 1:
        raise ValueError(f"capacity must be positive, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.result_type(x)),
                        example)
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add_batch(buffer: ReplayBuffer, items) -> ReplayBuffer:
    """Write ``N`` items (leaves with a leading (N,) axis, N <= capacity) at the insert position,
    wrapping around at the end and overwriting the oldest items once full."""
    capacity = buffer.capacity
    n = jax.tree.leaves(items)[0].shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} items to a buffer of capacity {capacity}")
    idx = (buffer.position + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x.astype(d.dtype), unique_indices=True),
                        buffer.data, items)
    return ReplayBuffer(data, (buffer.position + n) % capacity,
                        jnp.minimum(buffer.size + n, capacity))


def sample(buffer: ReplayBuffer, key, batch_size: int):
    """``batch_size`` items drawn uniformly, with replacement, from the filled slots.

    Indices are 32 random bits modulo the size (relative bias below size / 2^32, and a third of
    the compiled ops of ``jax.random.randint``). An empty buffer returns copies of slot 0
    (zeros): mask updates until it holds enough."""
    bits = jax.random.bits(key, (batch_size,), jnp.uint32)
    idx = (bits % jnp.maximum(buffer.size, 1).astype(jnp.uint32)).astype(jnp.int32)
    return jax.tree.map(lambda d: d[idx], buffer.data)
