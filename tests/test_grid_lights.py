"""Traffic lights (sim/lights.py), the grid network (sim/grid_network.py) and grid0/1-v0."""

import dataclasses

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from trafjax.envs import make
from trafjax.envs.gym import GymnasiumEnv
from trafjax.envs.rewards import desired_velocity_reward
from trafjax.sim import grid_network as gn
from trafjax.sim import lights
from trafjax.validation import ValidationError

STEPS = 400


# ------------------------------------------------------------------ formulas, hand-computed


def test_signals_of_each_phase():
    phase = jnp.arange(4)
    assert lights.signal(phase, 0).tolist() == [lights.GREEN, lights.YELLOW, lights.RED,
                                                lights.RED]
    assert lights.signal(phase, 1).tolist() == [lights.RED, lights.RED, lights.GREEN,
                                                lights.YELLOW]
    assert lights.next_green_axis(phase).tolist() == [0, 1, 1, 0]


def test_switch_yellow_lasts_its_time_and_ignores_commands():
    p = lights.LightParams(yellow_time=3.0)
    s = lights.LightState.create(2)
    s = lights.step(s, jnp.array([True, False]), p, 1.0)
    assert s.phase.tolist() == [1, 0] and s.time.tolist() == [0.0, 1.0]
    for _ in range(2):  # commands during the yellow are ignored
        s = lights.step(s, jnp.array([True, True]), p, 1.0)
        assert s.phase[0] == 1
    assert s.phase[1] == 1  # the green one switched on the first command
    s = lights.step(s, jnp.array([False, False]), p, 1.0)
    assert s.phase.tolist() == [2, 1] and s.time[0] == 0.0  # 3 s of yellow, then axis 1 green


def test_actuated_plan():
    plan = lights.PlanParams(min_green=8.0, max_green=45.0, max_gap=3.0)
    s = lights.LightState(phase=jnp.array([0, 0, 0, 2, 1]),
                          time=jnp.array([5.0, 10.0, 45.0, 10.0, 50.0]))
    demand = jnp.array([False, True, True, False, False])
    # before min green: hold; demand: extend; max green: switch; gap-out; yellow: no command
    assert lights.plan_switch(s, demand, plan).tolist() == [False, False, True, True, False]


def test_desired_velocity_reward_by_hand():
    speed, present = jnp.array([30.0, 40.0, 7.0]), jnp.array([True, True, False])
    best, cost = 50.0 * np.sqrt(2.0), np.sqrt(20.0**2 + 10.0**2)
    assert float(desired_velocity_reward(speed, present, 50.0)) == pytest.approx(
        (best - cost) / best)
    assert float(desired_velocity_reward(jnp.zeros(3), present, 50.0)) == 0.0  # max(., 0)
    assert float(desired_velocity_reward(speed, jnp.zeros(3, bool), 50.0)) == 0.0
    # the grid's (lines, slots) arrays: the same number as the flat vehicles
    grid = desired_velocity_reward(jnp.stack([speed, speed[::-1]]),
                                   jnp.stack([present, present[::-1]]), 50.0)
    flat = desired_velocity_reward(jnp.concatenate([speed, speed]),
                                   jnp.concatenate([present, present]), 50.0)
    assert float(grid) == pytest.approx(float(flat))


def test_tables_of_grid0():
    axis, light, count, approach = gn.GridNetwork(3, 3).tables()
    assert light[0].tolist() == [0, 1, 2] and light[1].tolist() == [2, 1, 0]  # row 0 E, W
    assert light[6].tolist() == [0, 3, 6] and light[7].tolist() == [6, 3, 0]  # col 0 N, S
    assert axis.tolist() == [0] * 6 + [1] * 6 and count.tolist() == [3] * 12
    # every light is approached once from each direction, at the right crossing
    for j in range(9):
        for line, k in approach[j]:
            assert light[line, k] == j
    lengths = gn.GridNetwork(3, 3).line_lengths(gn.GridGeometry())
    assert np.allclose(lengths, 300 + 2 * 300 + 100)


# ------------------------------------------------------------------ invariants under jit


@pytest.fixture(scope="module", params=[(3, 3), (2, 4)], ids=["grid0", "2x4"])
def random_rollout(request):
    """grid0 (and a 2 x 4 grid, whose row and column lines differ in length and padding) for
    STEPS steps, each light switching with probability 0.3 per step."""
    net, sim = gn.GridNetwork(*request.param, 32), gn.default_sim_params()
    geo, lp = gn.GridGeometry(), lights.LightParams()

    @jax.jit
    def run(key):
        def body(s, k):
            k_act, k_step = jax.random.split(k)
            switch = jax.random.uniform(k_act, (net.num_lights,)) < 0.3
            s2 = gn.step(net, sim, geo, lp, s, switch, k_step)
            before, after = s.traffic, s2.traffic
            return s2, dict(x0=before.position, x1=after.position, a0=before.active,
                            a1=after.active, phase=s2.lights.phase, gap=after.gap,
                            occupancy=gn.box_occupancy(net, geo, lp.box, after),
                            conserved=gn.conservation(after), inserted=after.num_inserted,
                            credit=after.inflow_credit, time=after.time[0])
        return jax.lax.scan(body, gn.init(net, sim, geo), jax.random.split(key, STEPS))

    final, trace = run(jax.random.key(3))
    return net, geo, lp, final, jax.tree.map(np.asarray, trace)


def test_no_vehicle_crosses_a_red_stop_line(random_rollout):
    net, geo, lp, _, tr = random_rollout
    stops = np.asarray(net.crossings(geo)) - 0.5 * lp.box  # (P, K)
    crossings = 0
    for t in range(STEPS):
        sig = np.asarray(gn.line_signals(net, jnp.asarray(tr["phase"][t])))  # what they saw
        same = tr["a0"][t] & tr["a1"][t] & (tr["x1"][t] >= tr["x0"][t])
        crossed = (same[..., None] & (tr["x0"][t][..., None] <= stops[:, None, :])
                   & (tr["x1"][t][..., None] > stops[:, None, :]))  # (P, N, K)
        assert not np.any(crossed & (sig[:, None, :] == lights.RED)), t
        crossings += crossed.sum()
    assert crossings > 200  # traffic did flow through the lights


def test_never_two_axes_at_a_light(random_rollout):
    _, _, _, _, tr = random_rollout
    ph = tr["phase"]
    go0, go1 = lights.signal(ph, 0) != lights.RED, lights.signal(ph, 1) != lights.RED
    assert not np.any(np.asarray(go0 & go1))  # never both directions green or yellow
    assert not np.any(tr["occupancy"][..., 0] & tr["occupancy"][..., 1])  # crossing shared
    assert np.any(tr["occupancy"][..., 0]) and np.any(tr["occupancy"][..., 1])


def test_yellow_lasts_exactly_the_minimum(random_rollout):
    _, _, lp, _, tr = random_rollout
    yellow = tr["phase"] % 2 == 1  # (T, M)
    for j in range(yellow.shape[1]):
        runs = np.diff(np.flatnonzero(np.diff(np.r_[0, yellow[:, j].astype(int), 0])))[::2]
        assert len(runs) > 10 and np.all(runs[:-1] == lp.yellow_time)  # the last may be cut


def test_conservation_no_nan_no_overlap(random_rollout):
    _, geo, _, final, tr = random_rollout
    assert tr["conserved"].all()
    arrived = tr["inserted"] + np.floor(tr["credit"])  # entered + waiting to enter
    owed = np.floor(tr["time"][:, None] * geo.inflow_rate / 3600.0 + 1e-3)
    assert np.all(np.abs(arrived - owed) <= 1)
    assert np.all(np.isfinite(tr["x1"])) and not np.any(np.asarray(final.traffic.invalid))
    assert np.all(tr["gap"][tr["a1"]] >= 0.0)
    assert int(np.sum(final.traffic.num_collisions)) == 0
    assert int(np.sum(final.traffic.num_exited)) > 200


# ------------------------------------------------------------------ the envs


@pytest.fixture(scope="module")
def grid0():
    return make("grid0-v0")


def test_spaces_match_flow(grid0):
    env, params = grid0
    assert env.observation_space(params).shape == (339,)  # Flow's grid0: (339,)
    assert env.action_space(params).shape == (9,)
    env1, params1 = make("grid1-v0")
    assert env1.observation_space(params1).shape == (915,)  # Flow's grid1: (915,)
    obs, _ = jax.jit(env1.reset)(jax.random.key(0), params1)  # op by op: 5x the CPU time
    assert obs.shape == (915,)


def test_env_checker_passes(grid0):
    check_env(GymnasiumEnv(*grid0), skip_render_check=True)
    env = gymnasium.make("trafjax/grid0-v0")
    obs, _ = env.reset(seed=0)
    assert obs in env.observation_space


def test_no_recompilation_when_params_change(grid0):
    env, params = grid0
    step = jax.jit(env.step)
    obs, state = env.reset(jax.random.key(0), params)
    action = jnp.ones(9)
    step(jax.random.key(1), state, action, params)
    other = params.replace(lights=params.lights.replace(yellow_time=4.0),
                           geometry=params.geometry.replace(inflow_rate=600.0),
                           target_velocity=40.0)
    obs, state, reward, *_ = step(jax.random.key(2), state, action, other)
    assert step._cache_size() == 1 and np.isfinite(float(reward))
    assert env.observation_space(params).contains(obs)


def test_bad_options_are_one_line_errors(grid0):
    env, params = grid0
    with pytest.raises(ValidationError, match="rows"):
        make("grid0-v0", rows=0)
    with pytest.raises(ValidationError, match="unknown option"):
        make("grid0-v0", lanes=2)
    with pytest.raises(ValidationError, match="yellow_time"):
        env.check_params(params.replace(lights=params.lights.replace(yellow_time=0.5)))
    with pytest.raises(ValidationError, match="box"):
        env.check_params(params.replace(lights=params.lights.replace(box=49.0),
                                        geometry=params.geometry.replace(exit_length=40.0)))
    with pytest.raises(ValidationError, match="max_green"):
        env.check_params(params.replace(plan=params.plan.replace(max_green=5.0)))


def test_plan_beats_never_switching(grid0):
    """The actuated baseline keeps traffic moving; lights that never switch jam one axis."""
    env, params = grid0

    @jax.jit
    def episode(key, use_plan):
        obs, state = env.reset(key, params)

        def body(state, k):
            action = jnp.where(use_plan, env.plan_action(state, params), -1.0)
            _, state, reward, _, _, info = env.step(k, state, action, params)
            return state, (reward, info["delay_reward"])
        return jax.lax.scan(body, state, jax.random.split(key, env.horizon))[1]

    plan_r, plan_d = episode(jax.random.key(0), True)
    stuck_r, stuck_d = episode(jax.random.key(0), False)
    assert float(plan_r.sum()) > 1.5 * float(stuck_r.sum())
    assert 0.0 < float(plan_d.max()) <= 30.0 / 35.0 + 0.05  # drivers' max speed 30 of 35
    assert dataclasses.is_dataclass(env) and env.horizon == 400
