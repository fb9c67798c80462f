"""Augmented Random Search (Mania et al. 2018), version V2-t, as one compiled loop.

Linear policy a = M (obs - mu) / sigma_obs, M (act_dim, obs_dim) from zeros, with (mu, sigma_obs)
the running statistics of every state the perturbed policies visited (V2: state normalisation).
Each iteration draws ``num_directions`` directions delta_k (entries N(0, 1)), rolls out
M +- nu delta_k (pairs on common episode keys, as in ``trafjax.rl.es``), keeps the ``top_b``
directions by max(r+_k, r-_k) (the "-t") and steps

    M <- M + lr / (b sigma_R) sum_{k in top b} (r+_k - r-_k) delta_k,

with sigma_R the std of the 2b returns used. With ``pair_baseline`` (the default) the returns are
first centred on each pair's mean (``population.pair_centred``): on a task drawn at random per
episode (ring-v0's length) the raw max(r+, r-) would keep the directions that drew the longest
rings and sigma_R would measure the spread of the lengths, not of the perturbations' effects;
centred, top b keeps the largest |r+ - r-| and sigma_R is their rms. M's output is read in
[-1, 1] and mapped (clipped) to the action box by ``scale_action`` (for ring-v0, [-1, 1] m/s^2
itself). The unperturbed policy is evaluated each iteration alongside (``policy_return``, the
mean over ``eval_members`` copies). ``decay`` lowers nu and the step size linearly to ``decay`` x
their values over the run (``population.hparam_schedule``); ``keep_best`` evaluates the
unperturbed policy on the same episodes every iteration and makes the best of them
(``population.Best``) the trained policy, as in ``trafjax.rl.es`` (``population.KeepBest``).

``make_train(ARSConfig(...), env, env_params)`` returns a ``Trainer``; float config fields
(``nu``, ``lr``, ``decay``) are traced hyperparameters.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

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
    pair_centred,
    population_keys,
    population_metrics,
)
from trafjax.rl.trainer import Trainer, check_config_type, hyperparameters
from trafjax.validation import POSITIVE, POSITIVE_INT, checked, fail


@dataclasses.dataclass(frozen=True)
class ARSConfig(PopulationBudget):
    """ARS settings, each with its valid range (checked on construction); floats are traced."""

    num_iterations: int = checked(500, POSITIVE_INT)
    num_directions: int = checked(25, POSITIVE_INT)  # 2 x 25 = 50 rollouts per iteration (Ch. 3.3)
    top_b: int = checked(25, POSITIVE_INT)  # directions used per update, <= num_directions
    episodes_per_member: int = checked(1, POSITIVE_INT)
    episode_length: int = checked(3000, POSITIVE_INT, "steps")  # ring-v0: its horizon
    nu: float = checked(0.02, POSITIVE)  # exploration noise std on M
    lr: float = checked(0.02, POSITIVE)  # step size alpha
    decay: float = checked(1.0, DECAY)  # nu and lr at the last iteration, x their start
    normalize_obs: bool = True
    pair_baseline: bool = True  # centre the returns per pair before top b and sigma_R
    eval_members: int = checked(1, POSITIVE_INT)  # unperturbed copies evaluated per iteration
    keep_best: bool = False  # fixed evaluation episodes; the best evaluated policy is the result

    def check(self) -> None:
        super().check()
        if self.top_b > self.num_directions:
            raise fail("top_b", self.top_b, f"<= num_directions = {self.num_directions}")


@struct.dataclass
class ARSState:
    params: jnp.ndarray  # (act_dim, obs_dim) policy matrix M
    obs_stats: RunningStats
    key: jnp.ndarray
    iteration: jnp.ndarray  # () int32
    hparams: dict
    eval_keys: jnp.ndarray | None  # with keep_best: (eval_members, episodes_per_member, 2)
    best: Best | None  # with keep_best: the best evaluated (M, obs_stats)


def top_directions(r_plus, r_minus, b: int):
    """Indices (b,) of the directions with the largest max(r+, r-), from r+- (N,)."""
    return jax.lax.top_k(jnp.maximum(r_plus, r_minus), b)[1]


def ars_step(r_plus, r_minus, deltas, b: int):
    """Update direction sum_{top b} (r+ - r-) delta / (b sigma_R) from r+- (N,), deltas (N, ...);
    sigma_R is the std of the 2b returns used (the step is zero when they are all equal)."""
    top = top_directions(r_plus, r_minus, b)
    rp, rm = r_plus[top], r_minus[top]
    sigma_r = jnp.std(jnp.concatenate([rp, rm]))
    return jnp.tensordot(rp - rm, deltas[top], axes=1) / (b * (sigma_r + 1e-8))


def make_train(config: ARSConfig, env, env_params) -> Trainer:
    check_config_type(config, ARSConfig)
    space = env.action_space(env_params)
    low, high = box_bounds(space)
    act_dim, obs_dim = space.shape[0], env.observation_space(env_params).shape[0]
    n, steps, copies = config.num_directions, config.steps_per_iteration, config.eval_members
    keep = KeepBest.of(config)

    def apply(m, obs_stats: RunningStats, obs):
        """Action (act_dim,) in env units of the policy matrix m at observation obs."""
        obs = obs_stats.normalize(obs) if config.normalize_obs else obs
        return scale_action(m @ obs, low, high)

    def init(key, hparams):
        m, stats = jnp.zeros((act_dim, obs_dim)), RunningStats.create(obs_dim)
        fixed_keys, best = keep.create(key, m, stats)
        return ARSState(m, stats, key, jnp.zeros((), jnp.int32), hparams, fixed_keys, best)

    def iteration(state: ARSState):
        hp = state.hparams
        key, k_noise, k_env = jax.random.split(state.key, 3)
        deltas = jax.random.normal(k_noise, (n,) + state.params.shape)
        keys = population_keys(k_env, n, config.episodes_per_member, copies, state.eval_keys)
        nu = hparam_schedule(hp, "nu", config.num_iterations)(state.iteration)
        members = antithetic_members(state.params, deltas, nu, copies)
        returns, moments = evaluate_population(env, env_params, apply, members, state.obs_stats,
                                               keys, config.episode_length)
        r_plus, r_minus = returns[:n], returns[n:2 * n]
        if config.pair_baseline:
            r_plus, r_minus = pair_centred(r_plus, r_minus)
        step = ars_step(r_plus, r_minus, deltas, config.top_b)
        metrics = population_metrics(state.iteration, steps, returns, jnp.linalg.norm(step), n)
        best = keep.update(state.best, metrics["policy_return"], state.params, state.obs_stats)
        obs_stats = (merge_perturbed_obs(state.obs_stats, moments, n) if config.normalize_obs
                     else state.obs_stats)
        lr = hparam_schedule(hp, "lr", config.num_iterations)(state.iteration)
        new_state = state.replace(params=state.params + lr * step, obs_stats=obs_stats,
                                  key=key, iteration=state.iteration + 1, best=best)
        return new_state, metrics

    def policy(state: ARSState):
        chosen = keep.chosen(state)
        return lambda obs: apply(chosen.params, chosen.obs_stats, obs)

    return Trainer(init, iteration, policy, config.num_iterations, steps,
                   hyperparameters(config))
