"""Running observation normalisation, carried in the training state (Welford / Chan updates),
and the map from raw observations to network inputs that every learner applies
(``observation_normalizer``)."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    mean: jnp.ndarray  # (obs_dim,)
    var: jnp.ndarray  # (obs_dim,)
    count: jnp.ndarray  # ()

    @classmethod
    def create(cls, obs_dim: int) -> RunningStats:
        return cls(jnp.zeros(obs_dim), jnp.ones(obs_dim), jnp.asarray(1e-4, jnp.float32))

    def update(self, batch, weight=None) -> RunningStats:
        """Merge a batch (..., obs_dim) of observations; ``weight`` (...,), if given, weighs
        each (a 0/1 mask leaves out the 0 rows; an all-zero weight changes nothing)."""
        batch = batch.reshape(-1, batch.shape[-1])
        if weight is None:
            n = batch.shape[0]
            b_mean, b_var = jnp.mean(batch, 0), jnp.var(batch, 0)
        else:
            w = weight.reshape(-1, 1)
            n = jnp.sum(w)
            b_mean = jnp.sum(w * batch, 0) / jnp.maximum(n, 1e-8)
            b_var = jnp.sum(w * (batch - b_mean) ** 2, 0) / jnp.maximum(n, 1e-8)
        total = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + b_var * n + delta**2 * self.count * n / total
        return RunningStats(mean, m2 / total, total)

    def head(self, n: int) -> RunningStats:
        """The statistics of the first ``n`` observation entries."""
        return RunningStats(self.mean[:n], self.var[:n], self.count)

    def normalize(self, obs, clip: float = 10.0):
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + 1e-8), -clip, clip)


def observation_normalizer(stats: RunningStats, enabled: bool) -> Callable:
    """The network input of raw observations (..., obs_dim): ``stats.normalize`` where
    ``enabled`` (static: a config's ``normalize_obs``), else the identity."""
    return stats.normalize if enabled else lambda obs: obs
