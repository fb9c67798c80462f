"""Simulator invariants under ``jit`` on scenarios built with ``trafjax.sim.scenarios``."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax import data
from trafjax.sim import metrics, models, scenarios
from trafjax.sim.network import virtual_leader, wrap
from trafjax.sim.state import AV
from trafjax.sim.step import rollout, update_leaders

I24_DRIVE = data.i24_drive("2021-03-08-22-35-14_0_4597")

RING_L, RING_N = 260.0, 22
RING_GAP = RING_L / RING_N - scenarios.VEHICLE_LENGTH  # 6.8181818 m


def _ring_v_star(params):
    return models.equilibrium_speed(models.idm_accel, params.human, jnp.float32(RING_GAP))


def _at_uniform_flow(scenario, params, v):
    """Initial ring state moving at speed ``v``; leaders recomputed, since the state caches the
    leader speeds that ``init`` saw (zero, at rest)."""
    state = scenario.init(params)
    state = state.replace(speed=jnp.full_like(state.speed, v))
    return update_leaders(scenario.sim.network, params.road, state)


@pytest.fixture(scope="module")
def wave_ring():
    """All-human 260 m / 22 vehicle ring, noise 0.2 (sqrt_dt), 3000 steps, two seeds."""
    scenario, params = scenarios.ring(RING_N, length=RING_L, noise=0.2, av_controller="human")
    assert scenario.sim.noise_form == "sqrt_dt"
    state = scenario.init(params)
    keys = jax.random.split(jax.random.PRNGKey(42), 2)
    run = jax.jit(jax.vmap(lambda k: rollout(scenario.sim, params, state, k, 3000)))
    final, frames = run(keys)
    return scenario, params, final, frames


# ------------------------------------------------------------------------------ ring


def test_noise_free_ring_stays_at_uniform_flow():
    scenario, params = scenarios.ring(RING_N, length=RING_L, noise=0.0, av_controller="human")
    v_star = float(_ring_v_star(params))
    assert abs(v_star - 4.82) < 0.01
    state = _at_uniform_flow(scenario, params, v_star)
    np.testing.assert_allclose(state.gap, RING_GAP, atol=1e-4)
    final, frames = jax.jit(lambda s: rollout(scenario.sim, params, s, jax.random.PRNGKey(0),
                                              3000))(state)
    dev = np.abs(np.asarray(frames.speed) - v_star).max(axis=1)  # (T,) worst vehicle per step
    mean = np.asarray(frames.speed).mean(axis=1)
    assert np.all(np.abs(mean - v_star) < 0.01), np.abs(mean - v_star).max()
    # Every vehicle stays within 0.01 m/s for the first 2500 steps (measured max 0.004). The
    # uniform flow at this density is string-unstable, so float32 rounding of the positions
    # (ulp(260 m) = 3e-5 m) grows like exp(0.022 t): measured 0.0107 m/s at step 3000, 0.09 at
    # step 4000; it is not a simulator error (a stable 400 m ring below stays within 1e-3).
    assert dev[:2500].max() < 0.01, dev[:2500].max()
    assert dev.max() < 0.03, dev.max()
    assert int(final.num_collisions) == 0


def test_noise_free_stable_ring_stays_at_uniform_flow():
    length = 400.0  # gap 13.18 m: IDM uniform flow at v* = 11.06 m/s is string-stable
    scenario, params = scenarios.ring(RING_N, length=length, noise=0.0, av_controller="human")
    v_star = float(models.equilibrium_speed(models.idm_accel, params.human,
                                            jnp.float32(length / RING_N - 5.0)))
    state = _at_uniform_flow(scenario, params, v_star)
    _, frames = jax.jit(lambda s: rollout(scenario.sim, params, s, jax.random.PRNGKey(0),
                                          3000))(state)
    assert np.abs(np.asarray(frames.speed) - v_star).max() < 1e-3


def test_noisy_human_ring_develops_stop_and_go_waves(wave_ring):
    _, _, final, frames = wave_ring
    speed = np.asarray(frames.speed)  # (seeds, T, N)
    for seed in range(speed.shape[0]):
        last = speed[seed, -1]
        assert last.std() > 1.0, last.std()
        assert last.min() < 1.0, last.min()
        # waves persist over the last 100 s, not a one-off dip
        assert float(metrics.speed_std(frames.speed[seed, -1000:],
                                       frames.active[seed, -1000:])) > 1.0
        # someone is (nearly) stopped in a good share of the steps (measured 33% / 41%) ...
        assert (speed[seed, -1000:].min(axis=1) < 1.0).mean() > 0.2
        # ... while someone else drives well above the uniform-flow speed 4.82 m/s (min 6.1)
        assert speed[seed, -1000:].max(axis=1).min() > 5.5
    # different seeds give different trajectories
    assert not np.allclose(speed[0, -1], speed[1, -1])


def test_ring_invariants(wave_ring):
    _, params, final, frames = wave_ring
    position = np.asarray(frames.position)
    speed = np.asarray(frames.speed)
    assert np.all(np.isfinite(position)) and np.all(np.isfinite(speed))
    assert np.all(np.isfinite(np.asarray(frames.accel)))
    assert int(final.num_collisions.sum()) == 0
    assert not np.asarray(frames.collided).any()
    assert np.asarray(frames.active).all() and np.asarray(frames.active).sum(-1).min() == RING_N
    assert np.all(position >= 0.0) and np.all(position < params.road.length)
    assert np.all(speed >= 0.0)
    assert np.all(np.asarray(final.gap) > 0.0)
    # the slot order is the road order: every vehicle keeps the same leader, so the sum of the
    # gaps plus the vehicle lengths is the ring length
    np.testing.assert_allclose(np.asarray(final.gap).sum(-1) + RING_N * 5.0, RING_L, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(final.time), 300.0, rtol=1e-4)


# ------------------------------------------------------------------------- open road


def test_open_road_conserves_vehicles():
    scenario, params = scenarios.open_road(num_slots=150, av_controller="human")
    state = scenario.init(params)
    assert int(state.active.sum()) == 0
    run = jax.jit(lambda s, k: rollout(scenario.sim, params, s, k, 1500))
    checked = []
    for i in range(2):  # 2 x 1500 steps, the second call reuses the compiled rollout
        state, frames = run(state, jax.random.PRNGKey(i))
        assert int(state.num_inserted) == int(state.num_exited) + int(state.active.sum())
        assert int(state.num_collisions) == 0 and not np.asarray(frames.collided).any()
        for arr in (frames.position, frames.speed, frames.accel):
            assert np.all(np.isfinite(np.asarray(arr)))
        active = np.asarray(frames.active)
        pos = np.asarray(frames.position)
        assert np.all(pos[active] >= 0.0) and np.all(pos[active] <= params.road.length)
        assert np.all(np.asarray(frames.speed)[active] >= 0.0)
        # inactive slots do not move
        assert np.all(np.asarray(frames.speed)[~active] == 0.0)
        checked.append((int(state.num_inserted), int(state.num_exited)))
    assert run._cache_size() == 1
    inserted, exited = checked[-1]
    assert inserted > 100 and exited > 0
    assert checked[1][0] > checked[0][0] and checked[1][1] > checked[0][1]


# -------------------------------------------------------------------- recompilation


def test_no_recompilation_when_only_params_change():
    scenario, params = scenarios.ring(RING_N, num_av=1, noise=0.2, av_controller="follower_stopper")
    traces = []

    def run(p, s, key):
        traces.append(1)
        final, frames = rollout(scenario.sim, p, s, key, 50)
        return final, frames.speed.mean()

    run = jax.jit(run)
    key = jax.random.PRNGKey(0)
    _, v1 = run(params, scenario.init(params), key)
    p_noise = params.replace(noise=0.1)
    _, v2 = run(p_noise, scenario.init(p_noise), key)
    p_len = params.replace(road=params.road.replace(length=230.0))
    _, v3 = run(p_len, scenario.init(p_len), key)
    p_idm = params.replace(human=params.human.replace(T=1.5, v0=25.0))
    _, v4 = run(p_idm, scenario.init(p_idm), key)
    assert len(traces) == 1
    assert run._cache_size() == 1
    # the parameters really reached the compiled program
    values = [float(v) for v in (v1, v2, v3, v4)]
    assert len(set(values)) == 4, values


def test_vmap_over_params_is_domain_randomisation():
    scenario, params = scenarios.ring(RING_N, noise=0.0, av_controller="human")
    lengths = jnp.array([230.0, 260.0, 290.0])
    batch = jax.vmap(lambda length: params.replace(road=params.road.replace(length=length)))(
        lengths
    )

    def run(p):
        final, frames = rollout(scenario.sim, p, scenario.init(p), jax.random.PRNGKey(0), 300)
        return final.position.max(), frames.speed.mean()

    max_pos, mean_speed = jax.jit(jax.vmap(run))(batch)
    assert np.all(np.asarray(max_pos) < np.asarray(lengths))
    assert np.all(np.diff(np.asarray(mean_speed)) > 0)  # more room, faster


# ------------------------------------------------------------------ differentiability


def _grad_ring():
    scenario, params = scenarios.ring(
        RING_N, num_av=1, noise=0.0, av_controller="external", av_failsafe=False
    )
    v_star = _ring_v_star(params)
    key = jax.random.PRNGKey(0)

    def init(p):
        return _at_uniform_flow(scenario, p, v_star)

    def mean_speed_of_actions(actions):
        _, frames = rollout(scenario.sim, params, init(params), key, 100, actions)
        return frames.speed.mean()

    def mean_speed_of_T(T):
        p = params.replace(human=params.human.replace(T=T))
        _, frames = rollout(scenario.sim, p, init(p), key, 100, jnp.zeros(100))
        return frames.speed.mean()

    return scenario, params, mean_speed_of_actions, mean_speed_of_T


def test_gradient_wrt_av_actions():
    scenario, params, f, _ = _grad_ring()
    assert int((scenario.init(params).kind == AV).sum()) == 1
    actions = 0.3 * jax.random.uniform(jax.random.PRNGKey(1), (100,), minval=-1.0, maxval=1.0)
    f_jit, g = jax.jit(f), jax.jit(jax.grad(f))(actions)
    assert g.shape == (100,) and np.all(np.isfinite(np.asarray(g)))
    # accelerating the AV raises the mean speed; earlier actions matter more
    assert np.all(np.asarray(g) > 0.0)
    assert float(g[0]) > float(g[50]) > float(g[-1])
    # the last action only changes the AV's last recorded speed, by dt: d mean/d a_99 = dt/(T N)
    assert float(g[-1]) == pytest.approx(0.1 / (100 * RING_N), rel=1e-3)
    # central finite difference along a random direction (entries ~ N(0, 1))
    d = jax.random.normal(jax.random.PRNGKey(2), (100,))
    eps = 1e-2
    fd = (float(f_jit(actions + eps * d)) - float(f_jit(actions - eps * d))) / (2 * eps)
    assert float(g @ d) == pytest.approx(fd, rel=5e-2)


def test_gradient_wrt_idm_time_headway():
    _, _, _, f = _grad_ring()
    g = float(jax.jit(jax.grad(f))(1.0))
    assert np.isfinite(g)
    assert g < 0.0  # a longer desired headway slows the whole ring
    eps = 1e-2
    f_jit = jax.jit(f)
    fd = (float(f_jit(1.0 + eps)) - float(f_jit(1.0 - eps))) / (2 * eps)
    assert g == pytest.approx(fd, rel=5e-2)


# --------------------------------------------------------------------------- platoon


@pytest.mark.parametrize("controller", ["human", "follower_stopper", "pi_saturation"])
def test_platoon_follows_i24_leader(controller):
    trajectory = scenarios.load_i24_trajectory(I24_DRIVE)
    scenario, params = scenarios.platoon(trajectory, num_vehicles=25, num_av=1,
                                         av_controller=controller)
    state = scenario.init(params)
    assert int((state.kind == AV).sum()) == 1
    # starts at the IDM equilibrium gap for the leader's initial speed, every gap the same
    v0 = float(trajectory["speed"][0])
    gap0 = np.asarray(state.gap)
    np.testing.assert_allclose(gap0, gap0[-1], rtol=1e-4)
    assert abs(float(models.idm_accel(params.human, v0, v0, gap0[-1]))) < 1e-3

    final, frames = jax.jit(lambda s: rollout(scenario.sim, params, s, jax.random.PRNGKey(0),
                                              600))(state)
    assert int(final.num_collisions) == 0 and not np.asarray(frames.collided).any()
    assert np.all(np.isfinite(np.asarray(frames.position)))
    assert np.all(np.asarray(frames.active))
    # front vehicle (slot N-1) behind the replayed leader at every step
    x_lead, _ = jax.vmap(lambda t: virtual_leader(params.road, t))(frames.time)
    front_gap = np.asarray(x_lead) - params.road.leader_length - np.asarray(frames.position[:, -1])
    assert np.all(front_gap > 0.0), front_gap.min()
    # road order is kept: every follower behind its leader
    pos = np.asarray(frames.position)
    assert np.all(pos[:, 1:] - pos[:, :-1] > 5.0)
    # the platoon keeps moving with the leader (the drive is at highway speed)
    assert float(np.asarray(frames.speed).mean()) > 10.0


@pytest.mark.parametrize("length", [260.0, 402.67, 2400.0, 0.5])
def test_wrap_is_jnp_mod_bit_for_bit_on_two_laps_either_side(length):
    """``network.wrap`` (no fmod call) gives ``jnp.mod``'s float32 bits on [-2 L, 2 L), the
    range of ring positions and of differences of two positions, ends and near-ends included;
    only an exact negative multiple of L differs, by the sign of zero."""
    L = np.float32(length)
    grid = np.linspace(-2 * L, 2 * L, 200_001, dtype=np.float32)[:-1]
    edges = np.array([np.nextafter(np.float32(e), np.float32(t))
                      for e in (-2 * L, -L, L, 2 * L) for t in (-np.inf, np.inf)])
    tiny = np.finfo(np.float32).tiny  # the smallest normal (XLA:CPU flushes subnormals)
    x = jnp.asarray(np.concatenate([grid, edges[(edges >= -2 * L) & (edges < 2 * L)],
                                    np.float32([-L, -tiny, 0.0, tiny, L])]))
    ours, ref = np.asarray(jax.jit(wrap)(x, L)), np.asarray(jnp.mod(x, L))
    np.testing.assert_array_equal(ours, ref)  # equal as numbers (-0 == +0)
    differ = ours.view(np.int32) != ref.view(np.int32)
    assert np.all(ref[differ] == 0.0) and np.all(np.signbit(ref[differ]))
    assert np.all((ours >= 0.0) & (ours <= L))
