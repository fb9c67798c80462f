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
itself). The unperturbed policy is evaluated each iteration alongside (``policy_return``).

``make_train(ARSConfig(...), env, env_params)`` returns a ``Trainer``; float config fields
(``nu``, ``lr``) are traced hyperparameters.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.rl.actions import box_bounds, scale_action
from trafjax.rl.normalize import RunningStats
from trafjax.rl.population import (
    PopulationBudget,
    antithetic_members,
    evaluate_population,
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
    normalize_obs: bool = True
    pair_baseline: bool = True  # centre the returns per pair before top b and sigma_R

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
    n, steps = config.num_directions, config.steps_per_iteration

    def apply(m, obs_stats: RunningStats, obs):
        """Action (act_dim,) in env units of the policy matrix m at observation obs."""
        obs = obs_stats.normalize(obs) if config.normalize_obs else obs
        return scale_action(m @ obs, low, high)

    def init(key, hparams):
        return ARSState(jnp.zeros((act_dim, obs_dim)), RunningStats.create(obs_dim), key,
                        jnp.zeros((), jnp.int32), hparams)

    def iteration(state: ARSState):
        hp = state.hparams
        key, k_noise, k_env = jax.random.split(state.key, 3)
        deltas = jax.random.normal(k_noise, (n,) + state.params.shape)
        returns, moments = evaluate_population(
            env, env_params, apply, antithetic_members(state.params, deltas, hp["nu"]),
            state.obs_stats, population_keys(k_env, n, config.episodes_per_member),
            config.episode_length)
        r_plus, r_minus = returns[:n], returns[n:-1]
        if config.pair_baseline:
            r_plus, r_minus = pair_centred(r_plus, r_minus)
        step = ars_step(r_plus, r_minus, deltas, config.top_b)
        obs_stats = (merge_perturbed_obs(state.obs_stats, moments) if config.normalize_obs
                     else state.obs_stats)
        new_state = state.replace(params=state.params + hp["lr"] * step, obs_stats=obs_stats,
                                  key=key, iteration=state.iteration + 1)
        return new_state, population_metrics(state.iteration, steps, returns,
                                             jnp.linalg.norm(step))

    def policy(state: ARSState):
        return lambda obs: apply(state.params, state.obs_stats, obs)

    return Trainer(init, iteration, policy, config.num_iterations, steps,
                   hyperparameters(config))
