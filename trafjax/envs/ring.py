"""``ring-v0``: Flow's single-agent ring (Wu et al.; thesis Ch. 2.1.1 and 3.2.2).

22 vehicles (21 IDM humans and 1 AV) on a single-lane ring whose circumference is drawn from the
integers in [220, 270] m at each reset; dt 0.1 s; a 750-step warm-up inside ``reset`` (the AV
drives as a human, so the stop-and-go wave has formed when control starts); horizon 3000 steps.
Observation per AV [v/15, (v_l - v)/15, ((x_l - x) mod L)/270]; action: AV acceleration in
[-1, 1] m/s^2; reward 0.2 mean(v) - 4 mean|a_AV| with a_AV the commanded AV accelerations (the
clipped action, as in Flow: the applied acceleration would hide commands a stopped vehicle cannot
follow); a collision terminates the episode with reward 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box, Env
from trafjax.sim import metrics
from trafjax.sim.scenarios import Scenario, ring
from trafjax.sim.state import TrafficState
from trafjax.sim.step import AVController, SimParams


@struct.dataclass
class RingParams:
    """Traced constants of the ring task."""

    sim: SimParams
    length_min: int = 220  # m, inclusive
    length_max: int = 270  # m, inclusive
    obs_speed_scale: float = 15.0  # m/s
    obs_length_scale: float = 270.0  # m
    reward_speed: float = 0.2  # per m/s of mean speed
    reward_accel: float = 4.0  # per m/s^2 of mean |AV acceleration|


@struct.dataclass
class RingState:
    traffic: TrafficState
    length: jnp.ndarray  # () m, the circumference drawn at reset
    t: jnp.ndarray  # () int, control steps since the warm-up


def draw_ring_length(key, params) -> jnp.ndarray:
    """A ring circumference (m, float) drawn from the integers in [length_min, length_max]."""
    return jax.random.randint(key, (), params.length_min, params.length_max + 1).astype(
        jnp.float32)


@dataclasses.dataclass(frozen=True)
class RingEnv(Env):
    """Static shape of the ring task. ``av_controller`` other than ``external`` makes the AV run
    a built-in controller after the warm-up (the action is then ignored): this is how the
    hand-crafted controllers are evaluated on exactly the same task."""

    num_vehicles: int = 22
    num_av: int = 1
    warmup_steps: int = 750
    horizon: int = 3000
    av_controller: AVController = "external"
    noise_form: str = "sqrt_dt"
    human_model: str = "idm"
    pi_history_steps: int = 380
    name: str = "ring-v0"

    def __post_init__(self):
        if not 1 <= self.num_av <= self.num_vehicles:
            raise ValueError(f"num_av must be in [1, {self.num_vehicles}], got {self.num_av}")

    @property
    def scenario(self) -> Scenario:
        scenario, _ = self._build()
        return scenario

    def _build(self):
        return ring(
            self.num_vehicles,
            self.num_av,
            human_model=self.human_model,
            av_controller=self.av_controller,
            noise_form=self.noise_form,
            pi_history_steps=self.pi_history_steps,
        )

    @property
    def av_slots(self) -> np.ndarray:
        return np.flatnonzero(self.scenario.av_mask())

    def default_params(self) -> RingParams:
        _, sim_params = self._build()
        return RingParams(sim=sim_params)

    def observation_space(self, params) -> Box:
        low = np.tile(np.array([0.0, -np.inf, 0.0], np.float32), self.num_av)
        return Box(low, np.inf, (3 * self.num_av,))

    def action_space(self, params) -> Box:
        lo, hi = params.sim.av_accel_min, params.sim.av_accel_max
        return Box(np.float32(lo), np.float32(hi), (self.num_av,))

    def sim_params(self, params: RingParams, length) -> SimParams:
        return params.sim.replace(road=params.sim.road.replace(length=length))

    def reset(self, key, params: RingParams):
        key_len, key_warm = jax.random.split(key)
        length = draw_ring_length(key_len, params)
        sim_params = self.sim_params(params, length)
        traffic = self.scenario.warm_start(sim_params, key_warm, self.warmup_steps)
        state = RingState(traffic=traffic, length=length, t=jnp.zeros((), jnp.int32))
        return self.observe(params, state), state

    def observe(self, params: RingParams, state: RingState):
        s, idx = state.traffic, self.av_slots
        v, v_lead = s.speed[idx], s.leader_speed[idx]
        dx = jnp.mod(s.position[(idx + 1) % self.num_vehicles] - s.position[idx], state.length)
        obs = jnp.stack([v / params.obs_speed_scale, (v_lead - v) / params.obs_speed_scale,
                         dx / params.obs_length_scale], axis=-1)
        return obs.reshape(-1).astype(jnp.float32)

    def step(self, key, state: RingState, action, params: RingParams):
        sim_params = self.sim_params(params, state.length)
        sim = self.scenario.sim
        traffic = state.traffic
        command = jnp.clip(jnp.asarray(action), sim_params.av_accel_min, sim_params.av_accel_max)
        av_accel = jnp.zeros(self.num_vehicles).at[self.av_slots].set(command)
        traffic = sim.step(sim_params, traffic, key, av_accel)
        state = state.replace(traffic=traffic, t=state.t + 1)
        crashed = jnp.any(traffic.collided)
        if self.av_controller != "external":  # built-in controllers: what they applied
            command = traffic.accel[self.av_slots]
        reward = (params.reward_speed * jnp.mean(traffic.speed)
                  - params.reward_accel * jnp.mean(jnp.abs(command)))
        reward = jnp.where(crashed, 0.0, reward)
        truncated = (state.t >= self.horizon) & ~crashed
        info = {
            "mean_speed": metrics.mean_speed(traffic.speed, traffic.active),
            "ring_length": state.length,
            "collisions": traffic.num_collisions,
        }
        return self.observe(params, state), state, reward, crashed, truncated, info
