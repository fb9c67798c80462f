"""Twin Delayed DDPG (TD3; Fujimoto, van Hoof and Meger 2018) as one compiled loop.

``make_train(TD3Config(...), env, env_params)`` returns a ``Trainer``; ``trainer(key)`` trains.
Float fields of the config are traced hyperparameters (``trainer.init(key, hparams)``).

The learner (networks, targets, optimiser states; targets, losses, the delayed update,
exploration) is ``trafjax.rl.td3_learner``, which the hierarchy's two levels use too; this module
is the flat algorithm around it: one replay buffer of transitions and the collect / update
schedule. ``td3_targets`` and ``critic_loss``, TD3's formulas, are exported here from there.
Actions live in [-1, 1] inside the learner and the replay buffer and are mapped to the env's box
by ``scale_action`` only when stepping the env, so every noise scale is in units of the
half-range of the action box.

One iteration is ``steps_per_iter`` steps of the ``num_envs`` envs. They run in *units*: collect
``train_freq * u`` steps with exploration noise, add them to the buffer, then ``gradient_steps * u``
gradient steps, where ``u`` is the smallest number of phases whose gradient steps are a multiple of
``policy_delay``; the delay is then a static schedule (each group of ``policy_delay`` critic
updates ends with one actor and target update), not a traced branch. Until ``random_steps`` env
steps are stored, actions are uniform over the box and no gradient steps run; from the unit that
reaches it on, actions are the actor's plus Gaussian noise and every unit trains. Metrics per
iteration: ``env_steps``, ``mean_return`` (episodes that ended in it, NaN if none), and the means
of ``critic_loss``, ``q_mean`` and ``actor_loss`` over its updates (NaN before the first).

The replay buffer is the only large part of ``TD3State`` and is held once: jit ``iteration`` (or a
chunk of them) with ``donate_argnums`` so XLA updates it in place instead of copying it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.rl import networks as nets
from trafjax.rl import replay
from trafjax.rl.actions import box_bounds, scale_action
from trafjax.rl.normalize import RunningStats, observation_normalizer
from trafjax.rl.rollout import collect, mean_episode_return, training_env
from trafjax.rl.td3_learner import POLYAK_RATE, TD3, TD3Learner, explore, learn_when
from trafjax.rl.td3_learner import critic_loss as critic_loss  # TD3's formulas, exported
from trafjax.rl.td3_learner import td3_targets as td3_targets
from trafjax.rl.trainer import (
    StepBudget,
    Trainer,
    check_config_type,
    copy_tree,
    hyperparameters,
)
from trafjax.validation import (
    FRACTION,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    checked,
    fail,
)


@dataclasses.dataclass(frozen=True)
class TD3Config(StepBudget):
    """TD3 settings, each with its valid range (checked on construction); defaults are those of
    TD3 as used for CHER (thesis Ch. 4.10), with one gradient step per env step. Floats are traced
    hyperparameters; the rest is static. Noise scales are in half-ranges of the action box."""

    total_steps: int = checked(1_000_000, POSITIVE_INT, "env steps")  # all envs, whole iterations
    num_envs: int = checked(1, POSITIVE_INT)
    steps_per_iter: int = checked(1_000, POSITIVE_INT, "steps per env")  # per iteration
    train_freq: int = checked(1, POSITIVE_INT, "steps per env")  # between gradient phases
    gradient_steps: int = checked(1, POSITIVE_INT)  # per phase (num_envs * train_freq env steps)
    random_steps: int = checked(10_000, NON_NEGATIVE_INT, "env steps")  # uniform actions first
    buffer_size: int = checked(200_000, POSITIVE_INT, "transitions")
    batch_size: int = checked(128, POSITIVE_INT, "transitions")
    gamma: float = checked(0.99, FRACTION)
    tau: float = checked(5e-3, POLYAK_RATE)
    actor_lr: float = checked(3e-4, POSITIVE)
    critic_lr: float = checked(3e-4, POSITIVE)
    policy_delay: int = checked(2, POSITIVE_INT)  # critic updates per actor and target update
    target_noise: float = checked(0.2, NON_NEGATIVE)  # target policy smoothing std (0: none)
    target_noise_clip: float = checked(0.5, NON_NEGATIVE)
    exploration_noise: float = checked(0.1, NON_NEGATIVE)  # Gaussian std
    reward_scale: float = checked(1.0, POSITIVE)  # rewards are multiplied by this for the targets
    huber: bool = True  # Huber (delta 1) critic loss, else squared error
    actor_hidden: tuple[int, ...] = checked((256, 256), POSITIVE_INT, "units")
    critic_hidden: tuple[int, ...] = checked((256, 256), POSITIVE_INT, "units")
    activation: nets.Activation = "relu"
    matmul: nets.MatmulPrecision = "float32"  # "bfloat16": bf16 matmul inputs, f32 accumulation
    normalize_obs: bool = False

    def check(self) -> None:
        super().check()
        if self.steps_per_iter % self.unit_steps:
            raise fail("steps_per_iter", self.steps_per_iter,
                       f"a multiple of {self.unit_steps} (train_freq times the phases per "
                       "policy_delay)")
        if self.num_envs * self.unit_steps > self.buffer_size:
            raise fail("buffer_size", self.buffer_size,
                       f">= one unit of collected transitions, num_envs * {self.unit_steps} = "
                       f"{self.num_envs * self.unit_steps}")

    @property
    def _phases_per_unit(self) -> int:
        return self.policy_delay // math.gcd(self.policy_delay, self.gradient_steps)

    @property
    def unit_steps(self) -> int:
        """Steps of each env collected per unit."""
        return self.train_freq * self._phases_per_unit

    @property
    def unit_gradient_steps(self) -> int:
        """Gradient steps per unit: a multiple of ``policy_delay``."""
        return self.gradient_steps * self._phases_per_unit


@struct.dataclass
class TD3State:
    learner: TD3Learner
    buffer: replay.ReplayBuffer  # items: see ``replay_item``
    obs_stats: RunningStats
    env_state: object
    obs: jnp.ndarray  # (num_envs, obs_dim)
    key: jnp.ndarray
    env_steps: jnp.ndarray  # () int32, env steps so far over all envs
    hparams: dict

    @property
    def actor(self) -> dict:
        """The policy's parameters."""
        return self.learner.actor


def replay_item(obs, action, reward, terminated, next_obs) -> dict:
    """What TD3 stores per transition: obs and next_obs (..., obs_dim) raw observations, action
    (..., act_dim) in [-1, 1], reward (...,), terminated (...,) as float32 (1: no bootstrap)."""
    return {"obs": obs, "action": action, "reward": reward,
            "terminated": terminated.astype(jnp.float32), "next_obs": next_obs}


def replay_batch(buffer: replay.ReplayBuffer, key, batch_size: int, normalize, reward_scale):
    """``batch_size`` stored transitions (``replay_item``) as the learner's batch: obs and
    next_obs (B, obs_dim) mapped to network inputs by ``normalize``, rewards (B,) times
    ``reward_scale``."""
    batch = replay.sample(buffer, key, batch_size)
    return {"obs": normalize(batch["obs"]), "action": batch["action"],
            "reward": batch["reward"] * reward_scale, "terminated": batch["terminated"],
            "next_obs": normalize(batch["next_obs"])}


def store_transitions(state: TD3State, tr, config: TD3Config) -> TD3State:
    """``state`` with the collected transitions ``tr`` (leaves (unit_steps, num_envs, ...),
    extras {"raw"}) added to the buffer and (``normalize_obs``) to the observation statistics,
    and ``env_steps`` advanced by them."""
    items = replay_item(tr.obs, tr.extras["raw"], tr.reward, tr.terminated, tr.next_obs)
    items = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), items)
    obs_stats = state.obs_stats.update(tr.obs) if config.normalize_obs else state.obs_stats
    return state.replace(buffer=replay.add_batch(state.buffer, items), obs_stats=obs_stats,
                         env_steps=state.env_steps + config.unit_steps * config.num_envs)


def unit_updates(td3: TD3, config: TD3Config, state: TD3State, fields):
    """The unit's gradient steps on ``fields`` = (learner, key), batches from ``state``'s buffer:
    groups of ``policy_delay`` critic updates, each group ending with one actor and target
    update. -> ((learner, key), info with a leading (groups,) axis)."""
    normalize = observation_normalizer(state.obs_stats, config.normalize_obs)

    def sample(key):
        return replay_batch(state.buffer, key, config.batch_size, normalize,
                            state.hparams["reward_scale"]), ()

    learner, key, info = td3.delayed_updates(
        *fields, sample, config.unit_gradient_steps // config.policy_delay, config.policy_delay,
        state.hparams)
    return (learner, key), info


def make_train(config: TD3Config, env, env_params) -> Trainer:
    """TD3 on ``env`` (observations (obs_dim,), a bounded Box of actions (act_dim,)), stepped as
    ``training_env(env, config.num_envs)``; -> a ``Trainer`` over ``TD3State``."""
    check_config_type(config, TD3Config)
    venv = training_env(env, config.num_envs)
    space = env.action_space(env_params)
    low, high = box_bounds(space)
    act_dim, obs_dim = space.shape[0], env.observation_space(env_params).shape[0]
    td3 = TD3.mlp(act_dim, config)

    def init(key, hparams):
        keys = jax.random.split(key, 4)  # actor, critics, env, the state's key
        learner = td3.init(keys[:2], obs_dim, act_dim, hparams["actor_lr"], hparams["critic_lr"])
        k_env, key = keys[2], keys[3]
        obs, env_state = venv.reset(k_env, env_params)
        obs0, act0 = jnp.zeros((obs_dim,)), jnp.zeros((act_dim,))
        example = replay_item(obs0, act0, jnp.zeros(()), jnp.zeros((), bool), obs0)
        return TD3State(learner, replay.init(example, config.buffer_size),
                        RunningStats.create(obs_dim), env_state, obs, key,
                        jnp.zeros((), jnp.int32), copy_tree(hparams))

    def unit(state: TD3State, _):
        """Collect ``unit_steps`` steps of every env, store them, then the gradient steps."""
        uniform = state.env_steps < config.random_steps
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)

        def act(k, obs):
            raw = explore(k, td3.act(state.learner, normalize(obs)), uniform,
                          state.hparams["exploration_noise"])
            return scale_action(raw, low, high), {"raw": raw}

        env_state, obs, key, tr = collect(venv, env_params, state.env_state, state.obs,
                                          state.key, act, config.unit_steps)
        state = store_transitions(state.replace(env_state=env_state, obs=obs, key=key), tr, config)
        started = ((state.env_steps >= config.random_steps)
                   & (state.buffer.size >= config.batch_size))
        (learner, key), info = learn_when(started, lambda f: unit_updates(td3, config, state, f),
                                          (state.learner, state.key))
        return state.replace(learner=learner, key=key), (tr, info)

    def iteration(state: TD3State):
        state, (tr, info) = jax.lax.scan(unit, state, None,
                                         length=config.steps_per_iter // config.unit_steps)
        metrics = {k: jnp.nanmean(v) for k, v in info.items()}  # NaN: no update yet
        metrics["env_steps"] = state.env_steps
        metrics["mean_return"] = mean_episode_return(tr)
        return state, metrics

    def policy(state: TD3State):
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
        return lambda obs: scale_action(td3.act(state.learner, normalize(obs)), low, high)

    return Trainer(init, iteration, policy, config.num_iterations, config.steps_per_iteration,
                   hyperparameters(config))
