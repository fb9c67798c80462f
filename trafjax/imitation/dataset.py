"""Labelled rollouts and the aggregated dataset of imitation learning.

A *labelled rollout* is one ``env.horizon``-step episode of an ``ExpertEnv`` from ``env.reset``
in which, at every step, the expert labels the state the step starts from
(``env.expert_action(state, params)``) and the executed action is either that label (an expert
step) or the learner's action on the observation. DAgger's rollouts are the learner's (an expert
step with probability ``beta``), behaviour cloning's are all the expert's; the labels are the
expert's in both, so the dataset is always (observation, expert action) pairs.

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
    """Labelled rollouts, leaves (num_rollouts, horizon, ...): ``obs`` (..., agents..., obs_dim),
    ``label`` (..., agents..., act_dim) the expert's actions in env units, ``weight``
    (..., agents...) float 1 for the rows of agents under control in a running episode
    (``env.agent_mask``) and 0 for the others, ``reward`` (...,) (0 after the episode
    ended)."""

    obs: jnp.ndarray
    label: jnp.ndarray
    weight: jnp.ndarray
    reward: jnp.ndarray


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


def labelled_rollout(env, params, act, key, expert_prob) -> Rollouts:
    """One labelled episode (leaves with a leading horizon axis). ``act(obs) -> action`` in env
    units; each step executes the expert's label with probability ``expert_prob`` (a scalar,
    traced or not; 1: an expert rollout), else ``act(obs)``."""
    k_reset, k_run = jax.random.split(key)
    obs, state = env.reset(k_reset, params)

    def body(carry, k):
        obs, state, alive = carry
        k_mix, k_step = jax.random.split(k)
        label = env.expert_action(state, params)
        expert = jax.random.uniform(k_mix) < expert_prob
        action = jnp.where(expert, label, act(obs))
        next_obs, state, reward, terminated, truncated, _ = env.step(k_step, state, action,
                                                                     params)
        weight = (env.agent_mask(state, params) & alive).astype(jnp.float32)
        out = Rollouts(obs, label, weight, jnp.where(alive, reward, 0.0))
        return (next_obs, state, alive & ~(terminated | truncated)), out

    init = (obs, state, jnp.ones((), bool))
    _, out = jax.lax.scan(body, init, jax.random.split(k_run, env.horizon))
    return out


def labelled_rollouts(env, params, act, key, expert_prob, num: int) -> Rollouts:
    """``num`` labelled episodes, vmapped (leaves (num, horizon, ...))."""
    keys = jax.random.split(key, num)
    return jax.vmap(lambda k: labelled_rollout(env, params, act, k, expert_prob))(keys)


def to_samples(rollouts: Rollouts, low, high, sample_every: int) -> dict:
    """The dataset samples of ``rollouts``: one step in ``sample_every`` of each episode, the
    agent axes flattened into the sample axis; labels scaled to [-1, 1] by the action box
    (``low``, ``high``: arrays of the action's shape). -> leaves (N, ...)."""
    obs = rollouts.obs[:, ::sample_every]
    label = unscale_action(rollouts.label[:, ::sample_every], low, high)
    weight = rollouts.weight[:, ::sample_every]
    return {"obs": obs.reshape(-1, obs.shape[-1]), "label": label.reshape(-1, label.shape[-1]),
            "weight": weight.reshape(-1)}


def episode_returns(rollouts: Rollouts) -> jnp.ndarray:
    """(num,) returns of the episodes (rewards of running steps summed)."""
    return jnp.sum(rollouts.reward, axis=1)


def action_rmse(rollouts: Rollouts, act) -> jnp.ndarray:
    """Root mean squared difference between ``act(obs)`` and the expert's labels over the
    running steps of ``rollouts``, in env action units: the imitation error on the states the
    rollouts visited."""
    pred = jax.vmap(jax.vmap(act))(rollouts.obs)
    sq = jnp.mean((pred - rollouts.label) ** 2, axis=-1)
    w = rollouts.weight
    return jnp.sqrt(jnp.sum(w * sq) / jnp.maximum(jnp.sum(w), 1.0))
