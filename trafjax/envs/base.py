"""The functional environment API and its wrappers.

    env, params = trafjax.envs.make("ring-v0")
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

An ``Env`` is a frozen (static, hashable) object; everything numeric is in ``params`` (traced) or
``state``. Wrappers compose: ``EpisodeStats(AutoReset(FrameStack(Vmap(env), 5)))``. Every wrapper
is written with element-wise ops, so it works on a single env and on a ``Vmap``-ed batch alike.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.validation import validate


@dataclasses.dataclass(frozen=True)
class Box:
    """A box space: ``low`` <= x <= ``high`` element-wise, of ``shape`` and ``dtype``."""

    low: float | np.ndarray
    high: float | np.ndarray
    shape: tuple[int, ...]
    dtype: Any = np.float32

    def sample(self, key) -> jnp.ndarray:
        """Uniform sample; unbounded dimensions are drawn from N(0, 1)."""
        low = np.broadcast_to(np.asarray(self.low, np.float32), self.shape)
        high = np.broadcast_to(np.asarray(self.high, np.float32), self.shape)
        bounded = np.isfinite(low) & np.isfinite(high)
        u = jax.random.uniform(key, self.shape, minval=np.where(bounded, low, 0.0),
                               maxval=np.where(bounded, high, 1.0))
        return jnp.where(bounded, u, jax.random.normal(key, self.shape)).astype(self.dtype)

    def contains(self, x) -> jnp.ndarray:
        x = jnp.asarray(x)
        if x.shape != self.shape:
            return jnp.asarray(False)
        return jnp.all((x >= self.low) & (x <= self.high))

    def to_gymnasium(self) -> gymnasium.spaces.Box:
        low = np.broadcast_to(np.asarray(self.low, self.dtype), self.shape)
        high = np.broadcast_to(np.asarray(self.high, self.dtype), self.shape)
        return gymnasium.spaces.Box(low=low, high=high, shape=self.shape, dtype=self.dtype)


def finite_action(action, low, high):
    """The env-boundary rule for actions: ``action`` clipped to [low, high] with every non-finite
    entry replaced (NaN -> 0, +inf -> high, -inf -> low), so a bad action can never poison the
    traffic state. -> (sanitised float32 action, number of non-finite entries as int32)."""
    action = jnp.asarray(action, jnp.float32)
    bad = jnp.sum(~jnp.isfinite(action), dtype=jnp.int32)
    clean = jnp.where(jnp.isnan(action), 0.0, action)
    return jnp.clip(clean, low, high), bad


def invalid_outcome(invalid, obs, reward):
    """A numerically invalid traffic state ends the episode: zero observation and reward, so no
    NaN reaches a learner. -> (obs, reward)."""
    return jnp.where(invalid, 0.0, obs), jnp.where(invalid, 0.0, reward)


class Env:
    """Base class of functional environments; subclasses are frozen dataclasses."""

    name: str = "env"

    def default_params(self):
        raise NotImplementedError

    def reset(self, key, params):
        """-> (obs, state)"""
        raise NotImplementedError

    def step(self, key, state, action, params):
        """-> (obs, state, reward, terminated, truncated, info)"""
        raise NotImplementedError

    def observation_space(self, params) -> Box:
        """Space of one observation; built from concrete params, outside ``jit``."""
        raise NotImplementedError

    def action_space(self, params) -> Box:
        """Space of one action; built from concrete params, outside ``jit``."""
        raise NotImplementedError

    def check_params(self, params) -> None:
        """Refuse ``params`` this env cannot run, with one line (``ValidationError``): fields
        outside their declared ranges, and what an env adds (e.g. vehicles that do not fit on
        the road). Called where params enter: ``make``, the runner, the Gymnasium adapter."""
        validate(params)

    def prepare_params(self, params):
        """``params`` with what an env computes once on the host before training (e.g. a bank of
        warmed-up traffic states); called by the runner after the overrides and the checks.
        Default: ``params`` unchanged."""
        return params

    @property
    def unwrapped(self) -> Env:
        return self


@dataclasses.dataclass(frozen=True)
class Wrapper(Env):
    """Forwards everything to ``env``; subclasses override what they change."""

    env: Env

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.env.name

    def default_params(self):
        return self.env.default_params()

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        return self.env.step(key, state, action, params)

    def observation_space(self, params) -> Box:
        return self.env.observation_space(params)

    def action_space(self, params) -> Box:
        return self.env.action_space(params)

    def check_params(self, params) -> None:
        self.env.check_params(params)

    def prepare_params(self, params):
        return self.env.prepare_params(params)

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    def __getattr__(self, attr):
        if attr == "env":  # not yet set during construction
            raise AttributeError(attr)
        return getattr(self.env, attr)


@dataclasses.dataclass(frozen=True)
class Vmap(Wrapper):
    """A batch of envs: keys, states and actions get a leading axis of size ``num_envs``.

    ``reset(key, params)`` takes one key and splits it. Params are shared unless
    ``params_batched`` (then they carry the leading axis too: domain randomisation, sweeps).
    """

    num_envs: int = 1
    params_batched: bool = False

    def _axis(self):
        return 0 if self.params_batched else None

    def reset(self, key, params):
        keys = jax.random.split(key, self.num_envs)
        return jax.vmap(self.env.reset, in_axes=(0, self._axis()))(keys, params)

    def step(self, key, state, action, params):
        keys = jax.random.split(key, self.num_envs)
        return jax.vmap(self.env.step, in_axes=(0, 0, 0, self._axis()))(keys, state, action, params)


def _select(done, new, old):
    """Per-env select of pytrees whose leaves have the batch shape of ``done`` as leading axes."""

    def pick(n, o):
        d = jnp.reshape(done, done.shape + (1,) * (n.ndim - done.ndim))
        return jnp.where(d, n, o)

    return jax.tree.map(pick, new, old)


SYNC_AXIS = "seeds"
"""Name of the vmapped axis of replicas (training seeds, grid points) that reset together."""


def any_across_replicas(flag, axis_name: str = SYNC_AXIS):
    """``flag`` OR-ed over the vmapped axis ``axis_name`` when one is bound (else ``flag``).

    Under ``jax.vmap(..., axis_name=SYNC_AXIS)`` the result is the same for every replica, so a
    ``lax.cond`` on it stays a real branch instead of becoming a select that runs both sides.
    """
    try:
        return jax.lax.psum(flag.astype(jnp.int32), axis_name) > 0
    except NameError:  # no such vmapped axis in scope: trace-time, static
        return flag


@dataclasses.dataclass(frozen=True)
class AutoReset(Wrapper):
    """Reset finished episodes inside ``step``; the returned obs is then the new episode's first
    and ``info["final_obs"]`` holds the last obs of the finished one.

    The reset runs under ``lax.cond`` on "any env done", so on a ``Vmap``-ed batch whose episodes
    end together (fixed horizons) it costs one reset per episode, not one per step. Under a vmap
    over replicas (seeds), a batched predicate would turn the cond into a select that resets every
    step (750 warm-up steps per step on ``ring-v0``); vmap replicas with
    ``axis_name=SYNC_AXIS`` and the predicate is taken over all of them. (For the same reason,
    wrap the batch: do not vmap an ``AutoReset``.)
    """

    def step(self, key, state, action, params):
        key_step, key_reset = jax.random.split(key)
        obs, state, reward, terminated, truncated, info = self.env.step(
            key_step, state, action, params
        )
        done = terminated | truncated

        def reset(_):
            obs_r, state_r = self.env.reset(key_reset, params)
            return _select(done, obs_r, obs), _select(done, state_r, state)

        new_obs, new_state = jax.lax.cond(any_across_replicas(jnp.any(done)), reset,
                                          lambda _: (obs, state), None)
        info = {**info, "final_obs": obs}
        return new_obs, new_state, reward, terminated, truncated, info


@struct.dataclass
class EpisodeStatsState:
    env_state: Any
    episode_return: jnp.ndarray
    episode_length: jnp.ndarray
    returned_episode_return: jnp.ndarray
    returned_episode_length: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class EpisodeStats(Wrapper):
    """Adds ``info["returned_episode_return"]``, ``info["returned_episode_length"]`` (of the last
    finished episode) and ``info["returned_episode"]`` (this step ended one). Put it outside
    ``AutoReset``."""

    def reset(self, key, params):
        obs, env_state = self.env.reset(key, params)
        zeros = jnp.zeros(obs.shape[:-1])  # one entry per env: observations are vectors
        return obs, EpisodeStatsState(env_state, zeros, zeros.astype(jnp.int32), zeros,
                                      zeros.astype(jnp.int32))

    def step(self, key, state, action, params):
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            key, state.env_state, action, params
        )
        done = terminated | truncated
        ret = state.episode_return + reward
        length = state.episode_length + 1
        state = EpisodeStatsState(
            env_state=env_state,
            episode_return=jnp.where(done, 0.0, ret),
            episode_length=jnp.where(done, 0, length),
            returned_episode_return=jnp.where(done, ret, state.returned_episode_return),
            returned_episode_length=jnp.where(done, length, state.returned_episode_length),
        )
        info = {
            **info,
            "returned_episode_return": state.returned_episode_return,
            "returned_episode_length": state.returned_episode_length,
            "returned_episode": done,
        }
        return obs, state, reward, terminated, truncated, info


@struct.dataclass
class FrameStackState:
    env_state: Any
    frames: jnp.ndarray  # (..., num_frames, obs_dim), newest last


@dataclasses.dataclass(frozen=True)
class FrameStack(Wrapper):
    """Observation = the ``num_frames`` most recent observations, flattened, oldest first; at reset
    every frame is the first observation. Put it inside ``AutoReset``."""

    num_frames: int = 5

    def observation_space(self, params) -> Box:
        space = self.env.observation_space(params)
        tile = lambda b: np.tile(np.broadcast_to(b, space.shape), self.num_frames)  # noqa: E731
        return Box(tile(space.low), tile(space.high), (space.shape[0] * self.num_frames,),
                   space.dtype)

    def reset(self, key, params):
        obs, env_state = self.env.reset(key, params)
        frames = jnp.repeat(obs[..., None, :], self.num_frames, axis=-2)
        return self._flat(frames), FrameStackState(env_state, frames)

    def step(self, key, state, action, params):
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            key, state.env_state, action, params
        )
        frames = jnp.concatenate([state.frames[..., 1:, :], obs[..., None, :]], axis=-2)
        return self._flat(frames), FrameStackState(env_state, frames), reward, terminated, \
            truncated, info

    @staticmethod
    def _flat(frames):
        return frames.reshape(frames.shape[:-2] + (-1,))
