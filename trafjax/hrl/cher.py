"""CHER's cooperative manager objective (thesis Ch. 4.4, eq. 4.7-4.9 and Theorem 1).

The manager's actor loss is

    L_m = -Q_m(s_0, g_0) - lambda [r_w(s_t, g_t, s_{t+1}) + Q_w(s_t, g_t, a_t)],  g_0 = pi_m(s_0),

where g_t is the goal the worker holds at step t of the meta-period: g_0 itself for absolute
goals, the goal transition g_t = s_0 + g_0 - s_t (on the goal entries) for relative goals. Both
terms are differentiated through g_0 into the manager's parameters, so the manager is pulled
towards goals the worker can reach and values. The worker state enters g_t once (s_0 + g_0 - s_t);
the public reference code later added it twice, which this follows the thesis in not doing.
lambda = 0 is plain HRL's manager update.
"""

from __future__ import annotations

import jax.numpy as jnp

from trafjax.hrl import goals


def worker_goal(meta_obs, goal, obs, goal_indices, relative: bool):
    """The goal the worker holds at ``obs`` for a goal set at ``meta_obs``: (B, goal_dim)."""
    if not relative:
        return goal
    return goals.goal_part(meta_obs, goal_indices) + goal - goals.goal_part(obs, goal_indices)


def cooperative_term(goal, batch, worker_q, goal_indices, relative: bool):
    """r_w(s_t, g_t, s_{t+1}) + Q_w(s_t, g_t, a_t) per sample (B,), as a function of the manager's
    goal ``goal`` (B, goal_dim). ``batch``: meta_obs (B, obs_dim) where the goal was set, obs and
    next_obs (B, obs_dim) of a worker step in that meta-period, action (B, act_dim) taken there.
    ``worker_q(obs, goal, action) -> (B,)``."""
    g_t = worker_goal(batch["meta_obs"], goal, batch["obs"], goal_indices, relative)
    if relative:
        r_w = goals.worker_reward_relative(batch["obs"], g_t, batch["next_obs"], goal_indices)
    else:
        r_w = goals.worker_reward_absolute(g_t, batch["next_obs"], goal_indices)
    return r_w + worker_q(batch["obs"], g_t, batch["action"])


def manager_actor_loss(manager_params, manager_policy, manager_q, worker_q, batch, lam,
                       goal_indices, relative: bool):
    """CHER's manager actor loss (mean over the batch).

    ``manager_policy(params, obs) -> goal`` (B, goal_dim); ``manager_q(obs, goal) -> (B,)``.
    """
    goal = manager_policy(manager_params, batch["meta_obs"])
    hrl = -jnp.mean(manager_q(batch["meta_obs"], goal))
    coop = jnp.mean(cooperative_term(goal, batch, worker_q, goal_indices, relative))
    return hrl - lam * coop
