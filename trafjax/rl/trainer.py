"""The contract every training algorithm fulfils, and the pure ``train(key)`` built from it.

An algorithm's ``make_train(config, env, env_params)`` returns a ``Trainer``:

- ``init(key, hparams) -> state``: the whole training state (networks, optimiser, env states,
  buffers, keys, counters) as one pytree;
- ``iteration(state) -> (state, metrics)``: one collect + update iteration, pure and jittable;
  ``metrics`` is a dict of scalars (``env_steps`` and ``mean_return`` at least);
- ``policy(state) -> act(obs) -> action``: the deterministic policy of a state, for evaluation;
  a policy with memory (a manager holding its goal for k steps) returns a ``PolicyWithMemory``
  instead, and evaluators step any policy through ``with_memory``.

``trainer(key)`` is the pure ``train(key)`` of ``docs/design.md``: ``init`` then ``num_iterations``
iterations in one ``lax.scan``. ``jax.vmap(trainer, axis_name=SYNC_AXIS)(keys)`` runs seeds;
floats of the config are traced *hyperparameters* (``hparams``), so
``jax.vmap(trainer, axis_name=SYNC_AXIS)(keys, hparams)`` sweeps them with one compilation. (The
axis name lets the replicas' episode resets stay one real ``lax.cond``; without it the vmap is
correct but resets every step, see ``envs.base.AutoReset``.) The shared outer loop
(``trafjax.runner``) calls the same ``init`` and ``iteration`` in compiled chunks, with logging
and checkpoints in between.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from trafjax.envs.base import SYNC_AXIS
from trafjax.validation import Validated, fail, validate


def hyperparameters(config) -> dict[str, jnp.ndarray]:
    """The float fields of a config dataclass, as float32 scalars: the traced hyperparameters."""
    return {f.name: jnp.float32(getattr(config, f.name)) for f in dataclasses.fields(config)
            if isinstance(getattr(config, f.name), float)}


def copy_tree(tree):
    """Fresh buffers, so a donated state never aliases its inputs or another of its fields."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity, so jax.jit(trainer) works
class Trainer:
    init: Callable[..., Any]
    iteration: Callable[[Any], tuple[Any, dict]]
    policy: Callable[[Any], Callable]
    num_iterations: int
    steps_per_iteration: int
    default_hparams: dict

    def vmap_seeds(self, keys, hparams: dict | None = None):
        """Train one replica per key, vmapped over ``SYNC_AXIS``. ``hparams``: None (the config's
        values for all) or a dict whose leaves have the same leading axis as ``keys``."""
        if hparams is None:
            return jax.vmap(lambda k: self(k), axis_name=SYNC_AXIS)(keys)
        return jax.vmap(self.__call__, axis_name=SYNC_AXIS)(keys, hparams)

    def __call__(self, key, hparams: dict | None = None):
        """-> (final state, metrics with a leading iteration axis)."""
        state = self.init(key, self.default_hparams if hparams is None else hparams)
        return self.run(state, self.num_iterations)

    def run(self, state, num_iterations: int):
        """``num_iterations`` iterations in one ``lax.scan``."""
        return jax.lax.scan(lambda s, _: self.iteration(s), state, None, length=num_iterations)


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyWithMemory:
    """A deterministic policy that carries memory between steps: ``carry = init(obs)`` at the
    first observation of an episode, then ``action, carry = step(carry, obs)`` every step."""

    init: Callable[[Any], Any]
    step: Callable[[Any, Any], tuple[Any, Any]]


def with_memory(policy) -> PolicyWithMemory:
    """Any policy as a ``PolicyWithMemory``: a plain ``act(obs)`` gets an empty carry."""
    if isinstance(policy, PolicyWithMemory):
        return policy
    return PolicyWithMemory(lambda obs: (), lambda carry, obs: (policy(obs), carry))


class EpisodeStep(NamedTuple):
    """One step of ``policy_episode``, as ``record`` sees it."""

    obs: Any  # the observation the policy acted on
    memory: Any  # the policy's memory after acting (() for a plain policy)
    next_obs: Any
    state: Any  # the env state after the step
    reward: Any
    info: dict
    alive: Any  # () bool: the episode was still running before this step


def policy_episode(env, params, policy, key, record: Callable[[EpisodeStep], Any]):
    """One ``env.horizon``-step episode of ``policy`` (``act(obs)`` or a ``PolicyWithMemory``)
    from ``env.reset`` (no auto-reset; steps after the episode ended have ``alive`` False).
    -> (``record`` of every step, leading axis horizon; the final env state)."""
    policy = with_memory(policy)
    k_reset, k_run = jax.random.split(key)
    obs, state = env.reset(k_reset, params)

    def body(carry, k):
        obs, state, memory, alive = carry
        action, memory = policy.step(memory, obs)
        next_obs, state, reward, terminated, truncated, info = env.step(k, state, action, params)
        out = record(EpisodeStep(obs, memory, next_obs, state, reward, info, alive))
        return (next_obs, state, memory, alive & ~(terminated | truncated)), out

    init = (obs, state, policy.init(obs), jnp.ones((), bool))
    (_, state, _, _), out = jax.lax.scan(body, init, jax.random.split(k_run, env.horizon))
    return out, state


class AlgorithmConfig(Validated):
    """Mixin of the algorithms' frozen config dataclasses: construction validates them once
    (``validate``: every ``checked`` field's declared range, then ``check``), outside ``jit``."""

    def __post_init__(self):
        validate(self)

    def check(self) -> None:
        """Fields typed as a ``Literal`` hold one of its values; subclasses add their cross-field
        rules after ``super().check()``."""
        check_choices(self)


def check_choices(config) -> None:
    """Raise ``ValidationError`` for the first ``Literal``-typed field of the dataclass
    ``config`` whose value is not one of the Literal's values."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        if typing.get_origin(hints[f.name]) is typing.Literal:
            choices = typing.get_args(hints[f.name])
            value = getattr(config, f.name)
            if not any(type(value) is type(c) and value == c for c in choices):
                raise fail(f.name, value, "one of " + ", ".join(map(repr, choices)))


class StepBudget(AlgorithmConfig):
    """Mixin for off-policy configs with ``total_steps``, ``num_envs`` and ``steps_per_iter``
    (steps of each env per iteration); ``total_steps`` must cover at least one iteration."""

    per_env_steps_field = "steps_per_iter"  # the field that sets steps of each env, for messages

    @property
    def steps_per_iteration(self) -> int:
        """Env steps (all envs) per iteration."""
        return self.num_envs * self.steps_per_iter

    @property
    def num_iterations(self) -> int:
        """Whole iterations in ``total_steps`` (rounded down)."""
        return self.total_steps // self.steps_per_iteration

    def check(self) -> None:
        super().check()
        if self.total_steps < self.steps_per_iteration:
            raise fail("total_steps", self.total_steps,
                       f"at least one iteration: num_envs * {self.per_env_steps_field} = "
                       f"{self.num_envs} * {self.steps_per_iter} = {self.steps_per_iteration} "
                       "env steps")


class RolloutBudget(StepBudget):
    """Mixin for on-policy configs with ``total_steps``, ``num_envs`` and ``num_steps`` (steps of
    each env per iteration)."""

    per_env_steps_field = "num_steps"

    @property
    def steps_per_iter(self) -> int:
        return self.num_steps


def check_config_type(config, cls):
    if not isinstance(config, cls):
        raise TypeError(f"expected a {cls.__name__}, got {type(config).__name__}")
