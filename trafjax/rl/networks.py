"""Networks of the flat learners (flax.linen): MLPs, policies, value and Q functions.

Shapes: observations (..., obs_dim), actions (..., act_dim). Continuous actions live in the env's
Box [low, high]; policies work in [-1, 1] and ``actions.scale_action`` maps to the box.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from trafjax.rl.actions import scale_action

Activation = Literal["tanh", "relu", "elu"]
"""The hidden-layer nonlinearities a config may name: the keys of ``ACTIVATIONS``."""

ACTIVATIONS: dict[Activation, Callable] = {"tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu}

MatmulPrecision = Literal["float32", "bfloat16"]
"""How a dense layer multiplies: ``float32`` throughout, or ``bfloat16``: inputs and kernel
rounded to bfloat16, products accumulated and returned in float32 (weights, biases, activations,
gradients and optimiser states stay float32). See ``mixed_precision_dot``."""


def mixed_precision_dot(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """``lax.dot_general`` on bfloat16-rounded operands with float32 accumulation and output.

    On this project's CPUs (AVX-512 / AMX-BF16) XLA runs such a dot through its bfloat16 kernels
    when it is canonical (x @ W, the forward pass of a dense layer): about 2-4x the float32 rate
    at (128, 256) x (256, 256). The transposed dots of the backward pass (g @ W^T, x^T @ g) fall
    back to float32 kernels, so a full gradient step gains less (``docs/results.md``)."""
    del preferred_element_type  # always float32
    return jax.lax.dot_general(lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16),
                               dimension_numbers, precision=precision,
                               preferred_element_type=jnp.float32)


DOT_GENERAL: dict[MatmulPrecision, Callable | None] = {"float32": None,
                                                       "bfloat16": mixed_precision_dot}


def orthogonal(scale: float = 1.0):
    """Orthogonal kernel initializer (Saxe et al. 2014), the distribution of flax's
    ``nn.initializers.orthogonal`` for 2-D kernels, from the same Gaussian draw.

    The orthonormal factor comes from Gram-Schmidt applied twice per column (plain JAX ops), not
    LAPACK's QR: several QR custom calls in one compiled program (the two levels of a hierarchy
    and their twin critics) deadlocked XLA's CPU runtime with jax 0.10. Kernel (n_in, n_out);
    the longer side gets orthonormal vectors.
    """

    def init(key, shape, dtype=jnp.float32):
        rows, cols = shape
        tall = rows >= cols
        a = jax.random.normal(key, (rows, cols) if tall else (cols, rows), jnp.float32)

        def column(j, q):
            v = a[:, j]
            done = q * (jnp.arange(q.shape[1]) < j)
            for _ in range(2):  # re-orthogonalise once: classical GS loses orthogonality
                v = v - done @ (done.T @ v)
            return q.at[:, j].set(v / jnp.linalg.norm(v))

        q = jax.lax.fori_loop(0, a.shape[1], column, jnp.zeros_like(a))
        return (scale * (q if tall else q.T)).astype(dtype)

    return init


class MLP(nn.Module):
    """Hidden layers of ``hidden`` units with ``activation``, then a linear layer of ``out``.

    ``dropout_rate`` > 0 drops hidden units (after each activation) when called with
    ``deterministic=False``, which needs a ``"dropout"`` rng (``apply(..., rngs=...)``)."""

    hidden: Sequence[int]
    out: int
    activation: Activation = "tanh"
    out_scale: float = 1.0  # orthogonal init gain of the last layer
    dropout_rate: float = 0.0
    matmul: MatmulPrecision = "float32"

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        act = ACTIVATIONS[self.activation]
        dot = DOT_GENERAL[self.matmul]
        for h in self.hidden:
            x = act(nn.Dense(h, kernel_init=orthogonal(np.sqrt(2)), dot_general=dot)(x))
            if self.dropout_rate > 0.0:
                x = nn.Dropout(self.dropout_rate, deterministic=deterministic)(x)
        return nn.Dense(self.out, kernel_init=orthogonal(self.out_scale), dot_general=dot)(x)


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian policy: mean = MLP(obs), a state-independent log std.

    Returns (mean, log_std), both (..., act_dim)."""

    hidden: Sequence[int]
    act_dim: int
    activation: Activation = "tanh"
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs):
        mean = MLP(self.hidden, self.act_dim, self.activation, out_scale=0.01)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.act_dim,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class DeterministicPolicy(nn.Module):
    """a = tanh(MLP(obs)) in [-1, 1]."""

    hidden: Sequence[int]
    act_dim: int
    activation: Activation = "relu"
    matmul: MatmulPrecision = "float32"

    @nn.compact
    def __call__(self, obs):
        return jnp.tanh(MLP(self.hidden, self.act_dim, self.activation, matmul=self.matmul)(obs))


class ValueNet(nn.Module):
    """V(obs), a scalar per observation."""

    hidden: Sequence[int]
    activation: Activation = "tanh"

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1, self.activation)(obs)[..., 0]


class QNet(nn.Module):
    """Q(obs, action), a scalar per pair."""

    hidden: Sequence[int]
    activation: Activation = "relu"
    matmul: MatmulPrecision = "float32"

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        return MLP(self.hidden, 1, self.activation, matmul=self.matmul)(x)[..., 0]


def gaussian_log_prob(mean, log_std, x):
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) / jnp.exp(log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), axis=-1)


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q):
    """KL(p || q) of diagonal Gaussians, summed over the last axis."""
    var_p, var_q = jnp.exp(2 * log_std_p), jnp.exp(2 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5,
                   axis=-1)


def sample_gaussian(key, mean, log_std):
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)


def sampling_policy(policy_net, policy_params, normalize, low, high):
    """The stochastic policy of a Gaussian policy network, as ``rollout.collect`` steps it:
    ``act(key, obs) -> (action scaled to [low, high], {"raw": the sampled raw action
    (..., act_dim), "log_prob": its log density (...)})``; ``normalize(obs)`` is applied first."""

    def act(key, obs):
        mean, log_std = policy_net.apply(policy_params, normalize(obs))
        raw = sample_gaussian(key, mean, log_std)
        return scale_action(raw, low, high), {"raw": raw,
                                              "log_prob": gaussian_log_prob(mean, log_std, raw)}

    return act


def mean_action_policy(policy_net, policy_params, normalize, low, high):
    """The deterministic policy of a Gaussian policy network: obs -> its mean action, scaled to
    [low, high]; ``normalize(obs)`` is applied first."""

    def act(obs):
        mean, _ = policy_net.apply(policy_params, normalize(obs))
        return scale_action(mean, low, high)

    return act
