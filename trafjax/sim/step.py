"""One simulation step: accelerations -> failsafe -> integrate -> boundaries -> lane changes
(multi-lane networks) -> leaders.

``Simulator`` is a frozen (static) description of which models run; ``SimParams`` holds every
number and is traced. ``Simulator.step`` is a pure function of (params, state, key, av_accel) and is
differentiable with respect to the AV accelerations and the driver parameters.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.sim import controllers, inflow, junction, lane_change, models, neighbours, noise, order
from trafjax.sim.inflow import inflow_is_av
from trafjax.sim.network import Network, RoadParams, find_leaders, speed_limit_ahead, wrap
from trafjax.sim.state import AV, HUMAN, TrafficState
from trafjax.validation import NON_NEGATIVE, POSITIVE, Range, Validated, checked, fail

AVController = controllers.ControllerName
NoiseForm = Literal["sqrt_dt", "unscaled"]
MAX_DT = 2.0  # s, the longest step accepted: the thesis's scenarios use 0.1 to 1 s
MAX_NOISE = 5.0  # m/s^2, the largest acceleration-noise std accepted (the thesis uses 0.2-0.3)
NON_POSITIVE = Range(high=0.0)
HUMAN_FAILSAFE_MARGIN = 0.01  # m: float32 rounding room, so a tight safe speed never overlaps


@struct.dataclass
class SimParams(Validated):
    """Traced simulation constants. ``human`` is the model struct new (inflow) vehicles get."""

    dt: float = checked(0.1, Range(0.0, MAX_DT, low_open=True), "s")
    road: RoadParams = struct.field(default_factory=RoadParams)
    human: Any = struct.field(default_factory=models.IDMParams)
    noise: float = checked(0.2, Range(0.0, MAX_NOISE), "m/s^2")  # human accel noise std
    limit_decel: float = checked(1.5, POSITIVE, "m/s^2")  # braking planned ahead of a lower limit
    av_accel_min: float = checked(-1.0, NON_POSITIVE, "m/s^2")
    av_accel_max: float = checked(1.0, NON_NEGATIVE, "m/s^2")
    failsafe_gap: float = checked(2.0, NON_NEGATIVE, "m")  # the gap the AV failsafe keeps (s0)
    follower_stopper: models.FollowerStopperParams = struct.field(
        default_factory=models.FollowerStopperParams
    )
    pi: models.PISaturationParams = struct.field(default_factory=models.PISaturationParams)
    lane_change: lane_change.LaneChangeParams = struct.field(
        default_factory=lane_change.LaneChangeParams
    )
    junction: junction.JunctionParams = struct.field(default_factory=junction.JunctionParams)

    def check(self):
        if not self.av_accel_max > self.av_accel_min:
            raise fail("av_accel_max", self.av_accel_max,
                       f"> av_accel_min = {self.av_accel_min:g} m/s^2")


@dataclasses.dataclass(frozen=True)
class Simulator:
    """Static choice of models.

    - ``human_model``: a key of ``models.HUMAN_MODELS``; every human (and every AV whose
      controller is ``human``) drives with it, using its own per-vehicle parameters.
    - ``av_controller``: the controller (``controllers.CONTROLLERS``) an AV gets when it is
      created (``Scenario.init``, the inflow): ``human`` (drives like the humans, noise
      included), ``external`` (the acceleration comes from the caller, e.g. an RL action),
      ``follower_stopper`` or ``pi_saturation``. Each slot is then driven by its own
      ``TrafficState.controller``, which an env may change (``controllers``).
    - ``controllers``: the static set of controllers the step computes; ``None`` (default) is
      ``human`` and ``av_controller``. A slot whose controller is not in the set drives as a
      human, so ``("human",)`` runs every vehicle as a human (a warm-up). Non-human controller
      accelerations are clipped to [av_accel_min, av_accel_max].
    - ``noise_form``: ``sqrt_dt`` adds sqrt(dt) N(0, noise) (Flow since mid-2020); ``unscaled``
      adds N(0, noise) (the earlier papers).
    - ``noise_generator``: how the N(0, 1) draws are made (``noise.GENERATORS``):
      ``threefry`` (default, ``jax.random.normal``) or ``box_muller`` (``noise.normal``: one
      fused Threefry-2x32 hash per two normals; a faster step but a slower compile, see
      ``docs/results.md``).
    - ``av_failsafe``: apply the safe-velocity failsafe (``models.safe_velocity``) to AVs not
      driving as humans, on the gap beyond ``failsafe_gap``.
    - ``human_failsafe``: cap human accelerations (noise included) by the same safe velocity on
      the gap less a 1 cm rounding margin, as SUMO caps every driver at its safe speed (Flow's
      default speed mode). In ordinary traffic it never binds (IDM keeps gaps far above v dt);
      it keeps noisy drivers with long steps (dt up to ``MAX_DT``) or extreme parameters from
      overlapping, so a collision can only come from an AV (or a failsafe turned off).
    - ``pi_history_steps``: length of the PI controller's speed memory (38 s / dt in Flow).
    - ``lane_changes``: on multi-lane networks, let the vehicles change lanes
      (``lane_change.change_lanes``: MOBIL, mandatory changes at lane ends) after each move.
    - ``merge_courtesy``: on multi-lane open roads with lane changes, followers yield to
      mergers (``lane_change.yield_to_mergers``, one more neighbour search per step); a road
      on which no lane ends early has no mergers and can turn it off.
    - ``lane_change_capacity``: evaluate MOBIL for at most this many slots per step, those whose
      decision is due (``lane_change.change_lanes``; all of them in a step with more); None:
      every slot. The results are the same; a capacity near the due count
      (``lane_change.decision_capacity``) makes the step faster.
    - ``junction``: None, or (ramp lane, main lane) of a multi-lane open road whose ramp meets
      the main road at a priority junction (``sim.junction``: ramp vehicles yield at the
      ramp's ``lane_change_from`` and enter the main lane there at their own speed).
    """

    network: Network
    human_model: str = "idm"
    av_controller: AVController = "external"
    controllers: tuple[str, ...] | None = None
    noise_form: NoiseForm = "sqrt_dt"
    noise_generator: noise.Generator = "threefry"
    av_failsafe: bool = True
    human_failsafe: bool = True
    pi_history_steps: int = 380
    lane_changes: bool = True
    merge_courtesy: bool = True
    lane_change_capacity: int | None = None
    junction: tuple[int, int] | None = None

    def __post_init__(self):
        if self.human_model not in models.HUMAN_MODELS:
            raise fail("human_model", self.human_model, f"one of {sorted(models.HUMAN_MODELS)}")
        if self.av_controller not in typing.get_args(AVController):
            raise fail("av_controller", self.av_controller,
                       f"one of {list(typing.get_args(AVController))}")
        if self.controllers is not None and not (
                isinstance(self.controllers, tuple)
                and set(self.controllers) <= set(controllers.CONTROLLERS)):
            raise fail("controllers", self.controllers,
                       f"a tuple of names from {list(controllers.CONTROLLERS)}")
        if self.noise_generator not in noise.GENERATORS:
            raise fail("noise_generator", self.noise_generator, f"one of {list(noise.GENERATORS)}")
        if self.noise_form not in typing.get_args(NoiseForm):
            raise fail("noise_form", self.noise_form, f"one of {list(typing.get_args(NoiseForm))}")
        if not (isinstance(self.pi_history_steps, int) and self.pi_history_steps >= 1):
            raise fail("pi_history_steps", self.pi_history_steps, "an integer >= 1")
        if self.lane_change_capacity is not None and not (
                isinstance(self.lane_change_capacity, int) and self.lane_change_capacity >= 1):
            raise fail("lane_change_capacity", self.lane_change_capacity,
                       "None or an integer >= 1")
        lanes = range(self.network.num_lanes)
        if self.junction is not None and not (
                self.network.topology == "open" and isinstance(self.junction, tuple)
                and len(self.junction) == 2 and set(self.junction) <= set(lanes)
                and self.junction[0] != self.junction[1]):
            raise fail("junction", self.junction,
                       "None or (ramp lane, main lane), two lanes of a multi-lane open road")

    def replace(self, **changes) -> Simulator:
        return dataclasses.replace(self, **changes)

    @property
    def accel_fn(self):
        return models.HUMAN_MODELS[self.human_model][1]

    def human_accel(self, params: SimParams, state: TrafficState, key):
        """Human-model acceleration of every slot (m/s^2), speed limit and noise included."""
        v0 = speed_limit_ahead(params.road, state.position, params.limit_decel)
        driver = state.driver.replace(v0=jnp.minimum(state.driver.v0, v0))
        accel = self.accel_fn(driver, state.speed, state.leader_speed, state.gap, params.dt)
        scale = jnp.sqrt(params.dt) if self.noise_form == "sqrt_dt" else 1.0
        z = noise.GENERATORS[self.noise_generator](key, accel.shape)
        return accel + scale * params.noise * z

    @property
    def controller_set(self) -> tuple[str, ...]:
        """The controllers the step computes, ``human`` first (static)."""
        names = self.controllers or ("human", self.av_controller)
        return tuple(c for c in controllers.CONTROLLERS if c in names or c == "human")

    def step(self, params: SimParams, state: TrafficState, key, av_accel=None) -> TrafficState:
        """Advance by ``params.dt``. ``av_accel``: (N,) or scalar m/s^2, read for the slots whose
        controller is ``external`` (needed when ``external`` is in ``controller_set``)."""
        seen = state  # what the drivers follow: on a multi-lane open road mergers too
        if (self.network.topology == "open" and self.network.num_lanes > 1 and self.lane_changes
                and self.merge_courtesy):
            gap, v_lead = lane_change.yield_to_mergers(self.network, params, state)
            seen = state.replace(gap=gap, leader_speed=v_lead)
        if self.junction is not None:
            seen = junction.yield_view(params.junction, params.road, seen, *self.junction)
        accel = self.human_accel(params, seen, key)
        if self.human_failsafe:
            accel = models.apply_failsafe(accel, seen.speed, seen.leader_speed,
                                          seen.gap - HUMAN_FAILSAFE_MARGIN, params.dt)
        pi = state.pi
        others = self.controller_set[1:]
        if others:
            av, driven, pi = controllers.controlled_accel(others, params, seen, av_accel,
                                                          self.av_failsafe)
            accel = jnp.where(driven, av, accel)
        accel = jnp.where(state.active, accel, 0.0)
        state = integrate(state.replace(pi=pi), accel, params.dt)
        av_id = controllers.controller_id(self.av_controller)
        if self.network.topology == "open" and self.network.num_lanes > 1:
            moved = order.repair(apply_outflow(params.road, state))
            state = inflow.apply_lane_inflow(self.accel_fn, params, moved, av_id)
            if self.junction is not None:
                state = junction.enter(params.road, state, *self.junction, params.dt)
        else:
            state = apply_boundaries(self.network, params, state, av_id)
        if self.network.num_lanes > 1 and self.lane_changes:
            state = lane_change.change_lanes(self.accel_fn, self.network, params, state,
                                             self.lane_change_capacity)
        return update_leaders(self.network, params.road, state)


def integrate(state: TrafficState, accel, dt) -> TrafficState:
    """Ballistic update x' = x + v dt + a dt^2/2, v' = v + a dt, with a >= -v/dt so v' >= 0."""
    a = jnp.maximum(accel, -state.speed / dt)
    return state.replace(
        position=state.position + state.speed * dt + 0.5 * a * dt**2,
        speed=jnp.maximum(state.speed + a * dt, 0.0),
        accel=a,
        time=state.time + dt,
    )


def apply_boundaries(network: Network, params: SimParams, state: TrafficState,
                     av_controller: int = controllers.HUMAN_DRIVEN) -> TrafficState:
    """Wrap positions on a ring; outflow and inflow on an open road (inflow AVs get controller
    ``av_controller``, an index into ``controllers.CONTROLLERS``); nothing for a platoon."""
    road = params.road
    if network.topology == "ring":
        return state.replace(position=wrap(state.position, road.length))
    if network.topology == "open":
        return apply_inflow(params, apply_outflow(road, state), av_controller)
    return state


def apply_outflow(road: RoadParams, state: TrafficState) -> TrafficState:
    """Free the slots of vehicles whose front passed the end of the road (inactive, at rest,
    driven by nobody: an env's external control ends with its vehicle)."""
    exited = state.active & (state.position > road.length)
    return state.replace(
        active=state.active & ~exited,
        speed=jnp.where(exited, 0.0, state.speed),
        controller=jnp.where(exited, controllers.HUMAN_DRIVEN, state.controller),
        num_exited=state.num_exited + jnp.sum(exited, dtype=jnp.int32),
    )


def apply_inflow(params: SimParams, state: TrafficState,
                 av_controller: int = controllers.HUMAN_DRIVEN) -> TrafficState:
    """Insert at most one vehicle at x = 0 when the inflow owes one, the next slot is free and the
    gap to the last vehicle is at least ``insert_min_gap + insert_headway * inflow_speed``.

    Inflow vehicles are evenly spaced in time (rate veh/h). Vehicles that cannot enter (road full
    at the entry, or no free slot) stay owed and enter as soon as there is room, as SUMO's
    delayed insertions do; ``inflow_credit`` is that backlog. Whether the k-th vehicle is an AV:
    ``inflow_is_av``; an AV is driven by ``av_controller``, a human by the human model. They
    take the driver parameters ``params.human``.
    """
    road, n = params.road, state.num_slots
    credit = state.inflow_credit + road.inflow_rate / 3600.0 * params.dt
    slot = state.insert_slot
    tail = (slot + 1) % n
    tail_gap = jnp.where(state.active[tail], state.position[tail] - state.length[tail], jnp.inf)
    room = tail_gap >= road.insert_min_gap + road.insert_headway * road.inflow_speed
    insert = (credit >= 1.0) & ~state.active[slot] & room
    is_new = insert & (jnp.arange(n) == slot)
    is_av = inflow_is_av(state.num_inserted + 1, road.inflow_av_fraction)
    kind = jnp.where(is_av, AV, HUMAN)
    controller = jnp.where(is_av, av_controller, controllers.HUMAN_DRIVEN)

    def put(old, new):
        return jnp.where(is_new, jnp.asarray(new, old.dtype), old)

    return state.replace(
        position=put(state.position, 0.0),
        speed=put(state.speed, road.inflow_speed),
        accel=put(state.accel, 0.0),
        active=state.active | is_new,
        kind=put(state.kind, kind),
        controller=put(state.controller, controller),
        driver=jax.tree.map(put, state.driver, params.human),
        num_inserted=state.num_inserted + insert.astype(jnp.int32),
        inflow_credit=credit - insert.astype(credit.dtype),
        insert_slot=jnp.where(insert, (slot - 1) % n, slot),
    )


def update_leaders(network: Network, road: RoadParams, state: TrafficState) -> TrafficState:
    """Recompute leaders and gaps, flag collisions (an active vehicle with a negative gap) and a
    numerically invalid state (an active vehicle whose position or speed is not finite)."""
    if network.num_lanes == 1:
        leader, gap, leader_speed = find_leaders(network, road, state)
    else:
        leader, gap, leader_speed = neighbours.find_leaders(network, road, state)
    collided = state.active & (gap < 0.0)
    finite = jnp.isfinite(state.position) & jnp.isfinite(state.speed)
    return state.replace(
        leader=leader,
        gap=gap,
        leader_speed=leader_speed,
        collided=collided,
        num_collisions=state.num_collisions + jnp.sum(collided, dtype=jnp.int32),
        invalid=state.invalid | jnp.any(state.active & ~finite),
    )


@struct.dataclass
class Frame:
    """What a trajectory records per step: every field (N,) (``time`` is ())."""

    time: jnp.ndarray
    position: jnp.ndarray
    speed: jnp.ndarray
    accel: jnp.ndarray
    lane: jnp.ndarray
    active: jnp.ndarray
    kind: jnp.ndarray
    collided: jnp.ndarray
    invalid: jnp.ndarray  # () bool, the state is numerically invalid (``TrafficState.invalid``)
    waiting: jnp.ndarray  # () int32, vehicles waiting to enter (multi-lane inflows; else 0)

    @classmethod
    def of(cls, s: TrafficState) -> Frame:
        waiting = (jnp.zeros((), jnp.int32) if s.entry is None
                   else jnp.sum(s.entry.waiting, axis=-1, dtype=jnp.int32))
        return cls(s.time, s.position, s.speed, s.accel, s.lane, s.active, s.kind, s.collided,
                   s.invalid, waiting)


def rollout(sim: Simulator, params: SimParams, state: TrafficState, key, num_steps: int,
            av_accel=None):
    """Run ``num_steps`` steps under ``lax.scan``; returns (final state, ``Frame`` per step with a
    leading time axis).

    ``av_accel``: None, or (num_steps, N) / (num_steps,) external AV accelerations.
    """
    keys = jax.random.split(key, num_steps)

    def body(s, inputs):
        k, a = inputs
        s = sim.step(params, s, k, a)
        return s, Frame.of(s)

    return jax.lax.scan(body, state, (keys, av_accel))
