"""A closed single-lane loop that crosses itself once, with right of way: the figure eight.

The loop is the single-lane ring of ``network.find_leaders`` (slots in road order, leader = next
slot, positions wrap at the loop length L); its path passes the same physical point twice, at
path positions ``minor`` (the yielding passage) and ``major`` (the priority passage). Each
passage is a conflict area ``width`` m long along the path, centred on the crossing point; a
vehicle is *inside* a passage while its body [front - length, front] overlaps it.

Right of way is a virtual stopped leader at the passage's entry line (front of the conflict
area), added by ``yield_view`` to the gap and leader speed the drivers see before each
``Simulator.step``; car following, the failsafes and the integration are the ring's:

- a vehicle approaching the minor passage stops at its entry while a priority vehicle is
  inside the major passage, or is close enough to reach it before the yielding vehicle could
  clear the crossing: distance to the major entry d_p < ``window_gap`` + v_p (t_clear +
  ``accept_time``), where t_clear is the time the yielding vehicle needs to cover its own
  distance to the entry plus ``width`` plus its length when it accelerates at
  ``clear_accel`` from its current speed (gap acceptance, as SUMO's minor-road drivers do);
- a vehicle approaching the major passage stops at its entry while a yielding vehicle is
  inside the minor passage (one that entered and then had to stop behind its own leader).

A vehicle already inside is never held, so no deadlock between the two rules. The human and AV
failsafes (``models.safe_velocity``) make a stop line that appears at a gap g >= v dt / 2 hold
exactly; ``window_gap`` >= 2.5 v dt + a dt^2 with a = 3 m/s^2 (``check_params`` takes v = the
speed limit) then guarantees that no two vehicles are ever inside the two passages at once (see
``tests/test_figure_eight.py``), as long as no vehicle is faster than that v: the humans are
capped by the limit, AVs are not (an AV far above the limit could outrun the window).

Figure-eight geometry (Flow's ``Figure8Network``, thesis Ch. 3.3): two 270-degree arcs of radius
r joined by two straight lines that cross at right angles at the centre; from the crossing point
to each arc's tangent point is exactly r, so the path is 4 r of straights plus 2 x 1.5 pi r of
arcs, (4 + 3 pi) r = 402.7 m at r = 30 m. We use this geometric length rather than Flow's 418 m:
Flow's extra 15 m are the lengths SUMO gives its junction-internal lanes, an artefact of how SUMO
builds the node, not road a driver covers. The path starts 30 m (r) before the minor crossing
point: minor at r, major at r + 2 r + 1.5 pi r + r (half a lap later).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.sim.junction import LANE_WIDTH, time_to_cover
from trafjax.sim.network import wrap
from trafjax.sim.scenarios import VEHICLE_LENGTH, Scenario, check_ring_fits, ring
from trafjax.sim.state import TrafficState
from trafjax.sim.step import Frame, SimParams, update_leaders
from trafjax.validation import (
    NON_NEGATIVE,
    POSITIVE,
    Range,
    Validated,
    ValidationError,
    checked,
    fail,
    validate,
)


def figure_eight_length(radius):
    """Loop length (m) of a figure eight of arc radius ``radius`` (m): (4 + 3 pi) r."""
    return (4.0 + 3.0 * np.pi) * radius


def figure_eight_crossings(radius):
    """Path positions (m) of the (minor, major) passages of the crossing: (r, (3 + 1.5 pi) r)."""
    return radius, (3.0 + 1.5 * np.pi) * radius


@struct.dataclass
class CrossingParams(Validated):
    """Traced constants of the crossing (defaults: the figure eight of radius 30 m)."""

    minor: float = checked(30.0, NON_NEGATIVE, "m")  # path position of the yielding passage
    major: float = checked(float(figure_eight_crossings(30.0)[1]), NON_NEGATIVE, "m")  # priority
    width: float = checked(LANE_WIDTH, POSITIVE, "m")  # conflict area along the path
    window_gap: float = checked(10.0, POSITIVE, "m")  # a priority vehicle this close always blocks
    accept_time: float = checked(1.0, NON_NEGATIVE, "s")  # margin after the yielder has cleared
    clear_accel: float = checked(1.0, Range(0.01), "m/s^2")  # the yielder's assumed acceleration


@struct.dataclass
class CrossingLoopParams(Validated):
    """Traced constants of a crossing loop: the simulation and the crossing."""

    sim: SimParams
    crossing: CrossingParams = struct.field(default_factory=CrossingParams)


def with_radius(params: CrossingLoopParams, radius) -> CrossingLoopParams:
    """``params`` with the loop length and both passages of a figure eight of ``radius`` (m);
    works on traced values."""
    minor, major = figure_eight_crossings(radius)
    sim = params.sim.replace(road=params.sim.road.replace(length=figure_eight_length(radius)))
    return params.replace(sim=sim, crossing=params.crossing.replace(minor=minor, major=major))


def entry_distance(entry, position, length):
    """(N,) m: how far each front is behind the entry line at path position ``entry`` along
    the loop of ``length`` m, in [0, length) (just past the line: nearly ``length``)."""
    return wrap(entry - position, length)


def inside(c: CrossingParams, center, state: TrafficState, length):
    """(N,) bool: active vehicles whose body overlaps the conflict area centred at ``center``."""
    past_entry = wrap(state.position - (center - 0.5 * c.width), length)
    return state.active & (past_entry < c.width + state.length)


def clear_time(c: CrossingParams, distance, state: TrafficState):
    """(N,) s: time to cover ``distance`` + ``width`` + the own length from the current speed
    at ``clear_accel``: the time a yielding vehicle needs to leave the crossing."""
    return time_to_cover(state.speed, distance + c.width + state.length, c.clear_accel)


def held(c: CrossingParams, state: TrafficState, length):
    """(minor_held, major_held), each (N,) bool: which vehicles the crossing holds at the entry
    of their next passage (see the module docstring). Small N: the minor rule compares every
    pair (N, N)."""
    d_minor = entry_distance(c.minor - 0.5 * c.width, state.position, length)
    d_major = entry_distance(c.major - 0.5 * c.width, state.position, length)
    in_minor, in_major = inside(c, c.minor, state, length), inside(c, c.major, state, length)
    reach = c.window_gap + state.speed[None, :] * (clear_time(c, d_minor, state)[:, None]
                                                   + c.accept_time)
    n = state.num_slots
    close = state.active[None, :] & (d_major[None, :] < reach) & ~jnp.eye(n, dtype=bool)
    minor_held = jnp.any(in_major) | jnp.any(close, axis=1)
    major_held = jnp.broadcast_to(jnp.any(in_minor), (n,))
    return minor_held & ~in_minor, major_held & ~in_major


def yield_view(c: CrossingParams, state: TrafficState, length) -> TrafficState:
    """``state`` with the gap (m) and leader speed (m/s) that the drivers see: a held vehicle
    whose entry line is nearer than its leader follows a stopped leader at that line."""
    minor_held, major_held = held(c, state, length)
    d_minor = entry_distance(c.minor - 0.5 * c.width, state.position, length)
    d_major = entry_distance(c.major - 0.5 * c.width, state.position, length)
    stop = jnp.minimum(jnp.where(minor_held, d_minor, jnp.inf),
                       jnp.where(major_held, d_major, jnp.inf))
    nearer = stop < state.gap
    return state.replace(gap=jnp.where(nearer, stop, state.gap),
                         leader_speed=jnp.where(nearer, 0.0, state.leader_speed))


def conflicts(c: CrossingParams, state: TrafficState, length):
    """() bool: vehicles inside both passages at once (what right of way must prevent)."""
    return jnp.any(inside(c, c.minor, state, length)) & jnp.any(inside(c, c.major, state, length))


@dataclasses.dataclass(frozen=True)
class CrossingLoop:
    """Static crossing loop: a single-lane ring ``Scenario`` whose drivers obey the crossing."""

    scenario: Scenario

    @property
    def num_slots(self) -> int:
        return self.scenario.num_slots

    def check_params(self, params: CrossingLoopParams) -> None:
        """Refuse what cannot run (``ValidationError``, one line): any field out of range, a
        passage off the loop, passages whose windows overlap, a ``window_gap`` too short for
        the speed limit and step (see the module docstring), vehicles that do not fit or a
        layout that starts with a vehicle inside a passage."""
        validate(params)
        self.scenario.check_params(params.sim)
        c, length = params.crossing, float(params.sim.road.length)
        for name in ("minor", "major"):
            if not getattr(c, name) < length:
                raise fail(f"crossing.{name}", getattr(c, name), f"< the loop length {length:g} m")
        if not c.width + 2.0 * c.window_gap < abs(float(c.major) - float(c.minor)):
            raise ValidationError("the two passages of the crossing must be more than "
                                  "width + 2 window_gap apart along the loop")
        v_max, dt = float(np.max(np.asarray(params.sim.road.limit_speeds))), float(params.sim.dt)
        need = 2.5 * v_max * dt + 3.0 * dt**2
        if not c.window_gap >= need:
            raise fail("crossing.window_gap", c.window_gap,
                       f">= 2.5 v_max dt + 3 dt^2 = {need:.3g} m (speed limit {v_max:g} m/s)")
        check_ring_fits(self.num_slots, length, "road.length")
        n = self.num_slots
        start = (np.arange(n) * length / n + float(c.minor) + 0.5 * length / n) % length  # init
        past = [(start - (float(x) - 0.5 * float(c.width))) % length for x in (c.minor, c.major)]
        if any(np.any(d < float(c.width) + VEHICLE_LENGTH) for d in past):
            raise ValidationError(f"{self.num_slots} evenly spaced vehicles start inside the "
                                  "crossing; use another number of vehicles")

    def init(self, params: CrossingLoopParams, key=None) -> TrafficState:
        """Vehicles evenly spaced at rest, the minor crossing point midway between two of
        them (no vehicle starts inside an even-sized loop's crossing)."""
        state = self.scenario.init(params.sim, key)
        length = params.sim.road.length
        spacing = length / self.num_slots
        position = jnp.mod(state.position + params.crossing.minor + 0.5 * spacing, length)
        return update_leaders(self.scenario.sim.network, params.sim.road,
                              state.replace(position=position.astype(jnp.float32)))

    def step(self, params: CrossingLoopParams, state: TrafficState, key, av_accel=None,
             sim=None) -> TrafficState:
        """One ``Simulator.step`` (``sim``, default the scenario's) with the crossing's view."""
        sim = self.scenario.sim if sim is None else sim
        seen = yield_view(params.crossing, state, params.sim.road.length)
        return sim.step(params.sim, seen, key, av_accel)

    def rollout(self, params: CrossingLoopParams, state: TrafficState, key, num_steps: int,
                av_accel=None):
        """``num_steps`` steps under ``lax.scan`` -> (final state, (``Frame``, conflict flag)
        per step); ``av_accel``: None or (num_steps, N)."""

        def body(s, inputs):
            k, a = inputs
            s = self.step(params, s, k, a)
            return s, (Frame.of(s), conflicts(params.crossing, s, params.sim.road.length))

        return jax.lax.scan(body, state, (jax.random.split(key, num_steps), av_accel))


def figure_eight(num_vehicles: int = 14, num_av: int = 0, radius: float = 30.0, *,
                 dt: float = 0.1, noise: float = 0.2, speed_limit: float = 30.0,
                 human: dict | None = None,
                 **sim_options) -> tuple[CrossingLoop, CrossingLoopParams]:
    """Flow's figure eight: ``num_vehicles`` (``num_av`` AVs, spread evenly) on a loop of arc
    radius ``radius`` (m) with one crossing; IDM humans (``human`` overrides fields) with
    acceleration noise ``noise`` (m/s^2), speed limit ``speed_limit`` (m/s); ``sim_options`` go
    to ``Simulator`` (``av_controller``, ...)."""
    scenario, sim = ring(num_vehicles, num_av, float(figure_eight_length(radius)), dt=dt,
                         noise=noise, human=human, **sim_options)
    sim = sim.replace(road=sim.road.replace(limit_speeds=np.full(1, speed_limit, np.float32)))
    loop = CrossingLoop(scenario)
    params = with_radius(CrossingLoopParams(sim=sim), radius)
    loop.check_params(params)
    return loop, params

