"""Multi-lane roads: lane layout, neighbour search, MOBIL lane changes, lane ends.

Layers: neighbours against a brute-force O(N^2) NumPy search; MOBIL against hand-computed IDM
accelerations; invariants over random multi-lane rings and roads under jit (no overlap, finite,
speeds >= 0, vehicles conserved); a forced merge in free traffic; no recompilation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.sim import lane_change, lanes, neighbours, scenarios
from trafjax.sim.network import Network
from trafjax.sim.state import FREE_GAP, NO_LEADER
from trafjax.sim.step import Simulator, rollout, update_leaders
from trafjax.validation import ValidationError

# ----------------------------------------------------------------------------- road layout


def test_segments_give_lane_extents_and_limits():
    num, road = lanes.road_from_segments(
        (lanes.Segment(100, 4, 23), lanes.Segment(310, 4, 23), lanes.Segment(140, 4, 23),
         lanes.Segment(280, 2, 23), lanes.Segment(155, 1, 23)))  # Flow's bottleneck, N = 1
    assert num == 4 and float(road.length) == 985.0
    np.testing.assert_allclose(road.lane_start, [0, 0, 0, 0])
    np.testing.assert_allclose(road.lane_end, [985, 830, 550, 550])
    np.testing.assert_allclose(road.limit_starts, [0, 100, 410, 550, 830])
    np.testing.assert_array_equal(np.asarray(lanes.ends_early(road)), [False, True, True, True])
    _, ramp = lanes.road_from_segments(
        (lanes.Segment(400, 1, 30, first_lane=1), lanes.Segment(200, 2, 30),
         lanes.Segment(100, 1, 30, first_lane=1)))
    np.testing.assert_allclose(ramp.lane_start, [400, 0])
    np.testing.assert_allclose(ramp.lane_end, [600, 700])


@pytest.mark.parametrize("segments, message", [
    ((), "at least one segment"),
    ((lanes.Segment(100, 2, 30), lanes.Segment(50, 1, 30), lanes.Segment(50, 2, 30)),
     "must be one stretch"),
    ((lanes.Segment(100, 1, 30, first_lane=1),), "held by no segment"),
])
def test_bad_roads_are_one_line_errors(segments, message):
    with pytest.raises(ValidationError, match=message):
        lanes.road_from_segments(segments)


def test_bad_segments_and_networks_are_refused():
    with pytest.raises(ValidationError, match="segment num_lanes"):
        lanes.Segment(100, 0, 30)
    with pytest.raises(ValidationError, match="segment length"):
        lanes.Segment(-5, 1, 30)
    with pytest.raises(ValidationError, match="num_lanes"):
        Network("platoon", 10, num_lanes=2)
    with pytest.raises(ValidationError, match="road.length"):
        scenarios.multilane_ring(num_vehicles=90, num_lanes=3, length=140.0)


# ----------------------------------------------------------------------------- neighbours


def brute_force(topology, length, x, lane, active, veh_len, num_lanes):
    """Leader / follower slots and gaps per (offset row, slot) by checking every pair."""
    n = len(x)
    out = {k: np.full((3, n), NO_LEADER if k in ("leader", "follower") else FREE_GAP)
           for k in ("leader", "follower", "leader_gap", "follower_gap")}
    for i in np.flatnonzero(active):
        for row, offset in enumerate(neighbours.OFFSETS):
            k = lane[i] + offset
            if not 0 <= k < num_lanes:
                continue
            others = [j for j in np.flatnonzero(active & (lane == k)) if j != i]
            if topology == "ring":
                if offset == 0 and not others:
                    out["leader"][row, i] = out["follower"][row, i] = i
                    out["leader_gap"][row, i] = out["follower_gap"][row, i] = length - veh_len[i]
                    continue
                ahead = {j: np.mod(x[j] - x[i], length) or length for j in others}
                behind = {j: np.mod(x[i] - x[j], length) for j in others}
            else:
                ahead = {j: x[j] - x[i] for j in others if x[j] > x[i]}
                behind = {j: x[i] - x[j] for j in others if x[j] <= x[i]}
            if ahead:
                j = min(ahead, key=ahead.get)
                out["leader"][row, i], out["leader_gap"][row, i] = j, ahead[j] - veh_len[j]
            if behind:
                j = min(behind, key=behind.get)
                out["follower"][row, i] = j
                out["follower_gap"][row, i] = behind[j] - veh_len[i]
    return out


@pytest.mark.parametrize("topology, num_lanes", [("ring", 2), ("ring", 4), ("open", 3)])
def test_neighbours_match_brute_force(topology, num_lanes):
    rng = np.random.default_rng(num_lanes)
    find = jax.jit(neighbours.find_neighbours, static_argnums=0)
    leaders = jax.jit(neighbours.find_leaders, static_argnums=0)
    for trial in range(4):
        n, length = 48, 400.0
        network = Network(topology, n, num_lanes=num_lanes)
        scenario, params = scenarios.multilane_ring(n, num_lanes, length)
        state = scenario.init(params)
        x = rng.uniform(0, length, n).astype(np.float32)
        lane = rng.integers(0, num_lanes, n)
        lane[rng.random(n) < 0.1] = 0  # some crowded, some near-empty lanes
        active = rng.random(n) < (0.8 if topology == "open" else 1.0)
        veh_len = rng.uniform(4, 6, n).astype(np.float32)
        state = state.replace(position=jnp.asarray(x), lane=jnp.asarray(lane, jnp.int32),
                              active=jnp.asarray(active), length=jnp.asarray(veh_len))
        got = find(network, params.road, state)
        want = brute_force(topology, length, x, lane, active, veh_len, num_lanes)
        for name in ("leader", "follower"):
            np.testing.assert_array_equal(np.asarray(getattr(got, name))[:, active],
                                          want[name][:, active], err_msg=f"{name} trial {trial}")
        for name in ("leader_gap", "follower_gap"):
            np.testing.assert_allclose(np.asarray(getattr(got, name))[:, active],
                                       want[name][:, active], atol=1e-3, err_msg=name)
        leader, gap, _ = leaders(network, params.road, state)
        np.testing.assert_array_equal(np.asarray(leader)[active], want["leader"][1, active])
        np.testing.assert_allclose(np.asarray(gap)[active], want["leader_gap"][1, active],
                                   atol=1e-3)


def test_neighbours_scale_to_thousands_of_vehicles():
    n, num_lanes, length = 3000, 5, 20_000.0
    scenario, params = scenarios.multilane_ring(n, num_lanes, length)
    state = scenario.init(params)
    nb = jax.jit(neighbours.find_neighbours, static_argnums=0)(scenario.sim.network,
                                                                params.road, state)
    per_lane_spacing = length * num_lanes / n
    np.testing.assert_allclose(np.asarray(nb.leader_gap[1]), per_lane_spacing - 5.0, atol=0.05)
    assert np.all(np.asarray(nb.leader[0])[np.asarray(state.lane) == 0] == NO_LEADER)


# ----------------------------------------------------------------------------- MOBIL


def idm(v, v_lead, gap, v0=30.0, T=1.0, a=1.0, b=1.5, s0=2.0):
    """Hand-written IDM (delta 4), the reference for the MOBIL cases."""
    s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2 * np.sqrt(a * b)))
    return a * (1 - (v / v0) ** 4 - (s_star / gap) ** 2)


def test_mobil_formula_cases():
    p = lane_change.LaneChangeParams()
    margin, safe = lane_change.mobil(p, 0.5, 0.0, 0.0, -1.0, 1)
    assert float(margin) == pytest.approx(0.3) and bool(safe)
    _, safe = lane_change.mobil(p, 0.5, 0.0, 0.0, -2.5, 1)  # new follower brakes > 2 m/s^2
    assert not bool(safe)
    marginal = dict(gain_self=0.3, gain_new_follower=-0.3, gain_old_follower=0.0,
                    accel_new_follower=-0.5, direction=1)
    assert float(lane_change.mobil(p, **marginal)[0]) == pytest.approx(0.1)  # selfish: go
    polite = p.replace(politeness=0.5)
    assert float(lane_change.mobil(polite, **marginal)[0]) == pytest.approx(-0.05)  # polite: stay
    biased = p.replace(keep_right_bias=0.3)
    assert float(lane_change.mobil(biased, 0.0, 0.0, 0.0, 0.0, -1)[0]) == pytest.approx(0.1)
    assert float(lane_change.mobil(biased, 0.0, 0.0, 0.0, 0.0, 1)[0]) == pytest.approx(-0.5)


def two_lane_ring(positions, speeds, lanes_, **lane_change_params):
    """A 2-lane 1000 m ring holding these vehicles, decisions due for every slot now."""
    params_lc = {"decision_period": 1e-3, **lane_change_params}
    scenario, params = scenarios.multilane_ring(len(positions), 2, 1000.0, dt=0.1, noise=0.0,
                                                lane_change=params_lc, v0_factors=())
    state = scenario.init(params).replace(
        position=jnp.asarray(positions, jnp.float32), speed=jnp.asarray(speeds, jnp.float32),
        lane=jnp.asarray(lanes_, jnp.int32), time=jnp.float32(10.0))
    return scenario, params, update_leaders(scenario.sim.network, params.road, state)


_change_lanes = jax.jit(lane_change.change_lanes, static_argnums=(0, 1))


def decide(scenario, params, state):
    out = _change_lanes(scenario.sim.accel_fn, scenario.sim.network, params, state)
    return np.asarray(out.lane)


def test_faster_lane_with_safe_gap_is_taken():
    # slot 0 at 20 m/s is 30 m behind a 10 m/s leader; lane 1 has only far-away vehicles
    scenario, params, state = two_lane_ring([0, 35, 500, 700], [20, 10, 20, 20], [0, 0, 1, 1])
    gain = idm(20, 20, 495.0) - idm(20, 10, 30.0)  # new leader is slot 2, 500 - 5 m ahead
    loss_new = (idm(20, 20, 1000 - 700 - 5.0) - idm(20, 20, 300 - 5 + 200 - 5.0))
    assert gain - 0.2 > 0 and idm(20, 20, 1000 - 700 - 5.0) > -2.0 and loss_new <= 0
    assert decide(scenario, params, state).tolist() == [1, 0, 1, 1]


def test_unsafe_gap_is_refused():
    # a fast vehicle 8 m behind in lane 1 would have to brake harder than 2 m/s^2
    scenario, params, state = two_lane_ring([0, 35, 500, -13 % 1000],
                                            [20, 10, 20, 25], [0, 0, 1, 1])
    assert idm(25, 20, 8.0) < -2.0
    assert decide(scenario, params, state)[0] == 0


def test_politeness_flips_a_marginal_case():
    # the gain of slot 0 is worth the new follower's loss only to a selfish driver
    pos, v, ln = [0, 60, 300, 975], [15, 12, 15, 15], [0, 0, 1, 1]
    gain = idm(15, 15, 295.0) - idm(15, 12, 55.0)
    loss_new = idm(15, 15, 20.0) - idm(15, 15, 320.0)  # slot 3, 25 m behind in lane 1
    loss_old = idm(12, 12, 995.0) - idm(12, 15, 935.0)  # slot 1, then alone in lane 0
    assert gain - 0.2 > 0 and idm(15, 15, 20.0) > -2.0
    assert gain + 0.5 * (loss_new + loss_old) - 0.2 < 0
    assert decide(*two_lane_ring(pos, v, ln))[0] == 1
    assert decide(*two_lane_ring(pos, v, ln, politeness=0.5))[0] == 0


def test_keep_right_bias_moves_an_idle_vehicle_right():
    pos, v, ln = [0, 500], [20, 20], [1, 0]  # free road, nothing to gain in either lane
    assert decide(*two_lane_ring(pos, v, ln)).tolist() == [1, 0]
    assert decide(*two_lane_ring(pos, v, ln, keep_right_bias=0.3)).tolist() == [0, 0]


def test_permission_interval_and_conflicts():
    pos, v, ln = [0, 35, 500, 700], [20, 10, 20, 20], [0, 0, 1, 1]
    scenario, params, state = two_lane_ring(pos, v, ln)
    forbidden = state.lane_memory.replace(allowed=jnp.asarray([False, True, True, True]))
    assert decide(scenario, params, state.replace(lane_memory=forbidden))[0] == 0
    recent = state.lane_memory.replace(last_change=jnp.full(4, 9.0))  # 1 s ago, min 2 s
    assert decide(scenario, params, state.replace(lane_memory=recent))[0] == 0
    # two vehicles side by side in lanes 0 and 2 both want the empty gap in lane 1
    scenario, params = scenarios.multilane_ring(4, 3, 1000.0, noise=0.0, v0_factors=(),
                                                lane_change={"decision_period": 1e-3})
    state = scenario.init(params).replace(
        position=jnp.asarray([0.0, 30.0, 0.0, 30.0]), speed=jnp.asarray([20.0, 10, 20, 10]),
        lane=jnp.asarray([0, 0, 2, 2]), time=jnp.float32(10.0))
    state = update_leaders(scenario.sim.network, params.road, state)
    new = decide(scenario, params, state)
    assert sorted(new[[0, 2]].tolist()) in ([0, 1], [1, 2])  # exactly one of them moves


# ----------------------------------------------------------------------------- invariants


def pair_overlaps(x, lane, active, veh_len, length=None):
    """Same-lane pairs closer than a vehicle length (brute force)."""
    count = 0
    for i in np.flatnonzero(active):
        for j in np.flatnonzero(active & (lane == lane[i])):
            if j == i:
                continue
            d = x[j] - x[i] if length is None else np.mod(x[j] - x[i], length)
            count += 0 <= d < veh_len[j] - 1e-3
    return count


def test_random_multilane_rings_keep_invariants():
    rng = np.random.default_rng(1)
    scenario, base = scenarios.multilane_ring(60, 3, 700.0, v0_factors=(1.0, 0.6, 1.0, 0.8))
    sim = scenario.sim
    k = 8
    base = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (k, *jnp.shape(x))), base)
    lc = base.lane_change.replace(
        politeness=jnp.asarray(rng.uniform(0, 0.5, k), jnp.float32),
        threshold=jnp.asarray(rng.uniform(0, 0.3, k), jnp.float32),
        safe_braking=jnp.asarray(rng.uniform(1, 4, k), jnp.float32),
        keep_right_bias=jnp.asarray(rng.uniform(0, 0.3, k), jnp.float32),
        min_interval=jnp.asarray(rng.uniform(0, 3, k), jnp.float32))
    params = base.replace(
        lane_change=lc, noise=jnp.asarray(rng.uniform(0, 0.5, k), jnp.float32),
        road=base.road.replace(length=jnp.asarray(rng.uniform(500, 900, k), jnp.float32)),
        dt=jnp.asarray(rng.choice([0.1, 0.2, 0.5], k), jnp.float32))
    states = jax.vmap(scenario.init)(params)

    def run(p, s, key):
        return rollout(sim, p, s, key, 600)

    keys = jax.random.split(jax.random.PRNGKey(0), k)
    final, frames = jax.jit(jax.vmap(run))(params, states, keys)
    assert int(jnp.sum(final.num_collisions)) == 0 and not bool(jnp.any(final.invalid))
    assert bool(jnp.all(jnp.isfinite(frames.position)) & jnp.all(frames.speed >= 0))
    assert bool(jnp.all((frames.lane >= 0) & (frames.lane < 3)))
    assert bool(jnp.all(frames.active))  # a ring keeps every vehicle
    assert int(jnp.sum(final.lane_memory.count)) > 0
    for b in range(k):
        assert pair_overlaps(np.asarray(final.position[b]), np.asarray(final.lane[b]),
                             np.ones(60, bool), np.full(60, 5.0),
                             float(params.road.length[b])) == 0
    lanes_ = np.concatenate([np.asarray(states.lane)[:, None], np.asarray(frames.lane)], 1)
    moved = (lanes_[:, 1:] != lanes_[:, :-1]).sum()
    assert moved == int(jnp.sum(final.lane_memory.count))  # every change recorded once


def merge_road(lane_changes=True, lane1_spacing=100.0):
    """A 2-lane 800 m road whose right lane ends at 400 m; 4 vehicles on each lane at 20 m/s."""
    num, road = lanes.road_from_segments((lanes.Segment(400, 2, 30),
                                          lanes.Segment(400, 1, 30, first_lane=1)))
    sim = Simulator(Network("open", 8, num_lanes=num), av_controller="human",
                    lane_changes=lane_changes)
    scenario = scenarios.Scenario(sim, num_initial=0)
    params = scenarios.SimParams(dt=0.1, road=road, noise=0.0,
                                 human=scenarios.default_human("idm"))
    scenario.check_params(params)
    x = np.r_[np.arange(4) * 60.0, np.arange(4) * lane1_spacing + 25.0]
    state = scenario.init(params).replace(
        position=jnp.asarray(x, jnp.float32), speed=jnp.full(8, 20.0),
        lane=jnp.asarray([0] * 4 + [1] * 4, jnp.int32), active=jnp.ones(8, bool),
        lane_memory=lane_change.LaneMemory.create(jnp.ones(8, bool)))
    return scenario, params, update_leaders(sim.network, params.road, state)


def test_forced_merge_completes_in_free_traffic():
    scenario, params, state = merge_road()
    final, frames = jax.jit(lambda s: rollout(scenario.sim, params, s, jax.random.PRNGKey(0),
                                              600))(state)
    lane, x, act = (np.asarray(a) for a in (frames.lane, frames.position, frames.active))
    assert int(final.num_collisions) == 0
    assert not np.any((lane == 0) & (x > 400.0) & act)  # nobody drives past its lane's end
    assert int(final.num_exited) == 8  # all reached the exit: the four merged
    assert int(final.lane_memory.count) >= 4


def test_no_gap_means_wait_at_the_lane_end():
    scenario, params, state = merge_road(lane_changes=False)
    final, frames = jax.jit(lambda s: rollout(scenario.sim, params, s, jax.random.PRNGKey(0),
                                              900))(state)
    waiting = np.asarray(final.active & (final.lane == 0))
    assert waiting.sum() == 4 and int(final.num_exited) == 4  # never vanish
    assert np.all(np.asarray(frames.position)[:, :4] <= 400.0 + 1e-3)
    assert float(final.speed[3]) < 0.05 and float(final.position[3]) > 390.0
    assert int(final.num_collisions) == 0


def test_params_change_does_not_recompile():
    scenario, params = scenarios.multilane_ring()
    step = jax.jit(scenario.sim.step)
    state = scenario.init(params)
    key = jax.random.PRNGKey(0)
    step(params, state, key)
    other = params.replace(lane_change=params.lane_change.replace(politeness=0.4, threshold=0.1),
                           road=params.road.replace(length=1200.0), noise=0.3)
    step(other, state, key)
    assert step._cache_size() == 1
