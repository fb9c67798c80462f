"""Traffic lights at the crossings of two axes (a grid's rows and columns), as pure functions.

Each light is in one of four phases (``LightState.phase``, int32):

- ``0``: axis 0 (the rows, east-west) green, axis 1 red;
- ``1``: axis 0 yellow, axis 1 red;
- ``2``: axis 1 (the columns, north-south) green, axis 0 red;
- ``3``: axis 1 yellow, axis 0 red.

So at most one axis is ever green or yellow: the two directions of a crossing never have right of
way together (``signal``). A green light switches to yellow on a switch command (an agent's
action > 0, or a plan's decision); the yellow lasts exactly ``LightParams.yellow_time`` s and then
the other axis turns green; commands during a yellow are ignored. This is Flow's
``TrafficLightGridEnv`` rule (its ``switch_time``: the time a yellow lasts before the other
direction gets green; there is no minimum green for an agent).

The yellow is 3 s by default, Flow's benchmark value (``switch_time = 3`` in
``flow/benchmarks/grid0.py``; thesis Ch. 3.3 says 2 s, which is Flow's env default). 3 s is also
what the stop decision needs: a vehicle that cannot stop before the line braking at
``stop_decel`` = 7.5 m/s^2 when the yellow starts is at most v / (2 stop_decel) = 2 s from the
line at 30 m/s and clears a 10 m crossing 0.5 s later, before the red; with a 2 s yellow it
would not.

Plans (``plan_switch``): Flow's all-human baseline ran SUMO's actuated program (green 31 s,
extended between 8 and 45 s while vehicles keep arriving, yellow 6 s:
``flow/benchmarks/baselines/grid0.py``). ``PlanParams`` gives an actuated plan of that kind: a
green ends at ``max_green``, or after ``min_green`` once no vehicle on the green approaches is
within ``max_gap`` s of its stop line (gap-out); ``min_green = max_green`` is a fixed-time plan.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from trafjax.validation import NON_NEGATIVE, Range, Validated, checked, fail

GREEN, YELLOW, RED = 0, 1, 2
NUM_PHASES = 4


@struct.dataclass
class LightParams(Validated):
    """Traced light constants."""

    yellow_time: float = checked(3.0, Range(1.0, 30.0), "s")  # how long a yellow lasts
    stop_decel: float = checked(7.5, Range(1.0, 20.0), "m/s^2")  # at a yellow, a vehicle that
    # cannot stop before the line braking at this is committed and crosses (Flow's decel)
    box: float = checked(10.0, Range(0.0, 50.0), "m")  # length of the crossing along a road; the
    # stop line is box/2 before the crossing's centre


@struct.dataclass
class PlanParams(Validated):
    """An actuated (or, with ``min_green = max_green``, fixed-time) signal plan."""

    min_green: float = checked(8.0, Range(0.0, 600.0), "s")
    max_green: float = checked(45.0, Range(1.0, 600.0), "s")  # >= min_green
    max_gap: float = checked(3.0, NON_NEGATIVE, "s")  # gap-out: no green-axis vehicle this close

    def check(self):
        if not self.max_green >= self.min_green:
            raise fail("max_green", self.max_green, f">= min_green = {self.min_green:g} s")


@struct.dataclass
class LightState:
    """Per light (shape (M,)): ``phase`` int32 in 0..3 and ``time`` s spent in it."""

    phase: jnp.ndarray
    time: jnp.ndarray

    @classmethod
    def create(cls, num_lights: int) -> LightState:
        """Every light starts with axis 0 green."""
        return cls(jnp.zeros(num_lights, jnp.int32), jnp.zeros(num_lights, jnp.float32))


def signal(phase, axis):
    """GREEN, YELLOW or RED that ``phase`` shows ``axis`` (0 or 1); element-wise."""
    own = jnp.asarray(phase) // 2 == axis
    return jnp.where(own, jnp.where(jnp.asarray(phase) % 2 == 0, GREEN, YELLOW), RED)


def is_yellow(phase):
    return jnp.asarray(phase) % 2 == 1


def next_green_axis(phase):
    """The axis that has or gets the right of way next: Flow's ``direction`` (0 or 1)."""
    phase = jnp.asarray(phase)
    return jnp.where(is_yellow(phase), 1 - phase // 2, phase // 2)


def step(state: LightState, switch, params: LightParams, dt) -> LightState:
    """Advance every light by ``dt`` s. ``switch`` (M,) bool: a green light turns yellow; a yellow
    that has lasted ``yellow_time`` gives the other axis green; ``switch`` is ignored on
    yellow."""
    time = state.time + dt
    yellow = is_yellow(state.phase)
    to_yellow = ~yellow & switch
    to_green = yellow & (time >= params.yellow_time - 1e-4)
    change = to_yellow | to_green
    phase = jnp.where(change, (state.phase + 1) % NUM_PHASES, state.phase)
    return LightState(phase=phase.astype(jnp.int32), time=jnp.where(change, 0.0, time))


def plan_switch(state: LightState, green_demand, params: PlanParams):
    """(M,) bool: the plan's switch command. ``green_demand`` (M,) bool: a vehicle on the green
    axis's approaches is within ``max_gap`` s of the stop line (the detector of an actuated
    light)."""
    green = ~is_yellow(state.phase)
    done = (state.time >= params.max_green) | ((state.time >= params.min_green) & ~green_demand)
    return green & done
