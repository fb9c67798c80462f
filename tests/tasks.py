"""Small JAX control tasks for the short learning tests (functional trafjax Env API)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.envs.base import Box, Env
from trafjax.rl.trainer import with_memory


@struct.dataclass
class PointMassParams:
    dt: float = 0.1  # s
    action_scale: float = 1.0  # m/s^2 per unit action
    start_range: float = 1.0  # m, |x0| <= start_range


@struct.dataclass
class PointMassState:
    x: jnp.ndarray
    v: jnp.ndarray
    t: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class PointMass(Env):
    """Drive a 1-D point mass to the origin and hold it there.

    obs [x, v]; action: acceleration in [-1, 1]; reward -(x^2 + 0.1 v^2 + 0.01 a^2) per step;
    ``horizon`` steps per episode. Over 100 steps with x0 uniform in [-1, 1], the zero action
    scores about -26 and the linear feedback a = -2x - 2v about -1.9.
    """

    horizon: int = 100
    name: str = "point-mass"

    def default_params(self):
        return PointMassParams()

    def observation_space(self, params):
        return Box(-jnp.inf, jnp.inf, (2,))

    def action_space(self, params):
        return Box(-1.0, 1.0, (1,))

    def reset(self, key, params):
        x = jax.random.uniform(key, (), minval=-params.start_range, maxval=params.start_range)
        state = PointMassState(x, jnp.zeros(()), jnp.zeros((), jnp.int32))
        return self._obs(state), state

    def step(self, key, state, action, params):
        a = jnp.clip(jnp.asarray(action).reshape(()), -1.0, 1.0) * params.action_scale
        v = state.v + a * params.dt
        x = state.x + v * params.dt
        reward = -(x**2 + 0.1 * v**2 + 0.01 * a**2)
        state = PointMassState(x, v, state.t + 1)
        truncated = state.t >= self.horizon
        return self._obs(state), state, reward, jnp.zeros((), bool), truncated, {}

    @staticmethod
    def _obs(state):
        return jnp.stack([state.x, state.v]).astype(jnp.float32)


def linear_policy_return(env, params, gain_x, gain_v, episodes=64, seed=0):
    """Mean return of a = clip(-gain_x x - gain_v v) over ``episodes`` (for thresholds)."""

    def episode(key):
        obs, state = env.reset(key, params)

        def body(carry, _):
            obs, state, ret = carry
            action = jnp.clip(-gain_x * obs[0] - gain_v * obs[1], -1.0, 1.0)[None]
            obs, state, r, *_ = env.step(key, state, action, params)
            return (obs, state, ret + r), None

        (_, _, ret), _ = jax.lax.scan(body, (obs, state, 0.0), None, length=env.horizon)
        return ret

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    return float(jnp.mean(jax.vmap(episode)(keys)))


@dataclasses.dataclass(frozen=True)
class GoalPointMass(PointMass):
    """PointMass with a goal space for the hierarchy: a goal is a desired position x in [-1, 1]
    (absolute), so a manager that learns to ask for x = 0 and a worker that learns to reach the
    goals it is given solve the task together."""

    name: str = "goal-point-mass"

    @property
    def goal_indices(self) -> tuple[int, ...]:
        return (0,)

    def goal_space(self, params):
        return Box(-1.0, 1.0, (1,))


def policy_return(env, params, policy, key, episodes=64):
    """Mean return over ``episodes`` episodes of a deterministic ``policy`` (``act(obs)`` or a
    ``PolicyWithMemory``), the same reset keys for every policy given the same ``key``."""
    policy = with_memory(policy)

    def episode(k):
        obs, state = env.reset(k, params)

        def body(carry, _):
            obs, state, memory, ret = carry
            action, memory = policy.step(memory, obs)
            obs, state, r, *_ = env.step(k, state, action, params)
            return (obs, state, memory, ret + r), None

        init = (obs, state, policy.init(obs), 0.0)
        return jax.lax.scan(body, init, None, length=env.horizon)[0][3]

    return jnp.mean(jax.vmap(episode)(jax.random.split(key, episodes)))
