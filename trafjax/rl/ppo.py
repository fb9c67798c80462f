"""Proximal Policy Optimisation (Schulman et al. 2017): clipped objective, GAE, epochs over
shuffled minibatches, as one compiled loop.

``make_train(PPOConfig(...), env, env_params)`` returns a ``Trainer``; ``trainer(key)`` trains.
Float fields of the config are traced hyperparameters (``trainer.init(key, hparams)``), so a
``vmap`` over learning rates compiles once.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from trafjax.rl import networks as nets
from trafjax.rl.actions import box_bounds
from trafjax.rl.normalize import RunningStats, observation_normalizer
from trafjax.rl.optim import gradient_step, minibatch_epochs
from trafjax.rl.rollout import collect, gae, mean_episode_return, training_env
from trafjax.rl.trainer import RolloutBudget, Trainer, check_config_type, hyperparameters
from trafjax.validation import (
    FINITE,
    FRACTION,
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_INT,
    checked,
    fail,
)


@dataclasses.dataclass(frozen=True)
class PPOConfig(RolloutBudget):
    """PPO settings, each with its valid range; floats are traced hyperparameters, the rest is
    static. Checked on construction (``trafjax.validation``)."""

    total_steps: int = checked(3_000_000, POSITIVE_INT, "env steps")  # over all envs
    num_envs: int = checked(32, POSITIVE_INT)
    num_steps: int = checked(375, POSITIVE_INT, "steps per env")  # per iteration
    num_epochs: int = checked(10, POSITIVE_INT)
    num_minibatches: int = checked(8, POSITIVE_INT)  # per epoch
    gamma: float = checked(0.999, FRACTION)  # discount per env step (1: undiscounted)
    gae_lambda: float = checked(0.97, FRACTION)
    clip_eps: float = checked(0.2, POSITIVE)  # the ratio is clipped to [1 - eps, 1 + eps]
    ent_coef: float = checked(0.0, NON_NEGATIVE)
    vf_coef: float = checked(0.5, POSITIVE)
    lr: float = checked(5e-4, POSITIVE)
    max_grad_norm: float = checked(0.5, POSITIVE)
    reward_scale: float = checked(0.01, POSITIVE)  # rewards are multiplied by this for the targets
    init_log_std: float = checked(-0.5, FINITE)  # of the raw action, in half-ranges of the box
    policy_hidden: tuple[int, ...] = checked((100, 50, 25), POSITIVE_INT, "units")
    value_hidden: tuple[int, ...] = checked((256, 256), POSITIVE_INT, "units")
    activation: nets.Activation = "tanh"
    normalize_obs: bool = True

    def check(self) -> None:
        super().check()
        if self.steps_per_iteration % self.num_minibatches:
            raise fail("num_minibatches", self.num_minibatches,
                       f"a divisor of num_envs * num_steps = {self.steps_per_iteration}")


@struct.dataclass
class PPOState:
    policy: dict
    value: dict
    opt_state: optax.OptState
    obs_stats: RunningStats
    env_state: object
    obs: jnp.ndarray
    key: jnp.ndarray
    iteration: jnp.ndarray
    hparams: dict


def ppo_optimizer(hp) -> optax.GradientTransformation:
    """Adam (eps 1e-5) at ``hp["lr"]`` on gradients clipped to global norm
    ``hp["max_grad_norm"]``: one optimiser for the policy and value parameters together."""
    return optax.chain(optax.clip_by_global_norm(hp["max_grad_norm"]),
                       optax.adam(hp["lr"], eps=1e-5))


def ppo_loss(policy_net, value_net, hp, params, minibatch):
    """The clipped surrogate, value and entropy loss of ``params`` ({"policy", "value"}) on a
    minibatch of ``training_batch``: obs (B, obs_dim) as the networks see them, raw (B, act_dim),
    log_prob, adv and target (B,). Advantages are standardised within the minibatch; the value
    loss is in units of the scaled reward squared. -> (total loss, {"policy_loss",
    "value_loss", "entropy" (nats per action), "approx_kl" (nats per sample)})."""
    mean, log_std = policy_net.apply(params["policy"], minibatch["obs"])
    log_prob = nets.gaussian_log_prob(mean, log_std, minibatch["raw"])
    ratio = jnp.exp(log_prob - minibatch["log_prob"])
    a = (minibatch["adv"] - minibatch["adv"].mean()) / (minibatch["adv"].std() + 1e-8)
    clipped = jnp.clip(ratio, 1.0 - hp["clip_eps"], 1.0 + hp["clip_eps"])
    pg_loss = -jnp.mean(jnp.minimum(ratio * a, clipped * a))
    v_pred = value_net.apply(params["value"], minibatch["obs"])
    v_loss = 0.5 * jnp.mean((v_pred - minibatch["target"]) ** 2)
    entropy = jnp.mean(nets.gaussian_entropy(log_std))
    total = pg_loss + hp["vf_coef"] * v_loss - hp["ent_coef"] * entropy
    approx_kl = jnp.mean((ratio - 1.0) - jnp.log(ratio))
    return total, {"policy_loss": pg_loss, "value_loss": v_loss, "entropy": entropy,
                   "approx_kl": approx_kl}


def training_batch(value_net, value_params, normalize, tr, hp) -> dict:
    """The flat batch of the collected transitions ``tr`` (leaves (num_steps, num_envs, ...),
    extras {"raw", "log_prob"}): network-input obs (``normalize``), raw actions, their
    log-probabilities, and the GAE advantages and value targets of the rewards scaled by
    ``hp["reward_scale"]``. -> leaves (num_steps * num_envs, ...)."""
    value = lambda o: value_net.apply(value_params, normalize(o))  # noqa: E731
    terminated = tr.terminated.astype(jnp.float32)
    dones = (tr.terminated | tr.truncated).astype(jnp.float32)
    adv, targets = gae(tr.reward * hp["reward_scale"], value(tr.obs), value(tr.next_obs),
                       terminated, dones, hp["gamma"], hp["gae_lambda"])
    batch = {"obs": normalize(tr.obs), "raw": tr.extras["raw"],
             "log_prob": tr.extras["log_prob"], "adv": adv, "target": targets}
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)


def ppo_epochs(policy_net, value_net, config: PPOConfig, hp, params, opt_state, batch, key):
    """``config.num_epochs`` epochs of ``config.num_minibatches`` shuffled minibatches of
    ``batch`` (``training_batch``), one ``ppo_optimizer`` step of ``ppo_loss`` each.
    -> (params, opt_state, info of ``ppo_loss`` with leading (num_epochs, num_minibatches))."""
    tx = ppo_optimizer(hp)

    def minibatch_step(carry, minibatch):
        params, opt_state = carry
        params, opt_state, _, info = gradient_step(
            lambda p: ppo_loss(policy_net, value_net, hp, p, minibatch), params, opt_state, tx)
        return (params, opt_state), info

    (params, opt_state), info = minibatch_epochs(minibatch_step, (params, opt_state), batch,
                                                 key, config.num_epochs, config.num_minibatches)
    return params, opt_state, info


def make_train(config: PPOConfig, env, env_params) -> Trainer:
    """PPO on ``env`` (observations (obs_dim,), a bounded Box of actions (act_dim,)), stepped as
    ``training_env(env, config.num_envs)``; -> a ``Trainer`` over ``PPOState``. Metrics per
    iteration: ``env_steps``, ``mean_return`` and the means of ``ppo_loss``'s info."""
    check_config_type(config, PPOConfig)
    venv = training_env(env, config.num_envs)
    space = env.action_space(env_params)
    low, high = box_bounds(space)
    act_dim, obs_dim = space.shape[0], env.observation_space(env_params).shape[0]
    policy_net = nets.GaussianPolicy(config.policy_hidden, act_dim, config.activation,
                                     config.init_log_std)
    value_net = nets.ValueNet(config.value_hidden, config.activation)

    def init(key, hparams):
        k_pi, k_v, k_env, key = jax.random.split(key, 4)
        dummy = jnp.zeros((obs_dim,))
        params = {"policy": policy_net.init(k_pi, dummy), "value": value_net.init(k_v, dummy)}
        obs, env_state = venv.reset(k_env, env_params)
        return PPOState(params["policy"], params["value"], ppo_optimizer(hparams).init(params),
                        RunningStats.create(obs_dim), env_state, obs, key,
                        jnp.zeros((), jnp.int32), hparams)

    def iteration(state: PPOState):
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
        act = nets.sampling_policy(policy_net, state.policy, normalize, low, high)
        env_state, obs, key, tr = collect(venv, env_params, state.env_state, state.obs,
                                          state.key, act, config.num_steps)
        batch = training_batch(value_net, state.value, normalize, tr, state.hparams)
        key, k_epochs = jax.random.split(key)
        params, opt_state, info = ppo_epochs(
            policy_net, value_net, config, state.hparams,
            {"policy": state.policy, "value": state.value}, state.opt_state, batch, k_epochs)
        obs_stats = state.obs_stats.update(tr.obs) if config.normalize_obs else state.obs_stats
        new_state = state.replace(policy=params["policy"], value=params["value"],
                                  opt_state=opt_state, obs_stats=obs_stats, env_state=env_state,
                                  obs=obs, key=key, iteration=state.iteration + 1)
        metrics = {k: jnp.mean(v) for k, v in info.items()}
        metrics["env_steps"] = (state.iteration + 1) * config.steps_per_iteration
        metrics["mean_return"] = mean_episode_return(tr)
        return new_state, metrics

    def policy(state: PPOState):
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
        return nets.mean_action_policy(policy_net, state.policy, normalize, low, high)

    return Trainer(init, iteration, policy, config.num_iterations, config.steps_per_iteration,
                   hyperparameters(config))
