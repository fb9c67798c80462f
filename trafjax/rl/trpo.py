"""Trust Region Policy Optimisation (Schulman et al. 2015) as Flow's ring experiments ran it
(rllab, thesis Ch. 3.2.2): KL step 0.01, gamma 0.999, a linear feature baseline, a diagonal
Gaussian MLP policy (32, 32, 32) tanh; one compiled loop.

Each iteration collects ``num_steps`` steps of ``num_envs`` envs, forms advantages from the
baseline (GAE; lambda 1 gives rllab's plain discounted returns minus the baseline), standardises
them, and takes one natural-gradient step: the surrogate gradient g, the direction x = F^-1 g by
conjugate gradient on Fisher-vector products (F the Hessian of the mean KL, plus damping), the
step sqrt(2 max_kl / x^T F x) x, shrunk by ``backtrack_coeff`` until the mean KL is within
``max_kl`` and the surrogate improves (else the policy is kept). Then the baseline is refitted.

Returns-to-go bootstrap from the baseline (the one fitted on the previous batch, as rllab predicts
before it fits) wherever a collected segment stops: at the end of the batch, and at time-limit
truncations (the time limit is treated as a cut of an unbounded task, as ``rollout.gae`` does; rllab
instead ends paths there with no bootstrap). Terminations (collisions) do not bootstrap. The
linear baseline's time features are fitted on the in-episode times of the batch, so let a batch
hold whole episodes (``num_steps`` a multiple of the horizon, the default for ring-v0): with
``num_steps`` 1000 of a 3000-step episode each fit extrapolates the cubic in t to the next
batch's times (explained variance about -12 on ring-v0 after a reset).

``make_train(TRPOConfig(...), env, env_params)`` returns a ``Trainer``; float fields of the config
are traced hyperparameters (``trainer.init(key, hparams)``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from trafjax.rl import networks as nets
from trafjax.rl.actions import box_bounds
from trafjax.rl.baseline import linear_baseline, value_baseline
from trafjax.rl.normalize import RunningStats, observation_normalizer
from trafjax.rl.rollout import collect, gae, mean_episode_return, training_env
from trafjax.rl.trainer import RolloutBudget, Trainer, check_config_type, hyperparameters
from trafjax.validation import (
    FINITE,
    FRACTION,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    checked,
    fail,
)

Baseline = Literal["linear", "value"]
"""``linear``: rllab's feature baseline; ``value``: an MLP (``trafjax.rl.baseline``)."""

BACKTRACK_COEFF = Range(0.0, 1.0, low_open=True, high_open=True)
"""Each backtracking try shrinks the step by this factor (1 would retry the same step, 0 a null
one)."""


@dataclasses.dataclass(frozen=True)
class TRPOConfig(RolloutBudget):
    """Static sizes and options, and the float hyperparameters (traced), each with its valid
    range (checked on construction); KL in nats per sample, steps in env steps."""

    total_steps: int = checked(6_000_000, POSITIVE_INT, "env steps")  # thesis Ch. 3: 6 M samples
    num_envs: int = checked(20, POSITIVE_INT)
    num_steps: int = checked(3000, POSITIVE_INT, "steps per env")  # whole ring-v0 episodes
    gamma: float = checked(0.999, FRACTION)  # discount per env step (1: undiscounted)
    gae_lambda: float = checked(1.0, FRACTION)  # 1: plain returns-to-go (rllab); 0.97 usual GAE
    max_kl: float = checked(0.01, POSITIVE, "nats")  # the trust region: mean KL(old || new)
    cg_iters: int = checked(10, POSITIVE_INT)
    cg_damping: float = checked(0.1, NON_NEGATIVE)  # (F + damping I) v; 0: the plain Fisher
    fisher_subsample: int = checked(5, POSITIVE_INT)  # F from every n-th sample (baselines 5)
    backtrack_coeff: float = checked(0.8, BACKTRACK_COEFF)
    backtrack_iters: int = checked(10, POSITIVE_INT)
    init_log_std: float = checked(0.0, FINITE)  # rllab's init_std 1
    policy_hidden: tuple[int, ...] = checked((32, 32, 32), POSITIVE_INT, "units")
    activation: nets.Activation = "tanh"
    baseline: Baseline = "linear"
    value_hidden: tuple[int, ...] = checked((64, 64), POSITIVE_INT, "units")
    value_lr: float = checked(1e-3, POSITIVE)
    value_epochs: int = checked(5, POSITIVE_INT)
    value_minibatches: int = checked(8, POSITIVE_INT)
    normalize_obs: bool = False
    init_policy: str = ""  # a TRPO run folder: start from its final policy (Ch. 7.3.2's transfer)
    init_policy_seed: int = checked(0, NON_NEGATIVE_INT)  # which of that run's seeds

    def check(self) -> None:
        super().check()
        if self.baseline == "value" and self.steps_per_iteration % self.value_minibatches:
            raise fail("value_minibatches", self.value_minibatches,
                       f"a divisor of num_envs * num_steps = {self.steps_per_iteration} "
                       "(baseline = 'value')")


@struct.dataclass
class TRPOState:
    policy: dict
    baseline: Any  # the baseline's state (linear weights, or value-net params and Adam moments)
    obs_stats: RunningStats
    env_state: object
    obs: jnp.ndarray  # (num_envs, obs_dim)
    episode_step: jnp.ndarray  # (num_envs,) int32: in-episode step index of ``obs``
    key: jnp.ndarray
    iteration: jnp.ndarray
    hparams: dict


def conjugate_gradient(fvp, b, iters: int, residual_tol: float = 1e-10):
    """Solve A x = b for a symmetric positive-definite A given as ``fvp(v) = A v``.

    b: (n,). Up to ``iters`` conjugate-gradient iterations from x = 0, stopping early once the
    squared residual r.r <= ``residual_tol``. Returns x (n,)."""

    def not_done(carry):
        k, _, _, _, rr = carry
        return (k < iters) & (rr > residual_tol)

    def cg_step(carry):
        k, x, r, p, rr = carry
        ap = fvp(p)
        alpha = rr / (p @ ap)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = r @ r
        return k + 1, x, r, r + (rr_new / rr) * p, rr_new

    init = (jnp.zeros((), jnp.int32), jnp.zeros_like(b), b, b, b @ b)
    return jax.lax.while_loop(not_done, cg_step, init)[1]


def backtracking_line_search(objective, constraint, x0, full_step, max_constraint, coeff,
                             iters: int):
    """Try x0 + coeff^k full_step for k = 0, 1, ..., iters - 1 and accept the first whose
    ``objective`` exceeds objective(x0) and whose ``constraint`` is <= ``max_constraint``
    (NaNs fail both); if none does, return x0 exactly.

    x0, full_step: (n,). Returns (x, info) with info: ``accepted`` (1.0 or 0.0), ``steps``
    (candidates evaluated), ``improvement`` and ``constraint`` of the returned x (0 if rejected).
    """
    f0 = objective(x0)

    def not_done(carry):
        k, accepted, *_ = carry
        return (k < iters) & ~accepted

    def try_step(carry):
        k = carry[0]
        x = x0 + coeff**k * full_step
        improvement, kl = objective(x) - f0, constraint(x)
        accepted = (improvement > 0.0) & (kl <= max_constraint)
        return k + 1, accepted, x, improvement, kl

    zero = jnp.zeros((), x0.dtype)
    init = (jnp.zeros((), jnp.int32), jnp.zeros((), bool), x0, zero, zero)
    steps, accepted, x, improvement, kl = jax.lax.while_loop(not_done, try_step, init)
    info = {"accepted": accepted.astype(jnp.float32), "steps": steps.astype(jnp.float32),
            "improvement": jnp.where(accepted, improvement, 0.0),
            "constraint": jnp.where(accepted, kl, 0.0)}
    return jnp.where(accepted, x, x0), info


def natural_gradient_step(apply_fn, params, obs, raw_actions, advantages, max_kl, damping,
                          cg_iters: int, backtrack_coeff, backtrack_iters: int,
                          fisher_subsample: int = 1):
    """One TRPO policy update of a diagonal Gaussian policy ``apply_fn(params, obs) ->
    (mean, log_std)`` on a flat batch: obs (B, obs_dim), raw_actions (B, act_dim) the sampled
    (unclipped) actions, advantages (B,) (already standardised).

    Maximises the surrogate mean(pi_new(a|s) / pi_old(a|s) A) within mean KL(old || new) <=
    ``max_kl``, both over the whole batch; the Fisher-vector products of the conjugate gradient
    use every ``fisher_subsample``-th sample. Returns (new params, info:
    ``surrogate_improvement``, ``kl``, ``line_search_accepted``, ``line_search_steps``)."""
    flat_old, unravel = ravel_pytree(params)
    mean_old, log_std_old = jax.lax.stop_gradient(apply_fn(params, obs))
    log_prob_old = nets.gaussian_log_prob(mean_old, log_std_old, raw_actions)

    def surrogate(flat):
        mean, log_std = apply_fn(unravel(flat), obs)
        ratio = jnp.exp(nets.gaussian_log_prob(mean, log_std, raw_actions) - log_prob_old)
        return jnp.mean(ratio * advantages)

    def mean_kl(flat, stride=1):
        mean, log_std = apply_fn(unravel(flat), obs[::stride])
        return jnp.mean(nets.gaussian_kl(mean_old[::stride], log_std_old[::stride], mean,
                                         log_std))

    # v -> (Hessian of the mean KL) v, linearised once for all the conjugate-gradient iterations
    _, kl_hvp = jax.linearize(jax.grad(lambda flat: mean_kl(flat, fisher_subsample)), flat_old)

    def fvp(v):
        return kl_hvp(v) + damping * v

    direction = conjugate_gradient(fvp, jax.grad(surrogate)(flat_old), cg_iters)
    step_size = jnp.sqrt(2.0 * max_kl / jnp.maximum(direction @ fvp(direction), 1e-12))
    flat_new, ls = backtracking_line_search(surrogate, mean_kl, flat_old, step_size * direction,
                                            max_kl, backtrack_coeff, backtrack_iters)
    info = {"surrogate_improvement": ls["improvement"], "kl": ls["constraint"],
            "line_search_accepted": ls["accepted"], "line_search_steps": ls["steps"]}
    return unravel(flat_new), info


def episode_steps(start, dones):
    """In-episode step index of each collected observation, from the done flags.

    start (num_envs,) int32: index of the first observation; dones (T, num_envs) bool.
    Returns (t (T, num_envs) int32, index of the observation after the last step (num_envs,))."""

    def advance(t, done):
        return jnp.where(done, 0, t + 1), t

    end, t = jax.lax.scan(advance, start, dones)
    return t, end


def standardize(x):
    return (x - jnp.mean(x)) / (jnp.std(x) + 1e-8)


def explained_variance(pred, targets):
    """1 - Var(targets - pred) / Var(targets): 1 is a perfect baseline, 0 a constant one."""
    return 1.0 - jnp.var(targets - pred) / (jnp.var(targets) + 1e-8)


def check_same_shapes(given, expected) -> None:
    """Raise ``ValueError`` unless the pytrees ``given`` and ``expected`` have the same
    structure and leaf shapes (a warm-start policy of another task)."""
    shapes = [jax.tree.map(jnp.shape, t) for t in (given, expected)]
    if jax.tree.structure(given) != jax.tree.structure(expected) or shapes[0] != shapes[1]:
        raise ValueError("the initial policy does not fit this task (different observation or "
                         "action sizes, or hidden layers)")


def config_baseline(config: TRPOConfig):
    """The ``trafjax.rl.baseline.Baseline`` that ``config.baseline`` names."""
    if config.baseline == "linear":
        return linear_baseline()
    return value_baseline(config.value_hidden, config.activation, config.value_epochs,
                          config.value_minibatches)


def init_policy(policy_net, key, obs_dim: int, init_log_std):
    """Fresh parameters of the Gaussian ``policy_net`` for observations (obs_dim,), with every
    entry of its log std (act_dim,) set to ``init_log_std`` (a traced hyperparameter)."""
    params = policy_net.init(key, jnp.zeros((obs_dim,)))
    params["params"]["log_std"] = jnp.full((policy_net.act_dim,), init_log_std)
    return params


def baseline_advantages(baseline, baseline_state, normalize, tr, obs_in, t, hp):
    """The ``baseline``'s values of the collected transitions ``tr`` (leaves (T, num_envs, ...)),
    their GAE advantages and the baseline's targets (returns-to-go bootstrapped by the baseline
    where a segment stops), all (T, num_envs). ``obs_in``: the network inputs of ``tr.obs``;
    ``t`` (T, num_envs): their in-episode step indices; ``normalize`` maps raw observations to
    network inputs."""
    values = baseline.predict(baseline_state, obs_in, t)
    next_values = baseline.predict(baseline_state, normalize(tr.next_obs), t + 1)
    adv, targets = gae(tr.reward, values, next_values, tr.terminated.astype(jnp.float32),
                       (tr.terminated | tr.truncated).astype(jnp.float32), hp["gamma"],
                       hp["gae_lambda"])
    return values, adv, targets


def learn_from_batch(policy_net, baseline, config: TRPOConfig, state: TRPOState, tr, t, key):
    """One iteration's learning from the collected transitions ``tr`` (leaves
    (T, num_envs, ...), extras {"raw"}) at in-episode steps ``t`` (T, num_envs): advantages
    from the baseline of ``state``, the natural-gradient step of its policy on the whole
    batch, then the baseline refitted to the batch's targets (``key`` split for it).
    -> (policy, baseline state, key, metrics but ``env_steps`` and ``mean_return``)."""
    hp = state.hparams
    normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
    obs_in = normalize(tr.obs)
    values, adv, targets = baseline_advantages(baseline, state.baseline, normalize, tr, obs_in,
                                               t, hp)
    raw = tr.extras["raw"]
    policy, info = natural_gradient_step(
        policy_net.apply, state.policy, obs_in.reshape(-1, obs_in.shape[-1]),
        raw.reshape(-1, raw.shape[-1]), standardize(adv).reshape(-1), hp["max_kl"],
        hp["cg_damping"], config.cg_iters, hp["backtrack_coeff"], config.backtrack_iters,
        config.fisher_subsample)
    key, k_baseline = jax.random.split(key)
    baseline_state, baseline_loss = baseline.update(state.baseline, obs_in, t, targets,
                                                    k_baseline, hp["value_lr"])
    metrics = {**info, "baseline_loss": baseline_loss,
               "explained_variance": explained_variance(values, targets),
               "entropy": jnp.mean(nets.gaussian_entropy(policy["params"]["log_std"]))}
    return policy, baseline_state, key, metrics


def make_train(config: TRPOConfig, env, env_params, initial_policy=None) -> Trainer:
    """The TRPO ``Trainer`` of ``env`` (a single, unbatched env with a Box action space).

    ``initial_policy``: (policy params, ``RunningStats``) to start every seed from (a warm
    start, ``config.init_policy``; the runner loads it), instead of a fresh policy; its shapes
    must be this task's (``ValueError`` otherwise).

    Metrics per iteration: ``env_steps``, ``mean_return`` (of the episodes that ended, NaN if
    none), ``surrogate_improvement`` (in standardised-advantage units), ``kl`` (mean KL of the
    accepted step, 0 if rejected), ``line_search_accepted`` (0 or 1), ``line_search_steps``,
    ``baseline_loss`` (mean squared error of the refitted baseline on the batch's targets, in
    reward units squared), ``explained_variance`` (of the baseline used for the advantages) and
    ``entropy`` (of the new policy, nats per action)."""
    check_config_type(config, TRPOConfig)
    venv = training_env(env, config.num_envs)
    space = env.action_space(env_params)
    low, high = box_bounds(space)
    act_dim, obs_dim = space.shape[0], env.observation_space(env_params).shape[0]
    policy_net = nets.GaussianPolicy(config.policy_hidden, act_dim, config.activation)
    baseline = config_baseline(config)
    if initial_policy is not None:
        fresh = init_policy(policy_net, jax.random.PRNGKey(0), obs_dim, 0.0)
        check_same_shapes(initial_policy, (fresh, RunningStats.create(obs_dim)))

    def init(key, hparams):
        k_pi, k_b, k_env, key = jax.random.split(key, 4)
        obs, env_state = venv.reset(k_env, env_params)
        pi, stats = ((init_policy(policy_net, k_pi, obs_dim, hparams["init_log_std"]),
                      RunningStats.create(obs_dim))
                     if initial_policy is None else jax.tree.map(jnp.asarray, initial_policy))
        return TRPOState(pi, baseline.init(k_b, obs_dim), stats, env_state, obs,
                         jnp.zeros((config.num_envs,), jnp.int32), key,
                         jnp.zeros((), jnp.int32), hparams)

    def iteration(state: TRPOState):
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
        act = nets.sampling_policy(policy_net, state.policy, normalize, low, high)
        env_state, obs, key, tr = collect(venv, env_params, state.env_state, state.obs,
                                          state.key, act, config.num_steps)
        t, episode_step = episode_steps(state.episode_step, tr.terminated | tr.truncated)
        policy, baseline_state, key, metrics = learn_from_batch(policy_net, baseline, config,
                                                                state, tr, t, key)
        obs_stats = state.obs_stats.update(tr.obs) if config.normalize_obs else state.obs_stats
        new_state = state.replace(policy=policy, baseline=baseline_state, obs_stats=obs_stats,
                                  env_state=env_state, obs=obs, episode_step=episode_step,
                                  key=key, iteration=state.iteration + 1)
        metrics["env_steps"] = (state.iteration + 1) * config.steps_per_iteration
        metrics["mean_return"] = mean_episode_return(tr)
        return new_state, metrics

    def policy(state: TRPOState):
        normalize = observation_normalizer(state.obs_stats, config.normalize_obs)
        return nets.mean_action_policy(policy_net, state.policy, normalize, low, high)

    return Trainer(init, iteration, policy, config.num_iterations, config.steps_per_iteration,
                   hyperparameters(config))
