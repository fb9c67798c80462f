"""Twin Delayed DDPG (TD3; Fujimoto, van Hoof and Meger 2018) as one compiled loop.

``make_train(TD3Config(...), env, env_params)`` returns a ``Trainer``; ``trainer(key)`` trains.
Float fields of the config are traced hyperparameters (``trainer.init(key, hparams)``).

Actions live in [-1, 1] inside the learner (actor output, replay buffer, critic input, noise) and
are mapped to the env's box by ``scale_action`` only when stepping the env, so every noise scale
is in units of the half-range of the action box. The pieces (``td3_targets``, ``critic_loss``,
``actor_loss``, ``update_critic``, ``update_actor``, ``polyak``) are module-level pure functions
of arrays and apply functions, for reuse by the hierarchical learners (a manager and a
goal-conditioned worker are two TD3 learners on their own observations and buffers).

Twin critics are one pytree of stacked parameters (leading axis 2) evaluated with ``jax.vmap``,
so both share one optimiser state and their first layers fuse into one matmul.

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
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from trafjax.envs.base import any_across_replicas
from trafjax.rl import networks as nets
from trafjax.rl import replay
from trafjax.rl.normalize import RunningStats
from trafjax.rl.rollout import collect, mean_episode_return, training_env
from trafjax.rl.trainer import StepBudget, Trainer, check_config_type, hyperparameters
from trafjax.validation import (
    FRACTION,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    checked,
    fail,
)

NUM_CRITICS = 2


POLYAK_RATE = Range(0.0, 1.0, low_open=True)
"""Target-network Polyak rate: 1 copies the online networks, 0 would never move the targets."""


@dataclasses.dataclass(frozen=True)
class TD3Config(StepBudget):
    """TD3 settings, each with its valid range (checked on construction); defaults are those of
    TD3 as used for CHER (parameters.md), with one gradient step per env step. Floats are traced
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
    actor: dict
    critic: dict  # twin critics: every leaf has a leading axis of NUM_CRITICS
    target_actor: dict
    target_critic: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    buffer: replay.ReplayBuffer  # items: see ``replay_item``
    obs_stats: RunningStats
    env_state: object
    obs: jnp.ndarray  # (num_envs, obs_dim)
    key: jnp.ndarray
    env_steps: jnp.ndarray  # () int32, env steps so far over all envs
    hparams: dict


def replay_item(obs, action, reward, terminated, next_obs) -> dict:
    """What TD3 stores per transition: obs and next_obs (..., obs_dim) raw observations, action
    (..., act_dim) in [-1, 1], reward (...,), terminated (...,) as float32 (1: no bootstrap)."""
    return {"obs": obs, "action": action, "reward": reward,
            "terminated": terminated.astype(jnp.float32), "next_obs": next_obs}


def twin_q(critic_net, params, obs, action):
    """Q_i(obs, action) of every critic of stacked ``params`` -> (NUM_CRITICS, ...)."""
    return jax.vmap(critic_net.apply, in_axes=(0, None, None))(params, obs, action)


def first_critic(params):
    """The parameters of critic 0 (Q1, the one the actor ascends) of stacked ``params``."""
    return jax.tree.map(lambda p: p[0], params)


def polyak(target, online, tau):
    """target <- target + tau (online - target), leaf-wise."""
    return jax.tree.map(lambda t, o: t + tau * (o - t), target, online)


def td3_targets(key, target_actor_fn: Callable, target_critic_fn: Callable, next_obs, reward,
                terminated, gamma, noise, noise_clip):
    """Clipped double-Q targets with target policy smoothing.

    y = r + gamma (1 - terminated) min_i Q'_i(s', clip(pi'(s') + clip(eps, -c, c), -1, 1)),
    eps ~ N(0, noise^2). ``target_actor_fn(next_obs) -> (B, act_dim)`` in [-1, 1];
    ``target_critic_fn(obs, action) -> (NUM_CRITICS, B)``; next_obs (B, obs_dim), reward and
    terminated (B,). Truncated episodes bootstrap: only ``terminated`` cuts. Returns y (B,),
    without gradient.
    """
    action = target_actor_fn(next_obs)
    eps = jnp.clip(noise * jax.random.normal(key, action.shape), -noise_clip, noise_clip)
    q = target_critic_fn(next_obs, jnp.clip(action + eps, -1.0, 1.0))
    return jax.lax.stop_gradient(reward + gamma * (1.0 - terminated) * jnp.min(q, axis=0))


def critic_loss(critic_params, critic_fn: Callable, obs, action, target, huber: bool):
    """Sum over critics of the batch-mean Huber (delta 1) or half squared TD error.

    ``critic_fn(params, obs, action) -> (NUM_CRITICS, B)``; obs (B, obs_dim), action
    (B, act_dim), target (B,). Returns (loss, Q of every critic (NUM_CRITICS, B)).
    """
    q = critic_fn(critic_params, obs, action)
    err = q - target
    per = optax.huber_loss(err) if huber else 0.5 * err**2
    return jnp.sum(jnp.mean(per, axis=-1)), q


def actor_loss(actor_params, actor_fn: Callable, q_fn: Callable, obs):
    """-mean_B Q1(obs, pi(obs)): ``actor_fn(params, obs) -> (B, act_dim)``,
    ``q_fn(obs, action) -> (B,)`` with the critic held fixed."""
    return -jnp.mean(q_fn(obs, actor_fn(actor_params, obs)))


def gradient_step(loss_fn: Callable, params, opt_state, tx: optax.GradientTransformation):
    """One optimiser step on ``loss_fn(params) -> (loss, aux)``; -> (params, opt_state, loss,
    aux)."""
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, aux


def update_critic(critic_params, opt_state, tx, critic_fn: Callable, obs, action, target,
                  huber: bool):
    """One step of ``critic_loss``; -> (params, opt_state, {"critic_loss", "q_mean"}), q_mean
    the mean Q1 of the batch before the step."""
    params, opt_state, loss, q = gradient_step(
        lambda p: critic_loss(p, critic_fn, obs, action, target, huber), critic_params,
        opt_state, tx)
    return params, opt_state, {"critic_loss": loss, "q_mean": jnp.mean(q[0])}


def update_actor(actor_params, opt_state, tx, actor_fn: Callable, q_fn: Callable, obs):
    """One step of ``actor_loss``; -> (params, opt_state, {"actor_loss"})."""
    params, opt_state, loss, _ = gradient_step(
        lambda p: (actor_loss(p, actor_fn, q_fn, obs), None), actor_params, opt_state, tx)
    return params, opt_state, {"actor_loss": loss}


def learn_when(started, learn: Callable, fields):
    """``learn(fields) -> (fields, info)`` once ``started``, else ``fields`` unchanged and NaN
    info of the same shape.

    ``started`` should depend on the step count only, which replicas (seeds, grid points)
    vmapped over SYNC_AXIS share; it is OR-ed over them, so the cond stays a real branch there
    too: no gradient work before the start, no select over the learner state after it.
    (Vmapped without the axis name it becomes a select: correct, a little slower.)
    """

    def wait(f):
        info = jax.eval_shape(learn, f)[1]
        return f, jax.tree.map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype), info)

    return jax.lax.cond(any_across_replicas(started), learn, wait, fields)


LEARNER_FIELDS = ("actor", "critic", "target_actor", "target_critic", "actor_opt", "critic_opt",
                  "key")


def _learner(state: TD3State) -> dict:
    """The fields of ``state`` that gradient steps change."""
    return {k: getattr(state, k) for k in LEARNER_FIELDS}


def copy_tree(tree):
    """Fresh buffers, so a donated state never aliases its inputs or another of its fields."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def make_train(config: TD3Config, env, env_params) -> Trainer:
    """TD3 on ``env`` (observations (obs_dim,), a bounded Box of actions (act_dim,)), stepped as
    ``training_env(env, config.num_envs)``; -> a ``Trainer`` over ``TD3State``."""
    check_config_type(config, TD3Config)
    venv = training_env(env, config.num_envs)
    space = env.action_space(env_params)
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    act_dim, obs_dim = space.shape[0], env.observation_space(env_params).shape[0]
    actor_net = nets.DeterministicPolicy(config.actor_hidden, act_dim, config.activation)
    critic_net = nets.QNet(config.critic_hidden, config.activation)
    critic_fn = lambda p, o, a: twin_q(critic_net, p, o, a)  # noqa: E731
    delay = config.policy_delay

    def optimizers(hp):
        return optax.adam(hp["actor_lr"]), optax.adam(hp["critic_lr"])

    def norm(stats, obs):
        return stats.normalize(obs) if config.normalize_obs else obs

    def init(key, hparams):
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        obs0, act0 = jnp.zeros((obs_dim,)), jnp.zeros((act_dim,))
        actor = actor_net.init(k_actor, obs0)
        critic = jax.vmap(critic_net.init, in_axes=(0, None, None))(
            jax.random.split(k_critic, NUM_CRITICS), obs0, act0)
        actor_tx, critic_tx = optimizers(hparams)
        obs, env_state = venv.reset(k_env, env_params)
        example = replay_item(obs0, act0, jnp.zeros(()), jnp.zeros((), bool), obs0)
        return TD3State(actor, critic, copy_tree(actor), copy_tree(critic), actor_tx.init(actor),
                        critic_tx.init(critic), replay.init(example, config.buffer_size),
                        RunningStats.create(obs_dim), env_state, obs, key,
                        jnp.zeros((), jnp.int32), copy_tree(hparams))

    def critic_step(state: TD3State, _):
        """One critic update on a fresh batch; -> (state, (info, the batch's normalised obs))."""
        hp = state.hparams
        key, k_sample, k_noise = jax.random.split(state.key, 3)
        batch = replay.sample(state.buffer, k_sample, config.batch_size)
        obs, next_obs = norm(state.obs_stats, batch["obs"]), norm(state.obs_stats,
                                                                   batch["next_obs"])
        target = td3_targets(
            k_noise, lambda o: actor_net.apply(state.target_actor, o),
            lambda o, a: critic_fn(state.target_critic, o, a), next_obs,
            batch["reward"] * hp["reward_scale"], batch["terminated"], hp["gamma"],
            hp["target_noise"], hp["target_noise_clip"])
        critic, critic_opt, info = update_critic(state.critic, state.critic_opt,
                                                 optimizers(hp)[1], critic_fn, obs,
                                                 batch["action"], target, config.huber)
        return state.replace(critic=critic, critic_opt=critic_opt, key=key), (info, obs)

    def delay_group(state: TD3State, _):
        """``policy_delay`` critic updates, then one actor update (on the last critic batch,
        against the updated Q1) and one Polyak update of both targets."""
        state, (info, obs) = jax.lax.scan(critic_step, state, None, length=delay)
        hp = state.hparams
        q1 = first_critic(state.critic)
        actor, actor_opt, actor_info = update_actor(
            state.actor, state.actor_opt, optimizers(hp)[0], actor_net.apply,
            lambda o, a: critic_net.apply(q1, o, a), obs[-1])
        state = state.replace(actor=actor, actor_opt=actor_opt,
                              target_actor=polyak(state.target_actor, actor, hp["tau"]),
                              target_critic=polyak(state.target_critic, state.critic, hp["tau"]))
        return state, {**info, **actor_info}

    def unit(state: TD3State, _):
        """Collect ``unit_steps`` steps of every env, store them, then the gradient steps."""
        hp = state.hparams
        uniform = state.env_steps < config.random_steps

        def act(k, obs):
            k_noise, k_uniform = jax.random.split(k)
            mean = actor_net.apply(state.actor, norm(state.obs_stats, obs))
            noisy = jnp.clip(mean + hp["exploration_noise"] * jax.random.normal(
                k_noise, mean.shape), -1.0, 1.0)
            raw = jnp.where(uniform, jax.random.uniform(k_uniform, mean.shape, minval=-1.0,
                                                        maxval=1.0), noisy)
            return nets.scale_action(raw, low, high), {"raw": raw}

        env_state, obs, key, tr = collect(venv, env_params, state.env_state, state.obs,
                                          state.key, act, config.unit_steps)
        items = replay_item(tr.obs, tr.extras["raw"], tr.reward, tr.terminated, tr.next_obs)
        items = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), items)
        obs_stats = state.obs_stats.update(tr.obs) if config.normalize_obs else state.obs_stats
        state = state.replace(
            buffer=replay.add_batch(state.buffer, items), obs_stats=obs_stats,
            env_state=env_state, obs=obs, key=key,
            env_steps=state.env_steps + config.unit_steps * config.num_envs)

        def learn(learner):
            s, info = jax.lax.scan(delay_group, state.replace(**learner), None,
                                   length=config.unit_gradient_steps // delay)
            return _learner(s), info

        started = ((state.env_steps >= config.random_steps)
                   & (state.buffer.size >= config.batch_size))
        learner, info = learn_when(started, learn, _learner(state))
        return state.replace(**learner), (tr, info)

    def iteration(state: TD3State):
        state, (tr, info) = jax.lax.scan(unit, state, None,
                                         length=config.steps_per_iter // config.unit_steps)
        metrics = {k: jnp.nanmean(v) for k, v in info.items()}  # NaN: no update yet
        metrics["env_steps"] = state.env_steps
        metrics["mean_return"] = mean_episode_return(tr)
        return state, metrics

    def policy(state: TD3State):
        def act(obs):
            return nets.scale_action(actor_net.apply(state.actor, norm(state.obs_stats, obs)),
                                     low, high)

        return act

    return Trainer(init, iteration, policy, config.num_iterations, config.steps_per_iteration,
                   hyperparameters(config))
