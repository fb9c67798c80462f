"""``figureeight0/1/2-v0``: Flow's figure-eight benchmarks (thesis Ch. 3.3, Table 3.1).

14 vehicles on the figure eight of ``trafjax.sim.crossing`` (a 402.7 m loop of arc radius 30 m
crossing itself once, right of way to the major passage): figureeight0 13 IDM humans and 1 AV,
figureeight1 7 and 7 interleaved, figureeight2 14 AVs. Episodes start at rest, evenly spaced
(Flow's benchmark has no warm-up); dt 0.1 s, horizon 1500 steps (150 s).

- Observation (2 N,): every vehicle's speed / ``obs_speed_scale`` (Flow: the network's maximum
  speed, 30 m/s) then its path position / loop length, in slot order (fixed vehicles: slots
  never overtake on a single lane; Flow's ``sort_vehicles = False``).
- Action (num_av,): AV accelerations in [av_accel_min, av_accel_max] = [-3, 3] m/s^2, the slots
  of ``Scenario.av_mask`` in increasing order; AVs keep the failsafe and obey the crossing.
- Reward (thesis eq. 3.3): max(||v_des 1|| - ||v - v_des||, 0) / ||v_des 1|| over all vehicles,
  v_des = ``target_speed`` = 20 m/s; a collision ends the episode with reward 0.

Humans are Flow's benchmark drivers: IDM (v0 30, T 1, a 1, b 1.5, delta 4, s0 2) with
acceleration noise N(0, 0.2) added unscaled, as in the 2018 Flow that produced Table 3.1
(``noise_form="unscaled"``). ``av_controller="human"`` drives the AV slots as humans and
ignores the action: the all-human baseline of Table 3.1 on the same episode. Note that Table 3.1
reports Flow's *evaluation* return, the per-step mean speed of all vehicles averaged over the
episode (m/s; ``AccelEnv.compute_reward`` with ``evaluate = True``), which is ``info["mean_speed"]``
here; the training reward is eq. 3.3.

Bad input: ``check_params`` refuses params the loop cannot run (``CrossingLoop.check_params``);
non-finite actions are read by ``finite_action`` and counted in ``info["invalid_actions"]``; a
numerically invalid state ends the episode with a zero observation and reward 0.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box, Env, finite_action, invalid_outcome
from trafjax.envs.rewards import desired_velocity_reward
from trafjax.sim import metrics
from trafjax.sim.crossing import (
    CrossingLoop,
    CrossingLoopParams,
    CrossingParams,
    conflicts,
    figure_eight,
    with_radius,
)
from trafjax.sim.scenarios import Scenario
from trafjax.sim.state import TrafficState
from trafjax.sim.step import AVController, SimParams
from trafjax.validation import (
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    Validated,
    checked,
    fail,
    validate,
)


@struct.dataclass
class FigureEightParams(Validated):
    """Traced constants of the figure-eight task."""

    sim: SimParams
    crossing: CrossingParams = struct.field(default_factory=CrossingParams)
    radius: float = checked(30.0, Range(5.0, 1000.0), "m")  # arc radius: loop (4 + 3 pi) r
    target_speed: float = checked(20.0, POSITIVE, "m/s")  # v_des of the reward
    obs_speed_scale: float = checked(30.0, POSITIVE, "m/s")

    def loop(self) -> CrossingLoopParams:
        """The crossing loop's params at this radius (works on traced values)."""
        return with_radius(CrossingLoopParams(sim=self.sim, crossing=self.crossing), self.radius)


@struct.dataclass
class FigureEightState:
    traffic: TrafficState
    t: jnp.ndarray  # () int32, control steps since the reset


@dataclasses.dataclass(frozen=True)
class FigureEightEnv(Env):
    """Static shape of the figure-eight task (defaults: figureeight0)."""

    num_vehicles: int = checked(14, Range(2, 200, integer=True))
    num_av: int = checked(1, POSITIVE_INT)  # <= num_vehicles, spread evenly over the slots
    horizon: int = checked(1500, POSITIVE_INT)
    warmup_steps: int = checked(0, NON_NEGATIVE_INT)  # all-human steps inside reset
    av_controller: AVController = "external"
    noise_form: str = "unscaled"
    name: str = "figureeight0-v0"

    def __post_init__(self):
        validate(self)
        if not self.num_av <= self.num_vehicles:
            raise fail("num_av", self.num_av, f"an integer in [1, {self.num_vehicles}]")

    @functools.cached_property
    def _built(self) -> tuple[CrossingLoop, CrossingLoopParams]:
        return figure_eight(self.num_vehicles, self.num_av, av_controller=self.av_controller,
                            noise_form=self.noise_form)

    @property
    def loop(self) -> CrossingLoop:
        return self._built[0]

    @property
    def scenario(self) -> Scenario:
        return self.loop.scenario

    @property
    def av_slots(self) -> np.ndarray:
        return np.flatnonzero(self.scenario.av_mask())

    def default_params(self) -> FigureEightParams:
        _, loop_params = self._built
        sim = loop_params.sim.replace(av_accel_min=-3.0, av_accel_max=3.0)
        return FigureEightParams(sim=sim, crossing=loop_params.crossing)

    def check_params(self, params: FigureEightParams) -> None:
        validate(params)
        self.loop.check_params(params.loop())

    def observation_space(self, params) -> Box:
        return Box(np.float32(0.0), np.float32(np.inf), (2 * self.num_vehicles,))

    def action_space(self, params) -> Box:
        lo, hi = params.sim.av_accel_min, params.sim.av_accel_max
        return Box(np.float32(lo), np.float32(hi), (self.num_av,))

    def reset(self, key, params: FigureEightParams):
        loop_params = params.loop()
        warmup = self.scenario.sim.replace(controllers=("human",))

        def body(traffic, k):
            return self.loop.step(loop_params, traffic, k, sim=warmup), None

        traffic, _ = jax.lax.scan(body, self.loop.init(loop_params),
                                  jax.random.split(key, self.warmup_steps))
        state = FigureEightState(traffic=traffic.replace(time=jnp.zeros_like(traffic.time)),
                                 t=jnp.zeros((), jnp.int32))
        return self.observe(params, state), state

    def observe(self, params: FigureEightParams, state: FigureEightState):
        s = state.traffic
        length = params.loop().sim.road.length
        return jnp.concatenate([s.speed / params.obs_speed_scale,
                                s.position / length]).astype(jnp.float32)

    def step(self, key, state: FigureEightState, action, params: FigureEightParams):
        loop_params = params.loop()
        command, bad_actions = finite_action(action, params.sim.av_accel_min,
                                             params.sim.av_accel_max)
        av_accel = jnp.zeros(self.num_vehicles).at[self.av_slots].set(command)
        traffic = self.loop.step(loop_params, state.traffic, key, av_accel)
        state = state.replace(traffic=traffic, t=state.t + 1)
        terminated = jnp.any(traffic.collided) | traffic.invalid
        reward = desired_velocity_reward(traffic.speed, traffic.active, params.target_speed)
        obs, reward = invalid_outcome(traffic.invalid, self.observe(params, state),
                                      jnp.where(terminated, 0.0, reward))
        truncated = (state.t >= self.horizon) & ~terminated
        info = {
            "mean_speed": metrics.mean_speed(traffic.speed, traffic.active),
            "collisions": traffic.num_collisions,
            "crossing_conflicts": conflicts(loop_params.crossing, traffic,
                                            loop_params.sim.road.length),
            "numerically_invalid": traffic.invalid,
            "invalid_actions": bad_actions,
        }
        return obs, state, reward, terminated, truncated, info


@dataclasses.dataclass(frozen=True)
class FigureEight1Env(FigureEightEnv):
    """figureeight1: 7 humans and 7 AVs, interleaved."""

    num_av: int = checked(7, POSITIVE_INT)
    name: str = "figureeight1-v0"


@dataclasses.dataclass(frozen=True)
class FigureEight2Env(FigureEightEnv):
    """figureeight2: 14 AVs."""

    num_av: int = checked(14, POSITIVE_INT)
    name: str = "figureeight2-v0"
