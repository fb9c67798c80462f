"""The TD3 learner (Twin Delayed DDPG; Fujimoto, van Hoof and Meger 2018), shared by flat TD3
(``trafjax.rl.td3``) and both levels of the hierarchy (``trafjax.hrl.hierarchy``).

``TD3Learner`` (a pytree) holds the actor, the twin critics, their targets and both Adam states
(which carry their learning rates, ``optim.adam``). Twin critics are one pytree of stacked
parameters (leading axis ``NUM_CRITICS``) evaluated with ``jax.vmap``, so both share one
optimiser state and their first layers fuse into one matmul. ``TD3`` (static: the networks and
the loss) works on it:

- ``init(keys, in_dim, act_dim, actor_lr, critic_lr)``;
- ``update(learner, key, sample, num_critic_steps, hp)``: the delayed update as a static
  schedule, ``num_critic_steps`` critic steps (``critic_update``) on fresh batches, then one
  actor step on the last batch (``actor_update``) and one Polyak update of both targets
  (``optax.incremental_update``); ``delayed_updates`` runs groups of them;
- ``act(learner, obs)``: the deterministic action; ``explore`` adds Gaussian noise to it or,
  before learning starts, draws uniformly.

Actions live in [-1, 1] inside the learner (actor output, critic input, noise), so every noise
scale is in half-ranges of the box the caller maps them to. ``hp`` is the dict of traced
hyperparameters; the learner reads ``gamma``, ``tau``, ``target_noise`` and
``target_noise_clip``. A batch is a dict of network inputs: ``obs`` and ``next_obs``
(B, in_dim), ``action`` (B, act_dim), ``reward`` (B,) as it enters the target (already scaled),
``terminated`` (B,) float32 (1: no bootstrap).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from trafjax.envs.base import any_across_replicas
from trafjax.rl import networks as nets
from trafjax.rl.optim import adam, gradient_step, stored_adam
from trafjax.rl.trainer import copy_tree
from trafjax.validation import Range

NUM_CRITICS = 2

POLYAK_RATE = Range(0.0, 1.0, low_open=True)
"""Target-network Polyak rate: 1 copies the online networks, 0 would never move the targets."""


@struct.dataclass
class TD3Learner:
    actor: dict
    critic: dict  # twin critics: every leaf has a leading axis of NUM_CRITICS
    target_actor: dict
    target_critic: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState


def twin_q(critic_net, params, obs, action):
    """Q_i(obs, action) of every critic of stacked ``params`` -> (NUM_CRITICS, ...)."""
    return jax.vmap(critic_net.apply, in_axes=(0, None, None))(params, obs, action)


def first_critic(params):
    """The parameters of critic 0 (Q1, the one the actor ascends) of stacked ``params``."""
    return jax.tree.map(lambda p: p[0], params)


def td3_targets(key, target_actor_fn: Callable, target_critic_fn: Callable, next_obs, reward,
                terminated, gamma, noise, noise_clip):
    """Clipped double-Q targets with target policy smoothing.

    y = r + gamma (1 - terminated) min_i Q'_i(s', clip(pi'(s') + clip(eps, -c, c), -1, 1)),
    eps ~ N(0, noise^2). ``target_actor_fn(next_obs) -> (B, act_dim)`` in [-1, 1];
    ``target_critic_fn(obs, action) -> (NUM_CRITICS, B)``; next_obs (B, obs_dim), reward and
    terminated (B,). Truncated episodes bootstrap: only ``terminated`` cuts. Returns y (B,),
    without gradient.
    """
    action = target_actor_fn(next_obs)
    eps = jnp.clip(noise * jax.random.normal(key, action.shape), -noise_clip, noise_clip)
    q = target_critic_fn(next_obs, jnp.clip(action + eps, -1.0, 1.0))
    return jax.lax.stop_gradient(reward + gamma * (1.0 - terminated) * jnp.min(q, axis=0))


def critic_loss(critic_params, critic_fn: Callable, obs, action, target, huber: bool):
    """Sum over critics of the batch-mean Huber (delta 1) or half squared TD error.

    ``critic_fn(params, obs, action) -> (NUM_CRITICS, B)``; obs (B, obs_dim), action
    (B, act_dim), target (B,). Returns (loss, Q of every critic (NUM_CRITICS, B)).
    """
    q = critic_fn(critic_params, obs, action)
    err = q - target
    per = optax.huber_loss(err) if huber else 0.5 * err**2
    return jnp.sum(jnp.mean(per, axis=-1)), q


def actor_loss(actor_params, actor_fn: Callable, q_fn: Callable, obs):
    """-mean_B Q1(obs, pi(obs)): ``actor_fn(params, obs) -> (B, act_dim)``,
    ``q_fn(obs, action) -> (B,)`` with the critic held fixed."""
    return -jnp.mean(q_fn(obs, actor_fn(actor_params, obs)))


def explore(key, action, uniform, noise):
    """Exploration around a deterministic ``action`` (..., act_dim) in [-1, 1]: uniform on
    [-1, 1] where ``uniform`` (bool, broadcast), else action + N(0, noise^2) clipped to [-1, 1]."""
    k_noise, k_uniform = jax.random.split(key)
    noisy = jnp.clip(action + noise * jax.random.normal(k_noise, action.shape), -1.0, 1.0)
    random = jax.random.uniform(k_uniform, action.shape, minval=-1.0, maxval=1.0)
    return jnp.where(uniform, random, noisy)


@dataclasses.dataclass(frozen=True)
class TD3:
    """The static part of a TD3 learner: its networks (actor output in [-1, 1]) and loss."""

    actor_net: nets.DeterministicPolicy
    critic_net: nets.QNet
    huber: bool = True

    @classmethod
    def mlp(cls, act_dim: int, config) -> TD3:
        """(256, 256)-style MLP actor and critics from a config's ``actor_hidden``,
        ``critic_hidden``, ``activation``, ``matmul`` and ``huber``, for actions (act_dim,)."""
        return cls(nets.DeterministicPolicy(config.actor_hidden, act_dim, config.activation,
                                            config.matmul),
                   nets.QNet(config.critic_hidden, config.activation, config.matmul),
                   config.huber)

    def init(self, keys, in_dim: int, act_dim: int, actor_lr, critic_lr) -> TD3Learner:
        """Fresh networks for inputs (in_dim,) and actions (act_dim,) from ``keys`` (the actor's
        and the critics' key, e.g. ``jax.random.split(key)``); targets are copies."""
        k_actor, k_critic = keys[0], keys[1]
        x0, a0 = jnp.zeros((in_dim,)), jnp.zeros((act_dim,))
        actor = self.actor_net.init(k_actor, x0)
        critic = jax.vmap(self.critic_net.init, in_axes=(0, None, None))(
            jax.random.split(k_critic, NUM_CRITICS), x0, a0)
        return TD3Learner(actor, critic, copy_tree(actor), copy_tree(critic),
                          adam(actor_lr).init(actor), adam(critic_lr).init(critic))

    def act(self, learner: TD3Learner, obs):
        """The deterministic action (..., act_dim) in [-1, 1] for network inputs ``obs``."""
        return self.actor_net.apply(learner.actor, obs)

    def q1(self, learner: TD3Learner):
        """Q1 of the online critics as ``q(obs, action) -> (...,)``."""
        params = first_critic(learner.critic)
        return lambda obs, action: self.critic_net.apply(params, obs, action)

    def critic_fn(self, params, obs, action):
        """Both critics of stacked ``params`` -> (NUM_CRITICS, ...)."""
        return twin_q(self.critic_net, params, obs, action)

    def critic_update(self, learner: TD3Learner, key, batch: dict, hp) -> tuple[TD3Learner, dict]:
        """One critic step towards ``td3_targets`` of ``batch``; -> (learner, {"critic_loss",
        "q_mean"}), q_mean the mean Q1 of the batch before the step."""
        target = td3_targets(
            key, lambda o: self.actor_net.apply(learner.target_actor, o),
            lambda o, a: self.critic_fn(learner.target_critic, o, a), batch["next_obs"],
            batch["reward"], batch["terminated"], hp["gamma"], hp["target_noise"],
            hp["target_noise_clip"])
        critic, critic_opt, loss, q = gradient_step(
            lambda p: critic_loss(p, self.critic_fn, batch["obs"], batch["action"], target,
                                  self.huber),
            learner.critic, learner.critic_opt, stored_adam(learner.critic_opt))
        info = {"critic_loss": loss, "q_mean": jnp.mean(q[0])}
        return learner.replace(critic=critic, critic_opt=critic_opt), info

    def actor_update(self, learner: TD3Learner, loss_fn: Callable, hp) -> tuple[TD3Learner, dict]:
        """One actor step on ``loss_fn(actor_params) -> loss``, then the Polyak update of both
        targets towards the online networks; -> (learner, {"actor_loss"})."""
        actor, actor_opt, loss, _ = gradient_step(lambda p: (loss_fn(p), None), learner.actor,
                                                  learner.actor_opt,
                                                  stored_adam(learner.actor_opt))
        tau = hp["tau"]
        learner = learner.replace(
            actor=actor, actor_opt=actor_opt,
            target_actor=optax.incremental_update(actor, learner.target_actor, tau),
            target_critic=optax.incremental_update(learner.critic, learner.target_critic, tau))
        return learner, {"actor_loss": loss}

    def update(self, learner: TD3Learner, key, sample: Callable, num_critic_steps: int, hp,
               actor_objective: Callable | None = None):
        """The delayed update: ``num_critic_steps`` critic steps, each on ``sample(key) ->
        (batch, aux)``, then one actor and target update on the last batch.

        The actor ascends Q1 (the updated critic) at the last batch's ``obs``, or minimises
        ``actor_objective(q1, aux)(actor_params)`` where given (``aux``: the last sample's).
        Keys: each critic step splits ``key`` into (next key, batch key, target-noise key).
        Returns (learner, key, info, aux): info's critic entries have a leading
        (num_critic_steps,) axis."""

        def critic_step(carry, _):
            learner, key = carry
            key, k_batch, k_noise = jax.random.split(key, 3)
            batch, aux = sample(k_batch)
            learner, info = self.critic_update(learner, k_noise, batch, hp)
            return (learner, key), (info, batch["obs"], aux)

        (learner, key), (info, obs, aux) = jax.lax.scan(critic_step, (learner, key), None,
                                                        length=num_critic_steps)
        aux = jax.tree.map(lambda x: x[-1], aux)
        q1 = self.q1(learner)
        if actor_objective is None:
            loss_fn = lambda p: actor_loss(p, self.actor_net.apply, q1, obs[-1])  # noqa: E731
        else:
            loss_fn = actor_objective(q1, aux)
        learner, actor_info = self.actor_update(learner, loss_fn, hp)
        return learner, key, {**info, **actor_info}, aux

    def delayed_updates(self, learner: TD3Learner, key, sample: Callable, num_groups: int,
                        policy_delay: int, hp):
        """``num_groups`` of ``update`` with ``policy_delay`` critic steps each (the actor
        ascends Q1); -> (learner, key, info with a leading (num_groups,) axis)."""

        def group(carry, _):
            learner, key, info, _ = self.update(*carry, sample, policy_delay, hp)
            return (learner, key), info

        (learner, key), info = jax.lax.scan(group, (learner, key), None, length=num_groups)
        return learner, key, info


def learn_when(started, learn: Callable, fields):
    """``learn(fields) -> (fields, info)`` once ``started``, else ``fields`` unchanged and NaN
    info of the same shape.

    ``started`` should depend on the step count only, which replicas (seeds, grid points)
    vmapped over SYNC_AXIS share; it is OR-ed over them, so the cond stays a real branch there
    too: no gradient work before the start, no select over the learner state after it.
    (Vmapped without the axis name it becomes a select: correct, a little slower.)
    """

    def wait(f):
        info = jax.eval_shape(learn, f)[1]
        return f, jax.tree.map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype), info)

    return jax.lax.cond(any_across_replicas(started), learn, wait, fields)
