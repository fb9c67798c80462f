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
(``noise_form="unscaled"``); ``noise_generator="box_muller"`` draws that noise from a cheaper
generator than ``jax.random.normal`` (a different stream of the same N(0, 1);
``trafjax.sim.noise``). ``controller="human"`` drives the AV slots as humans and
ignores the action: the all-human baseline of Table 3.1 on the same episode. Note that Table 3.1
reports Flow's *evaluation* return, the per-step mean speed of all vehicles averaged over the
episode (m/s; ``AccelEnv.compute_reward`` with ``evaluate = True``), which is ``info["mean_speed"]``
here; the training reward is eq. 3.3.

The env is a ``TrafficEnv`` (``trafjax.envs.traffic``: warm-up, crash handling, truncation and
the info dict are the shared ones) whose simulator steps go through the crossing
(``CrossingLoop.step``); ``info`` adds ``crossing_conflicts``.

Bad input: ``check_params`` refuses params the loop cannot run (``CrossingLoop.check_params``);
non-finite actions are read by ``finite_action`` and counted in ``info["invalid_actions"]``; a
numerically invalid state ends the episode with a zero observation and reward 0.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box
from trafjax.envs.rewards import desired_velocity_reward
from trafjax.envs.traffic import Controller, TrafficEnv, TrafficEnvState
from trafjax.sim.crossing import (
    CrossingLoop,
    CrossingLoopParams,
    CrossingParams,
    conflicts,
    figure_eight,
    with_radius,
)
from trafjax.sim.state import TrafficState
from trafjax.sim.step import SimParams, Simulator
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


@dataclasses.dataclass(frozen=True)
class FigureEightEnv(TrafficEnv):
    """Static shape of the figure-eight task (defaults: figureeight0)."""

    num_vehicles: int = checked(14, Range(2, 200, integer=True))
    num_av: int = checked(1, POSITIVE_INT)  # <= num_vehicles, spread evenly over the slots
    horizon: int = checked(1500, POSITIVE_INT)
    warmup_steps: int = checked(0, NON_NEGATIVE_INT)  # all-human steps inside reset
    controller: Controller = "policy"
    noise_form: str = "unscaled"
    noise_generator: str = "threefry"  # how the N(0, 1) draws are made (sim.noise.GENERATORS)
    name: str = "figureeight0-v0"
    sub_steps = 1  # one simulator step per action
    exit_window = 1  # a closed loop: no vehicle leaves

    def __post_init__(self):
        validate(self)
        if not self.num_av <= self.num_vehicles:
            raise fail("num_av", self.num_av, f"an integer in [1, {self.num_vehicles}]")
        self.check_static()

    @property
    def max_av(self) -> int:
        return self.num_av

    def build(self):
        return self.loop.scenario, self._loop_built[1].sim

    @functools.cached_property
    def _loop_built(self) -> tuple[CrossingLoop, CrossingLoopParams]:
        av_controller = "external" if self.controller == "policy" else "human"
        return figure_eight(self.num_vehicles, self.num_av, av_controller=av_controller,
                            noise_form=self.noise_form, noise_generator=self.noise_generator)

    @property
    def loop(self) -> CrossingLoop:
        return self._loop_built[0]

    @property
    def av_slots(self) -> np.ndarray:
        return np.flatnonzero(self.scenario.av_mask())

    def default_params(self) -> FigureEightParams:
        _, loop_params = self._loop_built
        sim = loop_params.sim.replace(av_accel_min=-3.0, av_accel_max=3.0)
        return FigureEightParams(sim=sim, crossing=loop_params.crossing)

    def sim_params(self, params: FigureEightParams) -> SimParams:
        return params.loop().sim

    def check_params(self, params: FigureEightParams) -> None:
        validate(params)
        self.loop.check_params(params.loop())

    def initial_traffic(self, params: FigureEightParams) -> TrafficState:
        return self.loop.init(params.loop())

    def advance(self, sim: Simulator, params: FigureEightParams, traffic, key, av_accel):
        return self.loop.step(params.loop(), traffic, key, av_accel, sim=sim)

    def observation_space(self, params) -> Box:
        return Box(np.float32(0.0), np.float32(np.inf), (2 * self.num_vehicles,))

    @property
    def action_shape(self) -> tuple[int, ...]:
        return (self.num_av,)

    def action_bounds(self, params) -> tuple:
        return params.sim.av_accel_min, params.sim.av_accel_max

    def control(self, params, state: TrafficEnvState, action):
        """Action entry i drives the i-th AV slot (in slot order)."""
        return state.traffic, jnp.zeros(self.num_vehicles).at[self.av_slots].set(action)

    def observe(self, params: FigureEightParams, state: TrafficEnvState):
        s = state.traffic
        length = self.sim_params(params).road.length
        return jnp.concatenate([s.speed / params.obs_speed_scale,
                                s.position / length]).astype(jnp.float32)

    def reward(self, params: FigureEightParams, state: TrafficEnvState, action):
        s = state.traffic
        return desired_velocity_reward(s.speed, s.active, params.target_speed)

    def extra_info(self, params: FigureEightParams, state: TrafficEnvState) -> dict:
        loop = params.loop()
        return {"crossing_conflicts": conflicts(loop.crossing, state.traffic,
                                                loop.sim.road.length)}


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
