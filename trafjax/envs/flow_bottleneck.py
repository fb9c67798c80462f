"""``bottleneck0/1/2-v0``: Flow's bottleneck benchmarks (thesis Ch. 3.3, Table 3.1; Flow's
``BottleneckDesiredVelocityEnv``) on ``trafjax.sim.highways.bottleneck``.

Edges 100 / 310 / 140 / 280 / 155 m with 4N / 4N / 4N / 2N / N lanes at 23 m/s (N = ``scale``:
bottleneck0 and 1: N = 1, bottleneck2: N = 2), fed 2500 N veh/h over the 4N lanes at 10 m/s;
``av_fraction`` of the inserted vehicles are AVs (10%, bottleneck1 25%). AVs drive with the
human model (noise included) whose desired speed v0 the agent moves; they change lanes like the
humans (the lanes that end must be left; Flow merges them at zipper junctions instead). dt 0.5 s,
40 warm-up steps, horizon 1500 (Flow's benchmark files; their docstrings say 1000).

- observation (140 N + 1,): per observed lane-segment (edges cut into 1 / 3 / 3 / 3 / 1 segments,
  each lane of a segment one lane-segment, 35 N of them) the number of humans / ``count_norm``
  (20), of AVs / 20, the humans' mean speed / ``obs_speed_scale`` (50 m/s), the AVs' / 50
  (0 where none), in four blocks, then the outflow over the last 10 s / ``outflow_norm`` (veh/h).
- action (20 N,): per controlled lane-segment (edges 2, 3, 4 cut into 2 segments each) the
  change of the max speed of the AVs in it, in [-max_speed_change, max_speed_change] (1.5 m/s,
  Flow's 3 m/s^2 x dt): v0 <- clip(v0 + a, min_speed, max_speed); AVs outside the controlled
  edges get v0 = max_speed (23 m/s).
- reward: the outflow over the last 5 s (veh/h, vehicles leaving the road) / (outflow_norm N).

Table 3.1's human row is not this return: Flow's baseline scripts report the outflow over the
last 500 s (veh/h); ``benchmarks/flow_table.py`` computes both from ``info["exits"]``.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box
from trafjax.envs.traffic import Controller, TrafficEnv, TrafficEnvState, count_window
from trafjax.sim import highways
from trafjax.sim.state import AV, HUMAN, TrafficState
from trafjax.sim.step import SimParams
from trafjax.validation import (
    FRACTION,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    Validated,
    checked,
    fail,
)

OBSERVED_SEGMENTS = (1, 3, 3, 3, 1)  # per edge of highways.BOTTLENECK_EDGES
CONTROLLED_SEGMENTS = (0, 2, 2, 2, 0)
REWARD_WINDOW = 10  # simulator steps: 5 s at dt 0.5
OBS_WINDOW = 20  # simulator steps: 10 s at dt 0.5


@struct.dataclass
class BottleneckParams(Validated):
    """Traced constants of the bottleneck task (the simulator's in ``sim``)."""

    sim: SimParams
    max_speed: float = checked(23.0, POSITIVE, "m/s")  # the AVs' highest v0, and their default
    min_speed: float = checked(0.01, POSITIVE, "m/s")  # the AVs' lowest v0 (< max_speed)
    max_speed_change: float = checked(1.5, Range(0.0, 10.0, low_open=True), "m/s")
    outflow_norm: float = checked(2000.0, POSITIVE, "veh/h")  # per unit of the scale N
    count_norm: float = checked(20.0, POSITIVE, "vehicles")
    obs_speed_scale: float = checked(50.0, POSITIVE, "m/s")

    def check(self):
        if not self.min_speed < self.max_speed:
            raise fail("min_speed", self.min_speed, f"< max_speed = {self.max_speed:g} m/s")


def lane_segments(scale: int, per_edge: tuple[int, ...]):
    """Static (start (S,) m, end (S,) m, lanes (S,), first index (S,), total) of the segments
    the edges are cut into (``per_edge[i]`` equal segments of edge i, none where 0); every lane
    of a segment is one lane-segment, numbered segment by segment, lanes within."""
    start, end, lanes = [], [], []
    x = 0.0
    for (length, width), count in zip(highways.BOTTLENECK_EDGES, per_edge, strict=True):
        cuts = np.linspace(x, x + length, count + 1)
        start += list(cuts[:-1])
        end += list(cuts[1:])
        lanes += [width * scale] * count
        x += length
    lanes = np.asarray(lanes, np.int32)
    first = np.concatenate([[0], np.cumsum(lanes)[:-1]]).astype(np.int32)
    return (np.asarray(start, np.float32), np.asarray(end, np.float32), lanes, first,
            int(lanes.sum()))


def lane_segment_index(traffic: TrafficState, segments) -> jnp.ndarray:
    """(N,) int32 lane-segment of each active slot, -1 outside every segment."""
    start, end, lanes, first, _ = segments
    x = traffic.position
    seg = jnp.clip(jnp.searchsorted(jnp.asarray(start), x, side="right") - 1, 0, len(start) - 1)
    inside = (traffic.active & (x >= start[0]) & (x < jnp.asarray(end)[seg])
              & (traffic.lane < jnp.asarray(lanes)[seg]))
    return jnp.where(inside, jnp.asarray(first)[seg] + traffic.lane, -1)


def outflow_rate(exits, sim_steps, window: int, dt) -> jnp.ndarray:
    """() veh/h out over the last ``window`` simulator steps of ``dt`` s (Flow's
    ``get_outflow_rate``; over the steps run when fewer)."""
    steps = jnp.clip(sim_steps, 1, window)
    return count_window(exits, sim_steps, window) * 3600.0 / (steps * dt)


@dataclasses.dataclass(frozen=True)
class FlowBottleneckEnv(TrafficEnv):
    """Static shape of a bottleneck benchmark (defaults: bottleneck0)."""

    scale: int = checked(1, Range(1, 4, integer=True))
    av_fraction: float = checked(0.1, FRACTION)
    horizon: int = checked(1500, POSITIVE_INT)
    warmup_steps: int = checked(40, NON_NEGATIVE_INT)
    sub_steps: int = checked(1, POSITIVE_INT)
    controller: Controller = "policy"
    name: str = "bottleneck0-v0"
    max_av: int = dataclasses.field(default=0, init=False)  # no agent rows: one action vector
    exit_window: int = dataclasses.field(default=OBS_WINDOW, init=False)

    def __post_init__(self):
        self.check_static()

    def build(self):
        return highways.bottleneck(self.scale, av_fraction=self.av_fraction, dt=0.5,
                                   av_controller="human")

    def default_params(self) -> BottleneckParams:
        return BottleneckParams(sim=self._built[1])

    @property
    def observed(self):
        return lane_segments(self.scale, OBSERVED_SEGMENTS)

    @property
    def controlled(self):
        return lane_segments(self.scale, CONTROLLED_SEGMENTS)

    @property
    def action_shape(self) -> tuple[int, ...]:
        return (self.controlled[-1],)

    def action_bounds(self, params) -> tuple:
        return -params.max_speed_change, params.max_speed_change

    def observation_space(self, params) -> Box:
        return Box(np.float32(0.0), np.float32(np.inf), (4 * self.observed[-1] + 1,))

    def adjust(self, params, traffic: TrafficState) -> TrafficState:
        """AVs change lanes like the humans (out of the lanes that end)."""
        memory = traffic.lane_memory
        return traffic.replace(lane_memory=memory.replace(allowed=memory.allowed
                                                          | traffic.active))

    def control(self, params, state: TrafficEnvState, action):
        s = state.traffic
        idx = lane_segment_index(s, self.controlled)
        moved = jnp.clip(s.driver.v0 + action[jnp.clip(idx, 0)], params.min_speed,
                         params.max_speed)
        v0 = jnp.where(idx >= 0, moved, params.max_speed)
        av = s.active & (s.kind == AV) & (self.controller == "policy")
        return s.replace(driver=s.driver.replace(v0=jnp.where(av, v0, s.driver.v0))), None

    def observe(self, params, state: TrafficEnvState) -> jnp.ndarray:
        s, total = state.traffic, self.observed[-1]
        idx = lane_segment_index(s, self.observed)
        blocks = []
        for kind in (HUMAN, AV):
            mine = (idx >= 0) & (s.kind == kind)
            onehot = (idx[:, None] == jnp.arange(total)[None, :]) & mine[:, None]  # (N, S)
            count = jnp.sum(onehot, axis=0)
            speed = jnp.sum(jnp.where(onehot, s.speed[:, None], 0.0), axis=0)
            blocks.append((count / params.count_norm,
                           jnp.where(count > 0, speed / jnp.maximum(count, 1), 0.0)
                           / params.obs_speed_scale))
        outflow = outflow_rate(state.exits, state.sim_steps, OBS_WINDOW, params.sim.dt)
        obs = jnp.concatenate([blocks[0][0], blocks[1][0], blocks[0][1], blocks[1][1],
                               (outflow / params.outflow_norm)[None]])
        return obs.astype(jnp.float32)

    def reward(self, params, state: TrafficEnvState, action) -> jnp.ndarray:
        rate = outflow_rate(state.exits, state.sim_steps, REWARD_WINDOW, params.sim.dt)
        return rate / (params.outflow_norm * self.scale)


@dataclasses.dataclass(frozen=True)
class FlowBottleneck1Env(FlowBottleneckEnv):
    """bottleneck1: N = 1 with 25% AVs (Flow's benchmark file)."""

    av_fraction: float = checked(0.25, FRACTION)
    name: str = "bottleneck1-v0"


@dataclasses.dataclass(frozen=True)
class FlowBottleneck2Env(FlowBottleneckEnv):
    """bottleneck2: N = 2 (8 / 8 / 8 / 4 / 2 lanes, 5000 veh/h), 10% AVs."""

    scale: int = checked(2, Range(1, 4, integer=True))
    name: str = "bottleneck2-v0"
