"""A grid of single-lane two-way roads with a traffic light at every crossing (Flow's
``TrafficLightGridNetwork``; thesis Ch. 3.3), as a batch of independent open lines.

Vehicles go straight, so each row and each column, in each direction, is an open single-lane
road (a *line*) fed at its start and left at its end, run by the ordinary open-road step
(``trafjax.sim.step``) under ``vmap``. Lines meet only at the lights: a line's vehicle whose next
stop line shows red, or yellow when it was not committed at the yellow's onset, or whose crossing
still holds a vehicle of the other axis, sees a stopped virtual leader at that stop line.

Layout (R rows, C columns; lights numbered ``row * C + col`` from the bottom left, as in Flow):
lines ``2r`` (eastbound) and ``2r + 1`` (westbound) are row r's; ``2R + 2c`` (northbound) and
``2R + 2c + 1`` (southbound) column c's. A line crossing n lights has n + 1 edges: the entry
edge (``entry_length``, Flow's ``short_length``), n - 1 inner edges (``inner_length``) and the
exit edge (``exit_length``, Flow's ``long_length``); its k-th crossing is centred at
``entry_length + k inner_length``. Lines are padded to the longest line's number of lights
with stop lines far beyond their end.

Bookkeeping per line: vehicles present at the start + inserted = exited + present, and the
inflow's backlog ``floor(inflow_credit)`` waits to enter (``conservation``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.sim import lights, models
from trafjax.sim.network import Network, RoadParams
from trafjax.sim.scenarios import Scenario
from trafjax.sim.state import TrafficState
from trafjax.sim.step import SimParams, Simulator
from trafjax.validation import NON_NEGATIVE, POSITIVE, POSITIVE_INT, Range, Validated, checked, fail

EAST, WEST, NORTH, SOUTH = range(4)  # the approaches of a light, in observation order
FAR = 1e5  # m beyond a line's end: where the padding stop lines are


@struct.dataclass
class GridGeometry(Validated):
    """Traced road constants of the grid."""

    inner_length: float = checked(300.0, Range(20.0, 5000.0), "m")
    entry_length: float = checked(300.0, Range(20.0, 5000.0), "m")  # where vehicles enter
    exit_length: float = checked(100.0, Range(20.0, 5000.0), "m")  # after the last light
    inflow_rate: float = checked(300.0, Range(0.0, 3600.0), "veh/h")  # per line
    inflow_speed: float = checked(30.0, NON_NEGATIVE, "m/s")
    speed_limit: float = checked(35.0, POSITIVE, "m/s")  # of every edge; caps the drivers' v0


@dataclasses.dataclass(frozen=True)
class GridNetwork:
    """Static grid shape: ``rows`` x ``cols`` lights and ``slots`` vehicle slots per line."""

    rows: int = checked(3, Range(1, 20, integer=True))
    cols: int = checked(3, Range(1, 20, integer=True))
    slots: int = checked(32, POSITIVE_INT)

    def __post_init__(self):
        for name in ("rows", "cols", "slots"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise fail(name, value, "an integer >= 1")

    @property
    def num_lights(self) -> int:
        return self.rows * self.cols

    @property
    def num_lines(self) -> int:
        return 2 * (self.rows + self.cols)

    @property
    def max_lights(self) -> int:
        return max(self.rows, self.cols)

    def tables(self):
        """Static numpy tables: ``axis`` (P,) 0 rows / 1 columns, ``light`` (P, K) the light id
        of each line's k-th crossing (-1 padding), ``count`` (P,) crossings per line, and
        ``approach`` (M, 4, 2) the (line, k) arriving at each light from EAST.. SOUTH."""
        rows, cols, k_max = self.rows, self.cols, self.max_lights
        axis = np.zeros(self.num_lines, np.int32)
        light = np.full((self.num_lines, k_max), -1, np.int32)
        count = np.zeros(self.num_lines, np.int32)
        approach = np.zeros((self.num_lights, 4, 2), np.int32)
        for r in range(rows):
            for direction, order in ((EAST, range(cols)), (WEST, range(cols - 1, -1, -1))):
                line = 2 * r + direction
                for k, c in enumerate(order):
                    light[line, k] = r * cols + c
                    approach[r * cols + c, direction] = (line, k)
                count[line] = cols
        for c in range(cols):
            for direction, order in ((NORTH, range(rows)), (SOUTH, range(rows - 1, -1, -1))):
                line = 2 * rows + 2 * c + direction - NORTH
                axis[line] = 1
                for k, r in enumerate(order):
                    light[line, k] = r * cols + c
                    approach[r * cols + c, direction] = (line, k)
                count[line] = rows
        return axis, light, count, approach

    def line_lengths(self, geo: GridGeometry):
        """(P,) m: each line's length."""
        _, _, count, _ = self.tables()
        return geo.entry_length + (jnp.asarray(count) - 1) * geo.inner_length + geo.exit_length

    def crossings(self, geo: GridGeometry):
        """(P, K) m: the centre of each line's k-th crossing (padding: ``FAR`` past the end)."""
        _, light, _, _ = self.tables()
        k = jnp.arange(self.max_lights, dtype=jnp.float32)
        centre = geo.entry_length + k * geo.inner_length
        return jnp.where(jnp.asarray(light) >= 0, centre[None, :], FAR)


def default_driver() -> models.GippsParams:
    """Flow's grid drivers (SUMO Krauss, a Gipps-type safe-speed model): max speed 30 m/s
    (``V_ENTER``), accel 2.6 (SUMO's default), decel 7.5, min gap 2.5 m, reaction 1 s."""
    return models.GippsParams(v0=30.0, acc=2.6, b=-7.5, b_l=-7.5, s0=2.5, tau=1.0)


def line_scenario(network: GridNetwork, noise_generator: str = "threefry") -> Scenario:
    """The open-road scenario every line runs: one vehicle at the line's start at t = 0 (Flow
    starts one per outer edge), then the inflow."""
    sim = Simulator(Network("open", network.slots), human_model="gipps", av_controller="human",
                    noise_generator=noise_generator)
    return Scenario(sim, num_initial=1)


def line_params(sim: SimParams, geo: GridGeometry, length) -> SimParams:
    """One line's ``SimParams``: its length, the speed limit and the inflow."""
    road = sim.road.replace(length=length, limit_starts=jnp.zeros(1),
                            limit_speeds=jnp.full(1, geo.speed_limit),
                            inflow_rate=geo.inflow_rate, inflow_speed=geo.inflow_speed)
    return sim.replace(road=road)


def default_sim_params() -> SimParams:
    """dt 1 s (Flow's ``sim_step``), small acceleration noise, entry at a 1 s headway."""
    return SimParams(dt=1.0, road=RoadParams(insert_headway=1.0, insert_min_gap=2.5),
                     human=default_driver(), noise=0.2)


@struct.dataclass
class GridState:
    """``traffic``: a ``TrafficState`` with a leading line axis (P, N); ``lights``: (M,);
    ``committed`` (P, N) int32: the crossing index a vehicle is committed to pass on yellow (-1
    none)."""

    traffic: TrafficState
    lights: lights.LightState
    committed: jnp.ndarray


def next_crossing(network: GridNetwork, geo: GridGeometry, box, traffic: TrafficState):
    """(P, N) int32 index of the next stop line ahead of each front bumper (= the edge the
    vehicle is on) and (P, N) m the distance to it."""
    stops = network.crossings(geo) - 0.5 * box  # (P, K)
    x = traffic.position
    k = jnp.sum(stops[:, None, :] < x[..., None], axis=-1).astype(jnp.int32)
    stop = jnp.take_along_axis(jnp.concatenate([stops, jnp.full_like(stops[:, :1], FAR)], 1),
                               k, axis=1)
    return k, stop - x


def line_signals(network: GridNetwork, phase):
    """(P, K) the signal (``lights.GREEN`` / ``YELLOW`` / ``RED``) each line sees at each
    crossing; padding crossings are green."""
    axis, light, _, _ = network.tables()
    sig = lights.signal(phase[np.maximum(light, 0)], jnp.asarray(axis)[:, None])
    return jnp.where(jnp.asarray(light) >= 0, sig, lights.GREEN)


def box_occupancy(network: GridNetwork, geo: GridGeometry, box, traffic: TrafficState):
    """(M, 2) bool: a vehicle of axis 0 / 1 overlaps light j's crossing (its front past the stop
    line, its rear not past the far side)."""
    axis, light, _, _ = network.tables()
    centre = network.crossings(geo)[:, None, :]  # (P, 1, K)
    x = traffic.position[..., None]
    rear = x - traffic.length[..., None]
    inside = traffic.active[..., None] & (x > centre - 0.5 * box) & (rear < centre + 0.5 * box)
    per_crossing = jnp.any(inside, axis=1)  # (P, K)
    target = jnp.where(light >= 0, light, network.num_lights)  # padding: dropped
    occupied = jnp.zeros((network.num_lights, 2), bool)
    cells = (target.reshape(-1), np.repeat(axis, network.max_lights))
    return occupied.at[cells].max(per_crossing.reshape(-1), mode="drop")


def cross_blocked(network: GridNetwork, occupancy):
    """(P, K) bool: the other axis still occupies this line's k-th crossing."""
    axis, light, _, _ = network.tables()
    other = occupancy[np.maximum(light, 0), (1 - axis)[:, None]]
    return jnp.where(jnp.asarray(light) >= 0, other, False)


def commit_on_yellow(network: GridNetwork, geo: GridGeometry, params: lights.LightParams,
                     state: GridState, old_phase, new_phase):
    """(P, N) ``committed`` after the lights changed from ``old_phase`` to ``new_phase``: a
    vehicle whose next crossing has just turned yellow for it and that cannot stop before the
    line braking at ``stop_decel`` commits to pass it (decided once, at the yellow's onset)."""
    traffic = state.traffic
    k, dist = next_crossing(network, geo, params.box, traffic)
    was = jnp.take_along_axis(_padded(line_signals(network, old_phase)), k, axis=1)
    now = jnp.take_along_axis(_padded(line_signals(network, new_phase)), k, axis=1)
    onset = (was == lights.GREEN) & (now == lights.YELLOW)
    cannot_stop = traffic.speed**2 > 2.0 * params.stop_decel * jnp.maximum(dist, 0.0)
    return jnp.where(traffic.active & onset & cannot_stop, k, state.committed)


def _padded(per_crossing):
    """(P, K) -> (P, K + 1) with a green column for 'past the last crossing'."""
    return jnp.concatenate([per_crossing, jnp.full_like(per_crossing[:, :1], lights.GREEN)], 1)


def light_obstacles(network: GridNetwork, geo: GridGeometry, params: lights.LightParams,
                    state: GridState) -> TrafficState:
    """The traffic as the drivers see it: where the next stop line must be respected (red; yellow
    unless committed; the other axis in the crossing) and is nearer than the leader, the gap is
    the distance to it and the leader speed 0."""
    traffic = state.traffic
    k, dist = next_crossing(network, geo, params.box, traffic)
    sig = jnp.take_along_axis(_padded(line_signals(network, state.lights.phase)), k, axis=1)
    blocked = jnp.take_along_axis(
        jnp.concatenate([cross_blocked(network, box_occupancy(network, geo, params.box, traffic)),
                         jnp.zeros_like(k[:, :1], bool)], 1), k, axis=1)
    stop = (sig == lights.RED) | ((sig == lights.YELLOW) & (state.committed != k)) | blocked
    nearer = stop & (dist < traffic.gap)
    return traffic.replace(gap=jnp.where(nearer, dist, traffic.gap),
                           leader_speed=jnp.where(nearer, 0.0, traffic.leader_speed))


def init(network: GridNetwork, sim: SimParams, geo: GridGeometry) -> GridState:
    """t = 0: one vehicle at each line's start, every light with axis 0 green."""
    scenario = line_scenario(network)
    lengths = network.line_lengths(geo)
    traffic = jax.vmap(lambda length: scenario.init(line_params(sim, geo, length)))(lengths)
    return GridState(traffic=traffic, lights=lights.LightState.create(network.num_lights),
                     committed=jnp.full(traffic.position.shape, -1, jnp.int32))


def step(network: GridNetwork, sim: SimParams, geo: GridGeometry, params: lights.LightParams,
         state: GridState, switch, key, noise_generator: str = "threefry") -> GridState:
    """One step of ``sim.dt`` s: the lights take the ``switch`` commands (M,) bool, vehicles
    commit on new yellows, then every line moves (one ``vmap``-ed open-road step)."""
    new_lights = lights.step(state.lights, switch, params, sim.dt)
    committed = commit_on_yellow(network, geo, params, state, state.lights.phase,
                                 new_lights.phase)
    state = state.replace(lights=new_lights, committed=committed)
    seen = light_obstacles(network, geo, params, state)
    scenario = line_scenario(network, noise_generator)
    lengths = network.line_lengths(geo)
    keys = jax.random.split(key, network.num_lines)

    def move(traffic, length, k):
        return scenario.sim.step(line_params(sim, geo, length), traffic, k)

    traffic = jax.vmap(move)(seen, lengths, keys)
    committed = jnp.where(state.traffic.active & traffic.active, committed, -1)  # new: none
    return state.replace(traffic=traffic, committed=committed)


def approach_vehicles(network: GridNetwork, geo: GridGeometry, box, traffic: TrafficState,
                      num_observed: int):
    """The ``num_observed`` vehicles nearest each light on each approach (those on the edge
    that ends at it): distance to the stop line (m), speed (m/s) and a found mask, each
    (M, 4, num_observed), nearest first; and each line's k-th edge's vehicle count and mean
    speed (P, K + 1)."""
    k, dist = next_crossing(network, geo, box, traffic)
    edges = jnp.arange(network.max_lights + 1)
    on = traffic.active[:, None, :] & (k[:, None, :] == edges[None, :, None])  # (P, K+1, N)
    score = jnp.where(on, -dist[:, None, :], -jnp.inf)
    top, idx = jax.lax.top_k(score, num_observed)  # (P, K+1, n_obs)
    found = jnp.isfinite(top)
    speed = jnp.take_along_axis(jnp.broadcast_to(traffic.speed[:, None, :], on.shape), idx, 2)
    _, _, _, approach = network.tables()
    line, kk = approach[..., 0], approach[..., 1]  # (M, 4)
    count = jnp.sum(on, axis=-1)
    mean_v = jnp.sum(jnp.where(on, traffic.speed[:, None, :], 0.0), -1) / jnp.maximum(count, 1)
    return (jnp.where(found, -top, 0.0)[line, kk], jnp.where(found, speed, 0.0)[line, kk],
            found[line, kk], count, mean_v)


def green_demand(network: GridNetwork, phase, dist, speed, found, max_gap):
    """(M,) bool for ``lights.plan_switch``: a vehicle on an approach of the axis that has the
    right of way reaches its stop line within ``max_gap`` s (``dist``, ``speed``, ``found``:
    (M, 4, n) from ``approach_vehicles``)."""
    soon = found & (dist <= max_gap * jnp.maximum(speed, 1.0))
    approach_axis = jnp.asarray([0, 0, 1, 1])
    own = approach_axis[None, :, None] == (phase // 2)[:, None, None]
    return jnp.any(soon & own, axis=(1, 2))


def conservation(traffic: TrafficState, num_initial: int = 1):
    """(P,) bool per line: initial + inserted == exited + present."""
    present = jnp.sum(traffic.active, axis=-1, dtype=jnp.int32)
    return num_initial + traffic.num_inserted == traffic.num_exited + present
