"""Multi-lane open roads: per-lane inflows and the i210, merge and bottleneck scenarios.

Layers: lane geometry, arrivals and the entry rule against hand-computed values; invariants of
each scenario under jit over a few hundred steps (vehicles in = out + present + waiting, no
overlap in any lane, nobody past its lane's end, finite, speeds >= 0, AVs keep their lane); a
forced merge completes in free traffic; a full road reports waiting vehicles; no recompilation
when only params change; the CLI refuses bad scenario arguments with exit status 2.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from open_road_checks import check_invariants

from trafjax import simulate
from trafjax.envs.merge import MergeEnv
from trafjax.sim import highways, inflow, lanes
from trafjax.sim.state import AV
from trafjax.sim.step import rollout
from trafjax.validation import ValidationError

STEPS = 300

# ----------------------------------------------------------------------------- by hand


def test_lane_geometry_of_the_scenarios():
    _, merge = highways.merge()
    np.testing.assert_allclose(merge.road.lane_start, [400, 0])  # ramp lane 0, main lane 1
    np.testing.assert_allclose(merge.road.lane_end, [650, 700])
    np.testing.assert_allclose(merge.road.lane_change_from, [600, 0])  # joins at 600 m
    np.testing.assert_allclose(merge.road.inflow_rate, [100, 2000])
    _, bn = highways.bottleneck(2)
    np.testing.assert_allclose(bn.road.lane_end, [985] * 2 + [830] * 2 + [550] * 4)
    np.testing.assert_allclose(bn.road.inflow_rate, np.full(8, 625.0))  # 2500 N over 4N lanes
    # lanes 4-7 end together at 550 m: lane 4 is one change from a longer lane, lane 7 four;
    # lanes 0 and 1 reach the exit (no longer lane: 8)
    assert np.asarray(lanes.hops_to_longer(bn.road)).tolist() == [8, 8, 1, 2, 1, 2, 3, 4]
    _, i210 = highways.i210(slow_speed=5.0)
    np.testing.assert_allclose(i210.road.limit_starts, [0, 2300])
    np.testing.assert_allclose(i210.road.limit_speeds, [29.06, 5.0], rtol=1e-6)
    assert i210.road.inflow_rate.shape == (5,) and float(i210.dt) == pytest.approx(0.4)
    assert [float(i210.human.a), float(i210.human.b), float(i210.noise)] == pytest.approx(
        [1.3, 2.0, 0.3])


def test_merge_has_a_slot_for_every_vehicle_of_a_full_jam():
    # 400 m main road alone, 200 + 50 m beside the ramp (2 lanes), 50 m after: 950 m of lane,
    # 7 m per stopped vehicle -> ceil(135.7) = 136 slots
    segments = (lanes.Segment(400.0, 1, 30.0, first_lane=1), lanes.Segment(200.0, 2, 30.0),
                lanes.Segment(50.0, 2, 30.0), lanes.Segment(50.0, 1, 30.0, first_lane=1))
    assert highways.jam_capacity(segments) == 136
    assert highways.merge()[0].num_slots == 136
    assert MergeEnv().num_slots == highways.merge()[0].num_slots  # the envs hold the same


def test_arrivals_are_evenly_spaced():
    queue = inflow.EntryQueue.create(2)
    rate = jnp.asarray([2000.0, 100.0])
    for _ in range(95):  # 19 s at dt 0.2: 2000 veh/h is one per 1.8 s, 100 veh/h one per 36 s
        queue = inflow.arrive(queue, rate, 0.2)
    assert queue.waiting.tolist() == [10, 0] and int(queue.arrived) == 10


def test_entry_needs_a_safe_gap():
    scenario, params = highways.merge(noise=0.0)
    state = scenario.init(params)

    def room(x_tail, v_tail):  # one vehicle in the main lane (lane 1, starting at 0)
        s = state.replace(position=state.position.at[0].set(x_tail),
                          speed=state.speed.at[0].set(v_tail), lane=state.lane.at[0].set(1),
                          active=state.active.at[0].set(True))
        return np.asarray(inflow.entry_room(scenario.sim.accel_fn, params, s,
                                            jnp.asarray([7.5, 10.0]))).tolist()

    assert room(200.0, 10.0) == [True, True]  # the ramp (lane 0, from 400 m) is empty
    assert room(16.0, 10.0) == [True, False]  # gap 11 m < 2 m + 1 s x 10 m/s
    assert room(25.0, 0.0) == [True, False]  # 20 m is spaced, but IDM brakes < -2 m/s^2
    assert room(60.0, 10.0) == [True, True]


@pytest.mark.parametrize("build, message", [
    (lambda: highways.i210(num_lanes=0), "num_lanes"),
    (lambda: highways.i210(inflow_per_lane=-5.0), "road.inflow_rate"),
    (lambda: highways.i210(slow_length=3000.0), "slow_length"),
    (lambda: highways.i210(length=float("nan")), "length"),
    (lambda: highways.merge(join_length=150.0), "join_length"),
    (lambda: highways.merge(ramp_inflow=float("nan")), "road.inflow_rate"),
    (lambda: highways.bottleneck(0), "scale"),
    (lambda: highways.bottleneck(inflow=-1.0), "road.inflow_rate"),
    (lambda: lanes.road_from_segments((lanes.Segment(100, 2, 30), lanes.Segment(50, 1, 30),
                                       lanes.Segment(50, 2, 30))), "must be one stretch"),
])
def test_builders_refuse_bad_arguments(build, message):
    with pytest.raises(ValidationError, match=message):
        build()


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "i210", "--lanes", "0"], "num_lanes"),
    (["--scenario", "bottleneck", "--inflow", "-5"], "inflow_rate"),
    (["--scenario", "merge", "--inflow", "nan"], "inflow_rate"),
    (["--scenario", "i210", "--slow-speed", "0"], "segment speed"),
    (["--scenario", "bottleneck", "--scale", "9"], "scale"),
])
def test_cli_refuses_bad_scenario_arguments(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        simulate.main([*argv, "--out", str(tmp_path / "run")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- under jit


@functools.cache
def compiled(name: str, **options):
    """(scenario, default params, jitted rollout of STEPS steps) of a scenario."""
    scenario, params = highways.SCENARIOS[name](**options)
    run = jax.jit(lambda p, s, k: rollout(scenario.sim, p, s, k, STEPS))
    return scenario, params, run


@pytest.mark.parametrize("name", ["i210", "merge", "bottleneck"])
def test_scenario_invariants(name):
    scenario, params, run = compiled(name)
    if name == "i210":  # 10% AVs driven as humans, which keep their lane
        params = params.replace(road=params.road.replace(inflow_av_fraction=0.1))
    final, frames = run(params, scenario.init(params), jax.random.PRNGKey(0))
    check_invariants(scenario, params, final, frames)
    assert int(final.num_exited) > 0
    if name != "i210":  # lanes end: mandatory changes (on the i210 in free flow none is due)
        assert int(final.lane_memory.count) > 0
    if name == "i210":
        kind, lane, act = (np.asarray(a) for a in (frames.kind, frames.lane, frames.active))
        stay = act[1:] & act[:-1] & (kind[1:] == AV) & (kind[:-1] == AV)
        assert stay.sum() > 0 and np.all(lane[1:][stay] == lane[:-1][stay])
        assert int((kind[-1] == AV)[act[-1]].sum()) > 0


def test_forced_merge_completes_in_free_traffic():
    scenario, base, run = compiled("merge")
    # traced: no recompile (a NumPy array like the builder's; a jax.Array compiled once more)
    road = base.road.replace(inflow_rate=np.asarray([300.0, 600.0], np.float32))
    params = base.replace(road=road)
    final, frames = run(params, scenario.init(params), jax.random.PRNGKey(1))
    check_invariants(scenario, params, final, frames)
    lane, act, x = (np.asarray(a) for a in (frames.lane, frames.active, frames.position))
    on_ramp = act[-1] & (lane[-1] == 0)
    ramp_entered = int(np.sum(act & (lane == 0) & (x == 400.0)))  # inserted at the ramp start
    assert ramp_entered >= 3  # 300 veh/h over 60 s: one every 12 s from t = 12 s
    # main-lane vehicles cannot move onto the ramp, so every change is a ramp vehicle merging:
    # all ramp vehicles that entered, less those still on it, merged exactly once
    assert int(final.lane_memory.count) == ramp_entered - int(on_ramp.sum())
    assert on_ramp.sum() <= 2  # no queue at the ramp's end in free traffic
    changed = act[1:] & act[:-1] & (lane[1:] != lane[:-1]) & (x[1:] >= x[:-1])  # not reused
    assert changed.sum() > 0 and np.all(x[1:][changed] >= 600.0)  # only past the junction
    assert run._cache_size() == 1


def test_full_road_reports_waiting_vehicles():
    scenario, params, run = compiled("merge", num_slots=6)
    final, frames = run(params, scenario.init(params), jax.random.PRNGKey(2))
    check_invariants(scenario, params, final, frames)
    assert int(final.active.sum()) == 6  # every slot taken
    assert int(final.entry.full_steps) > 0 and int(final.entry.waiting.sum()) > 0
