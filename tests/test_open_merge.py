"""Ch. 7's open merge (open-merge-v0) and perturbed ring (perturbed-ring-v0): the AV spacing of
each penetration, observation shape and padding, the reward against a hand computation, rows
only inside the ring's controlled region, the perturbation, conservation and no NaN under jit,
the Gymnasium checker, and the TRPO warm start from a run folder."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from experiment_files import TINY_TRPO_RING
from gymnasium.utils.env_checker import check_env

from trafjax import experiments, runner
from trafjax.envs import make
from trafjax.envs.gym import GymnasiumEnv
from trafjax.envs.perturbed_ring import perturbed_slot
from trafjax.sim.inflow import inflow_is_av
from trafjax.sim.state import AV, NO_LEADER

MERGE_SHORT = {"horizon": 30, "warmup_steps": 400}  # 80 s of warm-up: AVs are on the road
RING_SHORT = {"horizon": 40, "warmup_steps": 100}


def rollout(env, params, action):
    """A jitted episode of ``env.horizon`` steps at a constant ``action`` -> per-step outputs."""

    def run(key):
        _, state = env.reset(key, params)

        def body(s, k):
            o, s, r, te, tr, info = env.step(k, s, action, params)
            return s, (o, s, r, te, tr, info)

        return jax.lax.scan(body, state, jax.random.split(key, env.horizon))[1]

    return jax.jit(run)(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def merge():
    env, params = make("open-merge-v0", **MERGE_SHORT)
    return env, params, rollout(env, params, jnp.full(env.max_av, 0.3))


@pytest.fixture(scope="module")
def ring():
    env, params = make("perturbed-ring-v0", **RING_SHORT)
    return env, params, rollout(env, params, jnp.full(env.max_av, 0.3))


@pytest.mark.parametrize("percent, every", [(10.0, 10), (5.0, 20), (2.5, 40)])
def test_every_100_over_p_th_vehicle_is_an_av(percent, every):
    k = np.arange(1, 401)
    is_av = np.asarray(inflow_is_av(k, percent / 100.0))
    np.testing.assert_array_equal(np.flatnonzero(is_av) + 1, np.arange(every, 401, every))
    assert not np.asarray(inflow_is_av(k, 0.0)).any()


def test_open_merge_static_config():
    env, params = make("open-merge-v0")
    assert (env.sub_steps, env.horizon, env.max_av) == (5, 600, 5)
    assert float(params.sim.dt) == pytest.approx(0.2)
    assert env.sub_steps * float(params.sim.dt) == pytest.approx(1.0)  # an action every 1 s
    assert (params.v_des, params.headway_min, params.headway_weight) == (25.0, 1.0, 0.1)
    assert float(params.sim.av_accel_min) == -1.5 and float(params.sim.av_accel_max) == 1.5
    for p in (0.0, 0.025, 0.05):
        _, other = make("open-merge-v0", av_fraction=p)
        assert float(other.sim.road.inflow_av_fraction) == pytest.approx(p)


def test_merge_obs_padding_and_avs_on_main_road(merge):
    env, _, (obs, states, reward, term, trunc, info) = merge
    assert obs.shape == (env.horizon, 5 * env.max_av) and obs.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(reward >= 0))
    mask = np.asarray(info["av_mask"])
    assert mask.any() and not mask.all()  # 10% of ~30 vehicles: some rows padded
    rows = np.asarray(obs).reshape(env.horizon, env.max_av, 5)
    assert np.all(rows[~mask] == 0.0)
    t = states.traffic
    av = np.asarray(t.active & (t.kind == AV))
    on_ramp = np.asarray(t.lane == 0) & (np.asarray(t.position) < 600.0)
    assert not np.any(av & on_ramp)  # AVs only on the main road
    # about one in ten of the main road's vehicles is an AV
    main = np.asarray(t.active) & ~on_ramp
    assert 0.04 < av.sum() / main.sum() < 0.16


def test_merge_reward_by_hand(merge):
    env, params, (_, states, reward, *_) = merge
    for i in (5, env.horizon - 1):
        s = jax.tree.map(lambda x, i=i: np.asarray(x[i]), states)
        t = s.traffic
        v = t.speed[t.active]
        r_v = max(25.0 * np.sqrt(len(v)) - np.sqrt(np.sum((v - 25.0) ** 2)), 0.0) / (
            25.0 * np.sqrt(len(v)))
        penalty = 0.0
        for slot in s.rows[s.rows < t.active.shape[0]]:
            if t.leader[slot] != NO_LEADER and t.speed[slot] > 0:
                penalty += max(1.0 - t.gap[slot] / t.speed[slot], 0.0)
        assert float(reward[i]) == pytest.approx(max(r_v - 0.1 * penalty, 0.0), rel=1e-4,
                                                 abs=1e-6)


def test_merge_conserves_and_stays_finite(merge):
    env, _, (_, states, _, term, trunc, _) = merge
    t = states.traffic
    waiting = jnp.sum(t.entry.waiting, axis=-1)
    np.testing.assert_array_equal(t.entry.arrived, t.num_inserted + waiting)
    np.testing.assert_array_equal(t.num_inserted, t.num_exited + jnp.sum(t.active, axis=-1))
    assert not bool(jnp.any(term)) and bool(trunc[-1]) and not bool(jnp.any(trunc[:-1]))
    assert int(t.num_collisions[-1]) == 0 and not bool(jnp.any(t.invalid))
    assert bool(jnp.all(jnp.isfinite(t.speed))) and bool(jnp.all(jnp.isfinite(t.position)))


def test_ring_rows_only_in_controlled_region(ring):
    env, params, (obs, states, reward, term, _, info) = ring
    assert obs.shape == (env.horizon, 25) and not bool(jnp.any(term))
    t = states.traffic
    assert np.all(np.asarray(jnp.sum(t.active, axis=-1)) == 50)
    assert int(jnp.sum(t.kind[0] == AV)) == 5  # 10% of 50
    rows, mask = np.asarray(states.rows), np.asarray(info["av_mask"])
    pos = np.asarray(t.position)
    for i in range(env.horizon):
        held = rows[i][mask[i]]
        assert np.all(pos[i, held] < 700.0)
        inside = np.asarray(t.kind[i] == AV) & (pos[i] < 700.0)
        assert mask[i].sum() == min(env.max_av, inside.sum())
    assert mask.any() and bool(jnp.all(jnp.isfinite(obs))) and int(t.num_collisions[-1]) == 0


def test_perturbation_by_hand():
    env, params = make("perturbed-ring-v0")
    traffic = env.scenario.init(params.sim)
    traffic = traffic.replace(position=jnp.linspace(0.0, 1372.0, 50).at[3].set(598.0))
    # on at 0-3 s of each 36 s period; the vehicle nearest 600 m is slot 3 (598 m)
    assert int(perturbed_slot(traffic, 1400.0, params, jnp.float32(72.0))) == 3
    assert int(perturbed_slot(traffic, 1400.0, params, jnp.float32(38.0))) == 3
    assert int(perturbed_slot(traffic, 1400.0, params, jnp.float32(40.0))) == 50
    wrapped = params.replace(perturb_position=1399.0)  # nearest across the wrap: slot 0 (0 m)
    assert int(perturbed_slot(traffic, 1400.0, wrapped, jnp.float32(0.0))) == 0


def test_perturbed_vehicle_brakes(ring):
    env, params, (_, states, *_) = ring
    first = jax.tree.map(lambda x: x[0], states)  # after the first action (t = 1)
    state = first.replace(t=jnp.zeros((), jnp.int32))  # perturbation on at t = 0
    traffic, accel = env.control(params, state, jnp.zeros(env.max_av))
    slot = int(perturbed_slot(state.traffic, 1400.0, params, jnp.float32(0.0)))
    assert slot < 50 and float(accel[slot]) == -1.5 and int(traffic.controller[slot]) == 1


def test_gymnasium_checker_passes():
    for name, short in (("open-merge-v0", MERGE_SHORT), ("perturbed-ring-v0", RING_SHORT)):
        env, params = make(name, **short)
        check_env(GymnasiumEnv(env, params), skip_render_check=True)


def test_trpo_warm_start_from_a_run(tmp_path):
    """``init_policy``: every seed of a new TRPO run starts from the final policy of one seed of
    an earlier run; a policy of another shape and a seed the run lacks are refused."""
    path = tmp_path / "tiny_trpo.toml"
    path.write_text(TINY_TRPO_RING)
    source = tmp_path / "source"
    _, trained = runner.train(experiments.load(str(path)), source, progress=False)
    warm = runner.build(experiments.load(str(path), [f"init_policy={source}",
                                                     "init_policy_seed=1"]))
    start = warm.init_states()
    for a, b in zip(jax.tree.leaves(start.policy), jax.tree.leaves(trained.policy), strict=True):
        for seed in range(2):
            np.testing.assert_array_equal(a[seed], b[1])
    with pytest.raises(ValueError, match="does not fit"):
        runner.build(experiments.load(str(path), [f"init_policy={source}",
                                                  "policy_hidden=[16]"]))
    with pytest.raises(ValueError, match="not a seed"):
        runner.build(experiments.load(str(path), [f"init_policy={source}",
                                                  "init_policy_seed=2"]))
