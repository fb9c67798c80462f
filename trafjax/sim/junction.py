"""A priority junction where an on-ramp meets the main road (SUMO's merge, Flow's
``MergeNetwork``), as pure functions on fixed-shape arrays.

The road is ``sim.highways.merge``'s: the ramp is a lane (``ramp``) beside the main lane
(``main``) that opens at the junction point x_j = ``RoadParams.lane_change_from[ramp]``. With
the junction on (``Simulator.junction = (ramp, main)``) its vehicles do not look for a gap by
MOBIL; they cross a stop line at x_j:

- *yield* (``yield_view``, before the step's accelerations): a ramp vehicle whose front is
  before x_j sees a stopped leader at x_j unless the junction accepts it: no main-road vehicle
  inside the conflict area [x_j, x_j + ``width`` + ``min_gap``] (its rear before that end), and
  the nearest main-road vehicle behind x_j (distance d, speed v) cannot reach x_j before the
  merger has cleared it: d >= ``window_gap`` + r(v, t_clear + ``accept_time``), with t_clear
  the time the merger needs to cover its distance to x_j, ``width`` and its own length
  accelerating at ``clear_accel`` (as the figure eight's minor road, ``crossing.clear_time``)
  and r(v, t) the distance the main-road vehicle covers in t when it brakes at ``foe_decel``
  (v t - foe_decel t^2 / 2 until it stops). ``foe_decel`` = 0 is a driver who waits for a gap
  nobody has to brake for (SUMO's default, impatience 0); a larger one is SUMO's impatience,
  a merger that forces its way in expecting the main road to brake.
- *enter* (``enter``, after the move): the ramp vehicle furthest past x_j (one per step) moves
  to the main lane if it fits there: its gap to the main-road vehicle ahead is at least v dt / 2
  (+ 1 cm) at its own speed v, and so is the gap of the one behind at that one's speed, the
  room in which a driver stops within one step (``integrate``'s hardest braking, -v / dt), so
  the failsafes keep every gap positive. It enters at its own speed, so the main-road vehicle
  behind it now follows it and must brake. A vehicle that does not fit drives on along the
  ramp towards its end (a stopped leader) and enters once it fits. ``sim.highways.merge``
  turns MOBIL off with the junction on: Flow's merge has no lane changes (with MOBIL on,
  episodes of random AV actions come out the same, at 1.9x the cost of a step).

Two acceptance settings are named (``ACCEPTANCE``): ``yield``, SUMO's right of way
(``JunctionParams`` defaults: at 2000 veh/h on the main road a merger waits for ever, as in
SUMO); ``forced``, Flow's merge (its drivers' speed mode 1 ignores right of way): the merger
goes unless the main-road vehicle behind could not stop for it (``foe_decel`` 50 m/s^2,
no window, no margin).

Every rule is O(N) masked reductions over the slots; the shapes never change.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from trafjax.sim.state import TrafficState
from trafjax.validation import NON_NEGATIVE, POSITIVE, Range, Validated, checked

FAR = 1e6  # m, the distance to a main-road vehicle that is not there
STOP_MARGIN = 0.01  # m, float32 room beyond the one-step stopping distance v dt / 2
LANE_WIDTH = 3.2  # m, SUMO's default lane width: a conflict area's length along the path


def time_to_cover(speed, distance, accel):
    """(N,) s: time to cover ``distance`` (m) from ``speed`` (m/s) accelerating at ``accel``
    (m/s^2, > 0)."""
    return (jnp.sqrt(speed**2 + 2.0 * accel * distance) - speed) / accel


@struct.dataclass
class JunctionParams(Validated):
    """Traced constants of the merge junction (module docstring)."""

    width: float = checked(LANE_WIDTH, POSITIVE, "m")  # conflict area along the main road
    min_gap: float = checked(2.0, NON_NEGATIVE, "m")  # room the merger needs behind a leader
    window_gap: float = checked(10.0, NON_NEGATIVE, "m")  # a main vehicle this close blocks
    accept_time: float = checked(1.0, NON_NEGATIVE, "s")  # margin after the merger has cleared
    clear_accel: float = checked(1.0, Range(0.01), "m/s^2")  # the merger's assumed acceleration
    foe_decel: float = checked(0.0, NON_NEGATIVE, "m/s^2")  # braking it expects of the main road


def junction_point(road, ramp: int):
    """() m: x_j, where the ramp lane ``ramp`` opens onto the main road."""
    return road.lane_change_from[ramp]


def _main_around(state: TrafficState, main: int, x):
    """Nearest main-lane vehicles around ``x`` (m, ()): (behind: distance of its front behind
    x (m, FAR if none), its speed; ahead: the distance from x to its rear (m, FAR if none))."""
    on_main = state.active & (state.lane == main)
    behind = on_main & (state.position < x)
    d_behind = jnp.where(behind, x - state.position, FAR)
    k = jnp.argmin(d_behind)
    ahead = on_main & (state.position >= x)
    rear_ahead = jnp.min(jnp.where(ahead, state.position - state.length - x, FAR))
    return d_behind[k], jnp.where(d_behind[k] < FAR, state.speed[k], 0.0), rear_ahead


def _reach(v, decel, t):
    """(N,) m: distance a vehicle at speed ``v`` covers in ``t`` s braking at ``decel``."""
    stop_t = jnp.where(decel > 0, v / jnp.maximum(decel, 1e-6), jnp.inf)
    t = jnp.minimum(t, stop_t)
    return v * t - 0.5 * decel * t**2


def accepted(jp: JunctionParams, state: TrafficState, main: int, x_j):
    """(N,) bool: whether each vehicle could enter the junction now (the module docstring's
    gap acceptance; meaningful for the ramp vehicles before x_j)."""
    d_lag, v_lag, rear_ahead = _main_around(state, main, x_j)
    to_line = jnp.maximum(x_j - state.position, 0.0)
    t_clear = time_to_cover(state.speed, to_line + jp.width + state.length, jp.clear_accel)
    t_need = t_clear + jp.accept_time
    free_lag = d_lag >= jp.window_gap + _reach(v_lag, jp.foe_decel, t_need)
    return free_lag & (rear_ahead >= jp.width + jp.min_gap)


def yield_view(jp: JunctionParams, road, state: TrafficState, ramp: int,
               main: int) -> TrafficState:
    """``state`` with the gap (m) and leader speed (m/s) the drivers see: a ramp vehicle before
    x_j that the junction does not accept follows a stopped leader at x_j where that is nearer
    than its own leader."""
    x_j = junction_point(road, ramp)
    before = state.active & (state.lane == ramp) & (state.position < x_j)
    held = before & ~accepted(jp, state, main, x_j)
    stop = jnp.where(held, x_j - state.position, jnp.inf)
    nearer = stop < state.gap
    return state.replace(gap=jnp.where(nearer, stop, state.gap),
                         leader_speed=jnp.where(nearer, 0.0, state.leader_speed))


def enter(road, state: TrafficState, ramp: int, main: int, dt) -> TrafficState:
    """Move the ramp vehicle furthest past x_j onto the main lane if it fits between the
    main-lane vehicles around it (both gaps at least the one-step stopping distance v dt / 2
    of the vehicle behind, ``dt`` s); its lane memory records the change."""
    x_j = junction_point(road, ramp)
    past = state.active & (state.lane == ramp) & (state.position >= x_j)
    k = jnp.argmax(jnp.where(past, state.position, -FAR))
    x = state.position[k]
    d_lag, v_lag, rear_ahead = _main_around(state, main, x)
    own = rear_ahead >= 0.5 * state.speed[k] * dt + STOP_MARGIN
    behind = d_lag - state.length[k] >= 0.5 * v_lag * dt + STOP_MARGIN
    fits = past[k] & own & behind
    moved = fits & (jnp.arange(state.num_slots) == k)
    memory = state.lane_memory
    memory = memory.replace(last_change=jnp.where(moved, state.time, memory.last_change),
                            count=memory.count + fits.astype(memory.count.dtype))
    return state.replace(lane=jnp.where(moved, main, state.lane).astype(state.lane.dtype),
                         lane_memory=memory)


ACCEPTANCE = {
    "yield": {},
    "forced": {"window_gap": 0.0, "accept_time": 0.0, "foe_decel": 50.0},
}
"""Named ``JunctionParams`` overrides (module docstring): SUMO's right of way, Flow's merge."""
