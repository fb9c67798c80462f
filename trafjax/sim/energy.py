"""Fuel consumption: the Toyota RAV4 polynomial fits of the CLEAR project (thesis Ch. 6.8.1).

fuel rate f(v, a) [g/s] = C0 + C1 v + C2 v^2 + C3 v^3 + p0 a + p1 a v + p2 a v^2
                          + q0 a+^2 + q1 a+^2 v + z0 theta + z1 theta v,   a+ = max(a, 0),
floored at beta0 (for v2 only while v <= floor_speed) and never negative.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from flax import struct

METERS_PER_MILE = 1609.34


@struct.dataclass
class FuelModel:
    """Coefficients of one polynomial fit; ``gal_per_h_per_g_per_s`` converts g/s to gal/h."""

    C0: float
    C1: float
    C2: float
    C3: float
    p0: float
    p1: float
    p2: float
    q0: float
    q1: float
    beta0: float
    floor_speed: float  # m/s, the beta0 floor applies while v <= floor_speed
    z0: float
    z1: float
    gal_per_h_per_g_per_s: float


RAV4_V2 = FuelModel(
    C0=0.14631964767035743, C1=0.012179045946260292, C2=0.0, C3=2.7432588728174234e-05,
    p0=0.04553801347643801, p1=0.047436831067050676, p2=0.0018022443124799303,
    q0=0.0, q1=0.02609037187916979, beta0=0.013111753095302022, floor_speed=5.98,
    z0=1.4940081773441736, z1=1.2718495543500672, gal_per_h_per_g_per_s=1.268,
)
"""RAV4 fit v2 (CLEAR), the default."""

RAV4_V1 = FuelModel(
    C0=0.2451048741649357, C1=0.0038917402957447927, C2=0.0, C3=3.300502213720286e-05,
    p0=0.014702037699569862, p1=0.05120281741913924, p2=0.0018737840688257043,
    q0=0.0, q1=0.018538661491841867, beta0=0.19446296304000468, floor_speed=math.inf,
    z0=0.0, z1=0.0, gal_per_h_per_g_per_s=1.119,
)
"""RAV4 fit v1 (Flow fork); grade terms not given, so zero."""

MIDSIZE_SEDAN_V1 = FuelModel(
    C0=0.2676510821, C1=0.0124745682, C2=0.0, C3=2.863176e-05,
    p0=0.0242370426, p1=0.0623703437, p2=0.0019643227,
    q0=0.0, q1=0.0188909094, beta0=0.0, floor_speed=math.inf,
    z0=0.0, z1=0.0, gal_per_h_per_g_per_s=1.119,
)
"""Midsize sedan fit v1 (human cars in Ch. 5); gasoline conversion as v1."""

FUEL_MODELS = {"rav4_v2": RAV4_V2, "rav4_v1": RAV4_V1, "midsize_sedan_v1": MIDSIZE_SEDAN_V1}


def fuel_rate(model: FuelModel, v, a, grade=0.0):
    """Fuel rate in g/s at speed ``v`` (m/s), acceleration ``a`` (m/s^2), road grade (rad)."""
    a_pos = jnp.maximum(a, 0.0)
    f = (
        model.C0 + model.C1 * v + model.C2 * v**2 + model.C3 * v**3
        + model.p0 * a + model.p1 * a * v + model.p2 * a * v**2
        + model.q0 * a_pos**2 + model.q1 * a_pos**2 * v
        + model.z0 * grade + model.z1 * grade * v
    )
    floored = jnp.where(v <= model.floor_speed, jnp.maximum(f, model.beta0), f)
    return jnp.maximum(floored, 0.0)


def gallons_per_hour(model: FuelModel, v, a, grade=0.0):
    """Fuel rate in US gallons per hour."""
    return fuel_rate(model, v, a, grade) * model.gal_per_h_per_g_per_s


def mpg(model: FuelModel, speed, accel, dt, active=None, axis=None):
    """Miles per gallon = (distance / 1609.34) / (sum of gal/h * dt / 3600) over ``axis``.

    ``speed``, ``accel`` (and the ``active`` mask) are arrays such as (T, N): ``axis=0`` gives one
    value per vehicle, ``axis=None`` the whole network's.
    """
    mask = jnp.ones_like(speed) if active is None else active.astype(speed.dtype)
    miles = jnp.sum(speed * dt * mask, axis=axis) / METERS_PER_MILE
    gallons = jnp.sum(gallons_per_hour(model, speed, accel) * dt / 3600.0 * mask, axis=axis)
    return miles / jnp.maximum(gallons, 1e-12)
