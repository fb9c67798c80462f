"""A two-level goal-conditioned hierarchy (thesis Ch. 4) trained as one compiled loop: HRL, CHER
(fixed or dynamic lambda), HIRO and HAC.

``make_train(HierarchyConfig(variant="cher"), env, env_params)`` returns a ``Trainer`` like every
flat learner, so the runner, CLI, checkpoints and plots are shared. The env must expose
``goal_indices`` (static: the observation entries a goal covers) and ``goal_space(params)`` (the
``Box`` of a manager action, in goal units).

Structure. Every ``meta_period`` (k) steps the manager picks a goal g from the observation; the
worker acts every step on [obs, goal] (``worker_input``). Goals are absolute (the worker holds g)
or relative (the worker's goal follows h(s, g, s') = s + g - s'). The worker is rewarded by
``goals.worker_reward_absolute`` / ``worker_reward_relative``; the manager by the sum of the k env
rewards (times ``manager_reward_scale``). Both levels are TD3 learners built from the module-level
pieces of ``trafjax.rl.td3`` (targets, critic and actor steps, Polyak); actions and goals are in
[-1, 1] inside each learner and scaled to the env's action box and the goal box when used.
Both levels see observations normalised by running statistics (``normalize_obs``: the traffic
observations hold raw gaps up to 1e4 m, which saturate un-normalised actors), the worker sees its
goal mapped linearly to [-1, 1]; the buffer keeps raw observations, on which all goal arithmetic
(transitions, rewards, relabelling) works.

Hierarchical replay. One buffer of whole meta-periods (``period_item``): the k + 1 observations,
the k worker actions, env rewards and terminations, the manager's goal (in [-1, 1]) and how many
steps belong to the period. When an episode ends inside a period, the remaining steps (which run
in the next episode under a stale goal) are not valid: the worker never samples them and the
manager's transition ends at the episode's end. Worker transitions (s_j, g_j, a_j, r_j, s_{j+1},
g_{j+1}) are rebuilt from a sampled period and step at sampling time, so HAC's hindsight goals and
the worker rewards on them need no second buffer.

Variants (``variant``):

- ``hrl``: each level ascends its own critic (manager actor loss -Q_m(s, pi_m(s)));
- ``cher``: the manager's actor loss adds -lambda [r_w(s_t, g_t, s_{t+1}) + Q_w(s_t, g_t, a_t)]
  differentiated through g_t = goal transition of pi_m(s_0) (``trafjax.hrl.cher``), with lambda
  fixed (``cooperative_gain``) or, with ``dynamic_lambda``, exp(log-lambda) trained by Adam on
  lambda (r_w + Q_w - delta);
- ``hiro``: the manager's goals are relabelled at sampling time to the candidate under which the
  current worker most likely took the stored actions (``goals.hiro_relabel``);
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
``frozen_worker_seed`` of its final worker (networks, targets and observation statistics) becomes
this run's worker, acts on its own policy from the first step (only the manager explores at random
first) and is never updated; the new manager trains as its variant says (CHER's cooperative term
then uses the frozen worker's critic).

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
import numpy as np
import optax
from flax import struct

from trafjax.hrl import cher, goals
from trafjax.rl import networks as nets
from trafjax.rl import replay
from trafjax.rl.actions import box_bounds, scale_action, unscale_action
from trafjax.rl.normalize import RunningStats
from trafjax.rl.optim import adam, stored_adam
from trafjax.rl.rollout import Transition, mean_episode_return, training_env
from trafjax.rl.td3_learner import POLYAK_RATE, TD3, TD3Learner, explore, learn_when
from trafjax.rl.trainer import (
    PolicyWithMemory,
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
    are the thesis's (parameters.md, "TD3 as used for CHER" and "Hierarchy"). Floats are traced
    hyperparameters; the rest is static. Noise scales are in half-ranges of the action (goal)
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


@struct.dataclass
class HierarchyState:
    manager: TD3Learner
    worker: TD3Learner
    log_lambda: jnp.ndarray  # () CHER's log-lambda (constant unless dynamic_lambda)
    lambda_opt: optax.OptState
    buffer: replay.ReplayBuffer  # items: see ``period_item`` (raw observations)
    obs_stats: RunningStats  # of the observations collected so far (the manager's inputs)
    worker_stats: RunningStats  # obs_stats of the worker's entries (a frozen worker's own)
    env_state: object
    obs: jnp.ndarray  # (num_envs, obs_dim)
    key: jnp.ndarray
    env_steps: jnp.ndarray  # () int32, env steps so far over all envs
    hparams: dict


def load_frozen_worker(run_dir: str, seed: int):
    """The final worker ``TD3Learner`` and worker observation statistics of seed ``seed`` of the
    hierarchy run in ``run_dir`` (host arrays)."""
    from trafjax import runner  # the runner builds trainers: imported here, not at module level

    run = runner.load_run(run_dir)
    if run.experiment.algorithm != "hierarchy":
        raise ValueError(f"frozen_worker {run_dir} is a {run.experiment.algorithm} run, not a "
                         "hierarchy run")
    if not 0 <= seed < run.num_seeds:
        raise ValueError(f"frozen_worker_seed {seed} is not a seed of {run_dir} "
                         f"({run.num_seeds} seeds)")
    states = runner.restore_final_states(run, run_dir)
    return jax.tree.map(lambda x: np.asarray(x[seed]), (states.worker, states.worker_stats))


def worker_input(obs, goal):
    """What the worker sees: [obs, goal] (..., obs_dim + goal_dim), both as the networks take
    them (normalised observation, goal scaled to [-1, 1])."""
    return jnp.concatenate([obs, goal], axis=-1)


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


def sample_steps(key, num_valid):
    """One uniform valid step index per period, (B,) int32 in [0, num_valid)."""
    u = jax.random.uniform(key, num_valid.shape)
    return jnp.minimum((u * num_valid).astype(jnp.int32), num_valid - 1)


def take_step(x, j):
    """x (B, T, ...) at per-row step ``j`` (B,) -> (B, ...)."""
    return jnp.take_along_axis(x, j.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)[:, 0]


def make_train(config: HierarchyConfig, env, env_params) -> Trainer:
    """The hierarchy of ``config.variant`` on ``env`` (with ``goal_indices`` and ``goal_space``),
    stepped as ``training_env(env, config.num_envs)``; -> a ``Trainer`` over ``HierarchyState``."""
    check_config_type(config, HierarchyConfig)
    if not hasattr(env, "goal_indices") or not hasattr(env, "goal_space"):
        raise TypeError(f"{type(env).__name__} has no goal_indices / goal_space: the hierarchy "
                        "needs a goal-conditioned env such as ring-hrl-v0")
    venv = training_env(env, config.num_envs)
    idx = tuple(env.goal_indices)
    act_space, goal_space = env.action_space(env_params), env.goal_space(env_params)
    (act_low, act_high), (g_low, g_high) = box_bounds(act_space), box_bounds(goal_space)
    act_dim, goal_dim = act_space.shape[0], goal_space.shape[0]
    obs_dim = env.observation_space(env_params).shape[0]
    worker_obs_dim = config.worker_obs_size or obs_dim
    if worker_obs_dim > obs_dim:
        raise ValueError(f"worker_obs_size {worker_obs_dim} exceeds the observation size {obs_dim}")
    frozen = bool(config.frozen_worker)
    if len(idx) != goal_dim:
        raise ValueError(f"goal_indices has {len(idx)} entries but the goal space {goal_dim}")
    k, relative, variant = config.meta_period, config.relative_goals, config.variant
    actor_net = nets.DeterministicPolicy(config.actor_hidden, act_dim, config.activation)
    goal_net = nets.DeterministicPolicy(config.actor_hidden, goal_dim, config.activation)
    critic_net = nets.QNet(config.critic_hidden, config.activation)
    worker_td3 = TD3(actor_net, critic_net, config.huber)
    manager_td3 = TD3(goal_net, critic_net, config.huber)
    periods_per_unit = config.manager_actor_period // k

    def to_goal(raw):
        return scale_action(raw, g_low, g_high)

    def norm(stats: RunningStats, obs):
        return stats.normalize(obs) if config.normalize_obs else obs

    def worker_in(stats: RunningStats, obs, goal):
        """The worker network's input for a raw observation (its first ``worker_obs_dim``
        entries, normalised by the worker's ``stats``) and a goal in goal units (mapped linearly,
        not clipped, so CHER's gradient passes through it)."""
        return worker_input(norm(stats, obs[..., :worker_obs_dim]),
                            2.0 * (goal - g_low) / (g_high - g_low) - 1.0)

    def worker_reward(obs, goal, next_obs):
        if relative:
            return goals.worker_reward_relative(obs, goal, next_obs, idx)
        return goals.worker_reward_absolute(goal, next_obs, idx)

    def next_goal(obs, goal, next_obs):
        return goals.relative_goal_transition(obs, goal, next_obs, idx) if relative else goal

    def goal_target(meta_obs, goal):
        """The absolute target a goal set at ``meta_obs`` points at."""
        return goals.goal_part(meta_obs, idx) + goal if relative else goal

    def fresh_worker(key, hp):
        return (worker_td3.init(jax.random.split(key), worker_obs_dim + goal_dim, act_dim,
                                hp["actor_lr"], hp["critic_lr"]),
                RunningStats.create(worker_obs_dim))

    if frozen:
        loaded = load_frozen_worker(config.frozen_worker, config.frozen_worker_seed)
        expected = jax.eval_shape(fresh_worker, jax.random.PRNGKey(0),
                                  hyperparameters(config))
        shapes = lambda t: jax.tree.map(lambda x: x.shape, t)  # noqa: E731
        if (jax.tree.structure(loaded) != jax.tree.structure(expected)
                or shapes(loaded) != shapes(expected)):
            raise ValueError(f"the worker of {config.frozen_worker} does not fit this task: it "
                             f"must see {worker_obs_dim} observation entries and {goal_dim} goal "
                             f"entries and act in {act_dim} dims with the same networks "
                             "(set worker_obs_size to the observation part both tasks share)")

    def init(key, hparams):
        k_manager, k_worker, k_env, key = jax.random.split(key, 4)
        manager = manager_td3.init(jax.random.split(k_manager), obs_dim, goal_dim,
                                   hparams["actor_lr"], hparams["critic_lr"])
        worker, worker_stats = (jax.tree.map(jnp.asarray, loaded) if frozen
                                else fresh_worker(k_worker, hparams))
        log_lambda = jnp.log(jnp.asarray(hparams["cooperative_gain"], jnp.float32))
        if config.dynamic_lambda:
            log_lambda = jnp.full((), cher.INITIAL_LOG_LAMBDA, jnp.float32)
        obs, env_state = venv.reset(k_env, env_params)
        example = period_item(jnp.zeros((k + 1, obs_dim)), jnp.zeros((k, act_dim)),
                              jnp.zeros((k,)), jnp.zeros((k,), bool), jnp.ones((k,), bool),
                              jnp.zeros((goal_dim,)))
        return HierarchyState(manager, worker, log_lambda,
                              adam(hparams["lambda_lr"]).init(log_lambda),
                              replay.init(example, config.capacity),
                              RunningStats.create(obs_dim), worker_stats, env_state, obs, key,
                              jnp.zeros((), jnp.int32), copy_tree(hparams))

    # --- acting --------------------------------------------------------------------------------

    def meta_period(state: HierarchyState, carry, _):
        """One meta-period of every env: a goal, then k worker steps. -> (carry, (period items
        (num_envs, ...), Transition (k, num_envs), worker rewards and goal errors (k, num_envs)
        with validity))."""
        env_state, obs, key = carry
        hp, uniform = state.hparams, state.env_steps < config.random_steps
        key, k_goal = jax.random.split(key)
        stats = state.obs_stats
        raw_goal = explore(k_goal, manager_td3.act(state.manager, norm(stats, obs)), uniform,
                           hp["exploration_noise"])
        meta_obs, goal0 = obs, to_goal(raw_goal)

        def worker_step(c, _):
            env_state, obs, goal, alive, key = c
            key, k_act, k_env = jax.random.split(key, 3)
            raw = explore(k_act, worker_td3.act(state.worker,
                                                worker_in(state.worker_stats, obs, goal)),
                          uniform & (not frozen), hp["exploration_noise"])  # frozen: its skills
            nobs, env_state, reward, term, trunc, info = venv.step(
                k_env, env_state, scale_action(raw, act_low, act_high), env_params)
            final = info["final_obs"]
            tr = Transition(obs, raw, reward, term, trunc, final, None,
                            info["returned_episode_return"], info["returned_episode"])
            error = jnp.mean(jnp.abs(goal_target(meta_obs, goal0) - goals.goal_part(final, idx)),
                             -1)
            step = {"r_w": worker_reward(obs, goal, final), "goal_error": error, "valid": alive}
            return (env_state, nobs, next_goal(obs, goal, final), alive & ~(term | trunc),
                    key), (tr, step)

        alive = jnp.ones((config.num_envs,), bool)
        (env_state, obs, _, _, key), (tr, step) = jax.lax.scan(
            worker_step, (env_state, obs, goal0, alive, key), None, length=k)
        swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  (k, N, ...) -> (N, k, ...)
        observations = jax.vmap(period_observations)(swap(tr.obs), swap(tr.next_obs),
                                                     swap(step["valid"]))
        items = jax.vmap(period_item)(observations, swap(tr.action), swap(tr.reward),
                                      swap(tr.terminated), swap(step["valid"]), raw_goal)
        return (env_state, obs, key), (items, tr, step)

    # --- sampling ------------------------------------------------------------------------------

    def worker_batch(state: HierarchyState, key):
        """Worker transitions rebuilt from sampled periods (HAC: hindsight goals)."""
        k_periods, k_step, k_hindsight = jax.random.split(key, 3)
        p = replay.sample(state.buffer, k_periods, config.batch_size)
        j = sample_steps(k_step, p["num_valid"])
        held = jax.vmap(lambda o, g: goals.goal_sequence(o, g, idx, relative))(
            p["obs"], to_goal(p["goal"]))
        if variant == "hac":
            hindsight = jax.vmap(lambda o: goals.hindsight_goals(o, idx, relative))(p["obs"])
            relabel = jax.random.uniform(k_hindsight, (config.batch_size,)) >= state.hparams[
                "subgoal_testing_rate"]
            held = jnp.where(relabel[:, None, None], hindsight, held)
        obs, next_obs = take_step(p["obs"], j), take_step(p["obs"], j + 1)
        goal = take_step(held, j)
        stats = state.worker_stats
        return {"obs": worker_in(stats, obs, goal), "action": take_step(p["action"], j),
                "reward": worker_reward(obs, goal, next_obs),
                "terminated": take_step(p["terminated"], j),
                "next_obs": worker_in(stats, next_obs, next_goal(obs, goal, next_obs))}

    def worker_policy_of(state: HierarchyState):
        return lambda o, g: actor_net.apply(state.worker.actor, worker_in(state.worker_stats, o, g))

    def manager_batch(state: HierarchyState, key):
        """Manager transitions of sampled periods (HIRO / HAC relabel the goal; observations
        normalised), and one valid worker step per period (raw) for CHER's cooperative term."""
        k_periods, k_step, k_relabel = jax.random.split(key, 3)
        p = replay.sample(state.buffer, k_periods, config.batch_size)
        raw_goal = p["goal"]
        if variant == "hiro":
            mask = jnp.arange(k)[None] < p["num_valid"][:, None]
            relabelled = jax.vmap(lambda kk, o, a, g, m: goals.hiro_relabel(
                kk, worker_policy_of(state), o, a, g, idx, g_low, g_high, 1.0,
                config.hiro_candidates, relative, m))(
                jax.random.split(k_relabel, config.batch_size), p["obs"], p["action"],
                to_goal(raw_goal), mask)
            raw_goal = unscale_action(relabelled, g_low, g_high)
        elif variant == "hac":
            achieved = jax.vmap(lambda o: goals.achieved_goal(o, idx, relative))(p["obs"])
            relabel = jax.random.uniform(k_relabel, (config.batch_size,)) >= state.hparams[
                "subgoal_testing_rate"]
            raw_goal = jnp.where(relabel[:, None], unscale_action(achieved, g_low, g_high),
                                 raw_goal)
        j = sample_steps(k_step, p["num_valid"])
        meta_obs = p["obs"][:, 0]
        transitions = {"obs": norm(state.obs_stats, meta_obs), "action": raw_goal,
                       "reward": p["manager_reward"], "terminated": p["manager_terminated"],
                       "next_obs": norm(state.obs_stats, p["obs"][:, -1])}
        worker_step = {"meta_obs": meta_obs, "obs": take_step(p["obs"], j),
                       "next_obs": take_step(p["obs"], j + 1),
                       "action": take_step(p["action"], j)}
        return transitions, worker_step

    # --- learning ------------------------------------------------------------------------------

    def worker_group(state: HierarchyState, _):
        """``policy_delay`` worker critic updates, then one actor and target update."""
        worker, key, info, _ = worker_td3.update(
            state.worker, state.key, lambda k: (worker_batch(state, k), ()), config.policy_delay,
            state.hparams)
        return state.replace(worker=worker, key=key), {"worker_" + n: v for n, v in info.items()}

    def manager_update(state: HierarchyState):
        """The manager's critic updates of one unit, then its actor (CHER: cooperative) update,
        its targets and (dynamic lambda) log-lambda."""
        hp = state.hparams

        def sample(k):
            batch, worker_step = manager_batch(state, k)
            return {**batch, "reward": batch["reward"] * hp["manager_reward_scale"]}, worker_step

        stats = state.obs_stats  # the closures take raw observations (CHER's goal transition)
        q1_w = worker_td3.q1(state.worker)
        worker_q = lambda o, g, a: q1_w(worker_in(state.worker_stats, o, g), a)  # noqa: E731
        policy = lambda params, o: to_goal(goal_net.apply(params, norm(stats, o)))  # noqa: E731
        lam = jnp.exp(state.log_lambda)

        def cooperative(q1_m, batch):
            manager_q = lambda o, g: q1_m(norm(stats, o), unscale_action(g, g_low, g_high))  # noqa: E731
            return lambda p: cher.manager_actor_loss(p, policy, manager_q, worker_q, batch, lam,
                                                     idx, relative)

        manager, key, info, batch = manager_td3.update(
            state.manager, state.key, sample,
            config.manager_actor_period // config.manager_critic_period, hp,
            cooperative if variant == "cher" else None)
        value = cher.cooperative_term(policy(manager.actor, batch["meta_obs"]), batch, worker_q,
                                      idx, relative)
        log_lambda, lambda_opt = state.log_lambda, state.lambda_opt
        if config.dynamic_lambda:
            log_lambda, lambda_opt = cher.update_log_lambda(
                log_lambda, lambda_opt, value, hp["delta"], stored_adam(lambda_opt))
        state = state.replace(manager=manager, key=key, log_lambda=log_lambda,
                              lambda_opt=lambda_opt)
        info = {"manager_" + name: jnp.mean(v) for name, v in info.items()}
        lam = jnp.exp(log_lambda) if variant == "cher" else jnp.zeros(())
        return state, {**info, "worker_value": jnp.mean(value), "lambda": lam}

    def learn_unit(state: HierarchyState):
        """The updates of one unit: the worker's (none for a frozen worker), then the manager's."""
        worker_info = {}
        if not frozen:
            state, worker_info = jax.lax.scan(
                worker_group, state, None,
                length=config.manager_actor_period // config.policy_delay)
        state, manager_info = manager_update(state)
        return state, {**{n: jnp.mean(v) for n, v in worker_info.items()}, **manager_info}

    LEARNED = ("manager", "worker", "log_lambda", "lambda_opt", "key")

    def learned(state):
        return {f: getattr(state, f) for f in LEARNED}

    def unit(state: HierarchyState, _):
        """Collect ``manager_actor_period`` steps of every env, store them, then update."""
        (env_state, obs, key), (items, tr, step) = jax.lax.scan(
            lambda c, x: meta_period(state, c, x), (state.env_state, state.obs, state.key), None,
            length=periods_per_unit)
        items = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), items)
        obs_stats, worker_stats = state.obs_stats, state.worker_stats
        if config.normalize_obs:
            obs_stats = obs_stats.update(tr.obs)
            if not frozen:  # the worker's part of the same statistics
                worker_stats = obs_stats.head(worker_obs_dim)
        state = state.replace(buffer=replay.add_batch(state.buffer, items), obs_stats=obs_stats,
                              worker_stats=worker_stats,
                              env_state=env_state,
                              obs=obs, key=key,
                              env_steps=state.env_steps + config.manager_actor_period
                              * config.num_envs)

        def learn(fields):
            s, info = learn_unit(state.replace(**fields))
            return learned(s), info

        started = ((state.env_steps >= config.random_steps)
                   & (state.buffer.size >= config.batch_size))
        fields, info = learn_when(started, learn, learned(state))
        valid = step["valid"].astype(jnp.float32)
        collected = {"worker_reward": jnp.sum(step["r_w"] * valid) / jnp.sum(valid),
                     "goal_error": jnp.sum(step["goal_error"] * valid) / jnp.sum(valid)}
        return state.replace(**fields), (tr, {**info, **collected})

    def iteration(state: HierarchyState):
        state, (tr, info) = jax.lax.scan(unit, state, None,
                                         length=config.steps_per_iter
                                         // config.manager_actor_period)
        metrics = {name: jnp.nanmean(v) for name, v in info.items()}  # NaN: no update yet
        metrics["env_steps"] = state.env_steps
        metrics["mean_return"] = mean_episode_return(tr)
        return state, metrics

    def policy(state: HierarchyState) -> PolicyWithMemory:
        """The deterministic hierarchy: the manager's goal every k steps (carried by the goal
        transition in between), the worker's action every step. Memory: (goal (goal_dim,), steps
        since the goal was set, the observation it was set at)."""

        def manager_goal(obs):
            return to_goal(goal_net.apply(state.manager.actor, norm(state.obs_stats, obs)))

        def init_memory(obs):
            return manager_goal(obs), jnp.zeros((), jnp.int32), obs

        def step(memory, obs):
            goal, t, prev_obs = memory
            held = next_goal(prev_obs, goal, obs)
            goal = jnp.where(t % k == 0, manager_goal(obs), held)
            action = scale_action(worker_td3.act(state.worker,
                                                 worker_in(state.worker_stats, obs, goal)),
                                  act_low, act_high)
            return action, (goal, t + 1, obs)

        return PolicyWithMemory(init_memory, step)

    return Trainer(init, iteration, policy, config.num_iterations, config.steps_per_iteration,
                   hyperparameters(config))
