"""Goal arithmetic of the manager/worker hierarchy (thesis Ch. 4): goal transitions, worker
rewards, HAC's hindsight goals and HIRO's off-policy goal relabelling.

All functions are pure and unbatched. ``goal_indices`` (static, from the env) picks the entries
of an observation that a goal covers: a goal g has shape (goal_dim,), an observation (obs_dim,).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def goal_part(obs, goal_indices):
    """The goal-covered entries of ``obs`` (..., obs_dim) -> (..., goal_dim)."""
    return obs[..., jnp.asarray(goal_indices)]


def relative_goal_transition(obs, goal, next_obs, goal_indices):
    """h(s, g, s') = s + g - s' on the goal entries: the relative goal that keeps pointing at the
    same absolute target s + g after the state moves from s to s'."""
    return goal_part(obs, goal_indices) + goal - goal_part(next_obs, goal_indices)


def worker_reward_relative(obs, goal, next_obs, goal_indices):
    """-||s_g + g - s'_g||: the distance to the target the relative goal pointed at."""
    return -jnp.linalg.norm(relative_goal_transition(obs, goal, next_obs, goal_indices), axis=-1)


def worker_reward_absolute(goal, next_obs, goal_indices):
    """-||g - s'_g||: the distance of the reached state to the absolute goal."""
    return -jnp.linalg.norm(goal - goal_part(next_obs, goal_indices), axis=-1)


def hindsight_goals(observations, goal_indices):
    """HAC's egocentric hindsight goals of one meta-period.

    ``observations``: (k + 1, obs_dim), s_t ... s_{t+k}. Returns (k, goal_dim) with
    g~_{t+i} = s_{t+k} - s_{t+i} on the goal entries: the relative goal that was achieved.
    """
    parts = goal_part(observations, goal_indices)
    return parts[-1] - parts[:-1]


def goal_sequence(observations, goal, goal_indices):
    """The relative goals g_j = s_0 + g - s_j (j = 0 .. k-1) that a goal g set at s_0 becomes
    along a meta-period; ``observations`` (k + 1, obs_dim) -> (k, goal_dim)."""
    parts = goal_part(observations, goal_indices)
    return parts[0] + goal - parts[:-1]


def hiro_candidates(key, goal, observations, goal_indices, goal_low, goal_high,
                    num_candidates: int = 10):
    """HIRO's relabelling candidates for one meta-period, (num_candidates, goal_dim): the original
    goal, the achieved change s_k - s_0, and Gaussian samples around it with std half the goal
    range, all clipped to [goal_low, goal_high]."""
    parts = goal_part(observations, goal_indices)
    achieved = parts[-1] - parts[0]
    half = 0.5 * (jnp.asarray(goal_high) - jnp.asarray(goal_low))
    noise = jax.random.normal(key, (num_candidates - 2,) + achieved.shape) * half
    candidates = jnp.concatenate([goal[None], achieved[None], achieved + noise], axis=0)
    return jnp.clip(candidates, goal_low, goal_high)


def hiro_log_likelihood(worker_policy, observations, actions, goal, goal_indices, action_half):
    """-sum_j ||(a_j - pi_w(s_j, g_j)) / half_range||^2 over the meta-period, g_j the goal
    sequence of ``goal``. ``worker_policy(obs (k, obs_dim), goals (k, goal_dim)) -> (k, act_dim)``;
    ``actions`` (k, act_dim) as taken."""
    goals = goal_sequence(observations, goal, goal_indices)
    predicted = worker_policy(observations[:-1], goals)
    return -jnp.sum(((actions - predicted) / action_half) ** 2)


def hiro_relabel(key, worker_policy, observations, actions, goal, goal_indices, goal_low,
                 goal_high, action_half, num_candidates: int = 10):
    """The candidate goal under which the current worker most likely took ``actions``."""
    candidates = hiro_candidates(key, goal, observations, goal_indices, goal_low, goal_high,
                                 num_candidates)
    scores = jax.vmap(lambda g: hiro_log_likelihood(worker_policy, observations, actions, g,
                                                    goal_indices, action_half))(candidates)
    return candidates[jnp.argmax(scores)]
