"""Collecting experience from a batched env: the building block of the on-policy learners.

``training_env(env, num_envs)`` is the env stack every learner steps:
``EpisodeStats(AutoReset(Vmap(env, num_envs)))``. ``collect`` runs ``num_steps`` steps of it under
``lax.scan`` with a policy ``act(key, obs) -> (action, extras)`` and returns the transitions with
a leading (num_steps, num_envs) shape; ``gae`` turns them into advantages and value targets.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.envs.base import AutoReset, EpisodeStats, Vmap


def training_env(env, num_envs: int):
    """The batched, auto-resetting env with episode statistics that learners step."""
    return EpisodeStats(AutoReset(Vmap(env, num_envs=num_envs)))


@struct.dataclass
class Transition:
    obs: jnp.ndarray  # (..., obs_dim) observation the action was taken in
    action: jnp.ndarray  # (..., act_dim) action as sampled (before the env clips it)
    reward: jnp.ndarray  # (...,)
    terminated: jnp.ndarray  # (...,) bool
    truncated: jnp.ndarray  # (...,) bool
    next_obs: jnp.ndarray  # (..., obs_dim) observation after the step, before any auto-reset
    extras: Any  # what the policy returned besides the action (log-probs, values, ...)
    episode_return: jnp.ndarray  # (...,) return of the episode that ended at this step
    episode_done: jnp.ndarray  # (...,) bool: an episode ended at this step


def collect(env, env_params, env_state, obs, key, act, num_steps: int):
    """Step ``env`` (a ``training_env``) ``num_steps`` times with ``act``.

    Returns (env_state, obs, key, transitions with leading axes (num_steps, num_envs)).
    """

    def body(carry, _):
        env_state, obs, key = carry
        key, k_act, k_env = jax.random.split(key, 3)
        action, extras = act(k_act, obs)
        next_obs, env_state, reward, terminated, truncated, info = env.step(
            k_env, env_state, action, env_params
        )
        t = Transition(obs, action, reward, terminated, truncated, info["final_obs"], extras,
                       info["returned_episode_return"], info["returned_episode"])
        return (env_state, next_obs, key), t

    (env_state, obs, key), transitions = jax.lax.scan(body, (env_state, obs, key), None,
                                                      length=num_steps)
    return env_state, obs, key, transitions


def mean_episode_return(transitions: Transition):
    """Mean return of the episodes that ended in ``transitions`` (NaN if none did)."""
    done = transitions.episode_done
    total = jnp.sum(jnp.where(done, transitions.episode_return, 0.0))
    return jnp.where(jnp.any(done), total / jnp.maximum(jnp.sum(done), 1), jnp.nan)


def gae(rewards, values, next_values, terminated, dones, gamma, lam):
    """Generalised advantage estimates by a reverse ``lax.scan`` over time (axis 0).

    delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t);
    A_t = delta_t + gamma lam (1 - done_t) A_{t+1}, done = terminated or truncated, so truncated
    episodes bootstrap from V of their last observation. Returns (advantages, value targets).
    """
    deltas = rewards + gamma * (1.0 - terminated) * next_values - values

    def back(carry, x):
        delta, done = x
        adv = delta + gamma * lam * (1.0 - done) * carry
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(deltas[0]), (deltas, dones), reverse=True)
    return adv, adv + values
