"""i210-imitation-v0 (thesis Ch. 5) on a small two-lane road: spaces, the agent mask (AVs only),
the expert's labels against hand-computed eq. 5.3 values, invariants of expert steps under jit
(finite, no collision, AVs keep their lane) and no recompilation when the params change."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.envs.expert import ExpertEnv
from trafjax.envs.i210 import I210ImitationEnv
from trafjax.sim.state import AV
from trafjax.validation import ValidationError

SMALL = {"num_lanes": 2, "length": 600.0, "slow_length": 100.0, "num_slots": 120, "max_av": 8,
         "av_fraction": 0.1, "warmup_steps": 150, "horizon": 20, "count_at": 400.0}
STEPS = 12


@pytest.fixture(scope="module")
def episode():
    """(env, params, state after reset, states after each of STEPS expert steps, infos)."""
    env = I210ImitationEnv(controller="expert", **SMALL)
    params = env.default_params()

    def run(key):
        _, state = env.reset(key, params)
        zero = jnp.zeros(env.action_space(params).shape)

        def body(s, k):
            _, s, _, _, _, info = env.step(k, s, zero, params)
            return s, (s, info)

        return state, jax.lax.scan(body, state, jax.random.split(key, STEPS))[1]

    start, (states, infos) = jax.jit(run)(jax.random.PRNGKey(3))
    return env, params, start, states, infos


def test_spaces_and_bad_options():
    env = I210ImitationEnv(**SMALL)
    params = env.default_params()
    assert isinstance(env, ExpertEnv)
    assert env.observation_space(params).shape == (8, 15)
    space = env.action_space(params)
    assert space.shape == (8, 1) and (float(space.low), float(space.high)) == (-3.0, 1.0)
    assert I210ImitationEnv(**{**SMALL, "temporal": False}).obs_dim == 3
    with pytest.raises(ValidationError, match="count_at"):
        I210ImitationEnv(**{**SMALL, "count_at": 700.0})
    with pytest.raises(ValidationError, match="inflow_max"):
        env.check_params(params.replace(inflow_max=1800.0))


def test_reset_draws_the_grid_and_rows_are_the_avs(episode):
    env, params, start, states, _ = episode
    inflow, downstream = (float(x) for x in start.drawn)
    assert 1900.0 <= inflow <= 2300.0 and inflow % 50.0 == 0.0
    assert downstream in (5.0, 6.0, 7.0)
    s = start.traffic
    assert int(jnp.sum(s.active)) > 20  # the warm-up filled the road
    slots, valid = env.rows(start, params)
    mask = env.agent_mask(start, params)
    num_avs = int(jnp.sum(s.active & (s.kind == AV)))
    assert num_avs >= 2 and int(jnp.sum(mask)) == min(num_avs, env.max_av)
    assert bool(jnp.all(jnp.where(mask, (s.kind[slots] == AV) & s.active[slots], True)))
    pos = np.asarray(s.position[slots])[np.asarray(mask)]
    assert np.all(np.diff(pos) <= 0)  # front first
    obs = env.observe(params, start)
    assert bool(jnp.all(jnp.where(mask[:, None], True, obs == 0.0)))


def test_expert_labels_are_eq_5_3(episode):
    """U = 6 m/s everywhere ahead; rows set to hand-picked (v, v_lead, gap): free region
    v_cmd = U + 0.001 (gap - 6)^2, then clip((v_cmd - v) / 0.4, -3, 1)."""
    env, params, start, _, _ = episode
    slots, valid = env.rows(start, params)
    cases = np.array([[10.0, 10.0, 26.0], [6.0, 6.0, 16.0], [6.0, 6.0, 36.0], [8.0, 2.0, 5.0]])
    k = min(len(cases), int(valid.sum()))
    t = start.traffic
    picked = slots[:k]
    traffic = t.replace(speed=t.speed.at[picked].set(cases[:k, 0]),
                        leader_speed=t.leader_speed.at[picked].set(cases[:k, 1]),
                        gap=t.gap.at[picked].set(cases[:k, 2]))
    state = start.replace(traffic=traffic, segment_speed=jnp.full_like(start.segment_speed, 6.0))
    label = np.asarray(env.expert_action(state, params))[:, 0]
    # (6.4 - 10) / 0.4 -> -3; (6.1 - 6) / 0.4 = 0.25; (6.9 - 6) / 0.4 -> 1;
    # gap 5 <= dx1 = 4.5 + 36 / 3 = 16.5: v_cmd 0 -> -3
    expected = np.array([-3.0, 0.25, 1.0, -3.0])[:k]
    np.testing.assert_allclose(label[:k], expected, atol=1e-4)
    assert np.all(label[~np.asarray(valid)] == 0.0)


def test_expert_steps_keep_invariants(episode):
    env, params, start, states, infos = episode
    s = states.traffic
    assert bool(jnp.all(jnp.isfinite(jnp.where(s.active, s.position, 0.0))))
    assert int(jnp.max(infos["collisions"])) == 0 and not bool(jnp.any(s.invalid))
    was_av = start.traffic.active & (start.traffic.kind == AV)
    still = was_av & s.active[-1]
    assert bool(jnp.all(jnp.where(still, s.lane[-1] == start.traffic.lane, True)))  # lane kept
    assert bool(jnp.all(infos["abs_accel"] >= 0.0)) and int(jnp.min(infos["vehicles"])) > 0
    assert infos["crossings"].shape == (STEPS, 1)


def test_no_recompilation_when_params_change(episode):
    env, params, start, _, _ = episode
    env = dataclasses.replace(env, controller="policy")
    step = jax.jit(env.step)
    action = jnp.zeros(env.action_space(params).shape)
    key = jax.random.PRNGKey(0)
    step(key, start, action, params)
    changed = params.replace(
        inflow_min=2000.0, segment_refresh=4.0,
        sim=params.sim.replace(road=params.sim.road.replace(inflow_av_fraction=0.025)),
        obs=params.obs.replace(follower_stopper=params.obs.follower_stopper.replace(c=0.0)))
    step(key, start, action, changed)
    assert step._cache_size() == 1


def test_warm_bank_covers_the_grid_and_resets_start_from_it():
    """``warm_bank`` = 1 on a two-pair grid: the bank holds one warm-up per pair, each equal to
    the warm-up of that pair, and a reset starts from one of the bank's states."""
    env = I210ImitationEnv(controller="expert", warm_bank=1, **{**SMALL, "warmup_steps": 40})
    params = env.default_params().replace(inflow_min=2000.0, inflow_max=2050.0,
                                          downstream_min=6.0, downstream_max=6.0)
    assert env.default_params().warm is None
    bank = env.prepare_params(params).warm
    np.testing.assert_array_equal(np.asarray(bank.drawn), [[2000.0, 6.0], [2050.0, 6.0]])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    again = jax.jit(env.warm_up)(params, bank.drawn[1], keys[1])
    np.testing.assert_array_equal(np.asarray(again.position), np.asarray(bank.traffic.position[1]))
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(5), params.replace(warm=bank))
    i = int(np.flatnonzero(np.asarray(bank.drawn[:, 0]) == float(state.drawn[0]))[0])
    np.testing.assert_array_equal(np.asarray(state.traffic.position),
                                  np.asarray(bank.traffic.position[i]))
    assert int(jnp.sum(state.traffic.active)) > 5
