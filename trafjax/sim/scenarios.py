"""Scenario builders: a static ``Scenario`` (simulator + layout) and its default ``SimParams``.

    scenario, params = ring(length=260.0)
    state = scenario.init(params, key)
    state = scenario.sim.step(params, state, key)
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.sim import controllers, models
from trafjax.sim import order as position_order
from trafjax.sim.inflow import EntryQueue
from trafjax.sim.lane_change import LaneChangeParams, LaneMemory
from trafjax.sim.network import MAX_LENGTH, Network, RoadParams, virtual_leader
from trafjax.sim.state import AV, HUMAN, PIState, TrafficState
from trafjax.sim.step import SimParams, Simulator, update_leaders
from trafjax.validation import ValidationError, fail, is_traced, validate

VEHICLE_LENGTH = 5.0  # m


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Static description of a scenario: the simulator and the initial layout.

    ``num_initial`` vehicles are present at t = 0 (all slots on a ring or a platoon), ``num_av`` of
    them AVs, spread evenly over the slots. On a multi-lane network slot i starts in lane
    i mod L, and only humans change lanes unless ``av_lane_changes``. ``v0_factors`` makes the
    drivers differ: slot i's desired speed is ``v0 * v0_factors[i mod len]`` (empty: all alike).
    """

    sim: Simulator
    num_initial: int
    num_av: int = 0
    av_lane_changes: bool = False
    v0_factors: tuple[float, ...] = ()

    def __post_init__(self):
        n = self.sim.network.num_slots
        if not 0 <= self.num_initial <= n:
            raise fail("num_initial", self.num_initial, f"an integer in [0, {n}]")
        if not 0 <= self.num_av <= self.num_initial:
            raise fail("num_av", self.num_av, f"an integer in [0, {self.num_initial}] "
                       "(the vehicles present at the start)")
        if self.sim.network.topology in ("ring", "platoon") and self.num_initial != n:
            raise ValidationError("rings and platoons keep every slot active: "
                                  "num_initial = num_slots")
        if not all(np.isfinite(f) and 0.0 < f <= 10.0 for f in self.v0_factors):
            raise fail("v0_factors", list(self.v0_factors), "numbers in (0, 10]")

    def check_params(self, params: SimParams) -> None:
        """Refuse ``params`` this scenario cannot run (``ValidationError``, one line): any field
        outside its declared range, a human-model struct of another model, vehicles that do not
        fit on the ring, or a replayed leader of fewer than two samples."""
        validate(params)
        expected = models.HUMAN_MODELS[self.sim.human_model][0]
        if not isinstance(params.human, expected):
            raise ValidationError(f"human parameters are {type(params.human).__name__}, but the "
                                  f"human model {self.sim.human_model!r} needs {expected.__name__}")
        topology = self.sim.network.topology
        if topology == "ring" and self.sim.network.num_lanes == 1:
            check_ring_fits(self.num_slots, params.road.length, "road.length")
        if topology == "open" and self.num_initial and self.sim.network.num_lanes == 1:
            check_ring_fits(self.num_initial, params.road.length, "road.length")
        if topology == "platoon" and params.road.leader_time.shape[-1] < 2:
            raise ValidationError("the replayed leader trajectory needs at least two samples")
        if self.sim.network.num_lanes > 1:
            check_lanes(self, params)

    @property
    def num_slots(self) -> int:
        return self.sim.network.num_slots

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)

    def av_mask(self) -> np.ndarray:
        """(N,) bool: which initial slots hold AVs (evenly spread, first one at the lowest slot)."""
        n, m = self.num_initial, self.num_av
        mask = np.zeros(self.num_slots, bool)
        first = self.num_slots - n
        mask[first + (np.arange(m) * n) // max(m, 1)] = True
        return mask

    def init(self, params: SimParams, key=None) -> TrafficState:
        """Initial state: vehicles evenly spaced (ring, open road) or at equilibrium behind the
        replayed leader (platoon), at rest on rings and at the entry or equilibrium speed elsewhere.
        ``key`` is unused and reserved for randomised layouts."""
        del key
        if not is_traced(params):
            self.check_params(params)
        n, road = self.num_slots, params.road
        topology = self.sim.network.topology
        slot = jnp.arange(n, dtype=jnp.float32)
        present = jnp.arange(n) >= n - self.num_initial
        if topology == "ring":
            position = slot * road.length / n
            speed = jnp.zeros(n)
        elif topology == "open":
            spacing = road.length / jnp.maximum(self.num_initial, 1)
            position = jnp.where(present, (slot - (n - self.num_initial)) * spacing, 0.0)
            speed = jnp.where(present, jnp.min(road.inflow_speed), 0.0)  # per lane: lowest
        else:
            x_lead, v_lead = virtual_leader(road, 0.0)
            accel_fn = models.HUMAN_MODELS[self.sim.human_model][1]
            gap = equilibrium_gap(accel_fn, params.human, v_lead, params.dt)
            position = x_lead - road.leader_length - (n - 1 - slot) * (gap + VEHICLE_LENGTH) - gap
            speed = jnp.full(n, v_lead)
        kind = jnp.where(jnp.asarray(self.av_mask()), AV, HUMAN).astype(jnp.int32)
        num_lanes = self.sim.network.num_lanes
        memory = entry = None
        if num_lanes > 1:
            memory = LaneMemory.create((kind == HUMAN) | self.av_lane_changes)
        if num_lanes > 1 and topology == "open":
            entry = EntryQueue.create(num_lanes)
        state = TrafficState(
            position=position.astype(jnp.float32),
            speed=speed.astype(jnp.float32),
            accel=jnp.zeros(n),
            lane=jnp.arange(n, dtype=jnp.int32) % num_lanes,
            active=present,
            kind=kind,
            controller=jnp.where(kind == AV, controllers.controller_id(self.sim.av_controller),
                                 controllers.HUMAN_DRIVEN).astype(jnp.int32),
            length=jnp.full(n, VEHICLE_LENGTH, jnp.float32),
            driver=self.drivers(params),
            leader=jnp.zeros(n, jnp.int32),
            gap=jnp.zeros(n),
            leader_speed=jnp.zeros(n),
            collided=jnp.zeros(n, bool),
            pi=PIState.create(n, self.sim.pi_history_steps),
            time=jnp.zeros((), jnp.float32),
            num_collisions=jnp.zeros((), jnp.int32),
            invalid=jnp.zeros((), bool),
            num_inserted=jnp.zeros((), jnp.int32),
            num_exited=jnp.zeros((), jnp.int32),
            inflow_credit=jnp.zeros((), jnp.float32),
            insert_slot=jnp.asarray((n - self.num_initial - 1) % n, jnp.int32),
            lane_memory=memory,
            entry=entry,
        )
        if num_lanes > 1 and topology == "open":  # kept and repaired from step to step
            state = state.replace(position_order=position_order.sort(state)[0])
        return update_leaders(self.sim.network, road, state)


    def drivers(self, params: SimParams):
        """Per-slot human-model parameters (each field (N,)): ``params.human``, with the desired
        speeds scaled by ``v0_factors``."""
        n = self.num_slots
        driver = jax.tree.map(lambda p: jnp.full(n, p, jnp.float32), params.human)
        if not self.v0_factors:
            return driver
        factors = np.resize(np.asarray(self.v0_factors, np.float32), n)
        return driver.replace(v0=driver.v0 * jnp.asarray(factors))

    def warm_start(self, params: SimParams, key, steps: int) -> TrafficState:
        """``init`` then ``steps`` steps with every AV driving as a human (one compiled scan),
        with the clock reset to 0: the start of an episode whose traffic has settled (or whose
        waves have formed)."""
        warmup = self.sim.replace(controllers=("human",))

        def body(traffic, k):
            return warmup.step(params, traffic, k), None

        traffic, _ = jax.lax.scan(body, self.init(params), jax.random.split(key, steps))
        return traffic.replace(time=jnp.zeros_like(traffic.time))


def check_ring_fits(num_vehicles: int, length, name: str) -> None:
    """Refuse a road ``length`` (m) on which ``num_vehicles`` vehicles of ``VEHICLE_LENGTH`` m
    do not fit with a positive gap each (``ValidationError`` naming the field ``name``)."""
    if not np.all(np.asarray(length) > num_vehicles * VEHICLE_LENGTH):
        raise fail(name, length, f"> {num_vehicles} vehicles x {VEHICLE_LENGTH:g} m = "
                   f"{num_vehicles * VEHICLE_LENGTH:g} m (the vehicles must fit on the road)")


def check_lanes(scenario: Scenario, params: SimParams) -> None:
    """Refuse what a multi-lane scenario cannot run: lane extents, lane-change openings or
    inflows (one number or one per lane) of another lane count, vehicles that do not fit in
    their lanes."""
    network, road = scenario.sim.network, params.road
    if road.lane_start.shape[-1] != network.num_lanes:
        raise fail("road.lane_start", road.lane_start,
                   f"one start per lane ({network.num_lanes} lanes)")
    shapes = {"lane_change_from": [(network.num_lanes,)],
              "inflow_rate": [(), (network.num_lanes,)], "inflow_speed": [(), (network.num_lanes,)]}
    for name, allowed in shapes.items():
        value = getattr(road, name)
        if network.topology == "open" and np.shape(value) not in allowed:
            raise fail(f"road.{name}", value, f"one number per lane ({network.num_lanes})")
    per_lane = -(-scenario.num_initial // network.num_lanes)
    check_ring_fits(per_lane, road.length, "road.length")
    spans = (np.all(np.asarray(road.lane_start) <= 0.0)
             and np.all(np.asarray(road.lane_end) >= road.length))
    if network.topology == "open" and scenario.num_initial and not spans:
        raise ValidationError("initial vehicles on a multi-lane open road need every lane to "
                              "span the whole road (place them with state.replace otherwise)")


def equilibrium_gap(accel_fn, params, v, dt=0.1, iters: int = 60, max_gap: float = 1e3):
    """Gap (m) at which a vehicle following a leader at the same speed ``v`` does not accelerate."""

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        positive = accel_fn(params, v, v, mid, dt) > 0.0
        return jnp.where(positive, lo, mid), jnp.where(positive, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iters, bisect, (jnp.zeros_like(v), jnp.full_like(v, max_gap)))
    return 0.5 * (lo + hi)


def checked(scenario: Scenario, params: SimParams) -> tuple[Scenario, SimParams]:
    """``(scenario, params)`` after ``scenario.check_params(params)``: what every builder
    returns, so a scenario the Python API builds is one that can run."""
    scenario.check_params(params)
    return scenario, params


def default_human(human_model: str, **overrides):
    """The default parameter struct of a human model, with fields overridden."""
    return models.HUMAN_MODELS[human_model][0](**overrides)


def ring(
    num_vehicles: int = 22,
    num_av: int = 0,
    length: float = 260.0,
    *,
    dt: float = 0.1,
    noise: float = 0.2,
    human_model: str = "idm",
    human: dict | None = None,
    **sim_options,
) -> tuple[Scenario, SimParams]:
    """Single-lane ring of circumference ``length`` (m), vehicles evenly spaced at rest.

    ``human`` overrides fields of the human-model parameters; ``sim_options`` go to ``Simulator``
    (``av_controller``, ``noise_form``, ...).
    """
    sim = Simulator(Network("ring", num_vehicles), human_model=human_model, **sim_options)
    params = SimParams(
        dt=dt,
        road=RoadParams(length=length),
        human=default_human(human_model, **(human or {})),
        noise=noise,
    )
    return checked(Scenario(sim, num_initial=num_vehicles, num_av=num_av), params)


def multilane_ring(
    num_vehicles: int = 66,
    num_lanes: int = 3,
    length: float = 1000.0,
    num_av: int = 0,
    *,
    dt: float = 0.1,
    noise: float = 0.2,
    human_model: str = "idm",
    human: dict | None = None,
    lane_change: dict | None = None,
    av_lane_changes: bool = False,
    v0_factors: tuple[float, ...] = (1.0, 1.0, 1.0, 0.7),
    **sim_options,
) -> tuple[Scenario, SimParams]:
    """A ring of ``num_lanes`` lanes and circumference ``length`` (m): slot i starts in lane
    i mod ``num_lanes``, all evenly spaced at rest (so each lane holds ``num_vehicles /
    num_lanes`` vehicles at the same spacing). Humans drive the human model and change lanes by
    MOBIL (``lane_change`` overrides ``LaneChangeParams`` fields); every fourth driver wants 70%
    of the others' desired speed (``v0_factors``), which is what makes the others change lanes.
    """
    sim_options.setdefault("av_controller", "external" if num_av else "human")
    network = Network("ring", num_vehicles, num_lanes=num_lanes)
    sim = Simulator(network, human_model=human_model, **sim_options)
    params = SimParams(
        dt=dt,
        road=RoadParams(length=length, lane_start=jnp.zeros(num_lanes),
                        lane_end=jnp.full(num_lanes, MAX_LENGTH)),
        human=default_human(human_model, **(human or {})),
        noise=noise,
        lane_change=LaneChangeParams(**(lane_change or {})),
    )
    scenario = Scenario(sim, num_initial=num_vehicles, num_av=num_av,
                        av_lane_changes=av_lane_changes, v0_factors=tuple(v0_factors))
    return checked(scenario, params)


def open_road(
    num_slots: int = 200,
    length: float = 2800.0,
    *,
    limits: tuple[tuple[float, float], ...] = ((0.0, 30.0), (2500.0, 6.0)),
    inflow_rate: float = 2215.0,
    inflow_speed: float = 24.1,
    av_fraction: float = 0.0,
    num_initial: int = 0,
    dt: float = 0.4,
    noise: float = 0.3,
    human_model: str = "idm",
    human: dict | None = None,
    **sim_options,
) -> tuple[Scenario, SimParams]:
    """Single-lane open road [0, length] with an inflow at 0 and a free exit at the end.

    ``limits``: (start position m, speed limit m/s) of each segment, sorted by start, first at 0.
    The defaults are the Ch. 4.9 highway: 2500 m at 30 m/s, then a 300 m segment at 6 m/s, fed
    2215 veh/h at 24.1 m/s, IDM a 1.3, b 2.0, noise 0.3, dt 0.4.
    """
    starts = np.asarray([s for s, _ in limits], np.float32)
    if starts[0] != 0.0 or np.any(np.diff(starts) <= 0):
        raise ValidationError(f"limits = {limits}: speed-limit segments must start at 0 and "
                              "increase")
    sim_options.setdefault("av_controller", "external" if av_fraction > 0 else "human")
    sim = Simulator(Network("open", num_slots), human_model=human_model, **sim_options)
    human = {"a": 1.3, "b": 2.0, **(human or {})} if human_model == "idm" else human or {}
    params = SimParams(
        dt=dt,
        road=RoadParams(
            length=length,
            limit_starts=jnp.asarray(starts),
            limit_speeds=jnp.asarray([v for _, v in limits], jnp.float32),
            inflow_rate=inflow_rate,
            inflow_speed=inflow_speed,
            inflow_av_fraction=av_fraction,
        ),
        human=default_human(human_model, **human),
        noise=noise,
    )
    return checked(Scenario(sim, num_initial=num_initial, num_av=0), params)


TRAJECTORY_COLUMNS = {"time": "time_s", "position": "position_m", "speed": "speed_mps",
                      "accel": "accel_mps2"}
"""Array name -> column of an I-24 drive's ``trajectory.csv``."""


def load_i24_trajectory(folder: str | Path) -> dict[str, np.ndarray]:
    """Read ``trajectory.csv`` of an I-24 drive: arrays ``time`` (s), ``position`` (m), ``speed``
    (m/s), ``accel`` (m/s^2), each (M,).

    Refused with one line (``ValidationError``; ``FileNotFoundError`` without the file): missing
    columns, fewer than two rows, a value that is not a finite number, time not increasing,
    negative speeds."""
    path = Path(folder) / "trajectory.csv"
    if not path.is_file():
        raise FileNotFoundError(f"no trajectory.csv in {folder}")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = sorted(set(TRAJECTORY_COLUMNS.values()) - set(reader.fieldnames or []))
        if missing:
            raise ValidationError(f"{path}: missing columns {missing} (needs "
                                  f"{', '.join(TRAJECTORY_COLUMNS.values())})")
        rows = list(reader)
    if len(rows) < 2:
        raise ValidationError(f"{path}: {len(rows)} data rows; a drive needs at least two")
    out = {}
    for name, column in TRAJECTORY_COLUMNS.items():
        try:
            values = np.asarray([float(r[column]) for r in rows], np.float64)
        except (TypeError, ValueError):
            raise ValidationError(f"{path}: column {column} holds a value that is not a "
                                  "number") from None
        if not np.all(np.isfinite(values)):
            raise ValidationError(f"{path}: column {column} holds a non-finite value")
        out[name] = values.astype(np.float32)
    if np.any(np.diff(out["time"]) <= 0):
        raise ValidationError(f"{path}: time_s must increase from row to row")
    if np.any(out["speed"] < 0):
        raise ValidationError(f"{path}: speed_mps must be >= 0")
    return out


def platoon(
    trajectory: dict[str, np.ndarray],
    num_vehicles: int = 250,
    num_av: int = 10,
    *,
    dt: float = 0.1,
    noise: float = 0.0,
    human_model: str = "idm",
    human: dict | None = None,
    **sim_options,
) -> tuple[Scenario, SimParams]:
    """A platoon behind a leader replaying ``trajectory`` (keys time, position, speed), starting at
    the human model's equilibrium gap for the leader's initial speed. Defaults: Ch. 6.5 (250
    vehicles, one AV per 25, IDM v0 45, T 1)."""
    sim = Simulator(Network("platoon", num_vehicles), human_model=human_model, **sim_options)
    human = {"v0": 45.0, "T": 1.0, **(human or {})} if human_model == "idm" else human or {}
    params = SimParams(
        dt=dt,
        road=RoadParams(
            length=float(trajectory["position"][-1]),
            limit_speeds=jnp.full(1, 1e3),
            leader_time=jnp.asarray(trajectory["time"]),
            leader_position=jnp.asarray(trajectory["position"]),
            leader_speed=jnp.asarray(trajectory["speed"]),
        ),
        human=default_human(human_model, **human),
        noise=noise,
    )
    return checked(Scenario(sim, num_initial=num_vehicles, num_av=num_av), params)
