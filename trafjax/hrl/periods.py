"""Hierarchical replay: whole meta-periods in one buffer, both levels' transitions rebuilt from
sampled periods, and HIRO's and HAC's relabelling of them.

A stored period (``period_item``) holds the k + 1 raw observations s_0 .. s_k, the k worker
actions (in [-1, 1]), env rewards and terminations, the manager's goal (its action, in [-1, 1])
and how many steps belong to the period. When an episode ends inside a period, the remaining
steps (which run in the next episode under a stale goal) are not valid: the worker never samples
them and the manager's transition ends at the episode's end.

``PeriodSampler`` draws batches of periods. The worker's transitions (s_j, g_j, a_j, r_j,
s_{j+1}, g_{j+1}) are rebuilt at one uniform valid step j of each, so HAC's hindsight goals and
the worker rewards on them need no second buffer. The manager's transitions are (s_0, goal,
the period's reward, s_k), with one valid worker step of the period for CHER's cooperative term.
Relabelling (``relabel``):

- ``"hiro"``: the manager's goal becomes the candidate under which the current worker most
  likely took the stored actions (``Goals.hiro_relabel``);
- ``"hac"``: with probability 1 - ``subgoal_testing_rate`` a sampled period is relabelled in
  hindsight (the worker's goals become the achieved ones, and the manager's action the achieved
  goal); otherwise the original transition is kept.

Every transition is in raw units (observations as stored, goals in goal units for the worker and
in [-1, 1] for the manager's action); the learners map them to their network inputs.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from trafjax.hrl.goals import Goals
from trafjax.rl import replay

Relabel = Literal["none", "hiro", "hac"]


def period_item(observations, actions, rewards, terminated, valid, goal) -> dict:
    """One stored meta-period. ``observations`` (k + 1, obs_dim) s_0 .. s_k, where steps past
    an episode's end repeat its last observation; ``actions`` (k, act_dim) worker actions in
    [-1, 1]; ``rewards`` and ``terminated`` (k,) env values; ``valid`` (k,) bool, a prefix of
    True (the steps of the episode the period started in); ``goal`` (goal_dim,) the manager's
    action in [-1, 1]."""
    valid_f = valid.astype(jnp.float32)
    return {"obs": observations, "action": actions,
            "terminated": (terminated & valid).astype(jnp.float32),
            "manager_reward": jnp.sum(rewards * valid_f),
            "manager_terminated": jnp.any(terminated & valid).astype(jnp.float32),
            "num_valid": jnp.sum(valid.astype(jnp.int32)), "goal": goal}


def period_observations(obs, next_obs, valid):
    """s_0 .. s_k of a period from the k steps' ``obs`` and ``next_obs`` (k, obs_dim) (the final
    obs of an episode, before any reset) and ``valid`` (k,): positions past the last valid step
    repeat that step's next obs. -> (k + 1, obs_dim)."""
    num_valid = jnp.sum(valid.astype(jnp.int32))
    last = next_obs[num_valid - 1]
    seq = jnp.concatenate([obs[:1], next_obs], axis=0)
    keep = jnp.arange(seq.shape[0]) <= num_valid
    return jnp.where(keep[:, None], seq, last)


def period_items(tr, valid, goal) -> dict:
    """The stored periods of one meta-period of ``N`` envs: ``tr`` a ``Transition`` with leaves
    (k, N, ...), ``valid`` (k, N), ``goal`` (N, goal_dim) in [-1, 1]. -> items (N, ...)."""
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  (k, N, ...) -> (N, k, ...)
    observations = jax.vmap(period_observations)(swap(tr.obs), swap(tr.next_obs), swap(valid))
    return jax.vmap(period_item)(observations, swap(tr.action), swap(tr.reward),
                                 swap(tr.terminated), swap(valid), goal)


def init_buffer(capacity: int, k: int, obs_dim: int, act_dim: int, goal_dim: int):
    """An empty buffer of ``capacity`` periods of ``k`` steps."""
    example = period_item(jnp.zeros((k + 1, obs_dim)), jnp.zeros((k, act_dim)), jnp.zeros((k,)),
                          jnp.zeros((k,), bool), jnp.ones((k,), bool), jnp.zeros((goal_dim,)))
    return replay.init(example, capacity)


def sample_steps(key, num_valid):
    """One uniform valid step index per period, (B,) int32 in [0, num_valid)."""
    u = jax.random.uniform(key, num_valid.shape)
    return jnp.minimum((u * num_valid).astype(jnp.int32), num_valid - 1)


def take_step(x, j):
    """x (B, T, ...) at per-row step ``j`` (B,) -> (B, ...)."""
    return jnp.take_along_axis(x, j.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)[:, 0]


@dataclasses.dataclass(frozen=True, eq=False)
class PeriodSampler:
    """Batches of ``batch_size`` transitions of either level from a buffer of periods."""

    goals: Goals
    batch_size: int
    relabel: Relabel = "none"
    hiro_candidates: int = 10

    def _hindsight(self, key, subgoal_testing_rate):
        """(B,) bool: which sampled periods HAC relabels."""
        return jax.random.uniform(key, (self.batch_size,)) >= subgoal_testing_rate

    def worker(self, buffer, key, subgoal_testing_rate) -> dict:
        """Worker transitions: obs, goal, action, reward, terminated, next_obs, next_goal (B, ...),
        goals in goal units (HAC: hindsight goals where relabelled)."""
        k_periods, k_step, k_hindsight = jax.random.split(key, 3)
        p = replay.sample(buffer, k_periods, self.batch_size)
        j = sample_steps(k_step, p["num_valid"])
        held = jax.vmap(self.goals.sequence)(p["obs"], self.goals.from_unit(p["goal"]))
        if self.relabel == "hac":
            hindsight = jax.vmap(self.goals.hindsight)(p["obs"])
            relabel = self._hindsight(k_hindsight, subgoal_testing_rate)
            held = jnp.where(relabel[:, None, None], hindsight, held)
        obs, next_obs = take_step(p["obs"], j), take_step(p["obs"], j + 1)
        goal = take_step(held, j)
        return {"obs": obs, "goal": goal, "action": take_step(p["action"], j),
                "reward": self.goals.reward(obs, goal, next_obs),
                "terminated": take_step(p["terminated"], j), "next_obs": next_obs,
                "next_goal": self.goals.transition(obs, goal, next_obs)}

    def manager(self, buffer, key, worker_policy, subgoal_testing_rate):
        """Manager transitions (obs s_0, action the goal in [-1, 1] (HIRO / HAC: relabelled),
        reward, terminated, next_obs s_k; (B, ...)) and one valid worker step per period
        (meta_obs s_0, obs, next_obs, action) for CHER. ``worker_policy(obs, goal) -> action``
        (HIRO's likelihood) on raw observations (k, obs_dim) and goals (k, goal_dim)."""
        k_periods, k_step, k_relabel = jax.random.split(key, 3)
        p = replay.sample(buffer, k_periods, self.batch_size)
        goal = p["goal"]
        if self.relabel == "hiro":
            mask = jnp.arange(p["action"].shape[1])[None] < p["num_valid"][:, None]
            relabelled = jax.vmap(lambda kk, o, a, g, m: self.goals.hiro_relabel(
                kk, worker_policy, o, a, g, 1.0, self.hiro_candidates, m))(
                jax.random.split(k_relabel, self.batch_size), p["obs"], p["action"],
                self.goals.from_unit(goal), mask)
            goal = self.goals.to_unit(relabelled)
        elif self.relabel == "hac":
            achieved = jax.vmap(self.goals.achieved)(p["obs"])
            relabel = self._hindsight(k_relabel, subgoal_testing_rate)
            goal = jnp.where(relabel[:, None], self.goals.to_unit(achieved), goal)
        j = sample_steps(k_step, p["num_valid"])
        meta_obs = p["obs"][:, 0]
        transitions = {"obs": meta_obs, "action": goal, "reward": p["manager_reward"],
                       "terminated": p["manager_terminated"], "next_obs": p["obs"][:, -1]}
        worker_step = {"meta_obs": meta_obs, "obs": take_step(p["obs"], j),
                       "next_obs": take_step(p["obs"], j + 1),
                       "action": take_step(p["action"], j)}
        return transitions, worker_step
