"""What the population methods (ES, ``trafjax.rl.es``, and ARS, ``trafjax.rl.ars``) share:
the env-step budget of an iteration, antithetic members with common-random-number episode keys,
batched fixed-length episodes, observation statistics from the visited states (``Moments``
merged into ``RunningStats``), the linear decay of noise and step size over the run
(``decay_schedule``; of a named hyperparameter, ``hparam_schedule``) and the best unperturbed
policy seen on fixed evaluation episodes (``Best``, ``eval_keys``; the ``keep_best`` option wired
into a train state, ``KeepBest``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from trafjax.rl.normalize import RunningStats
from trafjax.rl.trainer import AlgorithmConfig
from trafjax.validation import Range, fail

DECAY = Range(0.0, 1.0, low_open=True)
"""Range of a config's ``decay`` (the final fraction of noise and step size): (0, 1]."""


class PopulationBudget(AlgorithmConfig):
    """Mixin for population configs (``num_directions`` antithetic pairs, ``episodes_per_member``
    episodes of ``episode_length`` steps, ``eval_members`` rows of the unperturbed policy,
    ``keep_best``): env steps per iteration, and keep_best's need of fixed evaluation episodes."""

    @property
    def steps_per_iteration(self) -> int:
        return population_steps(self.num_directions, self.episodes_per_member,
                                self.episode_length)

    def check(self) -> None:
        super().check()
        if self.keep_best and self.eval_members < 2:
            raise fail("eval_members", self.eval_members, ">= 2 with keep_best (the best is "
                       "chosen on the mean over these fixed episodes)")


def decay_schedule(value, decay, num_iterations: int):
    """``value`` at iteration 0, falling linearly to ``value * decay`` at the last iteration
    (``num_iterations - 1``) and held there: an optax schedule of the iteration (or optimiser
    step) count. ``value`` and ``decay`` may be traced."""
    return optax.linear_schedule(value, value * decay, max(num_iterations - 1, 1))


def hparam_schedule(hparams: dict, name: str, num_iterations: int):
    """The ``decay_schedule`` of the traced hyperparameter ``hparams[name]``, decayed to
    ``hparams["decay"]`` x its value over ``num_iterations`` iterations: an optax schedule of the
    iteration (or optimiser step) count."""
    return decay_schedule(hparams[name], hparams["decay"], num_iterations)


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


def merge_perturbed_obs(stats: RunningStats, moments: Moments,
                        num_directions: int) -> RunningStats:
    """``stats`` updated with the observations of the 2N perturbed members, from the (2N + C, E)
    ``moments`` of ``evaluate_population`` (the C unperturbed copies, last, are left out)."""
    return update_obs_stats(
        stats, jax.tree.map(lambda m: m[:2 * num_directions], moments).total())


def antithetic_members(center, noise, scale, copies: int = 1):
    """Members [center + scale noise_i (N), center - scale noise_i (N), center x copies]:
    (2N + copies, ...) from ``center`` (...) and ``noise`` (N, ...)."""
    return jnp.concatenate([center + scale * noise, center - scale * noise,
                            jnp.repeat(center[None], copies, axis=0)])


def pair_centred(r_plus, r_minus):
    """Returns of antithetic pairs less each pair's mean, (r+ - r-)/2 and (r- - r+)/2, from
    r+- (N,). The two members of a pair share their episode keys (``population_keys``), so the
    pair's mean is the baseline of its task draw (on ring-v0: the ring length, which moves a
    return by far more than a perturbation does); what is left is the perturbation's effect."""
    half = (r_plus - r_minus) / 2
    return half, -half


def population_keys(key, num_directions: int, episodes_per_member: int, copies: int = 1,
                    center=None):
    """Episode keys (2N + C, E) matching ``antithetic_members``: the two members of pair i share
    row i (common random numbers); the last C = ``copies`` rows, for the unperturbed policy, are
    fresh, or ``center`` (C, E) where given (the fixed ``eval_keys``)."""
    k_pairs, k_center = jax.random.split(key)
    pairs = jax.random.split(k_pairs, (num_directions, episodes_per_member))
    if center is None:
        center = jax.random.split(k_center, (copies, episodes_per_member))
    return jnp.concatenate([pairs, pairs, center])


EVAL_STREAM = 0x5EED
"""What ``eval_keys`` folds into a run's key: the evaluation keys are a stream of their own, and
the run's other draws are those of a run without them."""


def eval_keys(key, eval_members: int, episodes_per_member: int):
    """Fixed evaluation keys (C, E) for the C copies of the unperturbed policy, drawn once per
    run from ``key`` folded with ``EVAL_STREAM``, so that the policies of different iterations
    are compared on the same episodes."""
    return jax.random.split(jax.random.fold_in(key, EVAL_STREAM),
                            (eval_members, episodes_per_member))


@struct.dataclass
class Best:
    """The unperturbed policy with the highest mean return on the fixed evaluation episodes so
    far: its parameters, the observation statistics it acted with, and that return."""

    params: jnp.ndarray
    obs_stats: RunningStats
    value: jnp.ndarray  # () mean evaluation return; -inf before the first evaluation

    @classmethod
    def create(cls, params, obs_stats: RunningStats) -> Best:
        return cls(params, obs_stats, jnp.asarray(-jnp.inf, jnp.float32))

    def update(self, value, params, obs_stats: RunningStats) -> Best:
        """Keep (params, obs_stats) if their evaluation return ``value`` beats the best."""
        better = value > self.value
        return jax.tree.map(lambda new, old: jnp.where(better, new, old),
                            Best(params, obs_stats, jnp.asarray(value, jnp.float32)), self)


@dataclasses.dataclass(frozen=True)
class KeepBest:
    """A population config's ``keep_best`` option (static). On: the train state holds the fixed
    evaluation keys and a ``Best``, and the trained policy is the best evaluated one; off: both
    are None (the unperturbed policy is evaluated on fresh episodes) and it is the last."""

    enabled: bool
    eval_members: int
    episodes_per_member: int

    @classmethod
    def of(cls, config: PopulationBudget) -> KeepBest:
        return cls(config.keep_best, config.eval_members, config.episodes_per_member)

    def create(self, key, params, obs_stats: RunningStats) -> tuple[jnp.ndarray | None,
                                                                     Best | None]:
        """(``eval_keys`` (C, E, 2) of the run's ``key``, ``Best.create(params, obs_stats)``), or
        (None, None) when off."""
        if not self.enabled:
            return None, None
        return (eval_keys(key, self.eval_members, self.episodes_per_member),
                Best.create(params, obs_stats))

    def update(self, best: Best | None, value, params, obs_stats: RunningStats) -> Best | None:
        """``best`` after an iteration whose unperturbed (params, obs_stats) returned ``value`` on
        the evaluation keys (None when off)."""
        return best.update(value, params, obs_stats) if self.enabled else None

    def chosen(self, state):
        """What the trained policy acts with (``.params``, ``.obs_stats``): ``state.best`` when
        on, else ``state`` itself."""
        return state.best if self.enabled else state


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


def population_metrics(iteration, steps_per_iteration: int, returns, grad_norm,
                       num_directions: int):
    """Metrics of one iteration from the (2N + C,) member returns of ``antithetic_members``:
    ``policy_return`` is the mean over the C unperturbed copies."""
    return {"env_steps": (iteration + 1) * steps_per_iteration,
            "mean_return": jnp.mean(returns[:2 * num_directions]),
            "policy_return": jnp.mean(returns[2 * num_directions:]),
            "grad_norm": grad_norm}
