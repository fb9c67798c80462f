"""DAgger (Ross, Gordon and Bagnell 2011) and behaviour cloning as one compiled loop.

``make_train(ImitationConfig(variant="dagger"), env, env_params)`` returns a ``Trainer`` like
every learner, so the runner, CLI, checkpoints and plots are shared. The env must be an
``trafjax.envs.expert.ExpertEnv`` with a fixed ``horizon``: its expert labels any of its states.

Schedule (thesis Ch. 6: 10 initial simulations, then one new simulation per update, 50
iterations; Ch. 5 in samples: 30k from 20 expert rollouts, then 7.5k per epoch). ``init`` fills
the dataset with ``expert_rollouts`` episodes driven by the expert. Each iteration then runs
``updates_per_iter`` Adam steps of the mean squared error between the policy and the expert's
labels on batches drawn uniformly from the dataset, and ``rollouts_per_iter`` new labelled
episodes (``dataset.labelled_rollouts``) whose samples are aggregated into it:

- ``dagger``: the episodes are driven by the updated learner (at each step the expert's action
  instead with probability ``beta``, DAgger's mixing; 0 is the thesis's pure DAgger), so the
  dataset gains the expert's labels on the states the *learner* visits;
- ``bc``: the same schedule with the episodes driven by the expert, so the dataset only ever
  holds the expert's own states (behaviour cloning with DAgger's sample budget).

The dataset is a fixed-capacity ring (``buffer_size`` samples; once full the oldest are
overwritten) inside the training state; per-AV observations are flattened into samples (see
``dataset``). Network: ``MLP(hidden)`` with ``activation`` and dropout after each hidden layer
(training only), on observations normalised by running statistics of the dataset's
observations of weight 1 (``normalize_obs``); its output is the action in half-ranges of the
action box, clipped and scaled to the box when acting.

Metrics per iteration: ``env_steps`` (all episodes so far, the initial expert ones included),
``mean_return`` (of the iteration's new episodes: the learner's for DAgger, the expert's for BC;
the runner's ``eval_return`` is always the learner's), ``loss`` (mean training MSE of the
iteration, in squared half-ranges), ``action_rmse`` (the updated policy against the expert on
the new episodes' states, in action units) and ``dataset_size`` (samples held).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.envs.expert import ExpertEnv
from trafjax.envs.traffic import fixed_horizon
from trafjax.imitation import dataset
from trafjax.rl import networks as nets
from trafjax.rl import optim, replay
from trafjax.rl.actions import box_bounds, scale_action
from trafjax.rl.normalize import RunningStats, observation_normalizer
from trafjax.rl.trainer import (
    AlgorithmConfig,
    Trainer,
    check_config_type,
    copy_tree,
    hyperparameters,
)
from trafjax.validation import (
    FRACTION,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    ValidationError,
    checked,
    fail,
)

Variant = Literal["dagger", "bc"]


@dataclasses.dataclass(frozen=True)
class ImitationConfig(AlgorithmConfig):
    """DAgger / BC settings, each with its valid range (checked on construction); defaults are
    the thesis's Ch. 6 schedule and network. Floats are traced hyperparameters except
    ``dropout``, which shapes the network (static)."""

    variant: Variant = "dagger"
    num_iterations: int = checked(50, POSITIVE_INT)
    expert_rollouts: int = checked(10, NON_NEGATIVE_INT, "episodes")  # dataset before updating
    rollouts_per_iter: int = checked(1, POSITIVE_INT, "episodes")
    updates_per_iter: int = checked(500, POSITIVE_INT, "gradient steps")
    batch_size: int = checked(128, POSITIVE_INT, "samples")
    buffer_size: int = checked(1_000_000, POSITIVE_INT, "samples")
    sample_every: int = checked(1, POSITIVE_INT, "env steps")  # one step in k is stored
    lr: float = checked(1e-3, POSITIVE)
    beta: float = checked(0.0, FRACTION)  # P(the expert acts) at a step of a DAgger rollout
    dropout: float = checked(0.1, Range(0.0, 1.0, high_open=True))
    hidden: tuple[int, ...] = checked((32, 32, 32), POSITIVE_INT, "units")
    activation: nets.Activation = "relu"
    normalize_obs: bool = True


@struct.dataclass
class ImitationState:
    params: dict  # the policy network's
    opt_state: object
    buffer: replay.ReplayBuffer  # samples: see ``dataset``
    obs_stats: RunningStats
    key: jnp.ndarray
    env_steps: jnp.ndarray  # () int32, env steps of every episode so far
    hparams: dict


def check_env_fits(config: ImitationConfig, env, env_params) -> None:
    """Raise ``ValidationError`` unless ``env`` is an ``ExpertEnv`` with a fixed horizon and the
    dataset holds the samples of ``expert_rollouts`` and of ``rollouts_per_iter`` episodes."""
    if not isinstance(env, ExpertEnv) or fixed_horizon(env) is None:
        raise ValidationError(f"{type(env).__name__} is not an ExpertEnv with a fixed horizon; "
                              "imitation needs an env whose expert labels its states")
    num_agents = dataset.agents(env.observation_space(env_params).shape,
                                env.action_space(env_params).shape)
    per_rollout = dataset.samples_per_rollout(env.horizon, num_agents, config.sample_every)
    for name, episodes in (("expert_rollouts", config.expert_rollouts),
                           ("rollouts_per_iter", config.rollouts_per_iter)):
        if episodes * per_rollout > config.buffer_size:
            raise fail("buffer_size", config.buffer_size,
                       f">= the samples of {name} = {episodes} episodes ({episodes} x "
                       f"{per_rollout} = {episodes * per_rollout})")


def imitation_policy(net, params, normalize, low, high):
    """The deterministic policy of the network ``net`` at ``params``: obs (..., obs_dim) ->
    action (..., act_dim) in the box [low, high]; ``normalize(obs)`` is applied first."""
    return lambda obs: scale_action(net.apply(params, normalize(obs)), low, high)


def imitation_loss(net, normalize, params, batch, key):
    """Masked mean squared error of the network's output (dropout on, from ``key``) against the
    labels, in squared half-ranges of the action box: ``batch`` of dataset samples, obs
    (B, obs_dim) raw (``normalize`` maps them), label (B, act_dim) in [-1, 1], weight (B,).
    -> (loss, ())."""
    pred = net.apply(params, normalize(batch["obs"]), deterministic=False,
                     rngs={"dropout": key})
    err = jnp.mean((pred - batch["label"]) ** 2, axis=-1)
    w = batch["weight"]
    return jnp.sum(w * err) / jnp.maximum(jnp.sum(w), 1.0), ()


def dataset_updates(net, config: ImitationConfig, state: ImitationState, key):
    """``updates_per_iter`` Adam steps of ``imitation_loss`` on batches of ``batch_size`` samples
    drawn uniformly from the dataset; -> (params, opt_state, losses (updates_per_iter,))."""
    normalize = observation_normalizer(state.obs_stats, config.normalize_obs)

    def step(carry, k):
        k_batch, k_drop = jax.random.split(k)
        batch = replay.sample(state.buffer, k_batch, config.batch_size)
        params, opt_state, loss, _ = optim.gradient_step(
            lambda p: imitation_loss(net, normalize, p, batch, k_drop), *carry,
            optim.stored_adam(carry[1]))
        return (params, opt_state), loss

    (params, opt_state), losses = jax.lax.scan(
        step, (state.params, state.opt_state), jax.random.split(key, config.updates_per_iter))
    return params, opt_state, losses


def make_train(config: ImitationConfig, env, env_params) -> Trainer:
    """BC or DAgger (``config.variant``) on the ``ExpertEnv`` ``env`` (observations
    (..., obs_dim), a bounded Box of actions (..., act_dim) with the same leading axes, a fixed
    ``horizon``); -> a ``Trainer`` over ``ImitationState``."""
    check_config_type(config, ImitationConfig)
    check_env_fits(config, env, env_params)
    space = env.action_space(env_params)
    low, high = box_bounds(space)
    obs_dim, act_dim = env.observation_space(env_params).shape[-1], space.shape[-1]
    net = nets.MLP(config.hidden, act_dim, config.activation, dropout_rate=config.dropout)
    label_every_step = config.variant == "dagger" and config.beta > 0.0  # the expert may act

    def aggregate(buffer, stats, key, act, prob, num: int):
        """``num`` new labelled episodes of ``act`` (None: the expert) into the dataset; ->
        (buffer, stats, rollouts)."""
        rollouts = dataset.labelled_rollouts(env, env_params, act, key, prob, num,
                                             config.sample_every, label_every_step)
        samples = dataset.to_samples(rollouts, low, high)
        if config.normalize_obs:
            stats = stats.update(samples["obs"], samples["weight"])
        return replay.add_batch(buffer, samples), stats, rollouts

    def init(key, hparams):
        k_net, k_data, key = jax.random.split(key, 3)
        params = net.init(k_net, jnp.zeros((obs_dim,)))
        opt_state = optim.adam(hparams["lr"]).init(params)
        example = {"obs": jnp.zeros((obs_dim,)), "label": jnp.zeros((act_dim,)),
                   "weight": jnp.zeros(())}
        buffer, stats = replay.init(example, config.buffer_size), RunningStats.create(obs_dim)
        if config.expert_rollouts:
            buffer, stats, _ = aggregate(buffer, stats, k_data, None, 1.0,
                                         config.expert_rollouts)
        steps = jnp.asarray(config.expert_rollouts * env.horizon, jnp.int32)
        return ImitationState(params, opt_state, buffer, stats, key, steps, copy_tree(hparams))

    def iteration(state: ImitationState):
        k_updates, k_data, key = jax.random.split(state.key, 3)
        params, opt_state, losses = dataset_updates(net, config, state, k_updates)
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
        act = imitation_policy(net, params, normalize, low, high)  # the stats it trained on
        buffer, stats, rollouts = aggregate(
            state.buffer, state.obs_stats, k_data, None if config.variant == "bc" else act,
            state.hparams["beta"], config.rollouts_per_iter)
        state = state.replace(params=params, opt_state=opt_state, buffer=buffer,
                              obs_stats=stats, key=key,
                              env_steps=state.env_steps + config.rollouts_per_iter * env.horizon)
        metrics = {"env_steps": state.env_steps,
                   "mean_return": jnp.mean(rollouts.returns),
                   "loss": jnp.mean(losses), "action_rmse": dataset.action_rmse(rollouts, act),
                   "dataset_size": buffer.size}
        return state, metrics

    def policy(state: ImitationState):
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
        return imitation_policy(net, state.params, normalize, low, high)

    return Trainer(init, iteration, policy, config.num_iterations,
                   config.rollouts_per_iter * env.horizon, hyperparameters(config))
