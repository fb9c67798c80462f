"""The Ch. 5/6 experts, the segment-speed profile and the bottleneck scenario: hand-computed check
values, a NumPy reference for the window mean, and the bottleneck's position-dependent T."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax import data
from trafjax.sim import bottleneck, experts, models, segment_speeds
from trafjax.sim.state import AV, HUMAN
from trafjax.validation import ValidationError

P = experts.GlobalExpertParams()
window_mean = jax.jit(segment_speeds.window_mean_speed)  # one compile, not one per eager op


def test_table_6_2_defaults():
    assert (P.k_p, P.k_d, P.h_des, P.window, P.s_min, P.h_min, P.tau_s) == (
        2.0, 0.5, 2.0, 3000.0, 5.0, 0.5, 5.0)


def test_safety_filter_check_value():
    # (30 - 5 + 18*5 + 0.5*(-0.5)*25 - 0.5*20*5) / (0.5 + 2.5) = 58.75 / 3
    assert float(experts.safety_speed(P, 20.0, 18.0, 30.0, -0.5)) == pytest.approx(58.75 / 3)


@pytest.mark.parametrize("h, expected", [(0.5, 20.0), (1.0, 20.0), (1.5, 23.0), (2.0, 26.0),
                                         (3.0, 26.0)])
def test_synchronised_speed_blend(h, expected):
    assert float(experts.synchronised_speed(P, 20.0, h, 26.0)) == pytest.approx(expected)


@pytest.mark.parametrize("gap, v_lead, a_lead, expected", [
    (30.0, 18.0, -0.5, 58.75 / 3),  # h 1.5: PD 23 - 1 - 1 = 21 > v_fs, the filter binds
    (60.0, 18.0, -0.5, 27.0),  # h 3: v_des 26, PD 26 + 2 - 1 = 27 < v_fs 29.58
    (5.0, 0.0, -2.0, 0.0),  # v_fs (0 + 0 - 25 - 50) / 3 < 0: stop
])
def test_global_expert_check_values(gap, v_lead, a_lead, expected):
    v_c = experts.global_expert_speed(P, 20.0, v_lead, gap, a_lead, 26.0)
    assert float(v_c) == pytest.approx(expected, rel=1e-6)


def test_downstream_follower_stopper_check_value():
    # thesis eq. 5.3 (gap recovery, c = 0.001): U 5, v 4, h 10, v_l 5 -> 5.016;
    # U is the downstream mean here
    fs = models.follower_stopper_gap_recovery()
    v_cmd = experts.downstream_follower_stopper_speed(fs, 4.0, 5.0, 10.0, 5.0)
    assert float(v_cmd) == pytest.approx(5.016, abs=1e-5)


def test_speed_change_and_its_acceleration():
    assert float(experts.speed_change(P, 30.0, 20.0)) == 5.0
    assert float(experts.speed_change(P, 18.0, 20.0)) == -2.0
    # target min(22, v_fs 35) = 22 -> 20 m/s^2 clipped to 1.5, smoothed with a_prev
    assert float(experts.speed_change_accel(P, 2.0, 20.0, 20.0, 60.0, 0.0, 0.0, 0.1)) == 0.75
    assert float(experts.speed_change_accel(P, 2.0, 20.0, 20.0, 60.0, 0.0, -1.0, 0.1)) == 0.25
    # the safety filter binds a learner's action too: v_fs (5 - 5 + 0 - 50)/3 < 0 -> brake
    a = experts.speed_change_accel(P, 5.0, 20.0, 0.0, 5.0, 0.0, 0.0, 0.1)
    assert float(a) == 0.5 * P.accel_min


def test_stopped_av_has_finite_headway_and_command():
    v_c = experts.global_expert_speed(P, 0.0, 0.0, 50.0, 0.0, 20.0)
    assert np.isfinite(float(v_c)) and float(v_c) >= 0.0


POS = jnp.array([0.0, 1000.0, 2000.0])
SPD = jnp.array([10.0, 20.0, 20.0])


@pytest.mark.parametrize("x, expected", [(500.0, 18.75), (-500.0, 11.25), (2500.0, 20.0),
                                         (0.0, 15.0)])
def test_window_mean_check_values(x, expected):
    # 500..1500: (15->20 over 500 m) 8750 + 20 x 500 = 18750 over 1000 m; -500..500: 5000 + 6250
    v = window_mean(POS, SPD, x, 1000.0)
    assert float(v) == pytest.approx(expected, rel=1e-6)


def test_window_mean_matches_numpy_quadrature():
    rng = np.random.default_rng(0)
    pos = np.sort(rng.uniform(-5000, 15000, 30)).astype(np.float32)
    spd = rng.uniform(0, 35, 30).astype(np.float32)
    for x in rng.uniform(-8000, 16000, 20):
        grid = np.linspace(x, x + 3000.0, 30001)
        ref = np.trapezoid(np.interp(grid, pos, spd), grid) / 3000.0
        got = window_mean(jnp.asarray(pos), jnp.asarray(spd), x, 3000.0)
        assert float(got) == pytest.approx(ref, abs=2e-3)


def test_profile_in_force_and_simulated_segments():
    times = jnp.array([-10.0, 50.0, 110.0])
    table = jnp.arange(6.0).reshape(3, 2)
    for t, row in [(-100.0, 0), (0.0, 0), (50.0, 1), (200.0, 2)]:
        assert np.array_equal(segment_speeds.profile_at(times, table, t), table[row])
    edges = jnp.array([0.0, 500.0, 1000.0, 1500.0])
    got = jax.jit(segment_speeds.simulated_segment_speeds)(
        edges, jnp.array([100.0, 200.0, 700.0, 1600.0, 300.0]),
        jnp.array([10.0, 20.0, 5.0, 30.0, 99.0]), jnp.array([True, True, True, True, False]),
        35.0)
    assert np.allclose(got, [15.0, 5.0, 35.0])


def test_load_shipped_segment_speeds():
    for name in data.i24_drives():
        seg = segment_speeds.load_i24_segment_speeds(data.i24_drive(name))
        assert seg["speeds"].shape == (seg["times"].size, seg["positions"].size)
        assert np.all(np.diff(seg["times"]) > 0) and seg["positions"][0] < 0 < seg["positions"][-1]


def test_segment_speed_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="speed.csv"):
        segment_speeds.load_i24_segment_speeds(tmp_path)
    (tmp_path / "segments.json").write_text(json.dumps([0.0, 100.0]))
    (tmp_path / "speed.csv").write_text("time, 0, 1\n0,10,x\n")
    with pytest.raises(ValidationError, match="not a number"):
        segment_speeds.load_i24_segment_speeds(tmp_path)
    (tmp_path / "speed.csv").write_text("time, 0, 1\n60,10,11\n0,10,12\n")
    with pytest.raises(ValidationError, match="increase"):
        segment_speeds.load_i24_segment_speeds(tmp_path)
    (tmp_path / "speed.csv").write_text("time, 0\n0,10\n")
    with pytest.raises(ValidationError, match="segment speeds"):
        segment_speeds.load_i24_segment_speeds(tmp_path)


SMALL = {"length": 3000.0, "start": 2000.0, "num_slots": 300}


def test_bottleneck_defaults_and_headway_by_position():
    scenario, params = bottleneck.bottleneck_single()
    assert (params.start, float(params.sim.road.length), params.sim.dt) == (12000.0, 14000.0, 0.1)
    assert (params.sim.human.v0, params.sim.human.T, params.sim.noise) == (35.0, 1.24, 0.3)
    assert params.sim.road.inflow_av_fraction == pytest.approx(1 / 25)
    scenario, params = bottleneck.bottleneck_single(1.7, **SMALL)
    state = bottleneck.with_bottleneck_headway(params, scenario.init(params.sim))
    beyond = np.asarray(state.position) >= 2000.0
    assert np.all(np.asarray(state.driver.T)[beyond] == np.float32(1.7))
    assert np.all(np.asarray(state.driver.T)[~beyond] == np.float32(1.24))
    with pytest.raises(ValidationError, match="start"):
        bottleneck.bottleneck_single(start=15000.0)


def test_uncontrolled_avs_drive_as_humans_and_stay_avs():
    scenario, params = bottleneck.bottleneck_single(**SMALL)
    state = scenario.init(params.sim)
    key = jax.random.PRNGKey(1)
    n = state.num_slots
    is_av = np.asarray(state.kind) == AV
    assert is_av.any()
    stepped = bottleneck.bottleneck_step(scenario, params, state, key)  # no AV controlled
    as_humans = bottleneck.bottleneck_step(
        scenario, params, state.replace(kind=jnp.full(n, HUMAN, jnp.int32)), key)
    assert np.allclose(stepped.speed, as_humans.speed) and np.array_equal(
        np.asarray(stepped.kind)[np.asarray(state.active)], np.asarray(state.kind)[
            np.asarray(state.active)])
    brake = jnp.full(n, -3.0)
    controlled = jnp.asarray(is_av)
    driven = bottleneck.bottleneck_step(scenario, params.replace(
        sim=params.sim.replace(av_accel_min=-3.0)), state, key, brake, controlled)
    assert np.allclose(np.asarray(driven.accel)[is_av], -3.0)


def test_warm_up_builds_a_queue_before_the_bottleneck():
    scenario, params = bottleneck.bottleneck_single(1.8, **SMALL)
    traffic = jax.jit(lambda k: bottleneck.warm_up(scenario, params, k, 3000))(
        jax.random.PRNGKey(0))
    x, v, act = (np.asarray(a) for a in (traffic.position, traffic.speed, traffic.active))
    assert int(traffic.num_collisions) == 0 and float(traffic.time) == 0.0
    upstream = act & (x > 1000.0) & (x < 2000.0)
    entry = act & (x < 500.0)
    assert v[upstream].mean() < v[entry].mean() - 3.0  # congestion in front of the bottleneck
