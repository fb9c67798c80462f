"""``i210-imitation-v0``: the I-210-like five-lane highway of thesis Ch. 5 as an imitation env.

The road is ``trafjax.sim.highways.i210``: ``num_lanes`` (5) lanes of ``length`` (2400 m) at
29.06 m/s whose last ``slow_length`` (100 m) are limited to the downstream speed, fed at every
lane's start; IDM humans (a 1.3, b 2.0, noise 0.3) change lanes by MOBIL, the AVs (``av_fraction``
of the inserted vehicles, every 20th at 5%) keep their lane; dt 0.4 s. Each reset draws the
boundary conditions as the thesis does: the inflow in {inflow_min, inflow_min + inflow_step, ...,
inflow_max} veh/h per lane (1900-2300 by 50) and the downstream speed limit in {downstream_min,
..., downstream_max} m/s (5-7 by 1); set min = max to evaluate one pair. It then warms up
``warmup_steps`` (3600 s) with every AV driving as a human, and the episode runs ``horizon``
(600 s) steps with every AV on the road under control, front first, at most ``max_av`` (further
AVs drive as humans).

Action (``AccelerationImitationEnv``): the AVs' accelerations (max_av, 1) in [av_accel_min,
av_accel_max] = [-3, 1] m/s^2 (Table 5.1's a_max = 1), then the simulator's failsafe. Expert
(``expert="follower_stopper"``): FollowerStopper with gap recovery (eq. 5.3, c = 0.001) whose U is
the mean speed of the road ahead: the mean over the ``obs.expert.window`` m ahead (3000 m, beyond
the exit read as the last segment's speed, so near the exit U tends to the slow section's speed)
of the segment speeds, the mean speed of the vehicles of all lanes in each ``segment_length`` m
segment, refreshed every ``segment_refresh`` s; its label is clip((v_cmd - v)/dt, -3, 1).
Observation, ``agent_mask`` and ``controller``: ``trafjax.envs.imitation`` ((max_av, 15) with the
temporal observation, (max_av, 3) with ``temporal=False``, the ablation of Fig. 5.4).

``info`` adds, per step: ``crossings`` (1,) vehicles passing ``count_at`` (the throughput),
``abs_accel`` the sum of |acceleration| over the vehicles on the road (m/s^2) and ``vehicles``
their number (mean |acceleration| = sum abs_accel / sum vehicles); MPG from ``miles`` /
``gallons`` (RAV4 v2) of all vehicles on the road. The AV share is the traced
``params.sim.road.inflow_av_fraction`` (Fig. 5.5's penetration sweep needs no recompilation).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.imitation import (
    AccelerationImitationEnv,
    Controller,
    Expert,
    ObservationParams,
    check_literals,
    crossings,
    front_rows,
    refreshed,
)
from trafjax.sim import controllers
from trafjax.sim.highways import i210
from trafjax.sim.scenarios import Scenario
from trafjax.sim.segment_speeds import simulated_segment_speeds
from trafjax.sim.state import AV, TrafficState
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
    validate,
)

INFLOW = Range(0.0, 4000.0)  # veh/h per lane
SPEED = Range(0.0, 40.0, low_open=True)  # m/s


@struct.dataclass
class WarmStarts:
    """Warmed-up traffic states: ``traffic`` (K, ...) the states after the warm-up and ``drawn``
    (K, 2) their boundary conditions [inflow veh/h/lane, downstream speed m/s]."""

    traffic: TrafficState
    drawn: jnp.ndarray


@struct.dataclass
class I210ImitationParams(Validated):
    """Traced constants: the simulation (its inflow and downstream limit are redrawn at each
    reset), the observation and expert, the boundary-condition grid and the segment refresh;
    ``warm``: the warm-start bank of ``I210ImitationEnv.prepare_params`` (None: every reset
    warms up)."""

    sim: SimParams
    obs: ObservationParams
    inflow_min: float = checked(1900.0, INFLOW, "veh/h/lane")
    inflow_max: float = checked(2300.0, INFLOW, "veh/h/lane")  # >= inflow_min
    inflow_step: float = checked(50.0, POSITIVE, "veh/h/lane")
    downstream_min: float = checked(5.0, SPEED, "m/s")
    downstream_max: float = checked(7.0, SPEED, "m/s")  # >= downstream_min
    downstream_step: float = checked(1.0, POSITIVE, "m/s")
    segment_refresh: float = checked(10.0, POSITIVE, "s")
    warm: WarmStarts | None = None

    def check(self):
        if not self.inflow_max >= self.inflow_min:
            raise fail("inflow_max", self.inflow_max, f">= inflow_min = {self.inflow_min:g}")
        if not self.downstream_max >= self.downstream_min:
            raise fail("downstream_max", self.downstream_max,
                       f">= downstream_min = {self.downstream_min:g} m/s")


def grid_draw(key, low, high, step):
    """A uniform draw from {low, low + step, ..., <= high} (traced bounds)."""
    count = jnp.floor((high - low) / step + 1e-4).astype(jnp.int32) + 1
    return low + step * jax.random.randint(key, (), 0, count)


def grid_values(low: float, high: float, step: float) -> np.ndarray:
    """The values {low, low + step, ..., <= high} that ``grid_draw`` draws from (host)."""
    return low + step * np.arange(int(np.floor((high - low) / step + 1e-4)) + 1)


def boundary_pairs(params: I210ImitationParams) -> np.ndarray:
    """(K, 2) every [inflow veh/h/lane, downstream speed m/s] pair of the params' grid."""
    inflow = grid_values(float(params.inflow_min), float(params.inflow_max),
                         float(params.inflow_step))
    down = grid_values(float(params.downstream_min), float(params.downstream_max),
                       float(params.downstream_step))
    return np.stack(np.meshgrid(inflow, down, indexing="ij"), -1).reshape(-1, 2)


@dataclasses.dataclass(frozen=True)
class I210ImitationEnv(AccelerationImitationEnv):
    num_lanes: int = checked(5, POSITIVE_INT)
    length: float = checked(2400.0, POSITIVE, "m")
    slow_length: float = checked(100.0, POSITIVE, "m")  # < length
    num_slots: int = checked(1200, POSITIVE_INT)
    av_fraction: float = checked(0.05, FRACTION)  # the default params' AV share
    max_av: int = checked(96, POSITIVE_INT)
    segment_length: float = checked(100.0, POSITIVE, "m")
    warmup_steps: int = checked(9000, NON_NEGATIVE_INT)  # 3600 s at dt 0.4
    horizon: int = checked(1500, POSITIVE_INT)  # 600 s
    count_at: float = checked(2000.0, POSITIVE, "m")  # < length: where throughput is counted
    controller: Controller = "policy"
    expert: Expert = "follower_stopper"
    temporal: bool = True
    warm_bank: int = checked(0, NON_NEGATIVE_INT)  # warm-ups per grid pair; 0: one per reset
    name: str = "i210-imitation-v0"

    def __post_init__(self):
        validate(self)
        check_literals(self)
        if not self.count_at < self.length:
            raise fail("count_at", self.count_at, f"< length = {self.length:g} m")
        # built once, here (the builder refuses bad road arguments and is not traceable)
        scenario, sim = i210(self.num_lanes, self.length, av_fraction=self.av_fraction,
                             slow_length=self.slow_length, num_slots=self.num_slots,
                             av_controller="external")
        object.__setattr__(self, "_built", (scenario, sim.replace(av_accel_min=-3.0,
                                                                  av_accel_max=1.0)))

    @property
    def scenario(self) -> Scenario:
        return self._built[0]

    @property
    def edges(self) -> np.ndarray:
        """(S + 1,) segment edges (m) over the whole road."""
        count = int(np.ceil(self.length / self.segment_length))
        return (np.arange(count + 1) * self.segment_length).astype(np.float32)

    def default_params(self) -> I210ImitationParams:
        return I210ImitationParams(sim=self._built[1], obs=ObservationParams())

    def episode_sim(self, params: I210ImitationParams, drawn) -> SimParams:
        """The simulation params of an episode whose draw is ``drawn`` = [inflow veh/h/lane,
        downstream speed m/s]."""
        road = params.sim.road
        road = road.replace(inflow_rate=jnp.full(self.num_lanes, drawn[0]),
                            limit_speeds=jnp.asarray(road.limit_speeds).at[-1].set(drawn[1]))
        return params.sim.replace(road=road)

    def warm_up(self, params: I210ImitationParams, drawn, key) -> TrafficState:
        """The traffic after ``warmup_steps`` from the empty road, every AV driving as a human,
        under the boundary conditions ``drawn`` = [inflow veh/h/lane, downstream speed m/s]."""
        sim, none = self.episode_sim(params, drawn), jnp.zeros(self.num_slots, bool)

        def warm(traffic, k):
            return controllers.step_controlled(self.scenario.sim, sim, traffic, k,
                                               jnp.zeros(self.num_slots), none), None

        traffic, _ = jax.lax.scan(warm, self.scenario.init(sim),
                                  jax.random.split(key, self.warmup_steps))
        return traffic

    def prepare_params(self, params: I210ImitationParams) -> I210ImitationParams:
        """With ``warm_bank`` = n > 0: ``params`` with a bank of n warm-ups (fixed keys, so a
        resumed run gets the same bank) of every boundary-condition pair of the grid; each reset
        then starts from one of them at random instead of warming up (as the thesis code's
        non-Flow ring starts from precomputed warmed-up states). The pairs are drawn as
        uniformly as by the warm-up at each reset; what the bank loses is the variety of warm-up
        noise: n states per pair instead of a fresh one per episode."""
        if self.warm_bank == 0:
            return params
        drawn = jnp.asarray(np.repeat(boundary_pairs(params), self.warm_bank, axis=0),
                            jnp.float32)
        keys = jax.random.split(jax.random.PRNGKey(0), drawn.shape[0])
        traffic = jax.jit(jax.vmap(self.warm_up, in_axes=(None, 0, 0)))(params, drawn, keys)
        return params.replace(warm=WarmStarts(traffic, drawn))

    def reset(self, key, params: I210ImitationParams):
        k_in, k_down, k_warm = jax.random.split(key, 3)
        if params.warm is None:
            drawn = jnp.stack([
                grid_draw(k_in, params.inflow_min, params.inflow_max, params.inflow_step),
                grid_draw(k_down, params.downstream_min, params.downstream_max,
                          params.downstream_step)])
            traffic = self.warm_up(params, drawn, k_warm)
        else:
            i = jax.random.randint(k_in, (), 0, params.warm.drawn.shape[0])
            drawn = params.warm.drawn[i]
            traffic = jax.tree.map(lambda leaf: leaf[i], params.warm.traffic)
        state = self.initial_state(traffic, jnp.zeros(self.edges.shape[0] - 1), drawn=drawn)
        state = state.replace(segment_speed=self.measure_segments(state, params))
        return self.observe(params, state), state

    def rows(self, state, params):
        s = state.traffic
        return front_rows(s.active & (s.kind == AV), s.position, self.max_av)

    def measure_segments(self, state, params):
        s = state.traffic
        return simulated_segment_speeds(jnp.asarray(self.edges), s.position, s.speed, s.active,
                                        params.sim.human.v0)

    def segment_profile(self, state, params):
        edges = self.edges
        return jnp.asarray(0.5 * (edges[1:] + edges[:-1])), state.segment_speed

    def refresh_segments(self, state, params):
        return refreshed(self.measure_segments(state, params), state.segment_speed, state.t,
                         params.segment_refresh, params.sim.dt)

    def advance(self, key, state, av_accel, controlled, params):
        return controllers.step_controlled(self.scenario.sim,
                                           self.episode_sim(params, state.drawn), state.traffic,
                                           key, av_accel, controlled)

    def zone(self, traffic, params):
        return traffic.active

    def extra_info(self, before: TrafficState, after: TrafficState, params) -> dict:
        return {"crossings": crossings(before, after, (self.count_at,)),
                "abs_accel": jnp.sum(jnp.where(after.active, jnp.abs(after.accel), 0.0)),
                "vehicles": jnp.sum(after.active, dtype=jnp.int32)}
