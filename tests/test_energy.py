"""Fuel model tests (``trafjax.sim.energy``) against values computed by hand from the coefficient
tables of the thesis (Ch. 6.8.1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.sim import energy

# RAV4 v2 coefficients (thesis Ch. 6.8.1), repeated here so the test is independent of the module
C0, C1, C3 = 0.14631964767035743, 0.012179045946260292, 2.7432588728174234e-05
P0, P1, P2 = 0.04553801347643801, 0.047436831067050676, 0.0018022443124799303
Q1, BETA0 = 0.02609037187916979, 0.013111753095302022


@pytest.mark.parametrize(
    ("v", "expected_mpg"),
    [
        # f(10, 0) = C0 + 10 C1 + 1000 C3 = 0.14632 + 0.12179 + 0.02743 = 0.29554 g/s
        # gal/h = 1.268 * 0.29554 = 0.37475; mpg = (10*3600/1609.34)/0.37475 = 59.69
        (10.0, 59.69187363483674),
        # f(20, 0) = 0.14632 + 0.24358 + 0.21946 = 0.60936 g/s -> 0.77267 gal/h -> 57.90 mpg
        (20.0, 57.901602670448604),
        # f(30, 0) = 0.14632 + 0.36537 + 0.74068 = 1.25237 g/s -> 1.58801 gal/h -> 42.26 mpg
        (30.0, 42.259438355920146),
    ],
)
def test_rav4_v2_steady_speed_mpg(v, expected_mpg):
    steps = 600
    speed = jnp.full((steps,), v)
    accel = jnp.zeros((steps,))
    mpg = float(energy.mpg(energy.RAV4_V2, speed, accel, dt=0.1))
    assert mpg == pytest.approx(expected_mpg, rel=1e-4)
    # the thesis rounds these to 59.7 / 57.9 / 42.3
    assert round(mpg, 1) == {10.0: 59.7, 20.0: 57.9, 30.0: 42.3}[v]


def test_mpg_per_vehicle_axis_and_mask():
    # two vehicles, (T, N) = (100, 2): one at 10 m/s, one at 30 m/s
    speed = jnp.stack([jnp.full(100, 10.0), jnp.full(100, 30.0)], axis=1)
    accel = jnp.zeros_like(speed)
    per_vehicle = energy.mpg(energy.RAV4_V2, speed, accel, dt=0.1, axis=0)
    np.testing.assert_allclose(per_vehicle, [59.69187, 42.25944], rtol=1e-4)
    # whole network: total miles / total gallons = (10 + 30)/(0.37475 + 1.58801) * 3600/1609.34
    total = float(energy.mpg(energy.RAV4_V2, speed, accel, dt=0.1))
    assert total == pytest.approx(40.0 * 3600 / 1609.34 / (0.3747481384 + 1.5880063287), rel=1e-4)
    # masking out the fast vehicle leaves the slow one's mpg
    active = jnp.stack([jnp.ones(100, bool), jnp.zeros(100, bool)], axis=1)
    masked = float(energy.mpg(energy.RAV4_V2, speed, accel, dt=0.1, active=active))
    assert masked == pytest.approx(59.69187, rel=1e-4)


def test_rav4_v2_fuel_rate_hand_value():
    v, a = 15.0, 0.5
    # C0 + C1 v + C3 v^3            = 0.146320 + 0.182686 + 0.092585 = 0.421590
    # p0 a + p1 a v + p2 a v^2      = 0.022769 + 0.355776 + 0.202752 = 0.581297
    # q1 a+^2 v = 0.026090*0.25*15  = 0.097839;  total = 1.100727 g/s
    expected = (C0 + C1 * v + C3 * v**3 + P0 * a + P1 * a * v + P2 * a * v**2
                + Q1 * a**2 * v)
    assert expected == pytest.approx(1.1007269432638278, rel=1e-12)
    assert float(energy.fuel_rate(energy.RAV4_V2, v, a)) == pytest.approx(expected, rel=1e-5)
    # gal/h = 1.268 * f
    gph = float(energy.gallons_per_hour(energy.RAV4_V2, v, a))
    assert gph == pytest.approx(1.268 * expected, rel=1e-5)
    # braking: the a+^2 term vanishes, f(15, -0.2) = 0.421590 - 0.2 (0.045538 + 0.711552 + 0.405505)
    # = 0.421590 - 0.232519 = 0.189071
    f_brake = C0 + C1 * 15 + C3 * 15**3 - 0.2 * (P0 + P1 * 15 + P2 * 225)
    assert float(energy.fuel_rate(energy.RAV4_V2, 15.0, -0.2)) == pytest.approx(f_brake, rel=1e-5)


def test_rav4_v2_road_grade():
    # + z0 theta + z1 theta v: at v 10, a 0, theta 0.01: 0.295543 + 0.014940 + 0.127185 = 0.437668
    f = float(energy.fuel_rate(energy.RAV4_V2, 10.0, 0.0, grade=0.01))
    expected = 0.2955426958611346 + 0.01 * 1.4940081773441736 + 0.01 * 10 * 1.2718495543500672
    assert f == pytest.approx(expected, rel=1e-5)


def test_rav4_v2_floor_only_at_low_speed():
    a = -0.55
    # v = 5.9 <= 5.98: f = 0.223810 - 0.55*0.388151 = 0.010327 < beta0 = 0.013112 -> beta0
    assert float(energy.fuel_rate(energy.RAV4_V2, 5.9, a)) == pytest.approx(BETA0, rel=1e-5)
    # v = 6.1 > 5.98: f = 0.226839 - 0.55*0.401964 = 0.005758, not floored at beta0
    f_61 = float(energy.fuel_rate(energy.RAV4_V2, 6.1, a))
    assert f_61 == pytest.approx(0.0057581977456009625, rel=1e-3)
    assert f_61 < BETA0
    # v = 3, a = -3: f = 0.183601 - 3 (0.045538 + 0.142310 + 0.016220) = -0.428609 -> beta0
    assert float(energy.fuel_rate(energy.RAV4_V2, 3.0, -3.0)) == pytest.approx(BETA0, rel=1e-5)
    # above 5.98 a strongly negative polynomial is never reported as negative fuel
    assert float(energy.fuel_rate(energy.RAV4_V2, 10.0, -3.0)) == 0.0
    # above the floor speed and positive: the polynomial itself, f(10, -0.42) = 0.0014878
    f_10 = float(energy.fuel_rate(energy.RAV4_V2, 10.0, -0.42))
    assert f_10 == pytest.approx(0.0014877785952607386, rel=2e-3)


def test_rav4_v1_hand_values():
    # v1: C0 0.245105, C1 0.0038917, C3 3.3005e-5, p0 0.014702, p1 0.051203, p2 0.0018738,
    # q1 0.018539, beta0 0.194463
    # f(20, 1) = 0.245105 + 0.077835 + 0.264040 + 0.014702 + 1.024056 + 0.749514 + 0.370773
    #          = 2.746025 g/s
    f = float(energy.fuel_rate(energy.RAV4_V1, 20.0, 1.0))
    assert f == pytest.approx(2.7460251006269285, rel=1e-5)
    # gal/h = 1.119 * 2.746025 = 3.072802
    assert float(energy.gallons_per_hour(energy.RAV4_V1, 20.0, 1.0)) == pytest.approx(
        1.119 * 2.7460251006269285, rel=1e-5
    )
    # v1 floors at any speed: f(2, -1) = 0.128550 < beta0 -> 0.194463
    assert float(energy.fuel_rate(energy.RAV4_V1, 2.0, -1.0)) == pytest.approx(
        0.19446296304000468, rel=1e-6
    )


def test_midsize_sedan_hand_value():
    # f(25, 0.8) = 0.267651 + 0.311864 + 0.447371 (C0, C1 v, C3 v^3)
    #            + 0.019390 + 1.247407 + 0.982161 (p0 a, p1 a v, p2 a v^2)
    #            + 0.302255 (q1 a^2 v) = 3.578099 g/s
    f = float(energy.fuel_rate(energy.MIDSIZE_SEDAN_V1, 25.0, 0.8))
    assert f == pytest.approx(3.57809894558, rel=1e-5)
    assert energy.FUEL_MODELS["midsize_sedan_v1"] is energy.MIDSIZE_SEDAN_V1


def test_fuel_rate_vectorises_and_differentiates():
    v = jnp.linspace(0.0, 35.0, 11)
    a = jnp.linspace(-2.0, 2.0, 11)
    out = jax.vmap(energy.fuel_rate, in_axes=(None, 0, 0))(energy.RAV4_V2, v, a)
    np.testing.assert_allclose(out, energy.fuel_rate(energy.RAV4_V2, v, a), rtol=1e-6)
    assert np.all(np.asarray(out) >= 0.0)
    # d f/d v at (20, 0) = C1 + 3 C3 v^2 = 0.012179 + 0.032919 = 0.045098
    g = jax.grad(energy.fuel_rate, argnums=1)(energy.RAV4_V2, 20.0, 0.0)
    assert float(g) == pytest.approx(C1 + 3 * C3 * 400, rel=1e-5)
