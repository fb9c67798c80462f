"""Formula tests of ``trafjax.sim.models`` against values computed by hand.

Defaults used below (Flow's, as the thesis uses them): IDM v0 30, T 1, a 1, b 1.5, delta 4, s0 2;
OVM alpha 1, beta 1, h_st 2, h_go 15, v_max 30; Bando FTL alpha 0.5, beta 20, h_st 2, v_max 32;
Gipps v0 30, acc 1.5, b -1, b_l -1, s0 2, tau 1.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.sim import models

F32 = {"rtol": 1e-5, "atol": 1e-5}  # float32 tolerance for O(1) values


def _close(actual, expected, **tol):
    np.testing.assert_allclose(np.asarray(actual), expected, **{**F32, **tol})


# ------------------------------------------------------------------------------------ IDM


@pytest.mark.parametrize(
    ("v", "v_lead", "gap", "expected"),
    [
        # s* = 2 + max(0, 10*1 + 10*0/(2 sqrt 1.5)) = 12;
        # a = 1 - (10/30)^4 - (12/20)^2 = 1 - 1/81 - 0.36 = 0.6276543209876543
        (10.0, 10.0, 20.0, 0.6276543209876543),
        # closing in: v dv/(2 sqrt(ab)) = 10*5/(2*1.2247448714) = 20.412414523;
        # s* = 2 + 10 + 20.412414523 = 32.412414523; (s*/15)^2 = 4.669176068;
        # a = 1 - 1/81 - 4.669176068 = -3.681521747
        (10.0, 5.0, 15.0, -3.681521746671467),
        # leader much faster: 5*1 + 5*(-10)/2.449489743 = -15.41 < 0, so s* = s0 = 2;
        # a = 1 - (5/30)^4 - (2/30)^2 = 1 - 1/1296 - 1/225 = 0.994783950617284
        (5.0, 15.0, 30.0, 0.994783950617284),
    ],
)
def test_idm_hand_values(v, v_lead, gap, expected):
    _close(models.idm_accel(models.IDMParams(), v, v_lead, gap), expected)


def test_idm_zero_gap_is_floored_and_finite():
    # h = max(0, 1e-3) = 1e-3; s* = 2 at rest; a = 1 - 0 - (2/1e-3)^2 = 1 - 4e6
    a = models.idm_accel(models.IDMParams(), 0.0, 0.0, 0.0)
    assert np.isfinite(a)
    _close(a, 1.0 - 4.0e6, rtol=1e-6)
    # a negative gap (a collision) is floored the same way
    _close(models.idm_accel(models.IDMParams(), 0.0, 0.0, -3.0), 1.0 - 4.0e6, rtol=1e-6)


def test_idm_free_road_at_desired_speed_is_zero():
    # (v/v0)^4 = 1 and s*/h = (2 + 30)/1e4 ~ 0: a = -(32/1e4)^2 = -1.024e-5
    _close(models.idm_accel(models.IDMParams(), 30.0, 30.0, 1e4), -1.024e-5, atol=1e-7)


# ------------------------------------------------------------------------- other humans


def test_ovm_hand_value():
    # frac = (8.5 - 2)/(15 - 2) = 0.5; V = 30/2 (1 - cos(pi/2)) = 15;
    # a = 1*(15 - 10) + 1*(12 - 10) = 7
    _close(models.ovm_accel(models.OVMParams(), 10.0, 12.0, 8.5), 7.0)
    # below h_st: V = 0, a = (0 - 10) + (10 - 10) = -10; beyond h_go: V = 30, a = 20
    _close(models.ovm_accel(models.OVMParams(), 10.0, 10.0, 1.0), -10.0)
    _close(models.ovm_accel(models.OVMParams(), 10.0, 10.0, 50.0), 20.0)


def test_bando_ftl_hand_value():
    # h/h_st - 2 = 4/2 - 2 = 0, so V = 32 tanh 2/(1 + tanh 2) = 32*0.96402758/1.96402758
    # = 15.70694978; a = 0.5 (15.70694978 - 10) + 20 (8 - 10)/4^2 = 2.85347489 - 2.5 = 0.35347489
    _close(models.bando_ftl_accel(models.BandoFTLParams(), 10.0, 8.0, 4.0), 0.35347488889012624)


def test_gipps_hand_values():
    p = models.GippsParams()
    # v_acc = 10 + 2.5*1.5*1*(1 - 10/30) sqrt(0.025 + 1/3) = 10 + 2.5*0.59860950 = 11.49652375
    # disc = 1^2 (-1)^2 - (-1)(2 (30 - 2) - 1*10 - 10^2/(-1)) = 1 + 146 = 147
    # v_safe = 1*(-1) + sqrt 147 = 11.12435565; min(11.4965, 11.1244, 30) = 11.12435565
    # a = (11.12435565 - 10)/0.1 = 11.24355653
    _close(models.gipps_accel(p, 10.0, 10.0, 30.0, 0.1), 11.243556529821408, rtol=2e-5)
    # free road, v = 20, gap 200: v_acc = 20 + 3.75 (1/3) sqrt(0.025 + 2/3) = 21.03958125,
    # v_safe = -1 + sqrt(1 + 776) = 26.87 > v_acc, so a = (21.03958125 - 20)/0.1 = 10.39581246
    _close(models.gipps_accel(p, 20.0, 20.0, 200.0, 0.1), 10.395812458228875, rtol=2e-5)


# ---------------------------------------------------------------------- AV controllers


def test_follower_stopper_gap_recovery_check_values():
    p = models.follower_stopper_gap_recovery(U=5.0)
    # dv- = min(5 - 4, 0) = 0, dx = (4.5, 5.25, 6.0); h = 10 > dx3: v_cmd = 5 + 0.001 (10 - 6)^2
    v_cmd = models.follower_stopper_speed(p, 4.0, 5.0, 10.0)
    _close(v_cmd, 5.016)
    # (5.016 - 4)/0.4 = 2.54 -> clipped to 1
    _close(models.speed_to_accel(v_cmd, 4.0, 0.4, -1.0, 1.0), 1.0)
    # v_l = 0: v~ = 0, dx1 = 4.5 + 16/3 = 9.83 < 10 <= dx2 = 13.25: v_cmd = 0 * (...) = 0
    v_cmd0 = models.follower_stopper_speed(p, 4.0, 0.0, 10.0)
    _close(v_cmd0, 0.0)
    # (0 - 4)/0.4 = -10 -> clipped to -1
    _close(models.speed_to_accel(v_cmd0, 4.0, 0.4, -1.0, 1.0), -1.0)


def test_follower_stopper_time_headway_check_value():
    p = models.follower_stopper_time_headway(U=5.0)
    # dx1 = 4.5 + 0.4*4 = 6.1, dx2 = 5.25 + 1.2*4 = 10.05: region 1,
    # v_cmd = 5 (10 - 6.1)/(10.05 - 6.1) = 5*3.9/3.95 = 4.9367088607594924
    _close(models.follower_stopper_speed(p, 4.0, 5.0, 10.0), 4.9367088607594924, rtol=1e-6)


def test_follower_stopper_regions_plain():
    p = models.FollowerStopperParams(U=15.0)
    # v = v_l = 10 (dv- = 0): dx = (4.5, 5.25, 6.0), v~ = 10
    assert float(models.follower_stopper_speed(p, 10.0, 10.0, 4.0)) == 0.0  # h <= dx1
    # h = 5: 10 (5 - 4.5)/(5.25 - 4.5) = 6.6666667
    _close(models.follower_stopper_speed(p, 10.0, 10.0, 5.0), 20.0 / 3.0)
    # h = 5.5: 10 + (15 - 10)(5.5 - 5.25)/(6 - 5.25) = 11.6666667
    _close(models.follower_stopper_speed(p, 10.0, 10.0, 5.5), 35.0 / 3.0)
    # beyond dx3 with c = 0: U
    _close(models.follower_stopper_speed(p, 10.0, 10.0, 100.0), 15.0)


def test_pi_saturation_one_step():
    p = models.PISaturationParams()
    # v_mean 5, v_cmd_prev 4, v_l 6, h 12, v 5:
    # dx_s = max(2 (6 - 5), 4) = 4; v_target = 5 + 1 clip((12 - 7)/(30 - 7), 0, 1) = 5 + 5/23
    # alpha = clip((12 - 4)/2, 0, 1) = 1; beta = 1 - 1/2 = 0.5
    # v_cmd = 0.5 (1*(5 + 5/23) + 0*6) + 0.5*4 = 2.5 + 2.5/23 + 2 = 4.6086956521739
    _close(models.pi_saturation_speed(p, 5.0, 4.0, 6.0, 12.0, 5.0), 4.5 + 2.5 / 23.0)
    # h 5: v_target = 5 + clip(-2/23) = 5; alpha = (5 - 4)/2 = 0.5; beta = 0.75
    # v_cmd = 0.75 (0.5*5 + 0.5*6) + 0.25*4 = 4.125 + 1 = 5.125
    _close(models.pi_saturation_speed(p, 5.0, 4.0, 6.0, 5.0, 5.0), 5.125)
    # leader pulling away fast: dx_s = max(2 (15 - 5), 4) = 20 > h = 12, alpha = 0, beta = 1:
    # v_cmd = v_l = 15
    _close(models.pi_saturation_speed(p, 5.0, 4.0, 15.0, 12.0, 5.0), 15.0)


def test_safe_velocity_and_failsafe():
    # safe_velocity is Flow's 2h/dt + (v_l - v) adapted to the ballistic update (see its
    # docstring): v_safe = h/dt + (v_l - v)/2
    dt = 0.1
    # v_safe = 0.3/0.1 + 0/2 = 3; 10 + 1*0.1 > 3 -> a = (3 - 10)/0.1 = -70
    _close(models.safe_velocity(10.0, 10.0, 0.3, dt), 3.0)
    _close(models.apply_failsafe(1.0, 10.0, 10.0, 0.3, dt), -70.0)
    # v_safe = 1/0.1 + (4 - 10)/2 = 7
    _close(models.safe_velocity(10.0, 4.0, 1.0, dt), 7.0)
    # large gap: v_safe = 100 + 0 = 100, the command passes unchanged (either sign)
    _close(models.apply_failsafe(0.7, 10.0, 10.0, 10.0, dt), 0.7)
    _close(models.apply_failsafe(-2.0, 10.0, 10.0, 10.0, dt), -2.0)
    # v_safe = 0.2/0.1 + (0 - 10)/2 = -3 <= 0: stop in one step, a = -10/0.1 = -100
    _close(models.apply_failsafe(0.5, 10.0, 0.0, 0.2, dt), -100.0)


def test_failsafe_keeps_room_to_stop_under_ballistic_update():
    # the docstring's guarantee: with the leader braking to a stop (moving v_l dt/2), the new gap
    # h + v_l dt/2 - (v + v') dt/2 is at least v' dt/2, whenever v_safe >= 0
    dt = 0.1
    v, v_lead, gap = np.meshgrid(np.linspace(0, 30, 16), np.linspace(0, 30, 16),
                                 np.linspace(0.05, 20, 16), indexing="ij")
    v, v_lead, gap = (jnp.asarray(x.ravel(), jnp.float32) for x in (v, v_lead, gap))
    a = models.apply_failsafe(jnp.full_like(v, 3.0), v, v_lead, gap, dt)
    a = jnp.maximum(a, -v / dt)
    v_new = jnp.maximum(v + a * dt, 0.0)
    new_gap = gap + v_lead * dt / 2 - (v + v_new) * dt / 2
    ok = np.asarray(models.safe_velocity(v, v_lead, gap, dt)) >= 0.0
    assert ok.sum() > 100
    assert np.all(np.asarray(new_gap - v_new * dt / 2)[ok] >= -1e-4)


# ------------------------------------------------------------------------ equilibrium


def test_equilibrium_speed_ring_260_22():
    p = models.IDMParams()
    gap = 260.0 / 22.0 - 5.0  # 6.8181818 m
    v_star = models.equilibrium_speed(models.idm_accel, p, jnp.float32(gap))
    # the thesis: about 4.82 m/s. By hand: (2 + v)/6.81818 = sqrt(1 - (v/30)^4) ~ 0.999667
    # -> v ~ 6.81818*0.999667 - 2 = 4.8159
    assert abs(float(v_star) - 4.82) < 0.01
    assert abs(float(v_star) - 4.8159) < 1e-3
    assert abs(float(models.idm_accel(p, v_star, v_star, gap))) < 1e-5
    # a bit faster decelerates, a bit slower accelerates
    assert float(models.idm_accel(p, v_star + 0.05, v_star + 0.05, gap)) < 0.0
    assert float(models.idm_accel(p, v_star - 0.05, v_star - 0.05, gap)) > 0.0


def test_equilibrium_speed_batched_and_other_models():
    gaps = jnp.array([5.0, 10.0, 20.0, 40.0])
    v_star = models.equilibrium_speed(models.idm_accel, models.IDMParams(), gaps)
    assert v_star.shape == (4,)
    assert np.all(np.diff(np.asarray(v_star)) > 0)  # more room, faster uniform flow
    _close(models.idm_accel(models.IDMParams(), v_star, v_star, gaps), np.zeros(4), atol=1e-4)
    # OVM: accel(v, v, h) = V(h) - v, so v* = V(8.5) = 15
    v_ovm = models.equilibrium_speed(models.ovm_accel, models.OVMParams(), jnp.float32(8.5))
    _close(v_ovm, 15.0, atol=1e-4)


# ------------------------------------------------------------------------------- vmap


def test_models_vmap_over_vehicles():
    n = 7
    rng = np.random.default_rng(0)
    v = jnp.asarray(rng.uniform(0, 25, n), jnp.float32)
    v_lead = jnp.asarray(rng.uniform(0, 25, n), jnp.float32)
    gap = jnp.asarray(rng.uniform(1, 60, n), jnp.float32)
    # heterogeneous drivers: per-vehicle T and v0
    p = models.IDMParams(
        v0=jnp.linspace(20.0, 35.0, n), T=jnp.linspace(0.8, 1.8, n),
        a=jnp.ones(n), b=jnp.full(n, 1.5), delta=jnp.full(n, 4.0), s0=jnp.full(n, 2.0),
    )
    batched = jax.vmap(models.idm_accel)(p, v, v_lead, gap)
    assert batched.shape == (n,)
    for i in range(n):
        pi = jax.tree.map(lambda x, i=i: x[i], p)
        _close(batched[i], models.idm_accel(pi, v[i], v_lead[i], gap[i]), rtol=1e-6)

    fns = [
        (models.ovm_accel, models.OVMParams()),
        (models.bando_ftl_accel, models.BandoFTLParams()),
        (models.gipps_accel, models.GippsParams()),
    ]
    for fn, params in fns:
        out = jax.vmap(fn, in_axes=(None, 0, 0, 0, None))(params, v, v_lead, gap, 0.1)
        ref = [fn(params, v[i], v_lead[i], gap[i], 0.1) for i in range(n)]
        _close(out, np.asarray(ref), rtol=1e-6)

    fs = models.follower_stopper_gap_recovery(U=5.0)
    out = jax.vmap(models.follower_stopper_speed, in_axes=(None, 0, 0, 0))(fs, v, v_lead, gap)
    ref = [models.follower_stopper_speed(fs, v[i], v_lead[i], gap[i]) for i in range(n)]
    _close(out, np.asarray(ref), rtol=1e-6)
    cmd = jnp.ones(n)
    out = jax.vmap(models.apply_failsafe, in_axes=(0, 0, 0, 0, None))(cmd, v, v_lead, gap, 0.1)
    ref = [models.apply_failsafe(cmd[i], v[i], v_lead[i], gap[i], 0.1) for i in range(n)]
    _close(out, np.asarray(ref), rtol=1e-6)


def test_human_models_registry():
    assert set(models.HUMAN_MODELS) >= {"idm", "ovm", "bando_ftl", "gipps"}
    for params_cls, fn in models.HUMAN_MODELS.values():
        p = params_cls()
        assert hasattr(p, "v0")  # a speed limit caps every model the same way
        assert np.isfinite(float(fn(p, 10.0, 10.0, 20.0, 0.1)))
