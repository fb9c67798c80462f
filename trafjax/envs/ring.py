"""``ring-v0``: Flow's single-agent ring (Wu et al.; thesis Ch. 2.1.1 and 3.2.2).

22 vehicles (21 IDM humans and 1 AV) on a single-lane ring whose circumference is drawn from the
integers in [220, 270] m at each reset; dt 0.1 s; a 750-step warm-up inside ``reset`` (the AV
drives as a human, so the stop-and-go wave has formed when control starts); horizon 3000 steps.
Observation per AV [v/15, (v_l - v)/15, ((x_l - x) mod L)/270]; action: AV acceleration in
[-1, 1] m/s^2; reward 0.2 mean(v) - 4 mean|a_AV| with a_AV the commanded AV accelerations (the
clipped action, as in Flow: the applied acceleration would hide commands a stopped vehicle cannot
follow); a collision terminates the episode with reward 0.

Bad input: the params are checked by ``check_params`` (the vehicles must fit on the shortest
ring); a non-finite action entry is read as 0 m/s^2 (NaN) or the bound (+-inf) and counted in
``info["invalid_actions"]``; a numerically invalid traffic state (``TrafficState.invalid``)
terminates the episode with a zero observation and reward 0, flagged by
``info["numerically_invalid"]``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box, Env, finite_action, invalid_outcome
from trafjax.envs.traffic import HumanTwinByField
from trafjax.sim import metrics
from trafjax.sim.network import wrap
from trafjax.sim.scenarios import Scenario, check_ring_fits, ring
from trafjax.sim.state import TrafficState
from trafjax.sim.step import AVController, SimParams
from trafjax.validation import (
    FINITE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Validated,
    checked,
    fail,
    validate,
)


@struct.dataclass
class RingParams(Validated):
    """Traced constants of the ring task."""

    sim: SimParams
    length_min: int = checked(220, POSITIVE_INT, "m")  # inclusive
    length_max: int = checked(270, POSITIVE_INT, "m")  # inclusive, >= length_min
    obs_speed_scale: float = checked(15.0, POSITIVE, "m/s")
    obs_length_scale: float = checked(270.0, POSITIVE, "m")
    reward_speed: float = checked(0.2, FINITE)  # per m/s of mean speed
    reward_accel: float = checked(4.0, FINITE)  # per m/s^2 of mean |AV acceleration|

    def check(self):
        check_length_range(self)


def check_length_range(params) -> None:
    """Refuse ring-length ranges with length_max < length_min (``ValidationError``)."""
    if not params.length_max >= params.length_min:
        raise fail("length_max", params.length_max, f">= length_min = {params.length_min}")


@struct.dataclass
class RingState:
    traffic: TrafficState
    length: jnp.ndarray  # () m, the circumference drawn at reset
    t: jnp.ndarray  # () int, control steps since the warm-up


def draw_ring_length(key, params) -> jnp.ndarray:
    """A ring circumference (m, float) drawn from the integers in [length_min, length_max]."""
    return jax.random.randint(key, (), params.length_min, params.length_max + 1).astype(
        jnp.float32)


class VariableLengthRing:
    """What the ring tasks (``ring-v0``, ``ring-hrl-v0``) share: ``num_vehicles`` vehicles, the
    ``num_av`` AV slots of the scenario (``av_slots``) under control, on a ring whose circumference
    is drawn from the integers in [params.length_min, params.length_max] m at each reset, then
    ``warmup_steps`` steps with the AVs driving as humans. The env gives ``_build() ->
    (Scenario, SimParams)``; its params hold the simulator's as ``sim``."""

    num_vehicles: int
    num_av: int
    warmup_steps: int

    def check_av_count(self) -> None:
        """Refuse more AVs than vehicles (call from ``__post_init__``)."""
        if not self.num_av <= self.num_vehicles:
            raise fail("num_av", self.num_av, f"an integer in [1, {self.num_vehicles}]")

    def check_params(self, params) -> None:
        """Refuse params on whose shortest ring the vehicles do not fit."""
        validate(params)
        check_ring_fits(self.num_vehicles, params.length_min, "length_min")

    @property
    def scenario(self) -> Scenario:
        return self._build()[0]

    @property
    def av_slots(self) -> np.ndarray:
        return np.flatnonzero(self.scenario.av_mask())

    def sim_params(self, params, length) -> SimParams:
        """The simulator's params on a ring of ``length`` m."""
        return params.sim.replace(road=params.sim.road.replace(length=length))

    def start_episode(self, key, params) -> tuple[TrafficState, jnp.ndarray]:
        """-> (the traffic after the warm-up, the ring length drawn (m))."""
        key_len, key_warm = jax.random.split(key)
        length = draw_ring_length(key_len, params)
        traffic = self.scenario.warm_start(self.sim_params(params, length), key_warm,
                                           self.warmup_steps)
        return traffic, length

    def av_accel(self, command) -> jnp.ndarray:
        """(num_vehicles,) m/s^2: ``command`` (num_av,) in the AV slots, 0 elsewhere."""
        return jnp.zeros(self.num_vehicles).at[self.av_slots].set(command)


@dataclasses.dataclass(frozen=True)
class RingEnv(VariableLengthRing, HumanTwinByField, Env):
    """Static shape of the ring task. ``av_controller`` other than ``external`` makes the AV run
    a built-in controller after the warm-up (the action is then ignored): this is how the
    hand-crafted controllers are evaluated on exactly the same task."""

    num_vehicles: int = checked(22, POSITIVE_INT)
    num_av: int = checked(1, POSITIVE_INT)  # <= num_vehicles
    warmup_steps: int = checked(750, NON_NEGATIVE_INT)
    horizon: int = checked(3000, POSITIVE_INT)
    av_controller: AVController = "external"
    noise_form: str = "sqrt_dt"
    human_model: str = "idm"
    pi_history_steps: int = checked(380, POSITIVE_INT)
    name: str = "ring-v0"
    human_field = "av_controller"  # HasHumanBaseline: the twin's AVs drive as humans

    def __post_init__(self):
        validate(self)
        self.check_av_count()

    def _build(self):
        return ring(
            self.num_vehicles,
            self.num_av,
            human_model=self.human_model,
            av_controller=self.av_controller,
            noise_form=self.noise_form,
            pi_history_steps=self.pi_history_steps,
        )

    def default_params(self) -> RingParams:
        _, sim_params = self._build()
        return RingParams(sim=sim_params)

    def observation_space(self, params) -> Box:
        low = np.tile(np.array([0.0, -np.inf, 0.0], np.float32), self.num_av)
        return Box(low, np.inf, (3 * self.num_av,))

    def action_space(self, params) -> Box:
        lo, hi = params.sim.av_accel_min, params.sim.av_accel_max
        return Box(np.float32(lo), np.float32(hi), (self.num_av,))

    def reset(self, key, params: RingParams):
        traffic, length = self.start_episode(key, params)
        state = RingState(traffic=traffic, length=length, t=jnp.zeros((), jnp.int32))
        return self.observe(params, state), state

    def observe(self, params: RingParams, state: RingState):
        s, idx = state.traffic, self.av_slots
        v, v_lead = s.speed[idx], s.leader_speed[idx]
        dx = wrap(s.position[(idx + 1) % self.num_vehicles] - s.position[idx], state.length)
        obs = jnp.stack([v / params.obs_speed_scale, (v_lead - v) / params.obs_speed_scale,
                         dx / params.obs_length_scale], axis=-1)
        return obs.reshape(-1).astype(jnp.float32)

    def step(self, key, state: RingState, action, params: RingParams):
        sim_params = self.sim_params(params, state.length)
        sim = self.scenario.sim
        traffic = state.traffic
        command, bad_actions = finite_action(action, sim_params.av_accel_min,
                                             sim_params.av_accel_max)
        traffic = sim.step(sim_params, traffic, key, self.av_accel(command))
        state = state.replace(traffic=traffic, t=state.t + 1)
        terminated = jnp.any(traffic.collided) | traffic.invalid
        if self.av_controller != "external":  # built-in controllers: what they applied
            command = traffic.accel[self.av_slots]
        reward = (params.reward_speed * jnp.mean(traffic.speed)
                  - params.reward_accel * jnp.mean(jnp.abs(command)))
        obs, reward = invalid_outcome(traffic.invalid, self.observe(params, state),
                                      jnp.where(terminated, 0.0, reward))
        truncated = (state.t >= self.horizon) & ~terminated
        info = {
            "mean_speed": metrics.mean_speed(traffic.speed, traffic.active),
            "ring_length": state.length,
            "collisions": traffic.num_collisions,
            "numerically_invalid": traffic.invalid,
            "invalid_actions": bad_actions,
        }
        return obs, state, reward, terminated, truncated, info
