"""ring-hrl-v0 and highway-hrl-v0: spaces, frame stacking, rewards, slot mapping, no recompiles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trafjax.envs
from trafjax.envs.hrl_traffic import HighwayHRLEnv, RingHRLEnv, observed_gap
from trafjax.sim.state import AV


@pytest.fixture(scope="module")
def ring_env():
    env = RingHRLEnv(warmup_steps=50, horizon=30)
    return env, env.default_params()


@pytest.fixture(scope="module")
def highway_env():
    env = HighwayHRLEnv(warmup_steps=300, horizon=30)
    return env, env.default_params()


def _rollout(env, params, n, action_fn):
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    obs, state = reset(jax.random.PRNGKey(0), params)
    out = [(obs, state, None, None)]
    for i in range(n):
        obs, state, r, term, trunc, info = step(jax.random.PRNGKey(i + 1), state,
                                                action_fn(i), params)
        out.append((obs, state, r, info))
    return out


def test_make_registered():
    for name, cls in (("ring-hrl-v0", RingHRLEnv), ("highway-hrl-v0", HighwayHRLEnv)):
        env, params = trafjax.envs.make(name, warmup_steps=2)
        assert isinstance(env, cls) and env.name == name
        assert name in trafjax.envs.registered()


def test_ring_spaces(ring_env):
    env, p = ring_env
    assert env.observation_space(p).shape == (25,)
    assert env.action_space(p).shape == (1,)
    g = env.goal_space(p)
    assert g.shape == (1,) and float(g.low) == 0.0 and float(g.high) == 10.0
    assert env.goal_indices == (20,)
    assert float(p.sim.av_accel_max) == 0.5 and float(p.sim.av_accel_min) == -0.5
    assert float(p.sim.dt) == pytest.approx(0.2)
    assert float(p.sim.human.a) == pytest.approx(1.3) and float(p.sim.human.b) == 2.0
    assert RingHRLEnv().warmup_steps == 1500 and RingHRLEnv().horizon == 1500
    assert RingHRLEnv().reward_form == "mean_sq"  # the thesis's code (h-baselines)


def test_ring_rollout_frames_and_reward(ring_env):
    env, p = ring_env
    out = _rollout(env, p, 20, lambda i: jnp.array([np.sin(i)], jnp.float32))
    obs0, state0, _, _ = out[0]
    frames0 = np.asarray(obs0).reshape(5, 5)
    assert np.allclose(frames0, frames0[0])  # at reset every frame is the first observation
    assert 220 <= float(state0.length) <= 270
    for (prev, _, _, _), (obs, state, r, _info) in zip(out[:-1], out[1:], strict=True):
        assert np.all(np.isfinite(obs)) and np.isfinite(float(r))
        o, po = np.asarray(obs).reshape(5, 5), np.asarray(prev).reshape(5, 5)
        np.testing.assert_array_equal(o[:-1], po[1:])  # frames shift by one, newest last
        s, i = state.traffic, int(env.av_slots[0])
        f = (i - 1) % 22
        expect = [s.speed[i], s.leader_speed[i], s.gap[i], s.speed[f], s.gap[f]]
        np.testing.assert_allclose(o[-1], np.asarray(expect, np.float32), rtol=1e-6)
        assert float(o[-1, 0]) == float(obs[env.goal_indices[0]])
        v = np.asarray(s.speed, np.float64)
        assert not bool(np.any(s.collided))
        np.testing.assert_allclose(float(r), 0.1 * v.mean() ** 2, rtol=1e-5)  # h-baselines'
    # Ch. 4.9's formula on the same state: 0.1 n mean(v)^2 = 0.1 (sum v)^2 / n
    env2 = RingHRLEnv(warmup_steps=50, horizon=30, reward_form="n_mean_sq")
    v = np.asarray(out[-1][1].traffic.speed, np.float64)
    np.testing.assert_allclose(float(env2.reward(p, out[-1][1].traffic.speed)),
                               0.1 * (v.sum()) ** 2 / 22, rtol=1e-5)
    np.testing.assert_allclose(float(env.reward(p, out[-1][1].traffic.speed)),
                               0.1 * v.mean() ** 2, rtol=1e-5)


def test_ring_action_scaling(ring_env):
    env, p = ring_env
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(3), p)
    i = int(env.av_slots[0])
    for a in (-1.0, 1.0, 0.4):
        _, s, *_ = jax.jit(env.step)(jax.random.PRNGKey(4), state, jnp.array([a]), p)
        # failsafe may only brake harder than the command
        assert float(s.traffic.accel[i]) <= 0.5 * a + 1e-5
        assert float(s.traffic.accel[i]) >= -0.5 - 1e-5 or float(state.traffic.speed[i]) < 0.2


def test_ring_no_recompile(ring_env):
    env, p = ring_env
    traces = []

    def step(key, state, action, params):
        traces.append(1)
        return env.step(key, state, action, params)

    jstep = jax.jit(step)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    a = jnp.zeros(1)
    r1 = jstep(jax.random.PRNGKey(1), state, a, p)[2]
    p2 = p.replace(reward_scale=0.2, length_min=230)
    r2 = jstep(jax.random.PRNGKey(1), state, a, p2)[2]
    assert len(traces) == 1
    np.testing.assert_allclose(float(r2), 2 * float(r1), rtol=1e-5)


def test_highway_spaces(highway_env):
    env, p = highway_env
    assert env.observation_space(p).shape == (75,)
    assert env.action_space(p).shape == (5,)
    g = env.goal_space(p)
    assert g.shape == (5,) and float(g.low) == 0.0 and float(g.high) == 20.0
    assert env.goal_indices == (60, 63, 66, 69, 72)
    road = p.sim.road
    assert float(road.length) == 2800.0 and float(road.inflow_rate) == 2215.0
    assert float(road.inflow_av_fraction) == pytest.approx(1 / 22)
    assert env.scenario.num_initial == 0 and env.scenario.sim.av_controller == "external"


def test_highway_rollout(highway_env):
    env, p = highway_env
    out = _rollout(env, p, 20, lambda i: jnp.full(5, np.cos(i), jnp.float32))
    obs0, s0, _, _ = out[0]
    assert int(s0.traffic.active.sum()) > 20  # vehicles present after the warm-up
    assert np.allclose(np.asarray(obs0).reshape(5, 15), np.asarray(obs0)[:15])
    for (prev, _, _, _), (obs, state, r, _info) in zip(out[:-1], out[1:], strict=True):
        assert np.all(np.isfinite(obs)) and np.isfinite(float(r))
        o, po = np.asarray(obs).reshape(5, 15), np.asarray(prev).reshape(5, 15)
        np.testing.assert_array_equal(o[:-1], po[1:])
        s = state.traffic
        assert int(s.num_inserted) == int(s.num_exited) + int(s.active.sum())  # in = out + present
        # reward: mean speed over [500, 2300] m
        x, v, act = map(np.asarray, (s.position, s.speed, s.active))
        inside = act & (x >= 500) & (x <= 2300)
        expect = v[inside].mean() if inside.any() else 0.0
        np.testing.assert_allclose(float(r), expect, rtol=1e-5)
        # the newest frame holds the most downstream AVs, downstream first, zero padded
        av = act & (np.asarray(s.kind) == AV)
        order = np.flatnonzero(av)[np.argsort(-x[av])][:5]
        feats = o[-1].reshape(5, 3)
        for k, slot in enumerate(order):
            gap = min(float(s.gap[slot]) / 20.0, 5.0)  # the thesis code's gap feature
            np.testing.assert_allclose(feats[k], [v[slot], s.leader_speed[slot], gap], rtol=1e-6)
        assert np.all(feats[len(order):] == 0.0)


def test_highway_padding_and_slots():
    env = HighwayHRLEnv(warmup_steps=150)  # 60 s: ~36 vehicles, 1 AV (every 22nd)
    p = env.default_params()
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    s = state.traffic
    n_av = int(np.sum(np.asarray(s.active) & (np.asarray(s.kind) == AV)))
    assert 0 < n_av < 5
    feats = np.asarray(obs).reshape(5, 5, 3)[-1]
    assert np.all(feats[n_av:] == 0.0) and np.all(feats[:n_av, 0] > 0.0)
    slots, valid = env.controlled(s)
    assert int(valid.sum()) == n_av
    # full braking on controlled AVs is applied to them (and only to valid slots)
    _, s2, *_ = jax.jit(env.step)(jax.random.PRNGKey(1), state, -jnp.ones(5), p)
    for k in range(n_av):
        assert float(s2.traffic.accel[slots[k]]) <= -0.5 + 1e-5
        assert int(s2.traffic.kind[slots[k]]) == AV  # kind restored after the step


def test_highway_no_recompile(highway_env):
    env, p = highway_env
    traces = []

    def step(key, state, action, params):
        traces.append(1)
        return env.step(key, state, action, params)

    jstep = jax.jit(step)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    jstep(jax.random.PRNGKey(1), state, jnp.zeros(5), p)
    p2 = p.replace(sim=p.sim.replace(road=p.sim.road.replace(inflow_rate=1800.0)),
                   control_min=400.0)
    jstep(jax.random.PRNGKey(1), state, jnp.zeros(5), p2)
    assert len(traces) == 1


def test_highway_observed_gap_is_the_thesis_codes_scaled_and_capped_gap():
    # min(gap / 20 m, 5): 10 m -> 0.5, 100 m -> 5 (the cap), the free road's 1e4 m -> 5
    got = np.asarray(observed_gap(jnp.asarray([0.0, 10.0, 60.0, 100.0, 1e4])))
    np.testing.assert_allclose(got, [0.0, 0.5, 3.0, 5.0, 5.0], rtol=1e-6)
