"""Running one function over a stack of replicas (training seeds, grid cells): vmapped over
``SYNC_AXIS`` and, when the process has several XLA host devices, split over them.

At the sizes of this project's learners (batch 128, 256 units) XLA:CPU runs each matmul on one
thread and the ops of one update depend on each other, so a vmapped stack of seeds keeps one
core busy and the second nearly idle. Split over host devices (``set_host_devices``, one XLA
thread each), the replicas of each device run at the same time: three CHER seeds on three host
devices of a 2-core machine train about 1.5x as fast as the same seeds vmapped on one
(``docs/results.md``, "Throughput of the hierarchy").

Each device vmaps its own block of replicas, so ``any_across_replicas`` (the predicate that keeps
a ``lax.cond`` a real branch) is taken over that block, and the devices never wait for each other
inside a chunk. Every such cond here gives each replica its own result whatever the block: its
predicate is shared by all replicas (``learn_when``'s step count) or its branch selects per
replica (``AutoReset``). What does change with the
number of devices is the batch each matmul sees, and with it the last bits of float32 sums: a
run is reproducible from its seed for a given number of devices, and bit-identical on resume
when it resumes with the same number.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from trafjax.envs.base import SYNC_AXIS

DEVICE_AXIS = "devices"


def set_host_devices(count: int) -> None:
    """Give this process ``count`` XLA CPU devices. Must come before the first JAX operation
    (``ValueError`` for a count below 1, ``RuntimeError`` when JAX has already started)."""
    if count < 1:
        raise ValueError(f"devices {count}: must be at least 1")
    if count == 1 and jax.config.jax_num_cpu_devices in (-1, 1):
        return
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        raise RuntimeError(f"cannot use {count} host devices: JAX has already started in this "
                           "process; set them before the first JAX operation") from None


def devices_for(num_replicas: int, limit: int | None = None) -> int:
    """How many devices split ``num_replicas``: the largest divisor of it that is at most the
    process's device count and ``limit`` (1 when no larger divisor fits, e.g. 3 seeds on 2
    devices)."""
    fits = min(num_replicas, jax.device_count(), limit or num_replicas)
    return max(d for d in range(1, fits + 1) if num_replicas % d == 0)


def over_replicas(fn: Callable, num_replicas: int, *, donate: bool = False,
                  max_devices: int | None = None) -> Callable:
    """``fn(replica, *shared)`` -> a compiled ``(replicas, *shared)`` over the leading axis of
    every leaf of ``replicas`` (``num_replicas`` long), vmapped over ``SYNC_AXIS``; ``shared``
    arguments (e.g. a PRNG key) go to every replica unbatched. Every output leaf gains the
    replica axis. With ``donate`` the replicas' buffers are given up to the call. The replicas
    are split over ``devices_for(num_replicas, max_devices)`` devices."""
    def batched(replicas, *shared):
        in_axes = (0,) + (None,) * len(shared)
        return jax.vmap(fn, in_axes=in_axes, axis_name=SYNC_AXIS)(replicas, *shared)

    num_devices = devices_for(num_replicas, max_devices)
    if num_devices == 1:
        return jax.jit(batched, donate_argnums=0 if donate else ())
    mesh = Mesh(np.array(jax.devices()[:num_devices]), (DEVICE_AXIS,))
    split = NamedSharding(mesh, P(DEVICE_AXIS))
    compiled = jax.jit(
        lambda replicas, *shared: jax.shard_map(
            batched, mesh=mesh, in_specs=(P(DEVICE_AXIS),) + (P(),) * len(shared),
            out_specs=P(DEVICE_AXIS), check_vma=False)(replicas, *shared),
        donate_argnums=0 if donate else ())

    def call(replicas, *shared):
        return compiled(jax.device_put(replicas, split), *shared)

    return call
