"""The merge's priority junction (``sim.junction``): gap acceptance and entry by hand, then the
junction merge under jit (conservation, no overlap, no NaN, no recompilation across its
traced acceptance settings): a yielding merger waits at the line in dense traffic and merges
in light traffic; a forcing merger gets in at 2000 veh/h."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from open_road_checks import check_invariants

from trafjax.sim import highways, junction
from trafjax.sim.step import Simulator, rollout
from trafjax.validation import ValidationError

RAMP, MAIN = 0, 1
STEPS = 400  # 80 s at dt 0.2


@functools.cache
def empty(model: str):
    """(params, empty state) of the noiseless junction merge ``model``."""
    scenario, params = highways.merge(merge_model=model, noise=0.0)
    return params, scenario.init(params)


def placed(vehicles, model="yield"):
    """(params, state) of the junction merge with ``vehicles`` [(lane, x m, v m/s), ...] in
    slots 0.. (gaps unknown: set far, as before a leader search)."""
    params, s = empty(model)
    for k, (lane, x, v) in enumerate(vehicles):
        s = s.replace(lane=s.lane.at[k].set(lane), position=s.position.at[k].set(x),
                      speed=s.speed.at[k].set(v), active=s.active.at[k].set(True))
    return params, s.replace(gap=jnp.full_like(s.gap, 1e3), leader_speed=s.speed)


def test_acceptance_by_hand():
    # a merger stopped 10 m before the line (600 m) needs t_clear = sqrt(2 x 1 x (10 + 3.2 +
    # 5)) = 6.03 s, + 1 s margin: a main vehicle at 20 m/s must be >= 10 + 20 x 7.03 = 150.6 m
    # behind the line
    for x_main, held in [(560.0, True), (450.0, True), (440.0, False), (300.0, False)]:
        params, s = placed([(RAMP, 590.0, 0.0), (MAIN, x_main, 20.0)])
        seen = junction.yield_view(params.junction, params.road, s, RAMP, MAIN)
        assert float(seen.gap[0]) == pytest.approx(10.0 if held else 1e3), x_main
        if held:
            assert float(seen.leader_speed[0]) == 0.0
        assert float(seen.gap[1]) == 1e3  # main-road vehicles never see the line
    # a main vehicle inside the conflict area (rear 601 m < 600 + 3.2 + 2) blocks
    params, s = placed([(RAMP, 590.0, 0.0), (MAIN, 606.0, 20.0)])
    assert not bool(junction.accepted(params.junction, s, MAIN, 600.0)[0])
    # forcing (foe_decel 50, no window or margin): the main vehicle at 560 m, 20 m/s, stops
    # in 20^2 / 100 = 4 m < 40 m, so the merger goes; at 597 m (3 m) it does not
    for x_main, ok in [(560.0, True), (597.0, False)]:
        params, s = placed([(RAMP, 590.0, 0.0), (MAIN, x_main, 20.0)], "forced")
        assert bool(junction.accepted(params.junction, s, MAIN, 600.0)[0]) == ok


def test_reach_brakes_to_a_stop():
    t = jnp.asarray(3.0)
    assert float(junction._reach(20.0, 0.0, t)) == pytest.approx(60.0)
    assert float(junction._reach(20.0, 10.0, t)) == pytest.approx(20.0)  # stops after 2 s
    assert float(junction._reach(20.0, 5.0, t)) == pytest.approx(60.0 - 22.5)


def test_entry_by_hand():
    # a merger 1 m past the line at 3 m/s; the main vehicle behind at 20 m/s needs a gap of
    # 20 x 0.2 / 2 + 0.01 = 2.01 m: from 594 m its gap is 601 - 5 - 594 = 2 m (refused), from
    # 593 m 3 m (enters, at its own speed)
    for x_main, enters in [(593.0, True), (594.0, False)]:
        params, s = placed([(RAMP, 601.0, 3.0), (MAIN, x_main, 20.0)])
        out = junction.enter(params.road, s, RAMP, MAIN, params.dt)
        assert int(out.lane[0]) == (MAIN if enters else RAMP), x_main
        assert int(out.lane_memory.count) == int(enters) and float(out.speed[0]) == 3.0
    # the main vehicle ahead: its rear must be 3 x 0.1 + 0.01 m ahead of the merger's front
    for x_ahead, enters in [(606.32, True), (606.30, False)]:
        params, s = placed([(RAMP, 601.0, 3.0), (MAIN, x_ahead, 20.0)])
        out = junction.enter(params.road, s, RAMP, MAIN, params.dt)
        assert int(out.lane[0]) == (MAIN if enters else RAMP), x_ahead
    # only the merger furthest past the line enters in one step; one before it never does
    params, s = placed([(RAMP, 630.0, 5.0), (RAMP, 615.0, 5.0), (RAMP, 599.0, 5.0)])
    assert np.asarray(junction.enter(params.road, s, RAMP, MAIN, params.dt).lane[:3]).tolist() \
        == [MAIN, RAMP, RAMP]


def test_refuses_bad_options():
    with pytest.raises(ValidationError, match="merge_model"):
        highways.merge(merge_model="zipper")
    scenario, _ = highways.merge()
    with pytest.raises(ValidationError, match="junction"):
        Simulator(scenario.sim.network, junction=(1, 1))
    with pytest.raises(ValidationError, match="foe_decel"):
        highways.merge(merge_model="forced", junction={"foe_decel": -1.0})


@functools.cache
def compiled():
    """(scenario, yield params, forced params, jitted rollout of STEPS steps): one program for
    both acceptance settings (they are traced)."""
    scenario, yielding = highways.merge(merge_model="yield")
    _, forcing = highways.merge(merge_model="forced")
    return scenario, yielding, forcing, jax.jit(
        lambda p, s, k: rollout(scenario.sim, p, s, k, STEPS))


def with_inflow(params, ramp, main):
    rate = np.asarray([ramp, main], np.float32)
    return params.replace(road=params.road.replace(inflow_rate=rate))


def merged_at_line(frames):
    """(lane changes in each step (STEPS - 1,), whether every one was from the ramp at or
    past 600 m)."""
    lane, act, x = (np.asarray(a) for a in (frames.lane, frames.active, frames.position))
    changed = act[1:] & act[:-1] & (lane[1:] != lane[:-1]) & (x[1:] >= x[:-1])
    ok = np.all(lane[:-1][changed] == RAMP) & np.all(x[1:][changed] >= 600.0)
    return changed.sum(axis=1), bool(ok)


@pytest.mark.parametrize("case", ["yield_dense", "yield_light", "forced_dense"])
def test_junction_merge_under_jit(case):
    scenario, yielding, forcing, run = compiled()
    params = {"yield_dense": with_inflow(yielding, 600.0, 2000.0),
              "yield_light": with_inflow(yielding, 600.0, 300.0),
              "forced_dense": with_inflow(forcing, 600.0, 2000.0)}[case]
    final, frames = run(params, scenario.init(params), jax.random.PRNGKey(0))
    check_invariants(scenario, params, final, frames)
    changes, at_line = merged_at_line(frames)
    assert at_line
    lane, act, x, v = (np.asarray(a)[-1] for a in (frames.lane, frames.active,
                                                   frames.position, frames.speed))
    ramp = act & (lane == RAMP)
    if case == "yield_dense":  # 2000 veh/h: once the main road has reached the junction
        # (after about 30 s) no gap is long enough; the first merger waits at the line
        assert changes[STEPS // 2:].sum() == 0 and ramp.sum() >= 3
        first = np.argmax(np.where(ramp, x, -1.0))
        assert 595.0 < x[first] <= 600.0 and v[first] < 0.5
    else:  # merges go on, every one at the line (none left queued at the ramp's end)
        assert changes[STEPS // 2:].sum() >= 2 and not np.any(ramp & (x > 610.0))
    assert run._cache_size() == 1
