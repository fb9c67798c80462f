"""The interface of envs that carry an expert: what imitation learning (BC, DAgger) needs.

An env that declares ``ExpertEnv`` can label any of its own states with the action its expert
would take there, so DAgger can relabel the states the learner visits inside one compiled loop.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax.numpy as jnp


@runtime_checkable
class ExpertEnv(Protocol):
    """An env whose states can be labelled by an expert policy."""

    def expert_action(self, state: Any, params: Any) -> jnp.ndarray:
        """The action the expert takes in ``state``: the shape, units and bounds of
        ``action_space(params)``. Pure and jit-able; unbatched (``vmap`` for a batch)."""
        ...

    def agent_mask(self, state: Any, params: Any) -> jnp.ndarray:
        """Bool of the observation's leading (per-agent) axes, ``()`` for a vector observation:
        which rows of the observation in ``state`` are agents under control now (a learner
        weights the others 0). Pure and jit-able; unbatched."""
        ...
