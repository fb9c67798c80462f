"""A small expert task for the imitation tests: lane keeping on a curved road with unstable
lateral dynamics (the classic compounding-error demonstration of DAgger).

Each of ``num_lanes`` independent cars has a lateral offset y (m) and a phase p (rad) along a
curved road; per step of ``dt`` s: p += omega dt, y += dt (lam y + a - kappa(p)) clipped to
+-y_max, where kappa(p) = curve sin(p) (m/s, what the road's curvature demands) and lam > 0 makes
the drift unstable. The expert steers a* = kappa(p) - (lam + gain) y, so from y0 = 0 it keeps
y = 0 exactly: behaviour cloning never sees an offset and cannot learn to correct one, while
DAgger's learner drifts, is labelled, and learns. Observation per car [sin p, cos p, y / y_scale]
(num_lanes, 3); action per car (num_lanes, 1) in [-a_max, a_max] m/s; reward -mean(y^2) per step.

Why BC fails on every seed: its data has y = 0, so the weights that read y get no gradient and its
feedback gain on y is whatever initialisation left, of order 1 / y_scale (m/s per m); the lane
needs a gain above lam to be stable, which a y_scale of 10 puts out of chance's reach.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.envs.base import Box, Env


@struct.dataclass
class LaneParams:
    dt: float = 0.1  # s
    lam: float = 2.0  # 1/s, open-loop growth rate of the offset
    gain: float = 4.0  # 1/s, the expert's extra feedback
    curve: float = 1.0  # m/s, amplitude of kappa
    omega: float = 1.0  # rad/s
    y_max: float = 2.0  # m


@struct.dataclass
class LaneState:
    p: jnp.ndarray  # (num_lanes,) rad
    y: jnp.ndarray  # (num_lanes,) m


@dataclasses.dataclass(frozen=True)
class LaneKeeping(Env):
    num_lanes: int = 2
    horizon: int = 100
    a_max: float = 10.0  # m/s
    y_scale: float = 10.0  # m per observation unit
    name: str = "lane-keeping"

    def default_params(self):
        return LaneParams()

    def observation_space(self, params):
        return Box(-jnp.inf, jnp.inf, (self.num_lanes, 3))

    def action_space(self, params):
        return Box(-self.a_max, self.a_max, (self.num_lanes, 1))

    def reset(self, key, params):
        state = LaneState(jax.random.uniform(key, (self.num_lanes,), maxval=2 * jnp.pi),
                          jnp.zeros((self.num_lanes,)))
        return self._obs(state), state

    def step(self, key, state, action, params):
        a = jnp.clip(action[:, 0], -self.a_max, self.a_max)
        drift = params.lam * state.y + a - params.curve * jnp.sin(state.p)
        y = jnp.clip(state.y + params.dt * drift, -params.y_max, params.y_max)
        state = LaneState(state.p + params.omega * params.dt, y)
        false = jnp.zeros((), bool)
        return self._obs(state), state, -jnp.mean(y**2), false, false, {}

    def expert_action(self, state, params):
        a = params.curve * jnp.sin(state.p) - (params.lam + params.gain) * state.y
        return jnp.clip(a, -self.a_max, self.a_max)[:, None]

    def agent_mask(self, state, params):
        return jnp.ones((self.num_lanes,), bool)

    def _obs(self, state):
        return jnp.stack([jnp.sin(state.p), jnp.cos(state.p), state.y / self.y_scale], -1)
