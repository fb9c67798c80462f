"""``perturbed-ring-v0``: the closed stand-in for the open merge (thesis Ch. 7.3.2, Fig. 7.2),
the source task of the ring -> merge warm start.

A single-lane ring of 1400 m with 50 vehicles (the open merge's density, about 28 m per
vehicle), ``av_fraction`` of them AVs spread evenly (10%: every 10th vehicle). The merge's
on-ramp is mimicked by a periodic perturbation: every ``perturb_period`` s (36 s, the ramp's
100 veh/h) the vehicle nearest ``perturb_position`` brakes at ``sim.av_accel_min`` (-1.5
m/s^2) for ``perturb_duration`` s (3 s), whatever drives it. Only AVs inside the controlled
region [0, ``controlled_length``) (700 m, the open road's length) take agent rows; AVs outside
it drive as humans. Observation, action, reward, the agent rows, dt 0.2 s x 5 steps per action
and the 600-action horizon are the open merge's (``merge.OpenMergeEnv``), with the same
scales (``obs_length_scale`` 700 m), so a policy trained here runs on ``open-merge-v0``
unchanged. The reset warms up for ``warmup_steps`` (200 s) with every AV driving as a human,
from rest, evenly spaced.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct

from trafjax.envs.merge import MergeParams, OpenMergeEnv
from trafjax.envs.traffic import TrafficEnvState
from trafjax.sim import controllers, scenarios
from trafjax.sim.state import AV, TrafficState
from trafjax.validation import NON_NEGATIVE, NON_NEGATIVE_INT, POSITIVE, POSITIVE_INT, checked

PHASE_SLACK = 1e-3  # s: float32 rounding room when the clock meets a perturbation time


@struct.dataclass
class PerturbedRingParams(MergeParams):
    """The merge task's constants plus the ring's region and perturbation."""

    controlled_length: float = checked(700.0, POSITIVE, "m")  # AV rows only in [0, this)
    perturb_position: float = checked(600.0, NON_NEGATIVE, "m")  # the "junction"
    perturb_period: float = checked(36.0, POSITIVE, "s")  # 3600 / ramp inflow (100 veh/h)
    perturb_duration: float = checked(3.0, NON_NEGATIVE, "s")  # braking time of each one


def perturbed_slot(traffic: TrafficState, length, params: PerturbedRingParams, elapsed):
    """() int32: the slot braking now (the vehicle nearest ``perturb_position`` on a ring of
    ``length`` m), or ``num_slots`` when no perturbation is on at ``elapsed`` s."""
    n = traffic.num_slots
    offset = jnp.mod(traffic.position - params.perturb_position + length / 2, length) - length / 2
    nearest = jnp.argmin(jnp.where(traffic.active, jnp.abs(offset), jnp.inf))
    on = jnp.mod(elapsed + PHASE_SLACK, params.perturb_period) < params.perturb_duration
    return jnp.where(on, nearest, n).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class PerturbedRingEnv(OpenMergeEnv):
    """Static shape of the perturbed ring (``num_slots`` = the number of vehicles)."""

    num_slots: int = checked(50, POSITIVE_INT)
    warmup_steps: int = checked(1000, NON_NEGATIVE_INT)
    length: float = checked(1400.0, POSITIVE, "m")  # the circumference at default params
    name: str = "perturbed-ring-v0"

    def build(self):
        num_av = round(self.num_slots * self.av_fraction)
        return scenarios.ring(self.num_slots, num_av, self.length, dt=self.dt,
                              av_controller="human", controllers=("human", "external"))

    def default_params(self) -> PerturbedRingParams:
        sim = self._built[1]
        return PerturbedRingParams(sim=sim.replace(av_accel_min=-1.5, av_accel_max=1.5))

    def adjust(self, params, traffic: TrafficState) -> TrafficState:
        return traffic

    def eligible(self, params, traffic: TrafficState) -> jnp.ndarray:
        return traffic.active & (traffic.kind == AV) & (traffic.position
                                                        < params.controlled_length)

    def control(self, params, state: TrafficEnvState, action):
        """The open merge's control, then the perturbed vehicle (if any) brakes."""
        traffic, av_accel = super().control(params, state, action)
        elapsed = state.t.astype(jnp.float32) * (self.sub_steps * params.sim.dt)
        slot = perturbed_slot(traffic, params.sim.road.length, params, elapsed)
        controller = traffic.controller.at[slot].set(controllers.EXTERNAL, mode="drop")
        av_accel = av_accel.at[slot].set(params.sim.av_accel_min, mode="drop")
        return traffic.replace(controller=controller), av_accel
