"""Goal arithmetic of the manager/worker hierarchy (thesis Ch. 4): goal transitions, worker
rewards, HAC's hindsight goals and HIRO's off-policy goal relabelling.

All functions are pure and unbatched. ``goal_indices`` (static, from the env) picks the entries
of an observation that a goal covers: a goal g has shape (goal_dim,), an observation (obs_dim,).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def distance(x):
    """||x|| over the last axis, with gradient 0 (not NaN) at x = 0, where the worker reward of a
    reached goal is differentiated by CHER."""
    sq = jnp.sum(x**2, axis=-1)
    positive = sq > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def goal_part(obs, goal_indices):
    """The goal-covered entries of ``obs`` (..., obs_dim) -> (..., goal_dim)."""
    return obs[..., jnp.asarray(goal_indices)]


def relative_goal_transition(obs, goal, next_obs, goal_indices):
    """h(s, g, s') = s + g - s' on the goal entries: the relative goal that keeps pointing at the
    same absolute target s + g after the state moves from s to s'."""
    return goal_part(obs, goal_indices) + goal - goal_part(next_obs, goal_indices)


def worker_reward_relative(obs, goal, next_obs, goal_indices):
    """-||s_g + g - s'_g||: the distance to the target the relative goal pointed at."""
    return -distance(relative_goal_transition(obs, goal, next_obs, goal_indices))


def worker_reward_absolute(goal, next_obs, goal_indices):
    """-||g - s'_g||: the distance of the reached state to the absolute goal."""
    return -distance(goal - goal_part(next_obs, goal_indices))


def hindsight_goals(observations, goal_indices, relative: bool = True):
    """HAC's hindsight goals of one meta-period: the goals that were achieved.

    ``observations``: (k + 1, obs_dim), s_t ... s_{t+k}. Returns (k, goal_dim): egocentric
    (relative) g~_{t+i} = s_{t+k} - s_{t+i} on the goal entries, or for absolute goals the reached
    state s_{t+k} itself at every step.
    """
    parts = goal_part(observations, goal_indices)
    if relative:
        return parts[-1] - parts[:-1]
    return jnp.broadcast_to(parts[-1], parts[:-1].shape)


def goal_sequence(observations, goal, goal_indices, relative: bool = True):
    """The goals the worker holds along a meta-period for a goal g set at s_0,
    ``observations`` (k + 1, obs_dim) -> (k, goal_dim): relative g_j = s_0 + g - s_j, absolute
    g_j = g."""
    parts = goal_part(observations, goal_indices)
    if relative:
        return parts[0] + goal - parts[:-1]
    return jnp.broadcast_to(goal, parts[:-1].shape)


def achieved_goal(observations, goal_indices, relative: bool = True):
    """The manager action that the meta-period achieved: s_k - s_0 (relative) or s_k (absolute)
    on the goal entries; ``observations`` (k + 1, obs_dim) -> (goal_dim,)."""
    parts = goal_part(observations, goal_indices)
    return parts[-1] - parts[0] if relative else parts[-1]


def hiro_candidates(key, goal, observations, goal_indices, goal_low, goal_high,
                    num_candidates: int = 10, relative: bool = True):
    """HIRO's relabelling candidates for one meta-period, (num_candidates, goal_dim): the original
    goal, the achieved goal (``achieved_goal``), and Gaussian samples around it with std half the
    goal range, all clipped to [goal_low, goal_high]."""
    achieved = achieved_goal(observations, goal_indices, relative)
    half = 0.5 * (jnp.asarray(goal_high) - jnp.asarray(goal_low))
    noise = jax.random.normal(key, (num_candidates - 2,) + achieved.shape) * half
    candidates = jnp.concatenate([goal[None], achieved[None], achieved + noise], axis=0)
    return jnp.clip(candidates, goal_low, goal_high)


def hiro_log_likelihood(worker_policy, observations, actions, goal, goal_indices, action_half,
                        relative: bool = True, mask=None):
    """-sum_j ||(a_j - pi_w(s_j, g_j)) / half_range||^2 over the meta-period, g_j the goal
    sequence of ``goal``. ``worker_policy(obs (k, obs_dim), goals (k, goal_dim)) -> (k, act_dim)``;
    ``actions`` (k, act_dim) as taken; ``mask`` (k,) drops steps past an episode's end."""
    goals = goal_sequence(observations, goal, goal_indices, relative)
    predicted = worker_policy(observations[:-1], goals)
    per_step = jnp.sum(((actions - predicted) / action_half) ** 2, axis=-1)
    if mask is not None:
        per_step = jnp.where(mask, per_step, 0.0)
    return -jnp.sum(per_step)


def hiro_relabel(key, worker_policy, observations, actions, goal, goal_indices, goal_low,
                 goal_high, action_half, num_candidates: int = 10, relative: bool = True,
                 mask=None):
    """The candidate goal under which the current worker most likely took ``actions``."""
    candidates = hiro_candidates(key, goal, observations, goal_indices, goal_low, goal_high,
                                 num_candidates, relative)
    scores = jax.vmap(lambda g: hiro_log_likelihood(worker_policy, observations, actions, g,
                                                    goal_indices, action_half, relative,
                                                    mask))(candidates)
    return candidates[jnp.argmax(scores)]
