"""Goal-conditioned traffic tasks of the HRL chapter (thesis Ch. 4.9; h-baselines' ``ring`` and
``highway``): ``ring-hrl-v0`` and ``highway-hrl-v0``.

Both follow the functional API of ``ring-v0`` and add what a manager/worker hierarchy needs:

- ``goal_indices``: static tuple of the observation indices a goal covers. The goal is the AV's
  desired speed, so these are the ``v_ego`` entries of the newest frame.
- ``goal_space(params) -> Box``: the range of an (absolute) goal, in m/s.

Observations are a stack of the 5 most recent frames flattened oldest first (newest frame last),
speeds in m/s; the ring's gaps in m, the highway's as ``observed_gap`` (gap / 20 m, capped at 5)
like the thesis's code; at reset every frame equals the first
observation. The frame history is part of the env state (``frames``), so no ``FrameStack`` wrapper
is needed (do not add one). Actions are in [-1, 1] and are scaled inside ``step`` by the AV
acceleration bound (``SimParams.av_accel_max`` for a >= 0, ``-av_accel_min`` for a < 0; 0.5 m/s^2
by default). Bad input is handled as in ``ring-v0``: non-finite action entries are read by
``envs.base.finite_action`` and counted in ``info["invalid_actions"]``; a numerically invalid
traffic state terminates the episode with zero frames and reward (``info["numerically_invalid"]``).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box, Env, finite_action
from trafjax.envs.ring import VariableLengthRing, check_length_range
from trafjax.envs.traffic import HumanTwinByField
from trafjax.sim import controllers, metrics
from trafjax.sim.highways import jam_capacity
from trafjax.sim.lanes import Segment
from trafjax.sim.scenarios import Scenario, open_road, ring
from trafjax.sim.state import AV, TrafficState
from trafjax.sim.step import MAX_DT, SimParams
from trafjax.validation import (
    FINITE,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    Validated,
    checked,
    fail,
    validate,
)

NUM_FRAMES = 5
RING_FEATURES = 5  # v_ego, v_lead, gap_lead, v_follow, gap_follow
HIGHWAY_FEATURES = 3  # v_ego, v_lead, gap_lead
GAP_SCALE = 20.0  # m: the highway's observed gap is gap / GAP_SCALE ...
GAP_CAP = 5.0  # ... capped here (100 m and beyond: 5), as h-baselines' highway observation
HIGHWAY_LENGTH = 2800.0  # m: 2500 m at 30 m/s, then 300 m at 6 m/s
HIGHWAY_JAM_CAPACITY = jam_capacity((Segment(HIGHWAY_LENGTH, 1, 30.0),))  # 400 at standstill

RewardForm = Literal["n_mean_sq", "mean_sq"]


def _scale_action(action, sim: SimParams):
    """Map an action in [-1, 1] (clipped; non-finite entries as ``finite_action`` reads them) to
    an acceleration in [av_accel_min, av_accel_max]. -> (accel, number of non-finite entries)."""
    a, bad = finite_action(action, -1.0, 1.0)
    return jnp.where(a >= 0.0, a * sim.av_accel_max, -a * sim.av_accel_min), bad


def _outcome(env, state, reward, info: dict, bad_actions):
    """The end of an HRL env step: a collision or a numerically invalid state terminates (reward
    0; an invalid state also zeroes the frames, so no NaN reaches a learner), the horizon
    truncates. -> (obs, state, reward, terminated, truncated, info)."""
    traffic = state.traffic
    terminated = jnp.any(traffic.collided) | traffic.invalid
    frames = jnp.where(traffic.invalid, 0.0, state.frames)
    state = state.replace(frames=frames)
    reward = jnp.where(terminated, 0.0, reward)
    truncated = (state.t >= env.horizon) & ~terminated
    info = {**info, "numerically_invalid": traffic.invalid, "invalid_actions": bad_actions}
    return frames.reshape(-1), state, reward, terminated, truncated, info


def observed_gap(gap):
    """The highway's gap feature: min(gap / 20 m, 5), dimensionless. The leader of the most
    downstream vehicle is ``FREE_GAP`` (1e4 m) away; raw, that outlier would swamp the running
    observation normaliser's statistics of every other gap."""
    return jnp.minimum(gap / GAP_SCALE, GAP_CAP)


def _push_frame(frames, obs):
    """(F, D) frames, newest last -> drop the oldest, append ``obs`` (D,)."""
    return jnp.concatenate([frames[1:], obs[None]], axis=0)


class GoalSpeedSpaces:
    """Spaces shared by the HRL traffic envs: ``agents`` controlled AVs with ``features`` entries
    per frame, ``NUM_FRAMES`` frames, actions in [-1, 1] and one goal speed per AV (m/s)."""

    agents: int
    features: int

    @property
    def scenario(self) -> Scenario:
        """The static scenario the env steps (built by the env's ``_build``)."""
        return self._build()[0]

    @property
    def frame_size(self) -> int:
        return self.features * self.agents

    @property
    def goal_indices(self) -> tuple[int, ...]:
        """Indices of each AV's v_ego in the newest (last) frame of the observation."""
        base = (NUM_FRAMES - 1) * self.frame_size
        return tuple(base + self.features * k for k in range(self.agents))

    def observation_space(self, params) -> Box:
        return Box(0.0, np.inf, (NUM_FRAMES * self.frame_size,))

    def action_space(self, params) -> Box:
        return Box(np.float32(-1.0), np.float32(1.0), (self.agents,))

    def goal_space(self, params) -> Box:
        """Desired speed (m/s) of each controlled AV, shape (agents,)."""
        return Box(np.float32(params.goal_min), np.float32(params.goal_max), (self.agents,))


# ---------------------------------------------------------------------------------------------
# ring-hrl-v0
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class RingHRLParams(Validated):
    """Traced constants of the HRL ring."""

    sim: SimParams
    length_min: int = checked(220, POSITIVE_INT, "m")  # inclusive
    length_max: int = checked(270, POSITIVE_INT, "m")  # inclusive, >= length_min
    reward_scale: float = checked(0.1, FINITE)  # reward = reward_scale * n * mean(v)^2 (or no n)
    goal_min: float = checked(0.0, NON_NEGATIVE, "m/s")  # desired AV speed (absolute)
    goal_max: float = checked(10.0, POSITIVE, "m/s")  # > goal_min

    def check(self):
        check_length_range(self)
        check_goal_range(self)


def check_goal_range(params) -> None:
    """Refuse an empty goal range (``ValidationError``)."""
    if not params.goal_max > params.goal_min:
        raise fail("goal_max", params.goal_max, f"> goal_min = {params.goal_min:g} m/s")


@struct.dataclass
class RingHRLState:
    traffic: TrafficState
    length: jnp.ndarray  # () m, circumference drawn at reset
    t: jnp.ndarray  # () int32, control steps since the warm-up
    frames: jnp.ndarray  # (5, 5 * num_av) observation history, newest last


@dataclasses.dataclass(frozen=True)
class RingHRLEnv(GoalSpeedSpaces, VariableLengthRing, HumanTwinByField, Env):
    """``ring-hrl-v0``: the Ch. 4.9 ring for hierarchical RL.

    22 vehicles (21 IDM humans a 1.3, b 2.0, noise 0.2 with sqrt(dt) scaling, 1 AV) on a ring whose
    length is drawn from the integers in [220, 270] m at each reset; dt 0.2 s. ``reset`` runs
    ``warmup_steps`` steps with the AV driving as a human (default 1500 = 300 s, Ch. 4's "to
    allow for regular and persistent stop-and-go waves to form"; h-baselines' code warms up 500
    steps from states it already warmed up), then control starts; horizon 1500 control steps.

    Observation (25,) = 5 frames (oldest first) of, per AV, [v_ego (m/s), v_lead (m/s),
    gap_lead (m), v_follow (m/s), gap_follow (m)]; the follower of AV slot i is slot i - 1
    (cyclic) and its gap is that slot's bumper-to-bumper ``gap``. Action (num_av,) in [-1, 1],
    scaled by the 0.5 m/s^2 acceleration bound. Reward: ``mean_sq`` (the default, as in the
    thesis's own code, h-baselines' non-Flow ring) 0.1 mean(v)^2; ``n_mean_sq`` (the formula
    of Ch. 4.9) 0.1 n mean(v)^2 = 0.1/n (sum v)^2 with n = 22, 22 times larger, which puts the
    manager's Q values near 4e4 and pins its goal to a bound (``docs/results.md``); a collision
    gives reward 0 and terminates. Goal: desired AV speed in [0, 10] m/s.
    """

    num_vehicles: int = checked(22, POSITIVE_INT)
    num_av: int = checked(1, POSITIVE_INT)  # <= num_vehicles
    warmup_steps: int = checked(1500, NON_NEGATIVE_INT)  # thesis Ch. 4; a fully formed wave
    horizon: int = checked(1500, POSITIVE_INT)
    dt: float = checked(0.2, Range(0.0, MAX_DT, low_open=True), "s")
    reward_form: RewardForm = "mean_sq"  # the thesis's code; "n_mean_sq": Ch. 4.9's formula
    noise_form: str = "sqrt_dt"
    av_controller: str = "external"  # "human": the all-human baseline (actions are ignored)
    name: str = "ring-hrl-v0"
    human_field = "av_controller"  # HasHumanBaseline: the twin's AVs drive as humans

    def __post_init__(self):
        validate(self)
        self.check_av_count()
        if self.reward_form not in typing.get_args(RewardForm):
            raise fail("reward_form", self.reward_form, f"one of {typing.get_args(RewardForm)}")

    def _build(self):
        return ring(
            self.num_vehicles,
            self.num_av,
            dt=self.dt,
            noise=0.2,
            human={"a": 1.3, "b": 2.0},
            av_controller=self.av_controller,
            noise_form=self.noise_form,
            pi_history_steps=1,
        )

    features = RING_FEATURES

    @property
    def agents(self) -> int:
        return self.num_av

    def default_params(self) -> RingHRLParams:
        sim = self._build()[1].replace(av_accel_min=-0.5, av_accel_max=0.5)
        return RingHRLParams(sim=sim)

    def frame(self, state_traffic: TrafficState) -> jnp.ndarray:
        """One frame (5 num_av,): per AV [v_ego, v_lead, gap_lead, v_follow, gap_follow]."""
        s, idx = state_traffic, self.av_slots
        fol = (idx - 1) % self.num_vehicles
        f = jnp.stack([s.speed[idx], s.leader_speed[idx], s.gap[idx], s.speed[fol], s.gap[fol]],
                      axis=-1)
        return f.reshape(-1).astype(jnp.float32)

    def reward(self, params: RingHRLParams, speed) -> jnp.ndarray:
        """0.1 n mean(v)^2 (``n_mean_sq``) or 0.1 mean(v)^2 (``mean_sq``); speed (n,) m/s."""
        r = params.reward_scale * jnp.mean(speed) ** 2
        return r * speed.shape[-1] if self.reward_form == "n_mean_sq" else r

    def reset(self, key, params: RingHRLParams):
        traffic, length = self.start_episode(key, params)
        obs = self.frame(traffic)
        frames = jnp.repeat(obs[None], NUM_FRAMES, axis=0)
        state = RingHRLState(traffic=traffic, length=length, t=jnp.zeros((), jnp.int32),
                             frames=frames)
        return frames.reshape(-1), state

    def step(self, key, state: RingHRLState, action, params: RingHRLParams):
        sim_params = self.sim_params(params, state.length)
        command, bad_actions = _scale_action(jnp.reshape(action, (self.num_av,)), sim_params)
        traffic = self.scenario.sim.step(sim_params, state.traffic, key, self.av_accel(command))
        frames = _push_frame(state.frames, self.frame(traffic))
        state = state.replace(traffic=traffic, t=state.t + 1, frames=frames)
        info = {
            "mean_speed": metrics.mean_speed(traffic.speed, traffic.active),
            "ring_length": state.length,
            "collisions": traffic.num_collisions,
        }
        return _outcome(self, state, self.reward(params, traffic.speed), info, bad_actions)


# ---------------------------------------------------------------------------------------------
# highway-hrl-v0
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class HighwayHRLParams(Validated):
    """Traced constants of the HRL highway."""

    sim: SimParams
    control_min: float = checked(500.0, NON_NEGATIVE, "m")  # start of the reward (control) range
    control_max: float = checked(2300.0, POSITIVE, "m")  # end of the reward range
    goal_min: float = checked(0.0, NON_NEGATIVE, "m/s")  # desired AV speed
    goal_max: float = checked(20.0, POSITIVE, "m/s")  # > goal_min

    def check(self):
        if not self.control_max > self.control_min:
            raise fail("control_max", self.control_max, f"> control_min = {self.control_min:g} m")
        check_goal_range(self)


@struct.dataclass
class HighwayHRLState:
    traffic: TrafficState
    t: jnp.ndarray  # () int32, control steps since the warm-up
    frames: jnp.ndarray  # (5, 3 num_controlled) observation history, newest last


@dataclasses.dataclass(frozen=True)
class HighwayHRLEnv(GoalSpeedSpaces, HumanTwinByField, Env):
    """``highway-hrl-v0``: the Ch. 4.9 single-lane highway for hierarchical RL.

    Open road of 2500 m at 30 m/s plus a 300 m downstream segment at 6 m/s (2800 m), fed
    2215 veh/h entering at 24.1 m/s, 1 in 22 inflow vehicles an AV (deterministic); humans IDM
    a 1.3, b 2.0, noise 0.3 (sqrt(dt) scaling); dt 0.4 s; ``num_slots`` vehicle slots (default
    400, the road's jam capacity at 7 m a vehicle, so the queue behind the slow segment is never
    capped by a want of slots). The road starts empty and ``reset`` runs ``warmup_steps`` steps
    (default 1500 = 600 s, Ch. 4's warm-up for both traffic tasks) with every AV driving as a
    human.

    A centralised policy controls ``num_controlled`` = 5 AV slots: the 5 most downstream active
    AVs (``jax.lax.top_k`` over positions masked by kind == AV & active), ordered downstream
    first. Observation (75,) = 5 frames (oldest first) of, per controlled AV, [v_ego (m/s),
    v_lead (m/s), ``observed_gap(gap_lead)`` (min(gap / 20 m, 5))], zero where fewer than 5 AVs
    are present; a vehicle with nothing ahead sees ``v_lead = v_ego`` and gap 5 (the cap).
    Action (5,) in [-1, 1] scaled by the 0.5 m/s^2 bound, entries for padding ignored. AVs beyond
    the 5 controlled ones drive as humans (IDM with noise). Reward: mean speed (m/s) of the
    active vehicles whose position lies in [control_min, control_max] = [500, 2300] m, 0 when
    there are none; a collision gives reward 0 and terminates. Goal: desired speeds of the 5
    AV slots in [0, 20] m/s.
    """

    num_slots: int = checked(HIGHWAY_JAM_CAPACITY, POSITIVE_INT)
    num_controlled: int = checked(5, POSITIVE_INT)  # <= num_slots
    warmup_steps: int = checked(1500, NON_NEGATIVE_INT)  # thesis Ch. 4; the queue is formed
    horizon: int = checked(1500, POSITIVE_INT)
    dt: float = checked(0.4, Range(0.0, MAX_DT, low_open=True), "s")
    noise_form: str = "sqrt_dt"
    av_controller: str = "external"  # "human": the all-human baseline (actions are ignored)
    name: str = "highway-hrl-v0"
    human_field = "av_controller"  # HasHumanBaseline: the twin's AVs drive as humans

    def __post_init__(self):
        validate(self)
        if not self.num_controlled <= self.num_slots:
            raise fail("num_controlled", self.num_controlled,
                       f"an integer in [1, {self.num_slots}]")

    def _build(self):
        return open_road(
            self.num_slots,
            HIGHWAY_LENGTH,
            limits=((0.0, 30.0), (2500.0, 6.0)),
            inflow_rate=2215.0,
            inflow_speed=24.1,
            av_fraction=1.0 / 22.0,
            dt=self.dt,
            noise=0.3,
            human={"a": 1.3, "b": 2.0},
            av_controller=self.av_controller,
            noise_form=self.noise_form,
            pi_history_steps=1,
        )

    features = HIGHWAY_FEATURES

    @property
    def agents(self) -> int:
        return self.num_controlled

    def default_params(self) -> HighwayHRLParams:
        sim = self._build()[1].replace(av_accel_min=-0.5, av_accel_max=0.5)
        return HighwayHRLParams(sim=sim)

    def controlled(self, traffic: TrafficState):
        """(slots (K,) int32, valid (K,) bool) of the K most downstream active AVs, downstream
        first; invalid entries (fewer than K AVs) point at arbitrary non-AV slots."""
        is_av = (traffic.kind == AV) & traffic.active
        score = jnp.where(is_av, traffic.position, -jnp.inf)
        values, slots = jax.lax.top_k(score, self.num_controlled)
        return slots.astype(jnp.int32), jnp.isfinite(values)

    def frame(self, traffic: TrafficState) -> jnp.ndarray:
        """One frame (3 K,): per controlled AV [v_ego, v_lead, observed_gap(gap_lead)], zeros for
        padding."""
        slots, valid = self.controlled(traffic)
        f = jnp.stack([traffic.speed[slots], traffic.leader_speed[slots],
                       observed_gap(traffic.gap[slots])], axis=-1)
        return jnp.where(valid[:, None], f, 0.0).reshape(-1).astype(jnp.float32)

    def reward(self, params: HighwayHRLParams, traffic: TrafficState) -> jnp.ndarray:
        """Mean speed (m/s) of active vehicles with control_min <= x <= control_max; 0 if none."""
        x = traffic.position
        inside = traffic.active & (x >= params.control_min) & (x <= params.control_max)
        count = jnp.sum(inside)
        total = jnp.sum(jnp.where(inside, traffic.speed, 0.0))
        return jnp.where(count > 0, total / jnp.maximum(count, 1), 0.0)

    def reset(self, key, params: HighwayHRLParams):
        traffic = self.scenario.warm_start(params.sim, key, self.warmup_steps)
        obs = self.frame(traffic)
        frames = jnp.repeat(obs[None], NUM_FRAMES, axis=0)
        state = HighwayHRLState(traffic=traffic, t=jnp.zeros((), jnp.int32), frames=frames)
        return frames.reshape(-1), state

    def step(self, key, state: HighwayHRLState, action, params: HighwayHRLParams):
        sim = self.scenario.sim
        command, bad_actions = _scale_action(jnp.reshape(action, (self.num_controlled,)),
                                             params.sim)
        slots, valid = self.controlled(state.traffic)
        av_accel = jnp.zeros(self.num_slots).at[slots].set(jnp.where(valid, command, 0.0))
        # The controlled AVs take the action; every other vehicle (other AVs included) drives
        # with the human model.
        is_ctrl = jnp.zeros(self.num_slots, bool).at[slots].set(valid)
        traffic = controllers.step_controlled(sim, params.sim, state.traffic, key, av_accel,
                                              is_ctrl)
        frames = _push_frame(state.frames, self.frame(traffic))
        state = state.replace(traffic=traffic, t=state.t + 1, frames=frames)
        info = {
            "mean_speed": metrics.mean_speed(traffic.speed, traffic.active),
            "num_vehicles": jnp.sum(traffic.active, dtype=jnp.int32),
            "num_av": jnp.sum(traffic.active & (traffic.kind == AV), dtype=jnp.int32),
            "num_inserted": traffic.num_inserted,
            "num_exited": traffic.num_exited,
            "collisions": traffic.num_collisions,
        }
        return _outcome(self, state, self.reward(params, traffic), info, bad_actions)
