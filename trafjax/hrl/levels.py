"""The hierarchy's two levels: two TD3 learners (``trafjax.rl.td3_learner``), what each sees,
how both act through a meta-period, how each updates, and the deterministic policy.

What each level sees. Both see observations normalised by running statistics (``normalize``:
the traffic observations hold raw gaps up to 1e4 m, which saturate un-normalised actors): the
manager the whole observation (``obs_stats``), the worker ``Goals.worker_input`` of its part of
the observation (``worker_stats``) and of its goal. The buffer keeps raw observations, on which
all goal arithmetic (transitions, rewards, relabelling) works. Actions and goals are in [-1, 1]
inside each learner and scaled to the env's action box and to the goal box when used.

Updates: the worker's are TD3's delayed groups (``TD3.delayed_updates``); the manager's
(``manager_update``) are critic steps, then one actor step, which ascends Q_m (HRL) or adds
lambda times the worker's value of the goal (CHER, ``cher.manager_actor_loss``), then, with
dynamic lambda, one step of log-lambda on the same batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from trafjax.hrl import cher
from trafjax.hrl.goals import Goals
from trafjax.hrl.periods import period_items
from trafjax.rl import replay
from trafjax.rl.actions import scale_action
from trafjax.rl.normalize import RunningStats, observation_normalizer
from trafjax.rl.optim import stored_adam
from trafjax.rl.rollout import Transition
from trafjax.rl.td3_learner import TD3, TD3Learner, explore
from trafjax.rl.trainer import PolicyWithMemory


@struct.dataclass
class HierarchyState:
    manager: TD3Learner
    worker: TD3Learner
    log_lambda: jnp.ndarray  # () CHER's log-lambda (constant unless dynamic_lambda)
    lambda_opt: optax.OptState
    buffer: replay.ReplayBuffer  # items: ``periods.period_item`` (raw observations)
    obs_stats: RunningStats  # of the observations collected so far (the manager's inputs)
    worker_stats: RunningStats  # obs_stats of the worker's entries (a frozen worker's own)
    env_state: object
    obs: jnp.ndarray  # (num_envs, obs_dim)
    key: jnp.ndarray
    env_steps: jnp.ndarray  # () int32, env steps so far over all envs
    hparams: dict


@dataclasses.dataclass(frozen=True, eq=False)
class Levels:
    """The static parts of the two levels: the goals, the manager's and the worker's TD3 (their
    actors output goals and actions in [-1, 1]), the batched env they act on (a
    ``training_env``) and its params, the action box and the meta-period k."""

    goals: Goals
    manager: TD3
    worker: TD3
    venv: Any
    env_params: Any
    act_low: np.ndarray
    act_high: np.ndarray
    meta_period: int
    normalize: bool = True

    def norm(self, stats: RunningStats, obs):
        return observation_normalizer(stats, self.normalize)(obs)

    def worker_in(self, state: HierarchyState, obs, goal):
        """The worker network's input for raw ``obs`` and a goal in goal units."""
        part = self.norm(state.worker_stats, self.goals.worker_obs(obs))
        return self.goals.worker_input(part, goal)

    def manager_action(self, state: HierarchyState, obs):
        """The manager's deterministic action in [-1, 1] for raw ``obs``."""
        return self.manager.act(state.manager, self.norm(state.obs_stats, obs))

    def worker_action(self, state: HierarchyState, obs, goal):
        """The worker's deterministic action in [-1, 1] for raw ``obs`` and a goal."""
        return self.worker.act(state.worker, self.worker_in(state, obs, goal))

    def worker_batch(self, state: HierarchyState, t: dict) -> dict:
        """Network inputs of the worker transitions ``t`` (``PeriodSampler.worker``)."""
        return {"obs": self.worker_in(state, t["obs"], t["goal"]), "action": t["action"],
                "reward": t["reward"], "terminated": t["terminated"],
                "next_obs": self.worker_in(state, t["next_obs"], t["next_goal"])}

    def manager_batch(self, state: HierarchyState, t: dict) -> dict:
        """Network inputs of the manager transitions ``t`` (``PeriodSampler.manager``), rewards
        scaled by ``manager_reward_scale``."""
        return {**t, "obs": self.norm(state.obs_stats, t["obs"]),
                "next_obs": self.norm(state.obs_stats, t["next_obs"]),
                "reward": t["reward"] * state.hparams["manager_reward_scale"]}

    def collect_period(self, state: HierarchyState, carry, uniform, worker_uniform):
        """One meta-period of every env: a goal (uniform in [-1, 1] where ``uniform``, else the
        manager's plus noise), then k worker steps (uniform where ``worker_uniform``).
        ``carry`` = (env_state, obs, key). -> (carry, (period items (num_envs, ...),
        Transition (k, num_envs), worker rewards and goal errors (k, num_envs) with validity))."""
        env_state, obs, key = carry
        goals, noise = self.goals, state.hparams["exploration_noise"]
        key, k_goal = jax.random.split(key)
        raw_goal = explore(k_goal, self.manager_action(state, obs), uniform, noise)
        meta_obs, goal0 = obs, goals.from_unit(raw_goal)

        def worker_step(c, _):
            env_state, obs, goal, alive, key = c
            key, k_act, k_env = jax.random.split(key, 3)
            raw = explore(k_act, self.worker_action(state, obs, goal), worker_uniform, noise)
            nobs, env_state, reward, term, trunc, info = self.venv.step(
                k_env, env_state, scale_action(raw, self.act_low, self.act_high),
                self.env_params)
            final = info["final_obs"]
            tr = Transition(obs, raw, reward, term, trunc, final, None,
                            info["returned_episode_return"], info["returned_episode"])
            error = jnp.mean(jnp.abs(goals.target(meta_obs, goal0) - goals.part(final)), -1)
            step = {"r_w": goals.reward(obs, goal, final), "goal_error": error, "valid": alive}
            return (env_state, nobs, goals.transition(obs, goal, final),
                    alive & ~(term | trunc), key), (tr, step)

        alive = jnp.ones(obs.shape[:1], bool)
        (env_state, obs, _, _, key), (tr, step) = jax.lax.scan(
            worker_step, (env_state, obs, goal0, alive, key), None, length=self.meta_period)
        return (env_state, obs, key), (period_items(tr, step["valid"], raw_goal), tr, step)

    def policy(self, state: HierarchyState) -> PolicyWithMemory:
        """The deterministic hierarchy: the manager's goal every k steps (carried by the goal
        transition in between), the worker's action every step. Memory: (goal (goal_dim,), steps
        since the goal was set, the previous observation)."""
        goals, k = self.goals, self.meta_period

        def manager_goal(obs):
            return goals.from_unit(self.manager_action(state, obs))

        def init_memory(obs):
            return manager_goal(obs), jnp.zeros((), jnp.int32), obs

        def step(memory, obs):
            goal, t, prev_obs = memory
            goal = jnp.where(t % k == 0, manager_goal(obs), goals.transition(prev_obs, goal, obs))
            action = scale_action(self.worker_action(state, obs, goal), self.act_low,
                                  self.act_high)
            return action, (goal, t + 1, obs)

        return PolicyWithMemory(init_memory, step)


def manager_update(levels: Levels, state: HierarchyState, sample: Callable,
                   num_critic_steps: int, cooperative: bool, dynamic_lambda: bool):
    """The manager's critic steps on ``sample(key) -> (manager batch, CHER's worker step)``,
    then its actor step (HRL, or CHER where ``cooperative``) and targets, then (dynamic lambda)
    log-lambda. -> (state, metrics: ``manager_*`` losses, ``worker_value``, ``lambda``)."""
    hp, goals = state.hparams, levels.goals
    stats = state.obs_stats  # the closures take raw observations (CHER's goal transition)
    q1_w = levels.worker.q1(state.worker)
    worker_q = lambda o, g, a: q1_w(levels.worker_in(state, o, g), a)  # noqa: E731
    policy = lambda params, o: goals.from_unit(  # noqa: E731
        levels.manager.actor_net.apply(params, levels.norm(stats, o)))
    lam = jnp.exp(state.log_lambda)

    def cher_objective(q1_m, batch):
        manager_q = lambda o, g: q1_m(levels.norm(stats, o), goals.to_unit(g))  # noqa: E731
        return lambda p: cher.manager_actor_loss(p, policy, manager_q, worker_q, batch, lam,
                                                 goals.indices, goals.relative)

    manager, key, info, batch = levels.manager.update(
        state.manager, state.key, sample, num_critic_steps, hp,
        cher_objective if cooperative else None)
    value = cher.cooperative_term(policy(manager.actor, batch["meta_obs"]), batch, worker_q,
                                  goals.indices, goals.relative)
    log_lambda, lambda_opt = state.log_lambda, state.lambda_opt
    if dynamic_lambda:
        log_lambda, lambda_opt = cher.update_log_lambda(log_lambda, lambda_opt, value,
                                                        hp["delta"], stored_adam(lambda_opt))
    state = state.replace(manager=manager, key=key, log_lambda=log_lambda, lambda_opt=lambda_opt)
    metrics = {"manager_" + name: jnp.mean(v) for name, v in info.items()}
    lam = jnp.exp(log_lambda) if cooperative else jnp.zeros(())
    return state, {**metrics, "worker_value": jnp.mean(value), "lambda": lam}
