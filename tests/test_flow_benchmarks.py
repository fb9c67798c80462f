"""Flow's merge and bottleneck benchmarks (merge0/1/2-v0, bottleneck0/1/2-v0) and the traffic-env
base: reward formulas against hand-computed values, agent rows and padding, the Gymnasium
checker, horizon truncation, vehicle conservation, no recompilation on new params, bad input."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from trafjax.envs import make
from trafjax.envs.base import EpisodeStats
from trafjax.envs.flow_bottleneck import lane_segment_index, lane_segments, outflow_rate
from trafjax.envs.gym import GymnasiumEnv
from trafjax.envs.merge import headway_penalty
from trafjax.envs.rewards import desired_velocity_reward
from trafjax.envs.traffic import HasHorizon, HasScenario, count_window, fixed_horizon, refill_rows
from trafjax.sim.controllers import EXTERNAL
from trafjax.sim.state import AV
from trafjax.validation import ValidationError

MERGE_SHORT = {"horizon": 60, "warmup_steps": 40}
BOTTLENECK_SHORT = {"horizon": 12, "warmup_steps": 160}


def test_desired_velocity_reward_by_hand():
    speed = jnp.array([10.0, 20.0, 25.0, 3.0])
    active = jnp.array([True, True, True, False])
    best, miss = 25.0 * np.sqrt(3.0), np.sqrt(15.0**2 + 5.0**2)
    assert float(desired_velocity_reward(speed, active, 25.0)) == pytest.approx(
        (best - miss) / best, rel=1e-6)
    assert float(desired_velocity_reward(speed, jnp.zeros(4, bool), 25.0)) == 0.0
    # far above v_des: clipped at 0
    assert float(desired_velocity_reward(jnp.full(2, 80.0), jnp.ones(2, bool), 25.0)) == 0.0


def test_headway_penalty_by_hand():
    gap = jnp.array([5.0, 30.0, 1.0, 2.0])
    speed = jnp.array([10.0, 20.0, 0.0, 4.0])
    has_leader = jnp.array([True, True, True, False])
    # h = 0.5 s -> 0.5; h = 1.5 s -> 0; v = 0 and no leader are not counted
    assert float(headway_penalty(gap, speed, has_leader, 1.0)) == pytest.approx(0.5)
    assert float(headway_penalty(gap, speed, has_leader, 2.0)) == pytest.approx(
        (2.0 - 0.5) / 2.0 + (2.0 - 1.5) / 2.0)


def test_outflow_window_by_hand():
    exits = jnp.array([1, 0, 2, 0, 1, 0, 0, 3, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0], jnp.int32)
    # 12 steps written (indices 0..11); the last 10 are indices 2..11
    assert int(count_window(exits, jnp.int32(12), 10)) == 2 + 1 + 3 + 1 + 1
    assert int(count_window(exits, jnp.int32(3), 10)) == 3  # only 3 steps run
    # after wrapping (25 steps: newest at index 24 % 20 = 4): the last 5 are indices 0..4
    assert int(count_window(exits, jnp.int32(25), 5)) == 1 + 0 + 2 + 0 + 1
    rate = outflow_rate(exits, jnp.int32(12), 10, 0.5)  # 8 vehicles in 5 s
    assert float(rate) == pytest.approx(8 * 3600 / 5.0)


def test_lane_segments_match_flow_sizes():
    for scale, obs, act in ((1, 141, 20), (2, 281, 40)):
        env, params = make(f"bottleneck{2 if scale == 2 else 0}-v0")
        assert env.observation_space(params).shape == (obs,)
        assert env.action_space(params).shape == (act,)
    start, end, lanes, first, total = lane_segments(1, (1, 3, 3, 3, 1))
    np.testing.assert_allclose(start[:4], [0.0, 100.0, 100.0 + 310 / 3, 100.0 + 620 / 3])
    assert list(lanes) == [4, 4, 4, 4, 4, 4, 4, 2, 2, 2, 1] and total == 35
    assert list(first[:3]) == [0, 4, 8]
    traffic = SimpleNamespace(position=jnp.array([50.0, 120.0, 560.0, 560.0, 990.0]),
                              lane=jnp.array([3, 1, 1, 2, 0]), active=jnp.ones(5, bool))
    # edge 1 lane 3; edge 2 segment 1 lane 1; edge 4 (2 lanes) lane 1; lane 2 there: none;
    # past the end: none
    np.testing.assert_array_equal(lane_segment_index(traffic, (start, end, lanes, first, total)),
                                  [3, 5, 7 * 4 + 1, -1, -1])


def test_refill_rows_sticky_and_front_first():
    n = 6
    traffic = SimpleNamespace(position=jnp.array([10.0, 50.0, 30.0, 70.0, 5.0, 90.0]),
                              num_slots=n)
    eligible = jnp.array([True, True, True, False, True, True])
    rows0 = jnp.full(3, n, jnp.int32)
    rows, pos = refill_rows(traffic, rows0, jnp.zeros(3), eligible)
    np.testing.assert_array_equal(rows, [5, 1, 2])  # front-most first
    np.testing.assert_allclose(pos, [90.0, 50.0, 30.0])
    # slot 5 left and was reused by a new vehicle at 0 m; slot 1 kept; row 0 takes slot 0
    moved = SimpleNamespace(position=jnp.array([12.0, 55.0, 33.0, 70.0, 6.0, 0.0]), num_slots=n)
    rows, _ = refill_rows(moved, rows, pos, eligible.at[5].set(False))
    np.testing.assert_array_equal(rows, [0, 1, 2])


@pytest.fixture(scope="module")
def merge_rollout():
    """merge0 (policy AVs, a constant 0.5 m/s^2 action) over a 60-step episode after 40 warm-up
    steps, with its per-step outputs."""
    env, params = make("merge0-v0", **MERGE_SHORT)

    def run(key):
        obs, state = env.reset(key, params)

        def body(s, k):
            o, s, r, te, tr, info = env.step(k, s, jnp.full(env.max_av, 0.5), params)
            return s, (o, s, r, te, tr, info)

        return obs, state, jax.lax.scan(body, state, jax.random.split(key, env.horizon))

    return env, params, jax.jit(run)(jax.random.PRNGKey(0))


def test_merge_rows_padding_and_control(merge_rollout):
    env, params, (_, _, (_, (obs, states, reward, term, trunc, info))) = merge_rollout
    assert obs.shape == (env.horizon, 25) and obs.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(reward >= 0))
    mask = np.asarray(info["av_mask"])
    assert mask.any()  # some AVs were under control
    rows_obs = np.asarray(obs).reshape(env.horizon, env.max_av, 5)
    assert np.all(rows_obs[~mask] == 0.0)  # empty rows padded with zeros
    assert np.all(rows_obs[mask][:, 0] > 0.0)  # controlled AVs are moving
    rows = np.asarray(states.rows)
    kind, ctrl = np.asarray(states.traffic.kind), np.asarray(states.traffic.controller)
    active = np.asarray(states.traffic.active)
    for t in range(env.horizon):
        held = rows[t][mask[t]]
        assert len(set(held)) == len(held)  # distinct slots
        assert np.all(kind[t, held] == AV) and np.all(active[t, held])
        # as many rows as AVs present, up to max_av; only rows' vehicles take the action
        # (the rows were refilled after the step: a new row's AV is not yet external)
        assert mask[t].sum() == min(env.max_av, int(np.sum(active[t] & (kind[t] == AV))))
        assert np.all(ctrl[t, ~active[t] | (kind[t] != AV)] != EXTERNAL)
    # rows keep their vehicle: a row valid at t and t+1 whose vehicle moved on holds the same slot
    pos = np.asarray(states.row_position)
    same = mask[:-1] & mask[1:] & (pos[1:] >= pos[:-1])
    assert np.all(rows[1:][same] == rows[:-1][same])


def test_merge_truncates_at_horizon_and_conserves(merge_rollout):
    env, _, (_, _, (final, (_, states, _, term, trunc, info))) = merge_rollout
    assert not bool(jnp.any(term))
    np.testing.assert_array_equal(np.asarray(trunc), np.arange(1, env.horizon + 1) == env.horizon)
    t = states.traffic
    waiting = jnp.sum(t.entry.waiting, axis=-1)
    np.testing.assert_array_equal(t.entry.arrived, t.num_inserted + waiting)
    np.testing.assert_array_equal(t.num_inserted, t.num_exited + jnp.sum(t.active, axis=-1))
    exits = np.asarray(info["exits"])
    assert exits.sum() == int(final.traffic.num_exited - states.traffic.num_exited[0]) + exits[0]
    assert int(jnp.sum(final.traffic.collided)) == 0


def test_merge_human_controller_ignores_the_action(merge_rollout):
    _, params, (_, _, (_, (_, states, _, _, _, info))) = merge_rollout
    t = int(jnp.argmax(jnp.sum(info["av_mask"], axis=1)))  # a step with AVs in rows
    final = jax.tree.map(lambda x: x[t], states)
    env, _ = make("merge0-v0", controller="human", **MERGE_SHORT)
    final = final.replace(traffic=final.traffic.replace(
        controller=jnp.zeros_like(final.traffic.controller)))
    traffic, _ = env.control(params, final, jnp.full(env.max_av, -1.5))
    assert not bool(jnp.any(traffic.controller == EXTERNAL))
    assert bool(jnp.any(env.agent_mask(final, params)))  # rows are still observed


@pytest.fixture(scope="module")
def bottleneck_rollout():
    """bottleneck0 (zero action) over a 12-step episode after 160 warm-up steps, under
    ``EpisodeStats``: (env, params, reset state, per-step outputs)."""
    env, params = make("bottleneck0-v0", **BOTTLENECK_SHORT)
    stats = EpisodeStats(env)

    def run(key):
        obs, state = stats.reset(key, params)

        def body(s, k):
            o, s, r, te, tr, info = stats.step(k, s, jnp.zeros(env.action_shape), params)
            return s, (o, r, tr, info["exits"], s.env_state.exits, s.env_state.sim_steps)

        return state.env_state, jax.lax.scan(body, state, jax.random.split(key, env.horizon))[1]

    return env, params, *jax.jit(run)(jax.random.PRNGKey(3))


def test_bottleneck_action_moves_av_max_speed(bottleneck_rollout):
    env, params, state, _ = bottleneck_rollout
    s = state.traffic
    half = s.active & (jnp.arange(s.num_slots) % 2 == 0)  # every other vehicle an AV
    s = s.replace(driver=s.driver.replace(v0=jnp.full(s.num_slots, 20.0)),
                  kind=jnp.where(half, AV, s.kind))
    action = jnp.linspace(-1.5, 1.5, env.action_shape[0])
    traffic, av_accel = env.control(params, state.replace(traffic=s), action)
    assert av_accel is None
    idx = np.asarray(lane_segment_index(s, env.controlled))
    av = np.asarray(s.active & (s.kind == AV))
    v0 = np.asarray(traffic.driver.v0)
    assert av.sum() > 0 and (av & (idx >= 0)).sum() > 0
    expected = np.clip(20.0 + np.asarray(action)[np.maximum(idx, 0)], 0.01, 23.0)
    np.testing.assert_allclose(v0[av & (idx >= 0)], expected[av & (idx >= 0)], rtol=1e-6)
    np.testing.assert_allclose(v0[av & (idx < 0)], 23.0)
    np.testing.assert_allclose(v0[~av], 20.0)  # humans untouched


def test_bottleneck_episode_reward_is_normalised_outflow(bottleneck_rollout):
    env, _, _, (obs, reward, trunc, exits, buffers, steps) = bottleneck_rollout
    assert bool(trunc[-1]) and not bool(jnp.any(trunc[:-1]))
    assert bool(jnp.all(obs >= 0)) and obs.shape == (env.horizon, 141)
    for t in range(env.horizon):
        expected = count_window(buffers[t], steps[t], 10) * 3600 / 5.0 / 2000.0
        assert float(reward[t]) == pytest.approx(float(expected), rel=1e-5)
    assert float(jnp.sum(reward)) > 0  # vehicles reach the end after the warm-up


def test_gymnasium_checker_passes():
    for name, short in (("merge0-v0", MERGE_SHORT), ("bottleneck0-v0", BOTTLENECK_SHORT)):
        env, params = make(name, **short)
        check_env(GymnasiumEnv(env, params), skip_render_check=True)


def test_no_recompilation_when_only_params_change():
    env, params = make("merge0-v0", **MERGE_SHORT)
    step = jax.jit(env.step)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    action = jnp.zeros(env.max_av)
    step(jax.random.PRNGKey(1), state, action, params)
    other = params.replace(v_des=20.0, headway_weight=0.3,
                           sim=params.sim.replace(noise=0.1, av_accel_max=1.0))
    _, _, r, *_ = step(jax.random.PRNGKey(1), state, action, other)
    assert step._cache_size() == 1 and bool(jnp.isfinite(r))


def test_declared_capabilities():
    for name in ("merge0-v0", "bottleneck2-v0", "ring-v0"):
        env, _ = make(name)
        assert isinstance(env, HasScenario) and isinstance(env, HasHorizon)
        assert fixed_horizon(EpisodeStats(env)) == env.horizon
    assert fixed_horizon(object()) is None


@pytest.mark.parametrize("name, options, field", [
    ("merge0-v0", {"max_av": 0}, "max_av"),
    ("merge1-v0", {"av_fraction": 1.5}, "av_fraction"),
    ("merge2-v0", {"controller": "robot"}, "controller"),
    ("bottleneck0-v0", {"scale": 9}, "scale"),
    ("bottleneck1-v0", {"horizon": 0}, "horizon"),
    ("bottleneck2-v0", {"max_av": 3}, "max_av"),
])
def test_bad_options_are_one_line_errors(name, options, field):
    with pytest.raises(ValidationError) as err:
        make(name, **options)
    assert field in str(err.value) and "\n" not in str(err.value)


def test_bad_params_are_one_line_errors():
    env, params = make("merge0-v0")
    for bad, field in ((params.replace(v_des=-1.0), "v_des"),
                       (params.replace(obs_length_scale=float("nan")), "obs_length_scale")):
        with pytest.raises(ValidationError, match=field):
            env.check_params(bad)
    env, params = make("bottleneck0-v0")
    with pytest.raises(ValidationError, match="min_speed"):
        env.check_params(params.replace(min_speed=30.0))
    with pytest.raises(ValidationError, match="max_speed_change"):
        env.check_params(params.replace(max_speed_change=0.0))
