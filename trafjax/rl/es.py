"""Evolution strategies (Salimans et al. 2017) as one compiled loop, and the population pieces that
ARS (``trafjax.rl.ars``) shares: antithetic members, episode keys, batched fixed-length episodes
and observation statistics from the visited states.

Each ES iteration perturbs the flat policy parameters theta (``jax.flatten_util.ravel_pytree``)
with ``num_directions`` antithetic pairs theta +- sigma eps_i, eps_i ~ N(0, I); rolls every member
out for ``episodes_per_member`` fixed-length episodes in one ``vmap``; replaces the 2N returns by
their centred ranks in [-0.5, 0.5]; estimates g = sum_i (R+_i - R-_i) eps_i / (2 N sigma); and
hands -g to Adam with L2 weight decay. The unperturbed policy rides along as one extra member, so
every iteration also reports its return (``policy_return``). The members of a pair see the same
episode keys (common random numbers: same ring length, same driver noise), which takes the
randomness of the task out of R+ - R-.

``make_train(ESConfig(...), env, env_params)`` returns a ``Trainer``; float config fields
(``sigma``, ``lr``, ``l2_coef``) are traced hyperparameters.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from trafjax.rl import networks as nets
from trafjax.rl.actions import box_bounds, scale_action
from trafjax.rl.normalize import RunningStats
from trafjax.rl.trainer import AlgorithmConfig, Trainer, check_config_type, hyperparameters
from trafjax.validation import NON_NEGATIVE, POSITIVE, POSITIVE_INT, checked

OUT_INIT_SCALE = 0.01
"""Orthogonal-init gain of the policy's last layer: the initial policy acts close to zero (the
box centre), as with the small-variance output initialisation of Salimans et al."""


class PopulationBudget(AlgorithmConfig):
    """Mixin for population configs (``num_directions`` antithetic pairs, ``episodes_per_member``
    episodes of ``episode_length`` steps): env steps per iteration."""

    @property
    def steps_per_iteration(self) -> int:
        return population_steps(self.num_directions, self.episodes_per_member,
                                self.episode_length)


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
    hidden: tuple[int, ...] = checked((100, 50, 25), POSITIVE_INT, "units")
    activation: nets.Activation = "tanh"
    normalize_obs: bool = True


@struct.dataclass
class ESState:
    params: jnp.ndarray  # (num_params,) flat policy parameters theta
    opt_state: optax.OptState
    obs_stats: RunningStats
    key: jnp.ndarray
    iteration: jnp.ndarray  # () int32
    hparams: dict


# --- population pieces shared with ARS -------------------------------------------------------


def population_steps(num_directions: int, episodes_per_member: int, episode_length: int) -> int:
    """Env steps of the 2N perturbed members' episodes in one iteration (the unperturbed policy's
    evaluation episodes are not counted)."""
    return 2 * num_directions * episodes_per_member * episode_length


@struct.dataclass
class Moments:
    """Masked sums of visited observations x, shifted by a reference c (the running mean, for
    float32 accuracy): ``count`` = sum w, ``sum`` = sum w (x - c), ``sum_sq`` = sum w (x - c)^2."""

    count: jnp.ndarray  # (...,)
    sum: jnp.ndarray  # (..., obs_dim)
    sum_sq: jnp.ndarray  # (..., obs_dim)

    @classmethod
    def zeros(cls, obs_dim: int) -> Moments:
        return cls(jnp.zeros(()), jnp.zeros(obs_dim), jnp.zeros(obs_dim))

    def add(self, obs, shift, weight) -> Moments:
        """Add one observation (obs_dim,) with a 0/1 ``weight``."""
        d = jnp.where(weight, obs - shift, 0.0)
        return Moments(self.count + weight, self.sum + d, self.sum_sq + d**2)

    def total(self) -> Moments:
        """Sum over all leading axes."""
        return Moments(jnp.sum(self.count), self.sum.reshape(-1, self.sum.shape[-1]).sum(0),
                       self.sum_sq.reshape(-1, self.sum_sq.shape[-1]).sum(0))


def update_obs_stats(stats: RunningStats, moments: Moments) -> RunningStats:
    """Merge observations summarised by ``moments`` (shifted by ``stats.mean``) into ``stats``
    (Chan et al. parallel update, as ``RunningStats.update`` does for a batch)."""
    n = moments.count
    delta = moments.sum / jnp.maximum(n, 1.0)  # batch mean - stats.mean
    batch_var = jnp.maximum(moments.sum_sq / jnp.maximum(n, 1.0) - delta**2, 0.0)
    total = stats.count + n
    mean = stats.mean + delta * n / total
    m2 = stats.var * stats.count + batch_var * n + delta**2 * stats.count * n / total
    return RunningStats(mean, m2 / total, total)


def merge_perturbed_obs(stats: RunningStats, moments: Moments) -> RunningStats:
    """``stats`` updated with the observations of the 2N perturbed members, from the (2N + 1, E)
    ``moments`` of ``evaluate_population`` (the unperturbed member, last, is left out)."""
    return update_obs_stats(stats, jax.tree.map(lambda m: m[:-1], moments).total())


def antithetic_members(center, noise, scale):
    """Members [center + scale noise_i (N), center - scale noise_i (N), center]: (2N + 1, ...)
    from ``center`` (...) and ``noise`` (N, ...)."""
    return jnp.concatenate([center + scale * noise, center - scale * noise, center[None]])


def population_keys(key, num_directions: int, episodes_per_member: int):
    """Episode keys (2N + 1, E) matching ``antithetic_members``: the two members of pair i share
    row i (common random numbers); the last row, for the unperturbed policy, is its own."""
    k_pairs, k_center = jax.random.split(key)
    pairs = jax.random.split(k_pairs, (num_directions, episodes_per_member))
    center = jax.random.split(k_center, (1, episodes_per_member))
    return jnp.concatenate([pairs, pairs, center])


def run_episode(env, env_params, act: Callable, key, length: int, shift):
    """One episode of ``act(obs) -> action`` (env units), exactly ``length`` steps under
    ``lax.scan``; rewards and observations after termination or truncation are masked out.

    Returns (undiscounted return (), ``Moments`` of the observations actions were taken in,
    shifted by ``shift`` (obs_dim,))."""
    k_reset, k_steps = jax.random.split(key)
    obs, env_state = env.reset(k_reset, env_params)

    def body(carry, k):
        obs, env_state, alive, ret, moments = carry
        next_obs, env_state, reward, terminated, truncated, _ = env.step(
            k, env_state, act(obs), env_params)
        ret = ret + jnp.where(alive, reward, 0.0)
        moments = moments.add(obs, shift, alive.astype(jnp.float32))
        alive = alive & ~(terminated | truncated)
        return (next_obs, env_state, alive, ret, moments), None

    init = (obs, env_state, jnp.asarray(True), jnp.zeros(()), Moments.zeros(obs.shape[-1]))
    (_, _, _, ret, moments), _ = jax.lax.scan(body, init, jax.random.split(k_steps, length))
    return ret, moments


def evaluate_population(env, env_params, apply: Callable, members, obs_stats: RunningStats,
                        keys, length: int):
    """Roll out every member for one episode per key, all in one ``vmap``.

    ``apply(member, obs_stats, obs) -> action`` (env units); ``members``: pytree with a leading
    axis P; ``keys``: (P, E). Returns (mean return over the E episodes (P,), ``Moments`` (P, E) of
    each episode's observations, shifted by ``obs_stats.mean``)."""

    def member_episode(member, key):
        return run_episode(env, env_params, lambda obs: apply(member, obs_stats, obs), key,
                           length, obs_stats.mean)

    episodes = jax.vmap(jax.vmap(member_episode, in_axes=(None, 0)), in_axes=(0, 0))
    returns, moments = episodes(members, keys)
    return returns.mean(axis=1), moments


def population_metrics(iteration, steps_per_iteration: int, returns, grad_norm):
    """Metrics of one iteration from the (2N + 1,) member returns of ``antithetic_members``."""
    return {"env_steps": (iteration + 1) * steps_per_iteration,
            "mean_return": jnp.mean(returns[:-1]),
            "policy_return": returns[-1],
            "grad_norm": grad_norm}


# --- ES ----------------------------------------------------------------------------------------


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
    net = nets.MLP(config.hidden, act_dim, config.activation, out_scale=OUT_INIT_SCALE)
    _, unravel = ravel_pytree(net.init(jax.random.PRNGKey(0), jnp.zeros((obs_dim,))))
    n, steps = config.num_directions, config.steps_per_iteration

    def apply(theta, obs_stats: RunningStats, obs):
        """Action (act_dim,) in env units of the flat parameters theta at observation obs."""
        obs = obs_stats.normalize(obs) if config.normalize_obs else obs
        return scale_action(jnp.tanh(net.apply(unravel(theta), obs)), low, high)

    def optimizer(hp):
        return optax.chain(optax.add_decayed_weights(hp["l2_coef"]), optax.adam(hp["lr"]))

    def init(key, hparams):
        k_net, key = jax.random.split(key)
        theta, _ = ravel_pytree(net.init(k_net, jnp.zeros((obs_dim,))))
        return ESState(theta, optimizer(hparams).init(theta), RunningStats.create(obs_dim), key,
                       jnp.zeros((), jnp.int32), hparams)

    def iteration(state: ESState):
        hp = state.hparams
        key, k_noise, k_env = jax.random.split(state.key, 3)
        noise = jax.random.normal(k_noise, (n, state.params.shape[0]))
        returns, moments = evaluate_population(
            env, env_params, apply, antithetic_members(state.params, noise, hp["sigma"]),
            state.obs_stats, population_keys(k_env, n, config.episodes_per_member),
            config.episode_length)
        ranks = centered_ranks(returns[:-1])
        grad = antithetic_gradient(ranks[:n], ranks[n:], noise, hp["sigma"])
        updates, opt_state = optimizer(hp).update(-grad, state.opt_state, state.params)
        obs_stats = (merge_perturbed_obs(state.obs_stats, moments) if config.normalize_obs
                     else state.obs_stats)
        new_state = state.replace(params=optax.apply_updates(state.params, updates),
                                  opt_state=opt_state, obs_stats=obs_stats, key=key,
                                  iteration=state.iteration + 1)
        return new_state, population_metrics(state.iteration, steps, returns,
                                             jnp.linalg.norm(grad))

    def policy(state: ESState):
        return lambda obs: apply(state.params, state.obs_stats, obs)

    return Trainer(init, iteration, policy, config.num_iterations, steps,
                   hyperparameters(config))
