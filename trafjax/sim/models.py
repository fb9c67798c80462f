"""Car-following models and AV controllers as unbatched pure functions.

Every function acts on one vehicle: scalars in, scalar out. Batch over vehicles with ``jax.vmap``
(or plain broadcasting: the functions only use element-wise ``jnp`` ops, so arrays of any shape
work too). Units: m, s, m/s, m/s^2. ``gap`` is the bumper-to-bumper distance to the leader;
``v_lead`` is the leader's speed.

Human models share one signature, ``accel(params, v, v_lead, gap, dt) -> a``, so the simulator can
select one statically; their parameter structs all name the desired (maximum) speed ``v0`` so that a
road speed limit can cap it the same way for every model.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from trafjax.validation import NEGATIVE, NON_NEGATIVE, POSITIVE, Range, Validated, checked, fail

SPEED = Range(0.0, 100.0, low_open=True)  # m/s, a desired or maximum speed (360 km/h at most)
AT_LEAST_CM_S2 = Range(0.01)  # m/s^2: IDM divides by sqrt(a b); below 1 cm/s^2 is not a driver
MIN_GAP = 1e-3  # m, gaps are floored here before any division (DESIGN principle 8)


@struct.dataclass
class IDMParams(Validated):
    """Intelligent Driver Model (Treiber et al.; thesis Ch. 2.1). Defaults: Flow's ring."""

    v0: float = checked(30.0, SPEED, "m/s")  # desired speed
    T: float = checked(1.0, NON_NEGATIVE, "s")  # desired time headway
    a: float = checked(1.0, AT_LEAST_CM_S2, "m/s^2")  # maximum acceleration
    b: float = checked(1.5, AT_LEAST_CM_S2, "m/s^2")  # comfortable deceleration
    delta: float = checked(4.0, POSITIVE)  # acceleration exponent
    s0: float = checked(2.0, NON_NEGATIVE, "m")  # jam distance


def idm_accel(p: IDMParams, v, v_lead, gap, dt=None):
    """IDM acceleration a[1 - (v/v0)^delta - (s*/h)^2], s* = s0 + max(0, vT + v dv/(2 sqrt(ab)))."""
    del dt
    h = jnp.maximum(gap, MIN_GAP)
    s_star = p.s0 + jnp.maximum(0.0, v * p.T + v * (v - v_lead) / (2.0 * jnp.sqrt(p.a * p.b)))
    # (v/v0)^delta for a traced delta, as exp(delta log r): 10-15% faster than jnp.power on CPU,
    # and finite (zero) value and gradient at v = 0 thanks to the floor on r.
    free = jnp.exp(p.delta * jnp.log(jnp.maximum(v / p.v0, 1e-30)))
    return p.a * (1.0 - free - (s_star / h) ** 2)


@struct.dataclass
class OVMParams(Validated):
    """Optimal Velocity Model (Bando et al.) with a relative-velocity term. Defaults: Flow."""

    v0: float = checked(30.0, SPEED, "m/s")  # maximum speed v_max
    alpha: float = checked(1.0, NON_NEGATIVE, "1/s")  # gain on V(h) - v
    beta: float = checked(1.0, NON_NEGATIVE, "1/s")  # gain on v_lead - v
    h_st: float = checked(2.0, NON_NEGATIVE, "m")  # stopping headway
    h_go: float = checked(15.0, POSITIVE, "m")  # go headway, > h_st

    def check(self):
        if not self.h_go > self.h_st:
            raise fail("h_go", self.h_go, f"> h_st = {self.h_st:g} m")


def ovm_accel(p: OVMParams, v, v_lead, gap, dt=None):
    """a = alpha (V(h) - v) + beta (v_lead - v) with the cosine optimal-velocity function V."""
    del dt
    frac = jnp.clip((gap - p.h_st) / (p.h_go - p.h_st), 0.0, 1.0)
    v_opt = 0.5 * p.v0 * (1.0 - jnp.cos(jnp.pi * frac))
    return p.alpha * (v_opt - v) + p.beta * (v_lead - v)


@struct.dataclass
class BandoFTLParams(Validated):
    """Bando optimal velocity plus follow-the-leader term. Defaults: Flow."""

    v0: float = checked(32.0, SPEED, "m/s")  # maximum speed v_max
    alpha: float = checked(0.5, NON_NEGATIVE, "1/s")  # gain on V(h) - v
    beta: float = checked(20.0, NON_NEGATIVE, "m^2/s")  # gain on (v_lead - v)/h^2
    h_st: float = checked(2.0, POSITIVE, "m")  # headway scale


def bando_ftl_accel(p: BandoFTLParams, v, v_lead, gap, dt=None):
    """a = alpha (V(h) - v) + beta (v_lead - v)/h^2,
    V(h) = v_max (tanh(h/h_st - 2) + tanh 2)/(1 + tanh 2)."""
    del dt
    h = jnp.maximum(gap, MIN_GAP)
    v_opt = p.v0 * (jnp.tanh(h / p.h_st - 2.0) + jnp.tanh(2.0)) / (1.0 + jnp.tanh(2.0))
    return p.alpha * (v_opt - v) + p.beta * (v_lead - v) / h**2


@struct.dataclass
class GippsParams(Validated):
    """Gipps (1981) safe-speed model. Decelerations are negative numbers, as in Flow."""

    v0: float = checked(30.0, SPEED, "m/s")  # desired speed
    acc: float = checked(1.5, POSITIVE, "m/s^2")  # maximum acceleration
    b: float = checked(-1.0, NEGATIVE, "m/s^2")  # own maximum deceleration (negative)
    b_l: float = checked(-1.0, NEGATIVE, "m/s^2")  # the leader's, as estimated (negative)
    s0: float = checked(2.0, NON_NEGATIVE, "m")  # jam distance
    tau: float = checked(1.0, POSITIVE, "s")  # reaction time


def gipps_accel(p: GippsParams, v, v_lead, gap, dt):
    """a = (min(v_acc, v_safe, v0) - v)/dt with Gipps' free and safe speeds."""
    v_acc = v + 2.5 * p.acc * p.tau * (1.0 - v / p.v0) * jnp.sqrt(0.025 + v / p.v0)
    disc = p.tau**2 * p.b**2 - p.b * (2.0 * (gap - p.s0) - p.tau * v - v_lead**2 / p.b_l)
    v_safe = p.tau * p.b + jnp.sqrt(jnp.maximum(disc, 0.0))
    return (jnp.minimum(jnp.minimum(v_acc, v_safe), p.v0) - v) / dt


HUMAN_MODELS = {
    "idm": (IDMParams, idm_accel),
    "ovm": (OVMParams, ovm_accel),
    "bando_ftl": (BandoFTLParams, bando_ftl_accel),
    "gipps": (GippsParams, gipps_accel),
}
"""Name -> (parameter struct, acceleration function) of every human car-following model."""


def equilibrium_speed(accel_fn, params, gap, dt=0.1, iters: int = 60):
    """Uniform-flow speed v* solving accel(v*, v*, gap) = 0, by bisection on [0, v0] (m/s).

    For a ring of length L with N vehicles of length l, ``gap = L/N - l``. ``accel`` must decrease
    in v at fixed gap (true of every model here).
    """

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        positive = accel_fn(params, mid, mid, gap, dt) > 0.0
        return jnp.where(positive, mid, lo), jnp.where(positive, hi, mid)

    bounds = (jnp.zeros_like(gap), jnp.full_like(gap, params.v0))
    lo, hi = jax.lax.fori_loop(0, iters, bisect, bounds)
    return 0.5 * (lo + hi)


# ----------------------------------------------------------------------------- AV controllers


@struct.dataclass
class FollowerStopperParams(Validated):
    """FollowerStopper (thesis eq. 5.1) and its variants, chosen by value, not by code path.

    Plain: ``c = 0`` and ``h1 = h2 = h3 = 0``. Gap recovery (eq. 5.3): ``c = 0.001``. Time headway:
    ``h = (0.4, 1.2, 1.8)`` s, which adds ``h_k v`` to each threshold ``dx_k``.
    The middle-to-free region follows the thesis, ``v~ + (U - v~)(...)``; Flow's code writes
    ``U - v`` there instead.
    """

    U: float = checked(15.0, NON_NEGATIVE, "m/s")  # desired speed (Flow default)
    dx10: float = checked(4.5, NON_NEGATIVE, "m")
    dx20: float = checked(5.25, NON_NEGATIVE, "m")  # > dx10
    dx30: float = checked(6.0, NON_NEGATIVE, "m")  # > dx20
    d1: float = checked(1.5, POSITIVE, "m/s^2")
    d2: float = checked(1.0, POSITIVE, "m/s^2")
    d3: float = checked(0.5, POSITIVE, "m/s^2")
    h1: float = checked(0.0, NON_NEGATIVE, "s")
    h2: float = checked(0.0, NON_NEGATIVE, "s")
    h3: float = checked(0.0, NON_NEGATIVE, "s")
    c: float = checked(0.0, NON_NEGATIVE, "1/(m s)")  # gap-recovery gain

    def check(self):
        if not self.dx10 < self.dx20 < self.dx30:
            raise fail("dx10, dx20, dx30", [self.dx10, self.dx20, self.dx30], "increasing")


def follower_stopper_gap_recovery(U: float = 15.0) -> FollowerStopperParams:
    """FollowerStopper with the quadratic gap-recovery term of eq. 5.3 (c = 0.001)."""
    return FollowerStopperParams(U=U, c=0.001)


def follower_stopper_time_headway(U: float = 15.0) -> FollowerStopperParams:
    """Time-headway FollowerStopper (h1, h2, h3 = 0.4, 1.2, 1.8 s) with gap recovery."""
    return FollowerStopperParams(U=U, c=0.001, h1=0.4, h2=1.2, h3=1.8)


def follower_stopper_speed(p: FollowerStopperParams, v, v_lead, gap):
    """Commanded speed v_cmd (m/s) of FollowerStopper."""
    dv_minus = jnp.minimum(v_lead - v, 0.0)
    dx1 = p.dx10 + dv_minus**2 / (2.0 * p.d1) + p.h1 * v
    dx2 = p.dx20 + dv_minus**2 / (2.0 * p.d2) + p.h2 * v
    dx3 = p.dx30 + dv_minus**2 / (2.0 * p.d3) + p.h3 * v
    v_tilde = jnp.minimum(jnp.maximum(v_lead, 0.0), p.U)
    region1 = v_tilde * (gap - dx1) / (dx2 - dx1)
    region2 = v_tilde + (p.U - v_tilde) * (gap - dx2) / (dx3 - dx2)
    free = p.U + p.c * jnp.maximum(gap - dx3, 0.0) ** 2
    return jnp.where(
        gap <= dx1, 0.0, jnp.where(gap <= dx2, region1, jnp.where(gap <= dx3, region2, free))
    )


def speed_to_accel(v_cmd, v, dt, a_min, a_max):
    """Acceleration (m/s^2) that reaches ``v_cmd`` in one step, clipped to [a_min, a_max]."""
    return jnp.clip((v_cmd - v) / dt, a_min, a_max)


@struct.dataclass
class PISaturationParams(Validated):
    """Proportional-integral controller with saturation (Stern et al. 2018; Flow's PISaturation)."""

    gamma: float = checked(2.0, POSITIVE, "m")
    g_l: float = checked(7.0, NON_NEGATIVE, "m")  # lower gap threshold
    g_u: float = checked(30.0, POSITIVE, "m")  # upper gap threshold, > g_l
    v_catch: float = checked(1.0, NON_NEGATIVE, "m/s")  # catch-up speed

    def check(self):
        if not self.g_u > self.g_l:
            raise fail("g_u", self.g_u, f"> g_l = {self.g_l:g} m")


def pi_saturation_speed(p: PISaturationParams, v_mean, v_cmd_prev, v_lead, gap, v):
    """New commanded speed (m/s); ``v_mean`` is the mean of the AV's own recent speeds (U)."""
    dx_s = jnp.maximum(2.0 * (v_lead - v), 4.0)
    v_target = v_mean + p.v_catch * jnp.clip((gap - p.g_l) / (p.g_u - p.g_l), 0.0, 1.0)
    alpha = jnp.clip((gap - dx_s) / p.gamma, 0.0, 1.0)
    beta = 1.0 - 0.5 * alpha
    return beta * (alpha * v_target + (1.0 - alpha) * v_lead) + (1.0 - beta) * v_cmd_prev


def safe_velocity(v, v_lead, gap, dt):
    """Highest next-step speed (m/s) that cannot lead to a collision: h/dt + (v_l - v)/2.

    This is Flow's "safe_velocity" failsafe, 2h/dt + (v_l - v), adapted to ballistic integration.
    Flow's bound keeps the gap non-negative over one step under SUMO's Euler update (x' = x + v' dt,
    where stopping means not moving). Under the ballistic update a vehicle still moves v dt/2
    while braking to a stop, so the bound must also leave room to stop in the next step: with the
    leader braking to a stop (it moves at least v_l dt/2), the new gap
    h + v_l dt/2 - (v + v') dt/2 must be at least v' dt/2, which gives the bound above.
    """
    return gap / dt + 0.5 * (v_lead - v)


def apply_failsafe(accel, v, v_lead, gap, dt):
    """Cap the acceleration so that v + a dt does not exceed ``safe_velocity`` (braking harder
    than the controller's bounds if needed, as Flow does); stop if even that is impossible."""
    v_safe = safe_velocity(v, v_lead, gap, dt)
    capped = jnp.where(v_safe > 0.0, (v_safe - v) / dt, -v / dt)
    return jnp.where(v + accel * dt > v_safe, capped, accel)
