"""Labelled rollouts and the aggregated dataset of imitation learning.

A *labelled rollout* is one ``env.horizon``-step episode of an ``ExpertEnv`` from ``env.reset``
that records one step in ``sample_every``: the observation, the expert's label of the state the
step starts from (``env.expert_action(state, params)``) and the rows' weights. The executed
action is either the expert's (an expert step) or the learner's on the observation. DAgger's
rollouts are the learner's (an expert step with probability ``beta``), behaviour cloning's are
all the expert's; the labels are the expert's in both, so the dataset is always (observation,
expert action) pairs.

Per-agent observations. An env whose observation is per AV, ``(num_av, obs_dim)`` with actions
``(num_av, act_dim)``, is learnt by one shared per-AV policy: every leading axis of the
observation beyond the last is flattened into the sample axis, so one env step gives ``num_av``
samples of ``(obs_dim,)`` with labels ``(act_dim,)``. A vector observation ``(obs_dim,)`` gives
one sample per step. The dataset is a ``trafjax.rl.replay`` ring of samples
``{"obs": (obs_dim,), "label": (act_dim,) in [-1, 1], "weight": ()}``: labels in half-ranges of
the action box, weight 1 for the rows of agents under control (``ExpertEnv.agent_mask``: the
bottleneck's absent AV rows are 0) in a running episode and 0 after it ended (a crash), which
the loss masks out.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from trafjax.rl.actions import unscale_action


class Rollouts(NamedTuple):
    """Labelled rollouts, leaves (num_rollouts, recorded steps, ...): ``obs`` (..., agents...,
    obs_dim), ``label`` (..., agents..., act_dim) the expert's actions in env units, ``weight``
    (..., agents...) float 1 for the rows of agents under control in a running episode
    (``env.agent_mask``) and 0 for the others; ``returns`` (num_rollouts,) the episodes'."""

    obs: jnp.ndarray
    label: jnp.ndarray
    weight: jnp.ndarray
    returns: jnp.ndarray


def agents(obs_shape: tuple[int, ...], act_shape: tuple[int, ...]) -> int:
    """Samples per env step: the product of the observation's leading axes, which the action's
    leading axes must equal ((num_av, d) with (num_av, a), or (d,) with (a,))."""
    if len(obs_shape) < 1 or obs_shape[:-1] != act_shape[:-1]:
        raise ValueError(f"observations {obs_shape} and actions {act_shape} must share their "
                         "leading (per-agent) axes")
    return math.prod(obs_shape[:-1])


def samples_per_rollout(horizon: int, num_agents: int, sample_every: int) -> int:
    """Dataset samples one labelled rollout gives: one step in ``sample_every`` is kept."""
    return -(-horizon // sample_every) * num_agents


class Carry(NamedTuple):
    obs: jnp.ndarray
    state: object
    alive: jnp.ndarray  # () bool: the episode is still running
    ret: jnp.ndarray  # () the episode's return so far


def labelled_rollout(env, params, act, key, expert_prob, sample_every: int,
                     label_every_step: bool) -> Rollouts:
    """One labelled episode of ``env.horizon`` steps, recording one step in ``sample_every``
    (leaves with a leading ceil(horizon / sample_every) axis; ``returns`` the return, ()).

    ``act(obs) -> action`` in env units, or None for an expert rollout. With ``act``, each step
    executes the expert's action with probability ``expert_prob`` (traced or not), else
    ``act(obs)``; the expert is consulted on unrecorded steps only if ``label_every_step``
    (static: ``expert_prob`` may be above 0), so a pure learner rollout labels just the states
    it records."""
    k_reset, k_run = jax.random.split(key)
    obs, state = env.reset(k_reset, params)

    def step(c: Carry, k, label):
        k_mix, k_step = jax.random.split(k)
        if act is not None:
            learner = act(c.obs)
            if label is not None:
                learner = jnp.where(jax.random.uniform(k_mix) < expert_prob, label, learner)
        action = label if act is None else learner
        obs, state, reward, terminated, truncated, _ = env.step(k_step, c.state, action, params)
        return Carry(obs, state, c.alive & ~(terminated | truncated),
                     c.ret + jnp.where(c.alive, reward, 0.0))

    def plain(c, k):
        label = env.expert_action(c.state, params) if act is None or label_every_step else None
        return step(c, k, label), None

    def chunk(c: Carry, keys):
        """A recorded step, then the rest of the chunk unrecorded."""
        label = env.expert_action(c.state, params)
        weight = (env.agent_mask(c.state, params) & c.alive).astype(jnp.float32)
        record = (c.obs, label, weight)
        c = step(c, keys[0], label)
        c, _ = jax.lax.scan(plain, c, keys[1:])
        return c, record

    keys = jax.random.split(k_run, env.horizon)
    full = env.horizon // sample_every * sample_every
    c = Carry(obs, state, jnp.ones((), bool), jnp.zeros(()))
    c, records = jax.lax.scan(chunk, c, keys[:full].reshape(-1, sample_every, *keys.shape[1:]))
    if full < env.horizon:  # a last, shorter chunk
        c, last = chunk(c, keys[full:])
        records = jax.tree.map(lambda r, x: jnp.concatenate([r, x[None]]), records, last)
    return Rollouts(*records, c.ret)


def labelled_rollouts(env, params, act, key, expert_prob, num: int, sample_every: int,
                      label_every_step: bool) -> Rollouts:
    """``num`` labelled episodes, vmapped (leaves with a leading (num,) axis)."""
    keys = jax.random.split(key, num)
    return jax.vmap(lambda k: labelled_rollout(env, params, act, k, expert_prob, sample_every,
                                               label_every_step))(keys)


def to_samples(rollouts: Rollouts, low, high) -> dict:
    """The dataset samples of ``rollouts``, the episode, step and agent axes flattened into one
    sample axis; labels scaled to [-1, 1] by the action box (``low``, ``high``: arrays of the
    action's shape). -> leaves (N, ...)."""
    obs, label = rollouts.obs, unscale_action(rollouts.label, low, high)
    return {"obs": obs.reshape(-1, obs.shape[-1]), "label": label.reshape(-1, label.shape[-1]),
            "weight": rollouts.weight.reshape(-1)}


def action_rmse(rollouts: Rollouts, act) -> jnp.ndarray:
    """Root mean squared difference between ``act(obs)`` and the expert's labels over the
    running steps of ``rollouts``, in env action units: the imitation error on the states the
    rollouts visited."""
    pred = jax.vmap(jax.vmap(act))(rollouts.obs)
    sq = jnp.mean((pred - rollouts.label) ** 2, axis=-1)
    w = rollouts.weight
    return jnp.sqrt(jnp.sum(w * sq) / jnp.maximum(jnp.sum(w), 1.0))
