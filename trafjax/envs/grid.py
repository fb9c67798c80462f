"""``grid0-v0`` / ``grid1-v0``: Flow's traffic-light grid benchmarks (thesis Ch. 3.3, Table 3.1).

A 3 x 3 (grid0) or 5 x 5 (grid1) grid of single-lane two-way roads (``trafjax.sim.grid_network``:
300 m inner edges, 300 m entry and 100 m exit edges as in ``flow/benchmarks/grid0.py``, speed
limit 35 m/s, 300 veh/h entering every outer edge at 30 m/s, vehicles going straight); dt 1 s,
horizon 400 steps. The lights are the agent: one action per light in [-1, 1], > 0 switches a
green light to yellow (3 s, then the other axis green; ignored during a yellow,
``trafjax.sim.lights``).

Observation (Flow's ``TrafficLightGridPOEnv`` layout, 339 numbers for grid0, 915 for grid1): for
each light and each approach (east-, west-, north-, southbound) the ``num_observed`` vehicles
nearest the stop line: speeds / speed limit, then distances to the stop line / the longest
edge, then edge numbers / (edges - 1) (zeros where no vehicle); then each edge's density
(5 m x vehicles / edge length) and mean speed / speed limit; then per light the time in yellow /
yellow time (1 on green: a switch can occur), the axis that has or gets the right of way, and
whether it is yellow.

Reward: Flow's desired-velocity reward max(||v_des 1|| - ||v - v_des||, 0) / ||v_des 1|| over
the vehicles present, v_des = 50 m/s. ``info["delay_reward"]`` is Flow's evaluation reward
for this benchmark (``min_delay_unscaled``: mean speed / speed limit), the measure of the
baseline script. A collision or a numerically invalid state terminates the episode (reward 0).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box, Env, finite_action, invalid_outcome
from trafjax.envs.rewards import desired_velocity_reward
from trafjax.sim import grid_network as gn
from trafjax.sim import lights as signals
from trafjax.sim.scenarios import VEHICLE_LENGTH
from trafjax.sim.step import SimParams
from trafjax.validation import POSITIVE, POSITIVE_INT, Range, Validated, checked, fail, validate

OBS_HIGH = 3.0  # every feature is a fraction in [0, 1] but for noisy overspeeds; Flow's bound


@struct.dataclass
class GridParams(Validated):
    """Traced constants of the grid task."""

    sim: SimParams = struct.field(default_factory=gn.default_sim_params)
    geometry: gn.GridGeometry = struct.field(default_factory=gn.GridGeometry)
    lights: signals.LightParams = struct.field(default_factory=signals.LightParams)
    plan: signals.PlanParams = struct.field(default_factory=signals.PlanParams)  # the baseline's
    target_velocity: float = checked(50.0, POSITIVE, "m/s")  # v_des of the reward

    def check(self):
        geo, box = self.geometry, self.lights.box
        if not box < min(geo.inner_length, geo.entry_length, geo.exit_length):
            raise fail("lights.box", box, "shorter than every edge")


@struct.dataclass
class GridEnvState:
    grid: gn.GridState
    t: jnp.ndarray  # () int32, steps since the reset


@dataclasses.dataclass(frozen=True)
class GridEnv(Env):
    """Static shape of the grid task (defaults: grid0)."""

    rows: int = checked(3, Range(1, 20, integer=True))
    cols: int = checked(3, Range(1, 20, integer=True))
    slots_per_line: int = checked(32, POSITIVE_INT)  # vehicle slots of each line
    num_observed: int = checked(2, POSITIVE_INT)  # vehicles observed per approach
    horizon: int = checked(400, POSITIVE_INT)
    noise_generator: str = "threefry"
    name: str = "grid0-v0"

    def __post_init__(self):
        validate(self)
        if self.num_observed > self.slots_per_line:
            raise fail("num_observed", self.num_observed, f"<= slots_per_line = "
                       f"{self.slots_per_line}")
        gn.line_scenario(self.network, self.noise_generator)  # refuses a bad generator

    @property
    def network(self) -> gn.GridNetwork:
        return gn.GridNetwork(self.rows, self.cols, self.slots_per_line)

    def default_params(self) -> GridParams:
        return GridParams()

    def check_params(self, params: GridParams) -> None:
        validate(params)
        scenario = gn.line_scenario(self.network)
        for length in np.unique(np.asarray(self.network.line_lengths(params.geometry))):
            scenario.check_params(gn.line_params(params.sim, params.geometry, float(length)))

    @property
    def num_slots(self) -> int:
        """Vehicle slots over all lines."""
        return self.network.num_lines * self.slots_per_line

    @property
    def num_lights(self) -> int:
        return self.rows * self.cols

    def edges(self):
        """Static: (P, K + 1) bool, which (line, edge) exist, and their ids (0..E-1, else 0)."""
        _, _, count, _ = self.network.tables()
        real = np.arange(self.network.max_lights + 1)[None, :] <= count[:, None]
        ids = np.where(real, np.cumsum(real).reshape(real.shape) - 1, 0)
        return real, ids

    @property
    def obs_size(self) -> int:
        m, num_edges = self.num_lights, int(self.edges()[0].sum())
        return 3 * 4 * self.num_observed * m + 2 * num_edges + 3 * m

    def observation_space(self, params) -> Box:
        return Box(0.0, OBS_HIGH, (self.obs_size,))

    def action_space(self, params) -> Box:
        return Box(np.float32(-1.0), np.float32(1.0), (self.num_lights,))

    def reset(self, key, params: GridParams):
        del key
        grid = gn.init(self.network, params.sim, params.geometry)
        return self.observe(params, grid), GridEnvState(grid, jnp.zeros((), jnp.int32))

    def edge_lengths(self, geo: gn.GridGeometry):
        """(P, K + 1) m: entry, inner ..., exit (padding 1)."""
        _, _, count, _ = self.network.tables()
        e = np.arange(self.network.max_lights + 1)[None, :]
        return jnp.where(e == 0, geo.entry_length,
                         jnp.where(e == count[:, None], geo.exit_length,
                                   jnp.where(e < count[:, None], geo.inner_length, 1.0)))

    def observe(self, params: GridParams, state: gn.GridState):
        geo = params.geometry
        dist, speed, found, count, mean_v = gn.approach_vehicles(
            self.network, geo, params.lights.box, state.traffic, self.num_observed)
        real, ids = self.edges()
        num_edges = int(real.sum())
        _, _, _, approach = self.network.tables()
        edge_of = ids[approach[..., 0], approach[..., 1]] / max(num_edges - 1, 1)  # (M, 4)
        max_dist = jnp.maximum(jnp.maximum(geo.inner_length, geo.entry_length), geo.exit_length)
        density = VEHICLE_LENGTH * count / self.edge_lengths(geo)
        phase, time = state.lights.phase, state.lights.time
        yellow = signals.is_yellow(phase)
        last_change = jnp.where(yellow, jnp.minimum(time / params.lights.yellow_time, 1.0), 1.0)
        parts = [speed / geo.speed_limit, dist / max_dist,
                 jnp.where(found, edge_of[..., None], 0.0),
                 density[real], (mean_v / geo.speed_limit)[real],
                 last_change, signals.next_green_axis(phase), yellow]
        obs = jnp.concatenate([jnp.ravel(p).astype(jnp.float32) for p in parts])
        return jnp.clip(obs, 0.0, OBS_HIGH)

    def plan_action(self, state, params: GridParams):
        """(M,) the baseline's action (+1 switch, -1 hold): the actuated plan ``params.plan``
        (Flow's baseline ran SUMO's actuated lights); ``state`` as ``step`` takes it."""
        grid = state.grid
        dist, speed, found, _, _ = gn.approach_vehicles(
            self.network, params.geometry, params.lights.box, grid.traffic, 1)
        demand = gn.green_demand(self.network, grid.lights.phase, dist, speed, found,
                                 params.plan.max_gap)
        switch = signals.plan_switch(grid.lights, demand, params.plan)
        return jnp.where(switch, 1.0, -1.0)

    def step(self, key, state, action, params: GridParams):
        grid, t = state.grid, state.t
        command, bad_actions = finite_action(action, -1.0, 1.0)
        grid = gn.step(self.network, params.sim, params.geometry, params.lights, grid,
                       command > 0.0, key, self.noise_generator)
        traffic = grid.traffic
        t = t + 1
        terminated = jnp.any(traffic.collided) | jnp.any(traffic.invalid)
        v, present = traffic.speed, traffic.active
        n = jnp.sum(present)
        reward = desired_velocity_reward(v, present, params.target_velocity)  # over (P, N)
        mean_speed = jnp.sum(jnp.where(present, v, 0.0)) / jnp.maximum(n, 1)
        obs, reward = invalid_outcome(jnp.any(traffic.invalid), self.observe(params, grid),
                                      jnp.where(terminated, 0.0, reward))
        info = {
            "delay_reward": jnp.where(n > 0, mean_speed / params.geometry.speed_limit, 0.0),
            "mean_speed": mean_speed,
            "vehicles": n,
            "waiting": jnp.sum(jnp.floor(traffic.inflow_credit)).astype(jnp.int32),
            "exited": jnp.sum(traffic.num_exited),
            "collisions": jnp.sum(traffic.num_collisions),
            "numerically_invalid": jnp.any(traffic.invalid),
            "invalid_actions": bad_actions,
        }
        truncated = (t >= self.horizon) & ~terminated
        return obs, GridEnvState(grid, t), reward, terminated, truncated, info


@dataclasses.dataclass(frozen=True)
class Grid1Env(GridEnv):
    """grid1: 5 x 5 lights."""

    rows: int = checked(5, Range(1, 20, integer=True))
    cols: int = checked(5, Range(1, 20, integer=True))
    name: str = "grid1-v0"
