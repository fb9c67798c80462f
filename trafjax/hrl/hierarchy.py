"""A two-level goal-conditioned hierarchy (thesis Ch. 4) trained as one compiled loop: HRL, CHER
(fixed or dynamic lambda), HIRO and HAC.

``make_train(HierarchyConfig(variant="cher"), env, env_params)`` returns a ``Trainer`` like every
flat learner, so the runner, CLI, checkpoints and plots are shared. The env must be a
``goals.GoalEnv``: ``goal_indices`` (static: the observation entries a goal covers) and
``goal_space(params)`` (the ``Box`` of a manager action, in goal units).

Structure. Every ``meta_period`` (k) steps the manager picks a goal g from the observation; the
worker acts every step on its observation and the goal. Goals are absolute (the worker holds g)
or relative (the worker's goal follows h(s, g, s') = s + g - s'); ``goals.Goals`` holds that
arithmetic, the worker reward -||target - s'|| and the worker's input. The manager is rewarded by
the sum of the k env rewards (times ``manager_reward_scale``). Both levels are TD3 learners
(``trafjax.rl.td3_learner``), wired in ``levels``; one buffer of whole meta-periods and both
levels' batches from it, with HIRO's and HAC's relabelling, are ``periods``.

Variants (``variant``):

- ``hrl``: each level ascends its own critic (manager actor loss -Q_m(s, pi_m(s)));
- ``cher``: the manager's actor loss adds -lambda [r_w(s_t, g_t, s_{t+1}) + Q_w(s_t, g_t, a_t)]
  differentiated through g_t = goal transition of pi_m(s_0) (``trafjax.hrl.cher``), with lambda
  fixed (``cooperative_gain``) or, with ``dynamic_lambda``, exp(log-lambda) trained by Adam on
  lambda (r_w + Q_w - delta);
- ``hiro``: the manager's goals are relabelled at sampling time to the candidate under which the
  current worker most likely took the stored actions;
- ``hac``: with probability 1 - ``subgoal_testing_rate`` a sampled period is relabelled in
  hindsight (the worker's goals become the achieved ones and the manager's action the achieved
  goal); otherwise the original transition is kept.

Update schedule (thesis Ch. 4.10, per step of the env batch): worker critic every step and actor
every ``policy_delay`` steps; manager critic every ``manager_critic_period`` steps (one meta-period)
and actor every ``manager_actor_period``. A *unit* of ``manager_actor_period`` steps is collected,
then its updates run; before ``random_steps`` env steps are stored, both levels act uniformly at
random, and until then (and until ``batch_size`` meta-periods are stored) nothing trains.

What the worker sees. ``worker_obs_size`` = n restricts the worker's observation to obs[:n] (the
ant tasks use 29, the ant's own qpos and qvel, leaving the task context - range sensors, the goal's
position - to the manager), so one worker fits tasks whose observations differ past it. Worker
transfer (thesis Ch. 4.5.5): ``frozen_worker`` names a hierarchy run folder; seed
``frozen_worker_seed`` of its final worker (networks, targets and observation statistics, which
the runner loads and passes to ``make_train``) becomes this run's worker, acts on its own policy
from the first step (only the manager explores at random first) and is never updated; the new
manager trains as its variant says (CHER's cooperative term then uses the frozen worker's
critic).

Metrics per iteration: ``env_steps``, ``mean_return`` (env episodes ended in it), the worker's
and manager's ``*_critic_loss``, ``*_q_mean`` and ``*_actor_loss``, ``worker_value`` (mean
r_w + Q_w at the manager's current goals, what dynamic lambda compares with delta), ``lambda``,
``worker_reward`` (mean worker reward of the steps collected) and ``goal_error`` (mean absolute
difference, per goal entry, between the target the goal pointed at and the state reached at each
step: for the traffic tasks the |assigned speed - achieved AV speed| of thesis Fig. 4.6).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from trafjax.hrl import cher, periods
from trafjax.hrl.goals import Goals
from trafjax.hrl.levels import HierarchyState, Levels, manager_update
from trafjax.rl import networks as nets
from trafjax.rl import replay
from trafjax.rl.actions import box_bounds
from trafjax.rl.normalize import RunningStats
from trafjax.rl.optim import adam
from trafjax.rl.rollout import mean_episode_return, training_env
from trafjax.rl.td3_learner import POLYAK_RATE, TD3, learn_when
from trafjax.rl.trainer import (
    StepBudget,
    Trainer,
    check_config_type,
    copy_tree,
    hyperparameters,
)
from trafjax.validation import (
    FINITE,
    FRACTION,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    ValidationError,
    checked,
    fail,
)

Variant = Literal["hrl", "cher", "hiro", "hac"]


@dataclasses.dataclass(frozen=True)
class HierarchyConfig(StepBudget):
    """Settings of the hierarchy, each with its valid range (checked on construction); defaults
    are the thesis's (Ch. 4.10: TD3 as used for CHER, and the hierarchy's schedule). Floats are
    traced hyperparameters; the rest is static. Noise scales are in half-ranges of the action (goal)
    box, at both levels."""

    variant: Variant = "hrl"
    total_steps: int = checked(1_000_000, POSITIVE_INT, "env steps")  # all envs, whole iterations
    num_envs: int = checked(1, POSITIVE_INT)
    steps_per_iter: int = checked(1_000, POSITIVE_INT, "steps per env")  # per iteration
    meta_period: int = checked(10, POSITIVE_INT, "env steps")  # k: per manager decision
    relative_goals: bool = False  # h(s, g, s') = s + g - s' (ant); absolute for traffic
    random_steps: int = checked(10_000, NON_NEGATIVE_INT, "env steps")  # uniform goals, actions
    buffer_size: int = checked(200_000, POSITIVE_INT, "worker steps")  # // meta_period periods
    batch_size: int = checked(128, POSITIVE_INT)
    gamma: float = checked(0.99, FRACTION)  # per env step (worker), per meta-period (manager)
    tau: float = checked(5e-3, POLYAK_RATE)
    actor_lr: float = checked(3e-4, POSITIVE)
    critic_lr: float = checked(3e-4, POSITIVE)
    policy_delay: int = checked(2, POSITIVE_INT)  # worker critic updates per worker actor update
    manager_critic_period: int = checked(10, POSITIVE_INT, "env steps")  # per critic update
    manager_actor_period: int = checked(20, POSITIVE_INT, "env steps")  # per actor update
    target_noise: float = checked(0.2, NON_NEGATIVE)
    target_noise_clip: float = checked(0.5, NON_NEGATIVE)
    exploration_noise: float = checked(0.1, NON_NEGATIVE)
    manager_reward_scale: float = checked(1.0, POSITIVE)  # Ant Gather 10, Maze 0.1, traffic 1
    cooperative_gain: float = checked(0.01, NON_NEGATIVE)  # CHER's fixed lambda (0: plain HRL)
    dynamic_lambda: bool = False  # CHER: train log-lambda towards worker value ``delta``
    delta: float = checked(0.0, FINITE)  # target of r_w + Q_w for dynamic lambda
    lambda_lr: float = checked(3e-4, POSITIVE)
    subgoal_testing_rate: float = checked(0.3, FRACTION)  # HAC: P(keep the original transition)
    hiro_candidates: int = checked(10, Range(2, integer=True))  # the original and achieved goal
    huber: bool = True
    normalize_obs: bool = True  # running mean / std of observations at both levels' inputs
    worker_obs_size: int = checked(0, NON_NEGATIVE_INT)  # worker sees obs[:n] (0: all); ant: 29
    frozen_worker: str = ""  # a hierarchy run folder: its final worker is loaded and not trained
    frozen_worker_seed: int = checked(0, NON_NEGATIVE_INT)  # that run's seed (Ch. 4.5.5)
    actor_hidden: tuple[int, ...] = checked((256, 256), POSITIVE_INT, "units")
    critic_hidden: tuple[int, ...] = checked((256, 256), POSITIVE_INT, "units")
    activation: nets.Activation = "relu"
    matmul: nets.MatmulPrecision = "float32"  # "bfloat16": bf16 matmul inputs, f32 accumulation

    def check(self) -> None:
        super().check()
        if self.dynamic_lambda and self.variant != "cher":
            raise ValidationError(f"dynamic_lambda needs variant = 'cher', got variant = "
                                  f"{self.variant!r}")
        unit = self.manager_actor_period
        for name in ("meta_period", "manager_critic_period", "policy_delay"):
            if unit % getattr(self, name):
                raise fail("manager_actor_period", unit,
                           f"a multiple of {name} = {getattr(self, name)}")
        if self.steps_per_iter % unit:
            raise fail("steps_per_iter", self.steps_per_iter,
                       f"a multiple of manager_actor_period = {unit}")
        if self.capacity < self.num_envs * unit // self.meta_period:
            raise fail("buffer_size", self.buffer_size,
                       f">= num_envs * manager_actor_period = {self.num_envs * unit} worker "
                       "steps (one unit of collected meta-periods)")

    @property
    def capacity(self) -> int:
        """Meta-periods the buffer holds."""
        return self.buffer_size // self.meta_period


RELABEL: dict[str, periods.Relabel] = {"hrl": "none", "cher": "none", "hiro": "hiro",
                                       "hac": "hac"}
LEARNED = ("manager", "worker", "log_lambda", "lambda_opt", "key")  # what updates change


def check_worker_fits(worker, expected, config: HierarchyConfig, goals: Goals,
                      act_dim: int) -> None:
    """Raise ``ValueError`` unless the loaded ``worker`` has the structure and shapes of
    ``expected`` (this task's fresh worker, as ``jax.eval_shape`` gives it)."""
    shapes = lambda t: jax.tree.map(lambda x: x.shape, t)  # noqa: E731
    if jax.tree.structure(worker) != jax.tree.structure(expected) or (
            shapes(worker) != shapes(expected)):
        raise ValueError(f"the worker of {config.frozen_worker} does not fit this task: it must "
                         f"see {goals.worker_obs_dim} observation entries and {goals.dim} goal "
                         f"entries and act in {act_dim} dims with the same networks (set "
                         "worker_obs_size to the observation part both tasks share)")


def fresh_worker(worker_td3: TD3, goals: Goals, act_dim: int, key, hp):
    """A new worker (``TD3Learner`` on inputs of the worker's observation entries and a goal,
    actions (act_dim,)) and its observation statistics (worker_obs_dim,)."""
    return (worker_td3.init(jax.random.split(key), goals.worker_obs_dim + goals.dim, act_dim,
                            hp["actor_lr"], hp["critic_lr"]),
            RunningStats.create(goals.worker_obs_dim))


def init_state(levels: Levels, config: HierarchyConfig, obs_dim: int, frozen_worker, key,
               hparams) -> HierarchyState:
    """The state a seed starts from: a fresh manager, the worker (``frozen_worker`` where
    ``config.frozen_worker`` is set, else fresh), log-lambda (log ``cooperative_gain``, or
    ``cher.INITIAL_LOG_LAMBDA`` for dynamic lambda) and its Adam, an empty buffer and reset
    envs; observations (obs_dim,)."""
    goals, act_dim = levels.goals, levels.act_low.shape[0]
    k_manager, k_worker, k_env, key = jax.random.split(key, 4)
    manager = levels.manager.init(jax.random.split(k_manager), obs_dim, goals.dim,
                                  hparams["actor_lr"], hparams["critic_lr"])
    worker, worker_stats = (jax.tree.map(jnp.asarray, frozen_worker) if config.frozen_worker
                            else fresh_worker(levels.worker, goals, act_dim, k_worker, hparams))
    log_lambda = jnp.log(jnp.asarray(hparams["cooperative_gain"], jnp.float32))
    if config.dynamic_lambda:
        log_lambda = jnp.full((), cher.INITIAL_LOG_LAMBDA, jnp.float32)
    obs, env_state = levels.venv.reset(k_env, levels.env_params)
    buffer = periods.init_buffer(config.capacity, config.meta_period, obs_dim, act_dim,
                                 goals.dim)
    return HierarchyState(manager, worker, log_lambda, adam(hparams["lambda_lr"]).init(
        log_lambda), buffer, RunningStats.create(obs_dim), worker_stats, env_state, obs, key,
        jnp.zeros((), jnp.int32), copy_tree(hparams))


def store_periods(state: HierarchyState, items, tr, config: HierarchyConfig,
                  goals: Goals) -> HierarchyState:
    """``state`` with one unit's collected periods ``items`` (leaves (periods, num_envs, ...))
    added to the buffer, the unit's observations (``tr``: a ``Transition`` with leaves
    (periods, k, num_envs, ...)) merged into the statistics (``normalize_obs``; the worker's
    part too unless it is frozen), and ``env_steps`` advanced."""
    items = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), items)
    obs_stats, worker_stats = state.obs_stats, state.worker_stats
    if config.normalize_obs:
        obs_stats = obs_stats.update(tr.obs)
        if not config.frozen_worker:  # the worker's part of the same statistics
            worker_stats = obs_stats.head(goals.worker_obs_dim)
    return state.replace(buffer=replay.add_batch(state.buffer, items), obs_stats=obs_stats,
                         worker_stats=worker_stats,
                         env_steps=state.env_steps + config.manager_actor_period * config.num_envs)


def unit_updates(levels: Levels, sampler: periods.PeriodSampler, config: HierarchyConfig,
                 state: HierarchyState):
    """The updates of one unit: the worker's (none for a frozen worker), then the manager's.
    -> (state, metrics: ``worker_*`` (a trained worker), ``manager_*``, ``worker_value``,
    ``lambda``)."""
    hp, metrics, unit_steps = state.hparams, {}, config.manager_actor_period
    if not config.frozen_worker:
        worker, key, info = levels.worker.delayed_updates(
            state.worker, state.key, lambda k: (levels.worker_batch(state, sampler.worker(
                state.buffer, k, hp["subgoal_testing_rate"])), ()),
            unit_steps // config.policy_delay, config.policy_delay, hp)
        state = state.replace(worker=worker, key=key)
        metrics = {"worker_" + n: jnp.mean(v) for n, v in info.items()}

    def sample(k):
        worker_policy = lambda o, g: levels.worker_action(state, o, g)  # noqa: E731
        batch, worker_step = sampler.manager(state.buffer, k, worker_policy,
                                             hp["subgoal_testing_rate"])
        return levels.manager_batch(state, batch), worker_step

    state, manager_metrics = manager_update(
        levels, state, sample, unit_steps // config.manager_critic_period,
        config.variant == "cher", config.dynamic_lambda)
    return state, {**metrics, **manager_metrics}


def collection_metrics(step: dict) -> dict:
    """``worker_reward`` and ``goal_error``: the means of ``step``'s ``r_w`` and ``goal_error``
    (leaves (periods, k, num_envs), ``Levels.collect_period``) over its valid steps."""
    valid = step["valid"].astype(jnp.float32)
    return {"worker_reward": jnp.sum(step["r_w"] * valid) / jnp.sum(valid),
            "goal_error": jnp.sum(step["goal_error"] * valid) / jnp.sum(valid)}


def make_train(config: HierarchyConfig, env, env_params, frozen_worker=None) -> Trainer:
    """The hierarchy of ``config.variant`` on the ``GoalEnv`` ``env``, stepped as
    ``training_env(env, config.num_envs)``; -> a ``Trainer`` over ``HierarchyState``.
    ``frozen_worker``: the (``TD3Learner``, ``RunningStats``) of the run ``config.frozen_worker``
    names, as ``runner.load_frozen_worker`` loads it (needed exactly when that is set)."""
    check_config_type(config, HierarchyConfig)
    goals = Goals.of_env(env, env_params, config.relative_goals, config.worker_obs_size)
    act_low, act_high = box_bounds(env.action_space(env_params))
    obs_dim, act_dim = env.observation_space(env_params).shape[0], act_low.shape[0]
    worker_td3, manager_td3 = TD3.mlp(act_dim, config), TD3.mlp(goals.dim, config)
    levels = Levels(goals, manager_td3, worker_td3, training_env(env, config.num_envs),
                    env_params, act_low, act_high, config.meta_period, config.normalize_obs)
    sampler = periods.PeriodSampler(goals, config.batch_size, RELABEL[config.variant],
                                    config.hiro_candidates)
    frozen, unit_steps = bool(config.frozen_worker), config.manager_actor_period
    if frozen:
        if frozen_worker is None:
            raise ValueError(f"frozen_worker = {config.frozen_worker!r}: pass that run's worker "
                             "as make_train's frozen_worker (runner.load_frozen_worker)")
        check_worker_fits(frozen_worker, jax.eval_shape(
            lambda k, hp: fresh_worker(worker_td3, goals, act_dim, k, hp),
            jax.random.PRNGKey(0), hyperparameters(config)), config, goals, act_dim)

    def init(key, hparams):
        return init_state(levels, config, obs_dim, frozen_worker, key, hparams)

    def unit(state: HierarchyState, _):
        """Collect ``manager_actor_period`` steps of every env, store them, then update."""
        uniform = state.env_steps < config.random_steps
        (env_state, obs, key), (items, tr, step) = jax.lax.scan(
            lambda c, _: levels.collect_period(state, c, uniform, uniform & (not frozen)),
            (state.env_state, state.obs, state.key), None,
            length=unit_steps // config.meta_period)
        state = store_periods(state.replace(env_state=env_state, obs=obs, key=key), items, tr,
                              config, goals)

        def learn_fields(fields):
            s, info = unit_updates(levels, sampler, config, state.replace(**fields))
            return {f: getattr(s, f) for f in LEARNED}, info

        started = ((state.env_steps >= config.random_steps)
                   & (state.buffer.size >= config.batch_size))
        fields, info = learn_when(started, learn_fields, {f: getattr(state, f) for f in LEARNED})
        return state.replace(**fields), (tr, {**info, **collection_metrics(step)})

    def iteration(state: HierarchyState):
        state, (tr, info) = jax.lax.scan(unit, state, None,
                                         length=config.steps_per_iter // unit_steps)
        metrics = {name: jnp.nanmean(v) for name, v in info.items()}  # NaN: no update yet
        metrics["env_steps"] = state.env_steps
        metrics["mean_return"] = mean_episode_return(tr)
        return state, metrics

    return Trainer(init, iteration, levels.policy, config.num_iterations,
                   config.steps_per_iteration, hyperparameters(config))
