"""``platoon-imitation-v0``: a mixed-autonomy platoon behind a real I-24 drive (thesis Ch. 6.5).

250 vehicles (Table 6.1 IDM humans: v0 45, T 1, a 1.3, b 2.0, noise 0.3) follow a leader that
replays ``drive`` (a shipped drive's name, ``trafjax.data.i24_drives()``, or any folder in that
format); one vehicle in 25 is an AV, each leading a subplatoon of 24 humans (the first right
behind the leader). dt 0.1; the episode is the drive: ``horizon`` = its duration / 0.1 steps.
The expert's segment speeds are the drive's ``speed.csv`` (historical estimates, one row per
60 s or per 300 s, in force from their time on). Observation, action, expert, reward and
``controller``: ``trafjax.envs.imitation`` (observation (10, 15), action (10, 1)).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax import data
from trafjax.envs.imitation import (
    Controller,
    Expert,
    ImitationEnv,
    ObservationParams,
    check_literals,
)
from trafjax.sim import controllers
from trafjax.sim.scenarios import Scenario, load_i24_trajectory, platoon
from trafjax.sim.segment_speeds import load_i24_segment_speeds, profile_at
from trafjax.sim.state import AV, HUMAN
from trafjax.sim.step import SimParams
from trafjax.validation import POSITIVE_INT, Validated, checked, fail, validate

DT = 0.1  # s
HUMAN_PARAMS = {"v0": 45.0, "T": 1.0, "a": 1.3, "b": 2.0}  # Table 6.1, trajectory column
NOISE = 0.3  # m/s^2


@functools.lru_cache(maxsize=16)
def load_drive(drive: str) -> tuple[dict, dict]:
    """(trajectory, segment speeds) of a shipped drive's name or a drive folder; a missing or
    malformed drive is one line (``FileNotFoundError`` / ``ValidationError``)."""
    folder = Path(drive)
    if not folder.is_dir():
        if "/" in drive or drive not in data.i24_drives():
            raise FileNotFoundError(f"drive {drive!r}: no such folder or shipped drive "
                                    f"({', '.join(data.i24_drives())})")
        folder = data.i24_drive(drive)
    return load_i24_trajectory(folder), load_i24_segment_speeds(folder)


@struct.dataclass
class PlatoonImitationParams(Validated):
    """Traced constants: the simulation (the replayed leader in ``sim.road``), the observation
    and expert, and the drive's segment speeds."""

    sim: SimParams
    obs: ObservationParams
    segment_times: jnp.ndarray  # (R,) s, drive frame
    segment_positions: jnp.ndarray  # (S,) m, drive frame
    segment_table: jnp.ndarray  # (R, S) m/s


@dataclasses.dataclass(frozen=True)
class PlatoonImitationEnv(ImitationEnv):
    drive: str = data.i24_drives()[0]
    num_vehicles: int = checked(250, POSITIVE_INT)
    num_av: int = checked(10, POSITIVE_INT)  # <= num_vehicles
    controller: Controller = "policy"
    expert: Expert = "global"
    temporal: bool = True
    name: str = "platoon-imitation-v0"

    def __post_init__(self):
        validate(self)
        if not self.num_av <= self.num_vehicles:
            raise fail("num_av", self.num_av, f"an integer in [1, {self.num_vehicles}]")
        check_literals(self)
        load_drive(self.drive)

    @property
    def max_av(self) -> int:
        return self.num_av

    @property
    def horizon(self) -> int:
        time = load_drive(self.drive)[0]["time"]
        return int(np.floor((time[-1] - time[0]) / DT + 1e-6))

    @property
    def av_slots(self) -> np.ndarray:
        """(num_av,) AV slots: the front slot (right behind the leader), then every
        num_vehicles // num_av slots back."""
        return self.num_vehicles - 1 - np.arange(self.num_av) * (self.num_vehicles // self.num_av)

    def _build(self) -> tuple[Scenario, SimParams]:
        trajectory, _ = load_drive(self.drive)
        scenario, sim = platoon(trajectory, self.num_vehicles, 0, dt=DT, noise=NOISE,
                                human=HUMAN_PARAMS, av_controller="external")
        return scenario, sim.replace(av_accel_min=-3.0, av_accel_max=1.5)

    @property
    def scenario(self) -> Scenario:
        return self._build()[0]

    def default_params(self) -> PlatoonImitationParams:
        _, segments = load_drive(self.drive)
        return PlatoonImitationParams(
            sim=self._build()[1], obs=ObservationParams(),
            segment_times=jnp.asarray(segments["times"]),
            segment_positions=jnp.asarray(segments["positions"]),
            segment_table=jnp.asarray(segments["speeds"]))

    def reset(self, key, params: PlatoonImitationParams):
        del key  # the platoon starts at equilibrium behind the leader: nothing random
        traffic = self.scenario.init(params.sim)
        is_av = jnp.zeros(self.num_vehicles, bool).at[self.av_slots].set(True)
        traffic = traffic.replace(kind=jnp.where(is_av, AV, HUMAN).astype(jnp.int32))
        first = profile_at(params.segment_times, params.segment_table, 0.0)
        state = self.initial_state(traffic, first)
        return self.observe(params, state), state

    def rows(self, state, params):
        return jnp.asarray(self.av_slots), jnp.ones(self.num_av, bool)

    def segment_profile(self, state, params):
        return params.segment_positions, state.segment_speed

    def refresh_segments(self, state, params):
        return profile_at(params.segment_times, params.segment_table, state.traffic.time)

    def advance(self, key, state, av_accel, controlled, params):
        return controllers.step_controlled(self.scenario.sim, params.sim, state.traffic, key,
                                           av_accel, controlled)

    def zone(self, traffic, params):
        return traffic.active

