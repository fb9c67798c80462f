"""Baselines for the policy-gradient learners (TRPO): state-value estimates subtracted from the
returns to form advantages.

The **linear feature baseline** of Duan et al. (2016), rllab's ``LinearFeatureBaseline``, which
Flow's TRPO used (thesis Ch. 3.2.2): V(s, t) = phi(s, t) . w with

    phi(s, t) = [o, o^2, t/100, (t/100)^2, (t/100)^3, 1],   o = clip(obs, -10, 10),

2 obs_dim + 4 features, where t is the step index within the episode (0 at the reset observation),
and w fitted by ridge regression to each batch's discounted returns-to-go (``fit``).

The **value baseline** is an MLP V(obs) trained by Adam for a few epochs on the same targets.

Both are ``Baseline``s: three pure functions ``init``, ``predict`` and ``update``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from trafjax.rl import networks as nets
from trafjax.rl.optim import minibatch_epochs

OBS_CLIP = 10.0  # rllab clips observations to [-10, 10] before forming the features
TIME_SCALE = 100.0  # steps: the time features are powers of t / 100
REG = 1e-5  # ridge coefficient of the first solve
REG_TRIES = 5  # solves tried, the coefficient rising x10 each, until one is finite


def num_features(obs_dim: int) -> int:
    """Length of phi(s, t) for observations of ``obs_dim``."""
    return 2 * obs_dim + 4


def features(obs, t):
    """phi(s, t): obs (..., obs_dim), t (...) int steps since the episode began ->
    (..., 2 obs_dim + 4) float32."""
    o = jnp.clip(obs, -OBS_CLIP, OBS_CLIP)
    tau = (jnp.asarray(t, jnp.float32) / TIME_SCALE)[..., None]
    return jnp.concatenate([o, o**2, tau, tau**2, tau**3, jnp.ones_like(tau)], axis=-1)


def fit(feats, returns, reg: float = REG):
    """Ridge regression of ``returns`` (...) on ``feats`` (..., d) -> weights (d,): the minimiser
    of ||X w - y||^2 + reg ||w||^2, as rllab's ``np.linalg.lstsq(X^T X + reg I, X^T y)``.

    For float32 the normal equations are solved in column-scaled coordinates (each column divided
    by its root mean square, the Gram matrix by the number of samples: the same minimiser, a far
    better conditioned Cholesky factorisation with the cubic time features). The solve is tried
    with reg, 10 reg, ..., 10^4 reg and the first finite solution kept (zeros if none is).
    """
    x = feats.reshape(-1, feats.shape[-1])
    y = returns.reshape(-1)
    n = x.shape[0]
    scale = jnp.sqrt(jnp.mean(x**2, axis=0)) + 1e-8
    xs = x / scale
    gram = xs.T @ xs / n
    rhs = xs.T @ y / n

    def solve(r):  # w = scale * ws turns r ||w||^2 into r ||ws / scale||^2
        factor = jax.scipy.linalg.cho_factor(gram + jnp.diag(r / (n * scale**2)))
        return jax.scipy.linalg.cho_solve(factor, rhs)

    candidates = jax.vmap(solve)(reg * 10.0 ** jnp.arange(REG_TRIES))  # (REG_TRIES, d)
    finite = jnp.all(jnp.isfinite(candidates), axis=1)
    weights = jnp.where(jnp.any(finite), candidates[jnp.argmax(finite)], 0.0)
    return weights / scale


def predict(weights, feats):
    """V = feats . weights: weights (d,), feats (..., d) -> (...)."""
    return feats @ weights


class Baseline(NamedTuple):
    """A baseline as pure functions; obs (..., obs_dim), t (...) in-episode step indices.

    - ``init(key, obs_dim) -> state``;
    - ``predict(state, obs, t) -> values (...)``;
    - ``update(state, obs, t, targets, key, lr) -> (state, loss)``: fit to ``targets`` (...);
      ``loss`` is the mean squared error of the updated baseline on them. ``key`` and the
      learning rate ``lr`` are for the value baseline (the linear fit ignores them).
    """

    init: Callable[..., Any]
    predict: Callable[..., jnp.ndarray]
    update: Callable[..., tuple[Any, jnp.ndarray]]


def mean_squared_error(pred, targets):
    return jnp.mean((pred - targets) ** 2)


def linear_baseline() -> Baseline:
    """The linear feature baseline; its state is the weight vector (2 obs_dim + 4,)."""

    def init(key, obs_dim):
        return jnp.zeros(num_features(obs_dim))

    def predict_values(weights, obs, t):
        return predict(weights, features(obs, t))

    def update(weights, obs, t, targets, key, lr):
        feats = features(obs, t)
        weights = fit(feats, targets)
        return weights, mean_squared_error(predict(weights, feats), targets)

    return Baseline(init, predict_values, update)


@struct.dataclass
class ValueBaselineState:
    params: dict
    opt_state: optax.OptState  # Adam moments (the learning rate is applied outside)
    target_mean: jnp.ndarray  # () mean of the last fitted targets
    target_std: jnp.ndarray  # () their standard deviation: the net predicts standardised values


def value_baseline(hidden: Sequence[int], activation: str, epochs: int,
                   minibatches: int) -> Baseline:
    """An MLP V(obs) = mean + std * net(obs) (``networks.ValueNet``), with the targets' mean and
    std taken from each batch before fitting (rllab's ``normalize_outputs``), so it needs no
    reward scale; fitted by ``epochs`` passes of Adam over ``minibatches`` shuffled minibatches
    (the batch size must be divisible by ``minibatches``). The time index is not an input."""
    net = nets.ValueNet(tuple(hidden), activation)
    adam = optax.scale_by_adam(eps=1e-5)

    def init(key, obs_dim):
        params = net.init(key, jnp.zeros((obs_dim,)))
        return ValueBaselineState(params, adam.init(params), jnp.zeros(()), jnp.ones(()))

    def predict_values(state, obs, t):
        return state.target_mean + state.target_std * net.apply(state.params, obs)

    def loss_fn(params, obs, targets):
        return 0.5 * mean_squared_error(net.apply(params, obs), targets)

    def minibatch_step(lr):
        def step(state, mb):
            grads = jax.grad(loss_fn)(state.params, *mb)
            direction, opt_state = adam.update(grads, state.opt_state, state.params)
            params = jax.tree.map(lambda p, d: p - lr * d, state.params, direction)
            return state.replace(params=params, opt_state=opt_state), None

        return step

    def update(state, obs, t, targets, key, lr):
        obs_flat = obs.reshape(-1, obs.shape[-1])
        targets_flat = targets.reshape(-1)
        state = state.replace(target_mean=jnp.mean(targets_flat),
                              target_std=jnp.std(targets_flat) + 1e-6)
        standardized = (targets_flat - state.target_mean) / state.target_std
        state, _ = minibatch_epochs(minibatch_step(lr), state, (obs_flat, standardized), key,
                                    epochs, minibatches)
        pred = predict_values(state, obs_flat, t.reshape(-1))
        return state, mean_squared_error(pred, targets_flat)

    return Baseline(init, predict_values, update)
