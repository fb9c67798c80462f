"""Goal handling of the manager/worker hierarchy (thesis Ch. 4): one ``Goals`` object.

A goal g (goal_dim,) covers the entries ``indices`` (static, from the env) of an observation
(obs_dim,). It is absolute (a target for those entries) or relative (a change of them from the
state where the goal is held, HIRO's egocentric goals). Both are one arithmetic: a goal is a
target measured from an *origin*, the goal entries of the state it is held at (relative) or zero
(absolute); ``Goals.origin`` is the one place the two differ. With s_g the goal entries of s:

    target(s, g)          = origin(s) + g            the target g points at, held at s
    transition(s, g, s')  = target(s, g) - origin(s')    h(s, g, s') = s_g + g - s'_g, or g
    reward(s, g, s')      = -||target(s, g) - s'_g||     the worker's reward
    sequence(s_0..s_k, g)_j = target(s_0, g) - origin(s_j)   the goals held along a period
    achieved(s_0..s_k)    = s_k,g - origin(s_0)      the manager action the period achieved
    hindsight(s_0..s_k)_j = s_k,g - origin(s_j)      HAC's hindsight goals (reached at s_k)

The manager acts in [-1, 1]: ``from_unit`` maps to the goal box [low, high], ``to_unit`` back
(clipped). The worker sees its observation part obs[:worker_obs_dim] and the goal mapped linearly
to [-1, 1] (``worker_input``; not clipped, so CHER's gradient passes through it). HIRO's
candidate goals and their likelihood under the worker are goal arithmetic too (``hiro_*``).

Functions are pure and unbatched unless said otherwise: observations (..., obs_dim), goals
(..., goal_dim), a period's observations (k + 1, obs_dim) s_0 .. s_k. The functions below the
class take ``goal_indices`` and ``relative`` in place of a ``Goals``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from trafjax.rl.actions import box_bounds, scale_action, unscale_action


def distance(x):
    """||x|| over the last axis, with gradient 0 (not NaN) at x = 0, where the worker reward of a
    reached goal is differentiated by CHER."""
    sq = jnp.sum(x**2, axis=-1)
    positive = sq > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def goal_part(obs, goal_indices):
    """The goal-covered entries of ``obs`` (..., obs_dim) -> (..., goal_dim)."""
    return obs[..., jnp.asarray(goal_indices)]


@runtime_checkable
class GoalEnv(Protocol):
    """What the hierarchy needs of an env beyond the Env API: the observation entries a goal
    covers (static) and the goal box (goal units) for its params."""

    @property
    def goal_indices(self) -> tuple[int, ...]: ...

    def goal_space(self, params): ...


@dataclasses.dataclass(frozen=True, eq=False)
class Goals:
    """The goal space of a task and its arithmetic (module docstring). ``low`` and ``high``
    bound the goal box (goal units; broadcast to (goal_dim,)); ``worker_obs_dim`` is the size of
    the worker's observation part (None: all of it)."""

    indices: tuple[int, ...]
    relative: bool = False
    low: Any = -1.0
    high: Any = 1.0
    worker_obs_dim: int | None = None

    @classmethod
    def of_env(cls, env, env_params, relative: bool, worker_obs_size: int = 0) -> Goals:
        """The goals of a goal-conditioned env (``goal_indices``, ``goal_space(params)``); the
        worker sees obs[:worker_obs_size] (0: all)."""
        if not isinstance(env, GoalEnv):
            raise TypeError(f"{type(env).__name__} has no goal_indices / goal_space: the "
                            "hierarchy needs a goal-conditioned env such as ring-hrl-v0")
        indices, space = tuple(env.goal_indices), env.goal_space(env_params)
        if len(indices) != space.shape[0]:
            raise ValueError(f"goal_indices has {len(indices)} entries but the goal space "
                             f"{space.shape[0]}")
        obs_dim = env.observation_space(env_params).shape[0]
        if worker_obs_size > obs_dim:
            raise ValueError(f"worker_obs_size {worker_obs_size} exceeds the observation size "
                             f"{obs_dim}")
        return cls(indices, relative, *box_bounds(space), worker_obs_size or obs_dim)

    @property
    def dim(self) -> int:
        return len(self.indices)

    def part(self, obs):
        return goal_part(obs, self.indices)

    def origin(self, obs):
        """What a goal held at ``obs`` is measured from: its goal entries (relative) or 0."""
        return self.part(obs) if self.relative else 0.0

    def target(self, obs, goal):
        return self.origin(obs) + goal

    def transition(self, obs, goal, next_obs):
        return self.target(obs, goal) - self.origin(next_obs)

    def reward(self, obs, goal, next_obs):
        return -distance(self.target(obs, goal) - self.part(next_obs))

    def sequence(self, observations, goal):
        """(k, goal_dim): the goals held at s_0 .. s_{k-1} for ``goal`` set at s_0."""
        held = self.target(observations[0], goal) - self.origin(observations[:-1])
        return jnp.broadcast_to(held, (observations.shape[0] - 1, self.dim))

    def achieved(self, observations):
        return self.part(observations[-1]) - self.origin(observations[0])

    def hindsight(self, observations):
        """(k, goal_dim): the goals at s_0 .. s_{k-1} that s_k reached."""
        goals = self.part(observations[-1]) - self.origin(observations[:-1])
        return jnp.broadcast_to(goals, (observations.shape[0] - 1, self.dim))

    def from_unit(self, raw):
        """A manager action in [-1, 1] as a goal in the box (clipped first)."""
        return scale_action(raw, self.low, self.high)

    def to_unit(self, goal):
        """A goal as the manager action in [-1, 1] that gives it (clipped)."""
        return unscale_action(goal, self.low, self.high)

    def worker_obs(self, obs):
        """The worker's part of ``obs``, (..., worker_obs_dim)."""
        return obs[..., :self.worker_obs_dim]

    def worker_input(self, worker_obs, goal):
        """[worker_obs, goal mapped linearly to [-1, 1]] (..., worker_obs_dim + goal_dim), the
        worker network's input for its (normalised) observation part and a goal."""
        unit = 2.0 * (goal - self.low) / (self.high - self.low) - 1.0
        return jnp.concatenate([worker_obs, unit], axis=-1)

    def hiro_candidates(self, key, goal, observations, num_candidates: int = 10):
        """HIRO's relabelling candidates for one period, (num_candidates, goal_dim): the original
        goal, the achieved goal, and Gaussian samples around it with std half the goal range,
        all clipped to the goal box."""
        achieved = self.achieved(observations)
        half = 0.5 * (jnp.asarray(self.high) - jnp.asarray(self.low))
        noise = jax.random.normal(key, (num_candidates - 2,) + achieved.shape) * half
        candidates = jnp.concatenate([goal[None], achieved[None], achieved + noise], axis=0)
        return jnp.clip(candidates, self.low, self.high)

    def hiro_log_likelihood(self, worker_policy, observations, actions, goal, action_half,
                            mask=None):
        """-sum_j ||(a_j - pi_w(s_j, g_j)) / half_range||^2 over the period, g_j the goals held
        for ``goal``. ``worker_policy(obs (k, obs_dim), goals (k, goal_dim)) -> (k, act_dim)``;
        ``actions`` (k, act_dim) as taken; ``mask`` (k,) drops steps past an episode's end."""
        predicted = worker_policy(observations[:-1], self.sequence(observations, goal))
        per_step = jnp.sum(((actions - predicted) / action_half) ** 2, axis=-1)
        if mask is not None:
            per_step = jnp.where(mask, per_step, 0.0)
        return -jnp.sum(per_step)

    def hiro_relabel(self, key, worker_policy, observations, actions, goal, action_half,
                     num_candidates: int = 10, mask=None):
        """The candidate goal under which the current worker most likely took ``actions``."""
        candidates = self.hiro_candidates(key, goal, observations, num_candidates)
        scores = jax.vmap(lambda g: self.hiro_log_likelihood(
            worker_policy, observations, actions, g, action_half, mask))(candidates)
        return candidates[jnp.argmax(scores)]


def relative_goal_transition(obs, goal, next_obs, goal_indices):
    """h(s, g, s') = s + g - s' on the goal entries."""
    return Goals(goal_indices, relative=True).transition(obs, goal, next_obs)


def worker_reward_relative(obs, goal, next_obs, goal_indices):
    """-||s_g + g - s'_g||: the distance to the target the relative goal pointed at."""
    return Goals(goal_indices, relative=True).reward(obs, goal, next_obs)


def worker_reward_absolute(goal, next_obs, goal_indices):
    """-||g - s'_g||: the distance of the reached state to the absolute goal."""
    return Goals(goal_indices).reward(next_obs, goal, next_obs)


def hindsight_goals(observations, goal_indices, relative: bool = True):
    return Goals(goal_indices, relative).hindsight(observations)


def goal_sequence(observations, goal, goal_indices, relative: bool = True):
    return Goals(goal_indices, relative).sequence(observations, goal)


def achieved_goal(observations, goal_indices, relative: bool = True):
    return Goals(goal_indices, relative).achieved(observations)


def hiro_candidates(key, goal, observations, goal_indices, goal_low, goal_high,
                    num_candidates: int = 10, relative: bool = True):
    return Goals(goal_indices, relative, goal_low, goal_high).hiro_candidates(
        key, goal, observations, num_candidates)


def hiro_log_likelihood(worker_policy, observations, actions, goal, goal_indices, action_half,
                        relative: bool = True, mask=None):
    return Goals(goal_indices, relative).hiro_log_likelihood(worker_policy, observations,
                                                             actions, goal, action_half, mask)


def hiro_relabel(key, worker_policy, observations, actions, goal, goal_indices, goal_low,
                 goal_high, action_half, num_candidates: int = 10, relative: bool = True,
                 mask=None):
    return Goals(goal_indices, relative, goal_low, goal_high).hiro_relabel(
        key, worker_policy, observations, actions, goal, action_half, num_candidates, mask)
