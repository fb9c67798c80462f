"""The experts of Part II: AV controllers that see downstream traffic (thesis Ch. 5 and 6).

Every function acts on one AV, scalars in and scalars out (element-wise ``jnp`` ops, so arrays of
any shape broadcast too). Units: m, s, m/s, m/s^2. ``gap`` is the bumper-to-bumper space gap to
the leader; time headway h = gap / v. ``v_avg`` is the synchronised speed of eq. 6.6, the mean of
the segment-speed profile over the ``w`` metres ahead (``segment_speeds.window_mean_speed``).

- ``global_expert_speed``: the Ch. 6 "global sensing" expert (eq. 6.5): speed synchronisation
  (eq. 6.7) plus a PD gap regulation on time headway, capped by the safety filter (eq. 6.10),
  with Table 6.2's parameters.
- ``downstream_follower_stopper_speed``: FollowerStopper with gap recovery (eq. 5.3, c = 0.001)
  whose desired speed U is the same downstream mean speed ``v_avg``.
- ``speed_change`` and ``speed_change_accel``: the Ch. 6 action (a change of desired speed,
  clipped to +-5 m/s) and how it is applied (safety filter, then the public code's
  clip((v_des - v)/dt, -3, 1.5) and 0.5/0.5 smoothing with the previous acceleration).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from trafjax.sim import models
from trafjax.validation import NON_NEGATIVE, POSITIVE, Range, Validated, checked, fail

MIN_HEADWAY_SPEED = 0.1  # m/s: time headway gap / max(v, this), so a stopped AV's h is finite


@struct.dataclass
class GlobalExpertParams(Validated):
    """Table 6.2 (the expert) and the action conversion of the Ch. 6 public code."""

    k_p: float = checked(2.0, NON_NEGATIVE, "m/s^2")  # gain on h - h_des (m/s per s of headway)
    k_d: float = checked(0.5, NON_NEGATIVE)  # gain on v_l - v
    h_des: float = checked(2.0, NON_NEGATIVE, "s")  # desired time headway
    window: float = checked(3000.0, POSITIVE, "m")  # w of eq. 6.6
    s_min: float = checked(5.0, NON_NEGATIVE, "m")  # minimum safe space gap
    h_min: float = checked(0.5, NON_NEGATIVE, "s")  # minimum safe time headway
    tau_s: float = checked(5.0, POSITIVE, "s")  # safety decision horizon (and a_l's window)
    blend_low: float = checked(1.0, NON_NEGATIVE, "s")  # eq. 6.7: below, v_des = v
    blend_high: float = checked(2.0, POSITIVE, "s")  # eq. 6.7: above, v_des = v_avg
    max_speed_change: float = checked(5.0, POSITIVE, "m/s")  # the action bound
    accel_min: float = checked(-3.0, Range(high=0.0), "m/s^2")
    accel_max: float = checked(1.5, NON_NEGATIVE, "m/s^2")
    smoothing: float = checked(0.5, Range(0.0, 1.0, high_open=True))  # weight of a_prev

    def check(self):
        if not self.blend_high > self.blend_low:
            raise fail("blend_high", self.blend_high, f"> blend_low = {self.blend_low:g} s")


def time_headway(v, gap):
    """Time headway gap / v (s), v floored at ``MIN_HEADWAY_SPEED``."""
    return gap / jnp.maximum(v, MIN_HEADWAY_SPEED)


def synchronised_speed(p: GlobalExpertParams, v, h, v_avg):
    """Eq. 6.7: v below ``blend_low`` s of headway, v_avg above ``blend_high``, linear between."""
    w = jnp.clip((h - p.blend_low) / (p.blend_high - p.blend_low), 0.0, 1.0)
    return (1.0 - w) * v + w * v_avg


def safety_speed(p: GlobalExpertParams, v, v_lead, gap, a_lead):
    """Eq. 6.10: v_fs = (s - s_min + v_l tau + a_l tau^2/2 - v tau/2) / (h_min + tau/2), m/s.
    ``a_lead``: the leader's mean acceleration over the last ``tau_s`` seconds."""
    tau = p.tau_s
    num = gap - p.s_min + v_lead * tau + 0.5 * a_lead * tau**2 - 0.5 * v * tau
    return num / (p.h_min + 0.5 * tau)


def global_expert_speed(p: GlobalExpertParams, v, v_lead, gap, a_lead, v_avg):
    """Eq. 6.5: commanded speed max(0, min(v_des + k_p (h - h_des) + k_d (v_l - v), v_fs))."""
    h = time_headway(v, gap)
    v_des = synchronised_speed(p, v, h, v_avg)
    v_pd = v_des + p.k_p * (h - p.h_des) + p.k_d * (v_lead - v)
    return jnp.maximum(0.0, jnp.minimum(v_pd, safety_speed(p, v, v_lead, gap, a_lead)))


def downstream_follower_stopper_speed(fs: models.FollowerStopperParams, v, v_lead, gap, v_avg):
    """FollowerStopper's commanded speed (m/s) with U = ``v_avg`` (the mean speed of the road
    ahead); use ``models.follower_stopper_gap_recovery()`` for the Ch. 5 expert."""
    return models.follower_stopper_speed(fs.replace(U=v_avg), v, v_lead, gap)


def speed_change(p: GlobalExpertParams, v_cmd, v):
    """The Ch. 6 action: desired speed change v_cmd - v (m/s), clipped to +-max_speed_change."""
    return jnp.clip(v_cmd - v, -p.max_speed_change, p.max_speed_change)


def speed_change_accel(p: GlobalExpertParams, dv, v, v_lead, gap, a_lead, a_prev, dt):
    """Acceleration (m/s^2) an AV applies for the action ``dv`` (m/s): target speed
    max(0, min(v + dv, v_fs)) (the safety filter binds the expert and the imitated policy alike),
    then clip((target - v)/dt, accel_min, accel_max), then smoothing a_prev + (1 - s)(a - a_prev)
    with s = ``smoothing`` (0.5: the public code's 0.5 a + 0.5 a_prev)."""
    dv = jnp.clip(dv, -p.max_speed_change, p.max_speed_change)
    target = jnp.maximum(0.0, jnp.minimum(v + dv, safety_speed(p, v, v_lead, gap, a_lead)))
    a = jnp.clip((target - v) / dt, p.accel_min, p.accel_max)
    return p.smoothing * a_prev + (1.0 - p.smoothing) * a
