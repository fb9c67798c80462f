"""CHER's cooperative manager objective (thesis Ch. 4.4, eq. 4.7-4.9 and Theorem 1).

The manager's actor loss is

    L_m = -Q_m(s_0, g_0) - lambda [r_w(s_t, g_t, s_{t+1}) + Q_w(s_t, g_t, a_t)],  g_0 = pi_m(s_0),

where g_t is the goal the worker holds at step t of the meta-period (``Goals.transition`` of
g_0 from s_0 to s_t: g_0 itself for absolute goals, s_0 + g_0 - s_t on the goal entries for
relative goals). Both terms are differentiated through g_0 into the manager's parameters, so the
manager is pulled towards goals the worker can reach and values. The worker state enters g_t once
(s_0 + g_0 - s_t); the public reference code later added it twice, which this follows the thesis
in not doing. lambda = 0 is plain HRL's manager update. With ``dynamic_lambda`` the hierarchy
trains log-lambda by ``update_log_lambda``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from trafjax.hrl.goals import Goals
from trafjax.rl.optim import gradient_step

INITIAL_LOG_LAMBDA = -4.2  # thesis Ch. 4.4 (lambda about 0.015)


def worker_goal(meta_obs, goal, obs, goal_indices, relative: bool):
    """The goal the worker holds at ``obs`` for a goal set at ``meta_obs``: (B, goal_dim)."""
    return Goals(goal_indices, relative).transition(meta_obs, goal, obs)


def cooperative_term(goal, batch, worker_q, goal_indices, relative: bool):
    """r_w(s_t, g_t, s_{t+1}) + Q_w(s_t, g_t, a_t) per sample (B,), as a function of the manager's
    goal ``goal`` (B, goal_dim). ``batch``: meta_obs (B, obs_dim) where the goal was set, obs and
    next_obs (B, obs_dim) of a worker step in that meta-period, action (B, act_dim) taken there.
    ``worker_q(obs, goal, action) -> (B,)``."""
    goals = Goals(goal_indices, relative)
    g_t = goals.transition(batch["meta_obs"], goal, batch["obs"])
    return goals.reward(batch["obs"], g_t, batch["next_obs"]) + worker_q(batch["obs"], g_t,
                                                                          batch["action"])


def manager_actor_loss(manager_params, manager_policy, manager_q, worker_q, batch, lam,
                       goal_indices, relative: bool):
    """CHER's manager actor loss (mean over the batch).

    ``manager_policy(params, obs) -> goal`` (B, goal_dim); ``manager_q(obs, goal) -> (B,)``.
    """
    goal = manager_policy(manager_params, batch["meta_obs"])
    hrl = -jnp.mean(manager_q(batch["meta_obs"], goal))
    coop = jnp.mean(cooperative_term(goal, batch, worker_q, goal_indices, relative))
    return hrl - lam * coop


def dynamic_lambda_loss(log_lambda, worker_value, delta):
    """lambda (Q_w + r_w - delta) with lambda = exp(log_lambda); ``worker_value`` (B,) is
    r_w + Q_w of the batch. Minimised over log-lambda, lambda grows while the worker's value is
    below ``delta`` and shrinks above it."""
    return jnp.exp(log_lambda) * jnp.mean(worker_value - delta)


def update_log_lambda(log_lambda, opt_state, worker_value, delta, tx):
    """One optax step (Adam 3e-4 in the thesis) of log-lambda on ``dynamic_lambda_loss``;
    ``worker_value`` is treated as data. Returns (log_lambda, opt_state)."""
    value = jax.lax.stop_gradient(worker_value)
    log_lambda, opt_state, _, _ = gradient_step(
        lambda ll: (dynamic_lambda_loss(ll, value, delta), None), log_lambda, opt_state, tx)
    return log_lambda, opt_state
