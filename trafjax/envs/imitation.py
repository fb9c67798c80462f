"""The shared base of the imitation envs (``platoon-imitation-v0``, ``bottleneck-imitation-v0``,
``i210-imitation-v0``): local observations, the action, the expert and the segment speeds.

Conventions (a shared per-AV policy, as in the thesis: the learner treats AV rows as a batch):

- observation ``(max_av, 3 * num_frames)``: per AV row, [v / 10, v_lead / 10, min(gap, 500) /
  100] (m/s and m scaled by ``obs_speed_scale`` and ``obs_gap_scale``) now, then 2 s, 4 s, 6 s
  and 8 s ago (``frame_interval`` s apart): 15 features with the "temporal" observation
  (``temporal=True``), 3 with the current frame only. Rows of absent AVs are zero.
- action ``(max_av, 1)``: the change of desired speed dv (m/s), clipped to +-5 (Ch. 6). The AV
  targets max(0, min(v + dv, v_fs)) (the safety filter, eq. 6.10, binds the expert and the
  learner alike), accelerates clip((target - v)/dt, -3, 1.5) smoothed 0.5/0.5 with its previous
  acceleration (the public code), then the simulator's failsafe. ``AccelerationImitationEnv``
  (Ch. 5): the acceleration itself (m/s^2) in [sim.av_accel_min, sim.av_accel_max], then the
  failsafe; its expert's label is clip((v_cmd - v)/dt) of the expert's commanded speed.
- ``agent_mask(state)`` / ``info["av_mask"]`` ``(max_av,)`` bool: which rows are AVs under
  control now; a learner must weight the other rows 0.
- ``expert_action(state, params)`` ``(max_av, 1)``: the global-sensing expert's dv (eq. 6.5),
  reading segment speeds over the 3000 m ahead (``expert="global"``), or FollowerStopper with gap
  recovery whose U is that same downstream mean speed (``expert="follower_stopper"``), as the
  env's action.
- ``controller``: ``"policy"`` (the action drives the AVs), ``"expert"`` (the expert does; the
  action is ignored) or ``"human"`` (the AVs drive as humans: the baseline on the same episode).
- reward per step: miles - gallons x ``reward_mpg`` of all vehicles in the evaluated zone (RAV4
  v2): an episode's return is positive when its MPG beats ``reward_mpg`` (40). Imitation does not
  use it. ``info`` carries ``miles`` and ``gallons`` (2,) [AVs, all] for the MPG columns.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal

import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box, Env, finite_action, invalid_outcome
from trafjax.envs.traffic import HumanTwinByField
from trafjax.sim import energy, experts, models
from trafjax.sim.segment_speeds import window_mean_speed
from trafjax.sim.state import AV, TrafficState
from trafjax.sim.step import SimParams
from trafjax.validation import FINITE, POSITIVE, Validated, checked, fail, validate

Controller = Literal["policy", "expert", "human"]
Expert = Literal["global", "follower_stopper"]
NUM_FEATURES = 3  # v, v_lead, gap
NUM_FRAMES = 5  # now and 4 past frames
HISTORY_STEPS = 81  # per-step frames kept: 8 s at dt 0.1 (frame lags and the leader's 5 s)
GAP_CAP = 500.0  # m, gaps above read as this (the end of an open road reports 1e4)


@struct.dataclass
class ObservationParams(Validated):
    """Traced constants of the observation, the expert and the reward."""

    expert: experts.GlobalExpertParams = struct.field(
        default_factory=experts.GlobalExpertParams)
    follower_stopper: models.FollowerStopperParams = struct.field(
        default_factory=models.follower_stopper_gap_recovery)
    frame_interval: float = checked(2.0, POSITIVE, "s")  # between observed frames
    obs_speed_scale: float = checked(10.0, POSITIVE, "m/s")
    obs_gap_scale: float = checked(100.0, POSITIVE, "m")
    reward_mpg: float = checked(40.0, FINITE, "mpg")  # reward = miles - reward_mpg x gallons


@struct.dataclass
class ImitationState:
    traffic: TrafficState
    history: jnp.ndarray  # (HISTORY_STEPS, N, 3) per-slot [v, v_lead, gap], ring buffer by t
    command: jnp.ndarray  # (N,) m/s^2, the last acceleration the AV controller asked for
    segment_speed: jnp.ndarray  # (S,) m/s, the segment speeds the expert reads now
    t: jnp.ndarray  # () int, control steps so far
    drawn: jnp.ndarray  # scenario constants drawn at reset (the bottleneck's T, s; else 0)


def local_frame(traffic: TrafficState) -> jnp.ndarray:
    """(N, 3) [v, v_lead, gap] of every slot (m/s, m/s, m; gap capped at ``GAP_CAP``)."""
    gap = jnp.minimum(traffic.gap, GAP_CAP)
    return jnp.stack([traffic.speed, traffic.leader_speed, gap], axis=-1)


def front_rows(mask, position, max_av: int):
    """(slots (max_av,), valid (max_av,)): the slots in ``mask`` (N,) ordered by ``position``,
    front first, at most ``max_av`` (rows beyond the masked slots are invalid)."""
    slots = jnp.argsort(jnp.where(mask, -position, jnp.inf))[:max_av]
    return slots, mask[slots]


def refreshed(fresh, old, t, every_s, dt):
    """Segment speeds refreshed every ``every_s`` seconds: ``fresh`` on the control steps t = 0,
    k, 2k, ... (k = every_s / dt steps, at least 1), else ``old``."""
    every = jnp.maximum(jnp.round(every_s / dt), 1).astype(jnp.int32)
    return jnp.where(t % every == 0, fresh, old)


def crossings(before: TrafficState, after: TrafficState, positions) -> jnp.ndarray:
    """(K,) int32: vehicles whose front passed each of ``positions`` (K,) m in a step."""
    x = jnp.asarray(positions, jnp.float32)[:, None]
    crossed = (before.active & after.active)[None] & (before.position[None] < x) & (
        after.position[None] >= x)
    return jnp.sum(crossed, axis=1, dtype=jnp.int32)


def lag_steps(seconds, dt):
    """Whole steps in ``seconds`` (traced), within the kept history."""
    return jnp.clip(jnp.round(seconds / dt).astype(jnp.int32), 1, HISTORY_STEPS - 1)


class ImitationEnv(HumanTwinByField, Env):
    """Base of the imitation envs. Subclasses (frozen dataclasses) give ``controller``,
    ``expert``, ``temporal``, ``max_av``, ``horizon`` and: ``rows(state, params)`` -> (slots
    (max_av,), valid (max_av,)), ``segment_profile(state, params)`` -> (positions, speeds),
    ``advance(key, state, av_accel, controlled, params)`` -> traffic, ``zone(traffic, params)`` (the
    vehicles evaluated, (N,) bool) and a ``scenario``. Their params hold the simulator's params as
    ``sim`` and the observation's as ``obs`` (``sim_params`` / ``obs_params`` read them; an env
    that keeps them elsewhere overrides these)."""

    controller: Controller
    expert: Expert
    temporal: bool
    max_av: int

    @property
    def obs_dim(self) -> int:
        return NUM_FEATURES * (NUM_FRAMES if self.temporal else 1)

    def sim_params(self, params) -> SimParams:
        return params.sim

    def obs_params(self, params) -> ObservationParams:
        return params.obs

    def check_params(self, params) -> None:
        validate(params)
        self.scenario.check_params(self.sim_params(params))

    def observation_space(self, params) -> Box:
        return Box(np.float32(0.0), np.float32(np.inf), (self.max_av, self.obs_dim))

    def action_bounds(self, params) -> tuple:
        """(low, high) of every action entry: +-max_speed_change (m/s)."""
        bound = self.obs_params(params).expert.max_speed_change
        return -bound, bound

    def action_space(self, params) -> Box:
        low, high = (np.float32(b) for b in self.action_bounds(params))
        return Box(low, high, (self.max_av, 1))

    def agent_mask(self, state: ImitationState, params) -> jnp.ndarray:
        """(max_av,) bool: the rows that are AVs under control now."""
        return self.rows(state, params)[1]

    def initial_state(self, traffic: TrafficState, segment_speed, drawn=0.0) -> ImitationState:
        frames = jnp.broadcast_to(local_frame(traffic), (HISTORY_STEPS,) + traffic.gap.shape
                                  + (NUM_FEATURES,))
        return ImitationState(traffic=traffic, history=frames,
                              command=jnp.zeros_like(traffic.speed), segment_speed=segment_speed,
                              t=jnp.zeros((), jnp.int32), drawn=jnp.asarray(drawn, jnp.float32))

    def past(self, state: ImitationState, lag) -> jnp.ndarray:
        """(N, 3) frame of ``lag`` (< HISTORY_STEPS) steps ago; before the episode had that many
        steps, the first frame (``initial_state`` fills the whole history with it)."""
        return state.history[(state.t - lag) % HISTORY_STEPS]

    def observe(self, params, state: ImitationState) -> jnp.ndarray:
        op, dt = self.obs_params(params), self.sim_params(params).dt
        slots, valid = self.rows(state, params)
        lag = lag_steps(op.frame_interval, dt)
        lags = jnp.arange(NUM_FRAMES if self.temporal else 1) * jnp.minimum(
            lag, (HISTORY_STEPS - 1) // (NUM_FRAMES - 1))
        frames = jnp.stack([self.past(state, k)[slots] for k in lags], axis=1)  # (A, F, 3)
        scale = jnp.array([op.obs_speed_scale, op.obs_speed_scale, op.obs_gap_scale])
        obs = (frames / scale).reshape(self.max_av, self.obs_dim)
        return jnp.where(valid[:, None], obs, 0.0).astype(jnp.float32)

    def leader_accel(self, params, state: ImitationState) -> jnp.ndarray:
        """(N,) each slot's leader's mean acceleration over the last tau_s seconds (m/s^2)."""
        op, dt = self.obs_params(params), self.sim_params(params).dt
        lag = lag_steps(op.expert.tau_s, dt)
        then = self.past(state, lag)[:, 1]
        elapsed = jnp.minimum(lag, state.t) * dt
        return jnp.where(elapsed > 0, (state.traffic.leader_speed - then)
                         / jnp.maximum(elapsed, dt), 0.0)

    def expert_speed(self, state: ImitationState, params):
        """(v_cmd (max_av,) m/s, the expert's commanded speed of every row; slots; valid)."""
        op, s = self.obs_params(params), state.traffic
        slots, valid = self.rows(state, params)
        positions, speeds = self.segment_profile(state, params)
        x, v, v_lead, gap = s.position[slots], s.speed[slots], s.leader_speed[slots], s.gap[slots]
        v_avg = jnp.vectorize(lambda xi: window_mean_speed(positions, speeds, xi,
                                                           op.expert.window))(x)
        if self.expert == "global":
            a_lead = self.leader_accel(params, state)[slots]
            v_cmd = experts.global_expert_speed(op.expert, v, v_lead, gap, a_lead, v_avg)
        else:
            v_cmd = experts.downstream_follower_stopper_speed(op.follower_stopper, v, v_lead,
                                                              gap, v_avg)
        return v_cmd, slots, valid

    def expert_action(self, state: ImitationState, params) -> jnp.ndarray:
        """(max_av, 1) the expert's speed change (m/s) for every row (0 on absent rows)."""
        v_cmd, slots, valid = self.expert_speed(state, params)
        dv = experts.speed_change(self.obs_params(params).expert, v_cmd,
                                  state.traffic.speed[slots])
        return jnp.where(valid, dv, 0.0)[:, None]

    def rows_accel(self, params, state: ImitationState, action, slots) -> jnp.ndarray:
        """(max_av,) m/s^2 the rows' AVs apply for ``action`` (max_av,) (finite, in bounds)."""
        op, s, dt = self.obs_params(params), state.traffic, self.sim_params(params).dt
        a_lead = self.leader_accel(params, state)[slots]
        return experts.speed_change_accel(op.expert, action, s.speed[slots], s.leader_speed[slots],
                                          s.gap[slots], a_lead, state.command[slots], dt)

    def av_command(self, params, state: ImitationState, action):
        """-> (accel (N,) m/s^2 for the controlled slots, controlled (N,) bool, bad entries)."""
        n = state.traffic.num_slots
        low, high = self.action_bounds(params)
        action, bad = finite_action(jnp.reshape(action, (self.max_av,)), low, high)
        if self.controller == "expert":
            action = self.expert_action(state, params)[:, 0]
        slots, valid = self.rows(state, params)
        accel = self.rows_accel(params, state, action, slots)
        target = jnp.where(valid & (self.controller != "human"), slots, n)  # n: dropped
        controlled = jnp.zeros(n, bool).at[target].set(True, mode="drop")
        return jnp.zeros(n).at[target].set(accel, mode="drop"), controlled, bad

    def step(self, key, state: ImitationState, action, params):
        av_accel, controlled, bad = self.av_command(params, state, action)
        before = state.traffic
        traffic = self.advance(key, state, av_accel, controlled, params)
        t = state.t + 1
        history = state.history.at[t % HISTORY_STEPS].set(local_frame(traffic))
        state = state.replace(traffic=traffic, history=history, t=t,
                              command=jnp.where(controlled, av_accel, 0.0))
        state = state.replace(segment_speed=self.refresh_segments(state, params))
        miles, gallons = self.fuel(params, traffic)
        reward = miles[1] - self.obs_params(params).reward_mpg * gallons[1]
        terminated = jnp.any(traffic.collided) | traffic.invalid
        obs, reward = invalid_outcome(traffic.invalid, self.observe(params, state),
                                      jnp.where(terminated, 0.0, reward))
        info = {"miles": miles, "gallons": gallons, "av_mask": self.agent_mask(state, params),
                "collisions": traffic.num_collisions, "numerically_invalid": traffic.invalid,
                "invalid_actions": bad, **self.extra_info(before, traffic, params)}
        truncated = (t >= self.horizon) & ~terminated
        return obs, state, reward, terminated, truncated, info

    def fuel(self, params, traffic: TrafficState):
        """(miles (2,), gallons (2,)) of this step, [AVs, all] in the evaluated zone (RAV4 v2)."""
        dt = self.sim_params(params).dt
        zone = self.zone(traffic, params)
        groups = jnp.stack([zone & (traffic.kind == AV), zone]).astype(jnp.float32)
        miles = groups @ (traffic.speed * dt) / energy.METERS_PER_MILE
        gal = energy.gallons_per_hour(energy.RAV4_V2, traffic.speed, traffic.accel) * dt / 3600.0
        return miles, groups @ gal

    def refresh_segments(self, state: ImitationState, params) -> jnp.ndarray:
        return state.segment_speed

    def extra_info(self, before: TrafficState, after: TrafficState, params) -> dict:
        """Entries a subclass adds to ``info`` from the traffic before and after a step."""
        return {}


class AccelerationImitationEnv(ImitationEnv):
    """An imitation env whose action is the AVs' acceleration (thesis Ch. 5): (max_av, 1) m/s^2
    in [sim.av_accel_min, sim.av_accel_max] (the simulator's failsafe still applies); the
    expert's label is the acceleration that reaches its commanded speed in one step, clipped to
    the same bounds (``models.speed_to_accel``)."""

    def action_bounds(self, params) -> tuple:
        sim = self.sim_params(params)
        return sim.av_accel_min, sim.av_accel_max

    def expert_action(self, state: ImitationState, params) -> jnp.ndarray:
        v_cmd, slots, valid = self.expert_speed(state, params)
        low, high = self.action_bounds(params)
        a = models.speed_to_accel(v_cmd, state.traffic.speed[slots], self.sim_params(params).dt,
                                  low, high)
        return jnp.where(valid, a, 0.0)[:, None]

    def rows_accel(self, params, state: ImitationState, action, slots) -> jnp.ndarray:
        return action


def check_literals(env) -> None:
    """Refuse a ``Literal``-typed field of ``env`` holding another value (one line)."""
    hints = typing.get_type_hints(type(env))
    for f in dataclasses.fields(env):
        if typing.get_origin(hints[f.name]) is typing.Literal:
            choices = typing.get_args(hints[f.name])
            if getattr(env, f.name) not in choices:
                raise fail(f.name, getattr(env, f.name), f"one of {', '.join(choices)}")
