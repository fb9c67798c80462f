"""``bottleneck-imitation-v0``: the single-lane bottleneck of thesis Ch. 6.5 as an imitation env.

``trafjax.sim.bottleneck.bottleneck_single``: an open road whose humans' T rises from 1.24 s to
T beyond ``start`` (12 km); each reset draws T uniformly from [T_min, T_max] (1.4-1.8, the
thesis's randomisation; set them equal to evaluate one T), then warms up ``warmup_steps`` with
every AV a human (3600 s), then the episode runs ``horizon`` steps (3600 s) with the AVs in
[0, start) under control (the others drive as humans). The expert's segment speeds are the mean
speeds of the simulated vehicles in ``segment_length`` m segments of the whole road, refreshed
every ``segment_refresh`` s (60). AVs enter with the inflow, so their number varies: rows are the
controlled AVs in road order (front first), at most ``max_av``; further AVs drive as humans.
``info["crossings"]`` (2,) counts vehicles passing ``count_at`` (1 km and 9 km) in the step,
for Table 6.3's throughputs. Observation, action, expert, reward and ``controller``:
``trafjax.envs.imitation`` (observation (max_av, 15), action (max_av, 1)). Defaults are the
thesis's sizes (14 km road, 1200 slots, 72000 steps per episode: about 10 s per episode on one
core); ``make("bottleneck-imitation-v0", length=3000.0, start=2000.0, ...)`` is a small one.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.imitation import (
    Controller,
    Expert,
    ImitationEnv,
    ObservationParams,
    check_literals,
    crossings,
    front_rows,
    refreshed,
)
from trafjax.sim.bottleneck import (
    HEADWAY,
    BottleneckParams,
    bottleneck_single,
    bottleneck_step,
    warm_up,
)
from trafjax.sim.scenarios import Scenario
from trafjax.sim.segment_speeds import simulated_segment_speeds
from trafjax.sim.state import AV
from trafjax.sim.step import SimParams
from trafjax.validation import (
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Validated,
    checked,
    fail,
    validate,
)


@struct.dataclass
class BottleneckImitationParams(Validated):
    """Traced constants: the bottleneck (its T is redrawn each reset), the observation and
    expert, and the segment-speed refresh."""

    bottleneck: BottleneckParams
    obs: ObservationParams
    T_min: float = checked(1.4, HEADWAY, "s")
    T_max: float = checked(1.8, HEADWAY, "s")  # >= T_min
    segment_refresh: float = checked(60.0, POSITIVE, "s")

    def check(self):
        if not self.T_max >= self.T_min:
            raise fail("T_max", self.T_max, f">= T_min = {self.T_min:g} s")


@dataclasses.dataclass(frozen=True)
class BottleneckImitationEnv(ImitationEnv):
    length: float = checked(14000.0, POSITIVE, "m")
    start: float = checked(12000.0, POSITIVE, "m")  # < length
    num_slots: int = checked(1200, POSITIVE_INT)
    max_av: int = checked(64, POSITIVE_INT)
    segment_length: float = checked(500.0, POSITIVE, "m")
    warmup_steps: int = checked(36000, NON_NEGATIVE_INT)
    horizon: int = checked(36000, POSITIVE_INT)
    count_at: tuple = (1000.0, 9000.0)  # m, where throughput is counted
    controller: Controller = "policy"
    expert: Expert = "global"
    temporal: bool = True
    name: str = "bottleneck-imitation-v0"

    def __post_init__(self):
        validate(self)
        check_literals(self)
        object.__setattr__(self, "count_at", tuple(float(x) for x in self.count_at))
        if not self.start < self.length:
            raise fail("start", self.start, f"< length = {self.length:g} m")
        if not all(0.0 < x < self.length for x in self.count_at):
            raise fail("count_at", list(self.count_at), f"positions in (0, {self.length:g}) m")

    def _build(self) -> tuple[Scenario, BottleneckParams]:
        scenario, params = bottleneck_single(length=self.length, start=self.start,
                                             num_slots=self.num_slots)
        sim = params.sim.replace(av_accel_min=-3.0, av_accel_max=1.5)
        return scenario, params.replace(sim=sim)

    @property
    def scenario(self) -> Scenario:
        return self._build()[0]

    @property
    def edges(self) -> np.ndarray:
        """(S + 1,) segment edges (m) over the whole road."""
        count = int(np.ceil(self.length / self.segment_length))
        return (np.arange(count + 1) * self.segment_length).astype(np.float32)

    def default_params(self) -> BottleneckImitationParams:
        return BottleneckImitationParams(bottleneck=self._build()[1], obs=ObservationParams())

    def sim_params(self, params: BottleneckImitationParams) -> SimParams:
        return params.bottleneck.sim

    def reset(self, key, params: BottleneckImitationParams):
        key_T, key_warm = jax.random.split(key)
        T = jax.random.uniform(key_T, (), minval=params.T_min, maxval=params.T_max)
        bottleneck = params.bottleneck.replace(T=T)
        traffic = warm_up(self.scenario, bottleneck, key_warm, self.warmup_steps)
        state = self.initial_state(traffic, jnp.zeros(self.edges.shape[0] - 1), drawn=T)
        state = state.replace(segment_speed=self.measure_segments(state, params))
        return self.observe(params, state), state

    def controlled_slots(self, traffic, params) -> jnp.ndarray:
        """(N,) bool: AVs on [0, start)."""
        return traffic.active & (traffic.kind == AV) & (traffic.position < params.bottleneck.start)

    def rows(self, state, params):
        s = state.traffic
        return front_rows(self.controlled_slots(s, params), s.position, self.max_av)

    def measure_segments(self, state, params):
        s = state.traffic
        return simulated_segment_speeds(jnp.asarray(self.edges), s.position, s.speed, s.active,
                                        params.bottleneck.sim.human.v0)

    def segment_profile(self, state, params):
        edges = self.edges
        return jnp.asarray(0.5 * (edges[1:] + edges[:-1])), state.segment_speed

    def refresh_segments(self, state, params):
        return refreshed(self.measure_segments(state, params), state.segment_speed, state.t,
                         params.segment_refresh, params.bottleneck.sim.dt)

    def advance(self, key, state, av_accel, controlled, params):
        bottleneck = params.bottleneck.replace(T=state.drawn)
        return bottleneck_step(self.scenario, bottleneck, state.traffic, key, av_accel,
                               controlled)

    def zone(self, traffic, params):
        return traffic.active & (traffic.position < params.bottleneck.start)

    def extra_info(self, before, after, params) -> dict:
        """``crossings`` (len(count_at),): vehicles whose front passed each count position."""
        return {"crossings": crossings(before, after, self.count_at)}
