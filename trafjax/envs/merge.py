"""``merge0/1/2-v0``: Flow's merge benchmarks (thesis Ch. 3.3, Table 3.1; Flow's
``WaveAttenuationMergePOEnv``) on ``trafjax.sim.highways.merge``.

A single-lane main road (600 m to the junction, 100 m after it) fed 2000 veh/h at 10 m/s, an
on-ramp fed 100 veh/h at 7.5 m/s; ``av_fraction`` of the inserted vehicles are AVs (merge0 / 1 /
2: 10 / 25 / 33%), ``max_av`` of them under control (n_RL 5 / 13 / 17, ``TrafficEnv`` rows);
AVs that enter on the ramp drive as humans (Flow's AVs enter on the main road only). dt 0.5 s,
each action held for 2 simulator steps, horizon 750 actions (750 s), no warm-up (Flow's).
Ramp vehicles join at a priority junction that they force their way into as Flow's drivers do
(``merge_model="forced"``, ``sim.junction``); ``"yield"`` (SUMO's right of way) and
``"lane_change"`` (MOBIL along a join zone, the merge before Dec 18) are the alternatives.

- observation (5 max_av,): per row [v / vmax, (v_l - v) / vmax, gap_l / L, (v - v_f) / vmax,
  gap_f / L] (vmax ``obs_speed_scale`` 30 m/s, L ``obs_length_scale`` 700 m; no leader: v_l =
  vmax and gap_l = L; no follower: v_f = 0 and gap_f = L; gaps capped at L); empty rows are 0.
- action (max_av,): the rows' accelerations in [sim.av_accel_min, sim.av_accel_max] (+-1.5
  m/s^2); actions of empty rows are ignored; the simulator's failsafe applies.
- reward: max(0, r_v - w sum_rows max(h_min - h, 0) / h_min) with r_v = max(||v_des 1|| -
  ||v - v_des||, 0) / ||v_des 1|| over every vehicle on the road and h = gap / v the time
  headway of each row's AV (rows with a leader and v > 0), v_des 25 m/s (Flow's benchmark
  files pass 20), h_min 1 s, w 0.1; 0 after a collision (which ends the episode).

Table 3.1's human row is not this return: Flow's baseline scripts report the mean speed of all
vehicles (``info["mean_speed"]``); ``benchmarks/flow_table.py`` computes both.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box
from trafjax.envs.rewards import desired_velocity_reward
from trafjax.envs.traffic import Controller, TrafficEnv, TrafficEnvState
from trafjax.sim import controllers, highways
from trafjax.sim.state import AV, HUMAN, NO_LEADER, TrafficState
from trafjax.sim.step import NoiseForm, SimParams
from trafjax.validation import (
    FRACTION,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Validated,
    checked,
)

NUM_FEATURES = 5


@struct.dataclass
class MergeParams(Validated):
    """Traced constants of the merge task (the simulator's in ``sim``)."""

    sim: SimParams
    v_des: float = checked(25.0, POSITIVE, "m/s")
    headway_min: float = checked(1.0, POSITIVE, "s")
    headway_weight: float = checked(0.1, NON_NEGATIVE)  # per second of headway deficit / h_min
    obs_speed_scale: float = checked(30.0, POSITIVE, "m/s")
    obs_length_scale: float = checked(700.0, POSITIVE, "m")


def headway_penalty(gap, speed, has_leader, h_min) -> jnp.ndarray:
    """sum max(h_min - h, 0) / h_min over the rows (A,) with a leader and speed > 0, h = gap /
    speed the time headway (s)."""
    counted = has_leader & (speed > 0)
    h = jnp.maximum(gap / jnp.where(counted, speed, 1.0), 0.0)
    return jnp.sum(jnp.where(counted, jnp.maximum(h_min - h, 0.0) / h_min, 0.0))


def followers(traffic: TrafficState, slots) -> jnp.ndarray:
    """(A,) the slot whose own-lane leader is each of ``slots`` (A,), ``NO_LEADER`` if none."""
    match = traffic.active[None, :] & (traffic.leader[None, :] == slots[:, None])
    return jnp.where(jnp.any(match, axis=1), jnp.argmax(match, axis=1), NO_LEADER)


@dataclasses.dataclass(frozen=True)
class MergeEnv(TrafficEnv):
    """Static shape of a merge benchmark (defaults: merge0)."""

    av_fraction: float = checked(0.1, FRACTION)
    max_av: int = checked(5, POSITIVE_INT)
    horizon: int = checked(750, POSITIVE_INT)
    warmup_steps: int = checked(0, NON_NEGATIVE_INT)
    sub_steps: int = checked(2, POSITIVE_INT)
    dt: float = checked(0.5, POSITIVE, "s")  # simulator step
    noise_form: NoiseForm = "sqrt_dt"  # the human drivers' noise (``sim.step.Simulator``)
    merge_model: str = "forced"  # how ramp vehicles join (``sim.highways.MERGE_MODELS``)
    exit_window: int = checked(10, POSITIVE_INT)
    num_slots: int = checked(136, POSITIVE_INT)  # the road's jam capacity (highways.jam_capacity)
    controller: Controller = "policy"
    name: str = "merge0-v0"

    def __post_init__(self):
        self.check_static()

    def build(self):
        return highways.merge(av_fraction=self.av_fraction, dt=self.dt, num_slots=self.num_slots,
                              av_controller="human", controllers=("human", "external"),
                              noise_form=self.noise_form, merge_model=self.merge_model)

    def default_params(self) -> MergeParams:
        sim = self._built[1]
        return MergeParams(sim=sim.replace(av_accel_min=-1.5, av_accel_max=1.5))

    def observation_space(self, params) -> Box:
        low = np.tile(np.array([0.0, -np.inf, 0.0, -np.inf, 0.0], np.float32), self.max_av)
        high = np.tile(np.array([np.inf, np.inf, 1.0, np.inf, 1.0], np.float32), self.max_av)
        return Box(low, high, (NUM_FEATURES * self.max_av,))

    def action_bounds(self, params) -> tuple:
        return params.sim.av_accel_min, params.sim.av_accel_max

    @property
    def action_shape(self) -> tuple[int, ...]:
        return (self.max_av,)

    def adjust(self, params, traffic: TrafficState) -> TrafficState:
        """AVs that entered on the ramp (a lane starting after x = 0) drive as humans."""
        on_ramp = params.sim.road.lane_start[traffic.lane] > 0.0
        ramp_av = traffic.active & (traffic.kind == AV) & on_ramp
        return traffic.replace(
            kind=jnp.where(ramp_av, HUMAN, traffic.kind),
            controller=jnp.where(ramp_av, controllers.HUMAN_DRIVEN, traffic.controller),
            lane_memory=traffic.lane_memory.replace(
                allowed=traffic.lane_memory.allowed | ramp_av))

    def control(self, params, state: TrafficEnvState, action):
        """The rows' vehicles take the action; every other vehicle drives as a human."""
        traffic, rows = state.traffic, state.rows
        controlled = jnp.zeros(traffic.num_slots, bool).at[rows].set(
            self.controller == "policy", mode="drop")
        controller = jnp.where(controlled, controllers.EXTERNAL, controllers.HUMAN_DRIVEN)
        av_accel = jnp.zeros(traffic.num_slots).at[rows].set(action, mode="drop")
        return traffic.replace(controller=controller.astype(jnp.int32)), av_accel

    def row_features(self, params, state: TrafficEnvState):
        """(features (A, 5) unscaled [v, v_l, gap_l, v_f, gap_f], valid (A,), has_leader (A,))."""
        s, n = state.traffic, state.traffic.num_slots
        valid = state.rows < n
        slot = jnp.clip(state.rows, 0, n - 1)
        cap, vmax = params.obs_length_scale, params.obs_speed_scale
        has_leader = s.leader[slot] != NO_LEADER
        v_l = jnp.where(has_leader, s.leader_speed[slot], vmax)
        gap_l = jnp.where(has_leader, jnp.minimum(s.gap[slot], cap), cap)
        follower = followers(s, slot)
        has_f = follower != NO_LEADER
        f = jnp.clip(follower, 0, n - 1)
        v_f = jnp.where(has_f, s.speed[f], 0.0)
        gap_f = jnp.where(has_f, jnp.minimum(s.gap[f], cap), cap)
        feats = jnp.stack([s.speed[slot], v_l, gap_l, v_f, gap_f], axis=-1)
        return feats, valid, has_leader & valid

    def observe(self, params, state: TrafficEnvState) -> jnp.ndarray:
        f, valid, _ = self.row_features(params, state)
        vmax, length = params.obs_speed_scale, params.obs_length_scale
        v = f[:, 0]
        obs = jnp.stack([v / vmax, (f[:, 1] - v) / vmax, f[:, 2] / length,
                         (v - f[:, 3]) / vmax, f[:, 4] / length], axis=-1)
        return jnp.where(valid[:, None], obs, 0.0).reshape(-1).astype(jnp.float32)

    def reward(self, params, state: TrafficEnvState, action) -> jnp.ndarray:
        s = state.traffic
        f, _, has_leader = self.row_features(params, state)
        gap = s.gap[jnp.clip(state.rows, 0, s.num_slots - 1)]
        r_v = desired_velocity_reward(s.speed, s.active, params.v_des)
        penalty = headway_penalty(gap, f[:, 0], has_leader, params.headway_min)
        return jnp.maximum(r_v - params.headway_weight * penalty, 0.0)


@dataclasses.dataclass(frozen=True)
class Merge1Env(MergeEnv):
    """merge1: 25% AVs, 13 agent rows."""

    av_fraction: float = checked(0.25, FRACTION)
    max_av: int = checked(13, POSITIVE_INT)
    name: str = "merge1-v0"


@dataclasses.dataclass(frozen=True)
class Merge2Env(MergeEnv):
    """merge2: 33% AVs (every third vehicle), 17 agent rows."""

    av_fraction: float = checked(1.0 / 3.0, FRACTION)
    max_av: int = checked(17, POSITIVE_INT)
    name: str = "merge2-v0"


@dataclasses.dataclass(frozen=True)
class OpenMergeEnv(MergeEnv):
    """``open-merge-v0``: the open merge of Ch. 7 (ITSC 2018) on the merge benchmark's road:
    dt 0.2 s, each action held for 5 steps (actions every 1 s), horizon 600 actions (600 s), AV
    penetration ``av_fraction`` (Ch. 7: 0, 2.5, 5, 10%; every (1 / av_fraction)-th inserted
    vehicle an AV, ramp AVs driving as humans), at most 5 AV rows (the zero-padded n_RL of
    10%), a 100 s all-human warm-up so the road is full when control starts."""

    av_fraction: float = checked(0.1, FRACTION)
    horizon: int = checked(600, POSITIVE_INT)
    warmup_steps: int = checked(500, NON_NEGATIVE_INT)
    sub_steps: int = checked(5, POSITIVE_INT)
    dt: float = checked(0.2, POSITIVE, "s")
    name: str = "open-merge-v0"
