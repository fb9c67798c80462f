"""Brax ant tasks: API invariants, walls, apples and bombs, goal indices, vmapped rollouts.

Each task is compiled once (``jit(vmap(reset))``, ``jit(vmap(step))`` on a batch of 2) and the
tests share those programs, so the file stays within about a minute on 2 CPU cores.
"""

import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mujoco.mjx")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import trafjax  # noqa: E402
from trafjax.ant.envs import GOAL_RANGE  # noqa: E402
from trafjax.ant.walls import MAZE_CELL, MAZE_LAYOUT, layout_boxes, push_out  # noqa: E402

BATCH = 2
NAMES = ("ant-maze-v0", "ant-four-rooms-v0", "ant-gather-v0")


@functools.cache
def compiled(name):
    """(env, params, batched reset, batched step), jitted once per task."""
    env, params = trafjax.envs.make(name)
    reset = jax.jit(lambda key, p: jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(key, BATCH), p))
    step = jax.jit(lambda key, s, a, p: jax.vmap(env.step, in_axes=(0, 0, 0, None))(
        jax.random.split(key, BATCH), s, a, p))
    return env, params, reset, step


def set_torso(env, pstate, q_entries=None, qd_entries=None):
    """Batched pipeline state with some torso qpos / qvel entries replaced (mjx: q and qpos)."""
    q, qd = pstate.q, pstate.qd
    for i, v in (q_entries or {}).items():
        q = q.at[:, i].set(v)
    for i, v in (qd_entries or {}).items():
        qd = qd.at[:, i].set(v)
    assert env.pipeline == "mjx"
    return pstate.replace(q=q, qpos=q, qd=qd, qvel=qd)


@pytest.mark.parametrize("name", NAMES)
def test_api_rollout_under_vmap(name):
    env, params, reset, step = compiled(name)
    obs_dim = env.observation_space(params).shape[0]
    obs, state = reset(jax.random.key(0), params)
    assert obs.shape == (BATCH, obs_dim) and obs.dtype == jnp.float32
    assert env.action_space(params).shape == (8,)
    key = jax.random.key(1)
    for t in range(1, 11):
        key, k_act, k_step = jax.random.split(key, 3)
        action = jax.random.uniform(k_act, (BATCH, 8), minval=-30.0, maxval=30.0)
        obs, state, reward, terminated, truncated, info = step(k_step, state, action, params)
        assert obs.shape == (BATCH, obs_dim) and reward.shape == (BATCH,)
        assert terminated.dtype == jnp.bool_ and truncated.dtype == jnp.bool_
        assert bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(jnp.isfinite(reward)))
        np.testing.assert_array_equal(state.t, t)
    # the observation leads with qpos (15) and qvel (14) of the physics state
    np.testing.assert_allclose(obs[:, :15], state.physics.q, atol=1e-6)
    np.testing.assert_allclose(obs[:, 15:29], state.physics.qd, atol=1e-6)
    assert not bool(jnp.any(truncated))
    assert step._cache_size() == 1  # no recompilation across steps


def test_a_nan_action_never_reaches_the_physics():
    """A NaN action is read as 0 before the physics sees it (``envs.base.finite_action``; moved
    here from test_validation to run on this file's compiled programs)."""
    env, params, reset, step = compiled("ant-maze-v0")
    _, state = reset(jax.random.key(0), params)
    obs_nan, *_ = step(jax.random.key(1), state, jnp.full((BATCH, 8), jnp.nan), params)
    obs_zero, *_ = step(jax.random.key(1), state, jnp.zeros((BATCH, 8)), params)
    assert np.all(np.isfinite(obs_nan))
    np.testing.assert_array_equal(obs_nan, obs_zero)


def test_truncation_at_horizon():
    env, params, reset, step = compiled("ant-maze-v0")
    _, state = reset(jax.random.key(0), params)
    state = state.replace(t=jnp.full(BATCH, env.horizon - 1, jnp.int32))
    *_, terminated, truncated, _ = step(jax.random.key(1), state, jnp.zeros((BATCH, 8)), params)
    assert env.horizon == 500
    assert bool(jnp.all(truncated)) and not bool(jnp.any(terminated))


@pytest.mark.parametrize("name", NAMES)
def test_goal_indices_and_ranges(name):
    env, params, _, _ = compiled(name)
    assert env.goal_indices == tuple(range(15))
    space = env.goal_space(params)
    expected = [10, 10, 0.5, 1, 1, 1, 1, 0.5, 0.3, 0.5, 0.3, 0.5, 0.3, 0.5, 0.3]
    np.testing.assert_allclose(space.high, expected)
    np.testing.assert_allclose(space.low, -np.asarray(expected))
    np.testing.assert_allclose(GOAL_RANGE, expected)
    assert space.shape == (15,)


def test_navigation_goals_and_reward():
    env, params, reset, step = compiled("ant-maze-v0")
    obs, state = reset(jax.random.key(3), params)
    # training goals: uniform in [-4, 20]^2, appended to the observation
    assert bool(jnp.all((state.goal >= -4) & (state.goal <= 20)))
    np.testing.assert_allclose(obs[:, -2:], state.goal)
    # an evaluation goal is a traced choice: same program, goal (16, 16)
    obs, state = reset(jax.random.key(3), env.with_goal(params, 1))
    np.testing.assert_allclose(state.goal, [[16.0, 16.0]] * BATCH)
    obs, state, reward, *_, info = step(jax.random.key(4), state, jnp.zeros((BATCH, 8)),
                                        env.with_goal(params, 1))
    distance = jnp.linalg.norm(state.physics.q[:, :2] - 16.0, axis=-1)
    np.testing.assert_allclose(reward, -0.1 * distance, rtol=1e-5)
    assert not bool(jnp.any(info["success"]))
    assert reset._cache_size() == 1

    env4, params4, reset4, _ = compiled("ant-four-rooms-v0")
    _, state = reset4(jax.random.key(5), params4)
    corners = np.asarray(env4.eval_goals)
    for g in np.asarray(state.goal):
        assert np.min(np.abs(corners - g).sum(-1)) == 0.0


def test_ant_driven_into_walls_stays_out():
    """Torso shot at 20 m/s into the maze's top wall (y = 4) and left wall (x = -4)."""
    env, params, reset, step = compiled("ant-maze-v0")
    _, state = reset(jax.random.key(0), params)
    r = params.wall_radius
    # qvel entry -> value per env: env 0 moves +y at 20 m/s, env 1 moves -x at 20 m/s
    vel = {0: jnp.array([0.0, -20.0]), 1: jnp.array([20.0, 0.0])}
    for _ in range(8):
        physics = set_torso(env, state.physics, qd_entries=vel)
        state = state.replace(physics=physics)
        _, state, *_ = step(jax.random.key(1), state, jnp.zeros((BATCH, 8)), params)
        x, y = np.asarray(state.physics.q[:, 0]), np.asarray(state.physics.q[:, 1])
        assert y[0] <= 4.0 - r + 1e-4 and x[1] >= -4.0 + r - 1e-4
    assert y[0] > 4.0 - r - 0.3 and x[1] < -4.0 + r + 0.3  # it did reach the walls
    # no velocity left into the wall after the contact
    assert state.physics.qd[0, 1] <= 1e-6 and state.physics.qd[1, 0] >= -1e-6


def test_push_out_cases():
    boxes = layout_boxes(MAZE_LAYOUT, MAZE_CELL)
    assert len(boxes) == 6
    # inside a wall: leaves through the nearest face, velocity into it removed
    xy, v, hit = push_out(jnp.array([1.0, 4.5]), jnp.array([1.0, 3.0]), boxes, 0.25)
    np.testing.assert_allclose(xy, [1.0, 3.75], atol=1e-6)
    np.testing.assert_allclose(v, [1.0, 0.0], atol=1e-6)
    assert bool(hit)
    # free space: untouched, moving away from a wall keeps its velocity
    xy, v, hit = push_out(jnp.array([1.0, 3.8]), jnp.array([0.0, -2.0]), boxes, 0.25)
    np.testing.assert_allclose(xy, [1.0, 3.75], atol=1e-6)
    np.testing.assert_allclose(v, [0.0, -2.0])
    xy, v, hit = push_out(jnp.array([1.0, 1.0]), jnp.array([0.0, 2.0]), boxes, 0.25)
    np.testing.assert_allclose(xy, [1.0, 1.0])
    assert not bool(hit)
    # a convex corner (x = 12, y = 4 of the inner wall) pushes along the diagonal
    xy, _, _ = push_out(jnp.array([12.1, 3.9]), jnp.zeros(2), boxes, 0.25)
    np.testing.assert_allclose(jnp.linalg.norm(xy - jnp.array([12.0, 4.0])), 0.25, rtol=1e-5)


def test_apple_and_bomb_collected_once():
    """Env 0 has an apple and env 1 a bomb 0.5 m away; every other object is already caught, so
    catching it also ends the episode."""
    env, params, reset, step = compiled("ant-gather-v0")
    _, state = reset(jax.random.key(0), params)
    xy = state.physics.q[:, :2]
    apple, bomb = 0, env.num_apples
    objects = jnp.full_like(state.objects, 100.0)
    objects = objects.at[0, apple].set(xy[0] + jnp.array([0.5, 0.0]))
    objects = objects.at[1, bomb].set(xy[1] + jnp.array([0.0, 0.5]))
    collected = jnp.ones_like(state.collected).at[0, apple].set(False).at[1, bomb].set(False)
    state = state.replace(objects=objects, collected=collected)
    zero = jnp.zeros((BATCH, 8))
    _, state, reward, terminated, _, info = step(jax.random.key(1), state, zero, params)
    np.testing.assert_allclose(reward, [1.0, -1.0])
    assert bool(jnp.all(terminated))
    np.testing.assert_array_equal(info["apples"], [env.num_apples] * BATCH)
    np.testing.assert_array_equal(info["bombs"], [env.num_bombs] * BATCH)
    _, state, reward, *_ = step(jax.random.key(2), state, zero, params)
    np.testing.assert_allclose(reward, [0.0, 0.0])


def test_gather_objects_and_sensors():
    env, params, reset, step = compiled("ant-gather-v0")
    obs, state = reset(jax.random.key(7), params)
    objects = np.asarray(state.objects)
    assert objects.shape == (BATCH, 16, 2)
    for obj in objects:
        assert len({tuple(p) for p in obj}) == 16  # distinct cells
        assert np.all(obj % 2 == 0) and obj.min() >= -10 and obj.max() <= 8
        assert np.all(np.linalg.norm(obj, axis=-1) >= 2.0)
    # one apple 3 m straight ahead of an ant facing +x: intensity 0.5 in the middle bin
    q = jnp.asarray(np.r_[0.0, 0.0, 0.55, 1.0, 0.0, 0.0, 0.0, np.zeros(8)], jnp.float32)
    objs = jnp.full((16, 2), 100.0).at[0].set(jnp.array([3.0, 0.0]))
    readings = env.sensors(q, objs, jnp.zeros(16, bool), params)
    expected = np.zeros(20)
    expected[5] = 0.5  # bin of bearing 0 in [-pi, pi) split in 10
    np.testing.assert_allclose(readings, expected, atol=1e-6)
    # a bomb behind (bearing pi wraps to -pi: first bomb bin)
    objs = objs.at[env.num_apples].set(jnp.array([-3.0, 0.0]))
    readings = env.sensors(q, objs, jnp.zeros(16, bool), params)
    assert readings[10] == pytest.approx(0.5, abs=1e-5)
    assert obs.shape == (BATCH, 49)


def test_falling_terminates_with_zero_reward():
    env, params, reset, step = compiled("ant-gather-v0")
    _, state = reset(jax.random.key(0), params)
    xy = state.physics.q[:, :2]
    # torso raised to 1.5 m (above the 1.0 m limit), an apple right under it
    state = state.replace(physics=set_torso(env, state.physics, q_entries={2: 1.5}),
                          objects=state.objects.at[:, 0].set(xy))
    _, _, reward, terminated, truncated, info = step(jax.random.key(1), state,
                                                     jnp.zeros((BATCH, 8)), params)
    assert bool(jnp.all(terminated)) and not bool(jnp.any(truncated))
    assert bool(jnp.all(info["fell"]))
    np.testing.assert_allclose(reward, 0.0)


def test_registry_without_mujoco_gives_clear_error():
    code = ("import sys; sys.modules['mujoco'] = None\n"
            "import trafjax\n"
            "try:\n    trafjax.envs.make('ant-maze-v0')\n"
            "except ImportError as e:\n    print(e)\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env)
    assert 'pip install -e ".[ant]"' in out.stdout


def test_ant_tasks_run_without_brax():
    """The default pipeline calls MuJoCo's MJX directly: with Brax unimportable an ant env is
    made, reset and stepped, printing nothing else; a Brax pipeline then names the install."""
    code = ("import sys; sys.modules['brax'] = None\n"
            "import jax, trafjax\n"
            "env, params = trafjax.envs.make('ant-maze-v0')\n"
            "run = jax.jit(lambda k: env.step(k, env.reset(k, params)[1], jax.numpy.ones(8),\n"
            "                                 params)[0])\n"
            "obs = run(jax.random.key(0))\n"
            "print(bool(jax.numpy.all(jax.numpy.isfinite(obs))), obs.shape)\n"
            "try:\n    trafjax.envs.make('ant-maze-v0', pipeline='spring')\n"
            "except ImportError as e:\n    print(e)\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env)
    lines = out.stdout.splitlines()
    assert lines[0] == "True (31,)"
    assert "needs Brax" in lines[1] and "pip install" in lines[1]
    assert len(lines) == 2 and "warp" not in out.stderr and "Brax" not in out.stderr


def test_an_ant_worker_fits_every_ant_task():
    """The ant experiments' workers see obs[:29] (the ant's qpos and qvel), which every ant task
    shares, so a Gather worker can be frozen into a Maze or Four Rooms hierarchy (Ch. 4.5.5)."""
    from trafjax import experiments
    from trafjax.hrl.hierarchy import make_train

    shapes = []
    for task in ("antgather", "antmaze", "antfourrooms"):
        exp = experiments.load(f"cher_{task}", [])
        assert exp.config.worker_obs_size == 29
        env, params = trafjax.envs.make(exp.env)
        assert env.observation_space(params).shape[0] > 29  # task context follows the ant
        trainer = make_train(exp.config, env, params)
        state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), trainer.default_hparams)
        shapes.append(jax.tree.map(lambda x: x.shape, (state.worker, state.worker_stats)))
    assert shapes[0] == shapes[1] == shapes[2]
    assert shapes[0][1].mean == (29,)
