"""Evolution strategies (Salimans et al. 2017) as one compiled loop, on the population pieces
it shares with ARS (``trafjax.rl.population``).

Each ES iteration perturbs the flat policy parameters theta (``jax.flatten_util.ravel_pytree``)
with ``num_directions`` antithetic pairs theta +- sigma eps_i, eps_i ~ N(0, I); rolls every member
out for ``episodes_per_member`` fixed-length episodes in one ``vmap``; replaces the 2N returns by
their centred ranks in [-0.5, 0.5]; estimates g = sum_i (R+_i - R-_i) eps_i / (2 N sigma); and
hands -g to Adam with L2 weight decay. The unperturbed policy rides along as ``eval_members``
extra members, so every iteration also reports its return (``policy_return``). The members of a
pair see the same episode keys (common random numbers: same ring length, same driver noise),
which takes the randomness of the task out of R+ - R-.

Options for a task whose zero action is a strong local optimum (ring-v0 charges 4 |a| for the
commanded acceleration): ``zero_init_output`` starts from the zero action exactly (the policy's
last layer is all zeros, so the box centre is its action everywhere); ``decay`` lowers sigma and
Adam's step size linearly to ``decay`` x their values over the run (``population.hparam_schedule``);
``keep_best`` evaluates the unperturbed policy on the same ``eval_members`` episodes every
iteration and makes the best of them (``population.Best``) the trained policy
(``population.KeepBest``).

``make_train(ESConfig(...), env, env_params)`` returns a ``Trainer``; float config fields
(``sigma``, ``lr``, ``l2_coef``, ``decay``) are traced hyperparameters.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from trafjax.rl import networks as nets
from trafjax.rl.actions import box_bounds, scale_action
from trafjax.rl.normalize import RunningStats
from trafjax.rl.population import (
    DECAY,
    Best,
    KeepBest,
    PopulationBudget,
    antithetic_members,
    evaluate_population,
    hparam_schedule,
    merge_perturbed_obs,
    population_keys,
    population_metrics,
)
from trafjax.rl.trainer import Trainer, check_config_type, hyperparameters
from trafjax.validation import NON_NEGATIVE, POSITIVE, POSITIVE_INT, checked

OUT_INIT_SCALE = 0.01
"""Orthogonal-init gain of the policy's last layer: the initial policy acts close to zero (the
box centre), as with the small-variance output initialisation of Salimans et al."""


@dataclasses.dataclass(frozen=True)
class ESConfig(PopulationBudget):
    """ES settings, each with its valid range (checked on construction); floats are traced."""

    num_iterations: int = checked(500, POSITIVE_INT)
    num_directions: int = checked(25, POSITIVE_INT)  # antithetic pairs: 2 x 25 rollouts (Ch. 3.3)
    episodes_per_member: int = checked(1, POSITIVE_INT)
    episode_length: int = checked(3000, POSITIVE_INT, "steps")  # ring-v0: its horizon
    sigma: float = checked(0.02, POSITIVE)  # parameter noise std
    lr: float = checked(0.01, POSITIVE)  # Adam step size
    l2_coef: float = checked(0.005, NON_NEGATIVE)  # weight decay (added to the descent direction)
    decay: float = checked(1.0, DECAY)  # sigma and lr at the last iteration, x their start
    hidden: tuple[int, ...] = checked((100, 50, 25), POSITIVE_INT, "units")
    activation: nets.Activation = "tanh"
    normalize_obs: bool = True
    zero_init_output: bool = False  # last layer all zeros: the initial policy is the zero action
    eval_members: int = checked(1, POSITIVE_INT)  # unperturbed copies evaluated per iteration
    keep_best: bool = False  # fixed evaluation episodes; the best evaluated policy is the result


@struct.dataclass
class ESState:
    params: jnp.ndarray  # (num_params,) flat policy parameters theta
    opt_state: optax.OptState
    obs_stats: RunningStats
    key: jnp.ndarray
    iteration: jnp.ndarray  # () int32
    hparams: dict
    eval_keys: jnp.ndarray | None  # with keep_best: (eval_members, episodes_per_member, 2)
    best: Best | None  # with keep_best: the best evaluated (params, obs_stats)


def centered_ranks(x):
    """Centred ranks of ``x`` (n,), n >= 2: the smallest -> -0.5, the largest -> 0.5, evenly
    spaced in between (ties broken by position)."""
    ranks = jnp.argsort(jnp.argsort(x)).astype(jnp.float32)
    return ranks / (x.shape[0] - 1) - 0.5


def antithetic_gradient(f_plus, f_minus, noise, sigma):
    """Antithetic estimate of grad_theta E[f(theta + sigma eps)]:
    sum_i (f+_i - f-_i) eps_i / (2 N sigma), from f+- (N,) and noise eps (N, ...)."""
    return jnp.tensordot(f_plus - f_minus, noise, axes=1) / (2 * noise.shape[0] * sigma)


def make_train(config: ESConfig, env, env_params) -> Trainer:
    check_config_type(config, ESConfig)
    space = env.action_space(env_params)
    low, high = box_bounds(space)
    act_dim, obs_dim = space.shape[0], env.observation_space(env_params).shape[0]
    out_scale = 0.0 if config.zero_init_output else OUT_INIT_SCALE
    net = nets.MLP(config.hidden, act_dim, config.activation, out_scale=out_scale)
    _, unravel = ravel_pytree(net.init(jax.random.PRNGKey(0), jnp.zeros((obs_dim,))))
    n, steps, copies = config.num_directions, config.steps_per_iteration, config.eval_members
    keep = KeepBest.of(config)

    def apply(theta, obs_stats: RunningStats, obs):
        """Action (act_dim,) in env units of the flat parameters theta at observation obs."""
        obs = obs_stats.normalize(obs) if config.normalize_obs else obs
        return scale_action(jnp.tanh(net.apply(unravel(theta), obs)), low, high)

    def optimizer(hp):
        return optax.chain(optax.add_decayed_weights(hp["l2_coef"]),
                           optax.adam(hparam_schedule(hp, "lr", config.num_iterations)))

    def init(key, hparams):
        k_net, k_run = jax.random.split(key)
        theta, _ = ravel_pytree(net.init(k_net, jnp.zeros((obs_dim,))))
        stats = RunningStats.create(obs_dim)
        fixed_keys, best = keep.create(key, theta, stats)
        return ESState(theta, optimizer(hparams).init(theta), stats, k_run,
                       jnp.zeros((), jnp.int32), hparams, fixed_keys, best)

    def iteration(state: ESState):
        hp = state.hparams
        sigma = hparam_schedule(hp, "sigma", config.num_iterations)(state.iteration)
        key, k_noise, k_env = jax.random.split(state.key, 3)
        noise = jax.random.normal(k_noise, (n, state.params.shape[0]))
        keys = population_keys(k_env, n, config.episodes_per_member, copies, state.eval_keys)
        returns, moments = evaluate_population(
            env, env_params, apply, antithetic_members(state.params, noise, sigma, copies),
            state.obs_stats, keys, config.episode_length)
        ranks = centered_ranks(returns[:2 * n])
        grad = antithetic_gradient(ranks[:n], ranks[n:], noise, sigma)
        updates, opt_state = optimizer(hp).update(-grad, state.opt_state, state.params)
        metrics = population_metrics(state.iteration, steps, returns, jnp.linalg.norm(grad), n)
        best = keep.update(state.best, metrics["policy_return"], state.params, state.obs_stats)
        obs_stats = (merge_perturbed_obs(state.obs_stats, moments, n) if config.normalize_obs
                     else state.obs_stats)
        new_state = state.replace(params=optax.apply_updates(state.params, updates),
                                  opt_state=opt_state, obs_stats=obs_stats, key=key,
                                  iteration=state.iteration + 1, best=best)
        return new_state, metrics

    def policy(state: ESState):
        chosen = keep.chosen(state)
        return lambda obs: apply(chosen.params, chosen.obs_stats, obs)

    return Trainer(init, iteration, policy, config.num_iterations, steps,
                   hyperparameters(config))
