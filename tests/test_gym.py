"""The Gymnasium adapters and registration of trafjax envs."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import trafjax
from trafjax.envs import make
from trafjax.envs.gym import GymnasiumEnv, GymnasiumVectorEnv, register_gymnasium_envs

SHORT = {"warmup_steps": 50, "horizon": 100}


@pytest.fixture(scope="module")
def short_env():
    return GymnasiumEnv(*make("ring-v0", **SHORT))


@pytest.mark.filterwarnings("ignore:.*infinity")  # ring-v0's observations are unbounded
def test_check_env_passes():
    check_env(GymnasiumEnv(*make("ring-v0")), skip_render_check=True)


def test_gymnasium_make_after_import():
    assert trafjax.__version__ == "0.1.0"
    env = gymnasium.make("trafjax/ring-v0", **SHORT)
    assert isinstance(env.unwrapped, GymnasiumEnv)
    obs, info = env.reset(seed=0)
    assert obs.shape == (3,) and obs.dtype == np.float32 and info == {}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in env.observation_space
    assert isinstance(reward, float) and terminated is False and truncated is False
    assert set(info) == {"mean_speed", "ring_length", "collisions", "numerically_invalid",
                         "invalid_actions"}
    assert all(np.isscalar(v) for v in info.values())


def test_registration_is_idempotent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_gymnasium_envs()
        register_gymnasium_envs()
    assert "trafjax/ring-v0" in gymnasium.registry


def test_same_seed_same_obs_different_seeds_differ(short_env):
    other = GymnasiumEnv(*make("ring-v0", **SHORT))
    np.testing.assert_array_equal(short_env.reset(seed=7)[0], other.reset(seed=7)[0])
    action = np.zeros(1, np.float32)
    np.testing.assert_array_equal(short_env.step(action)[0], other.step(action)[0])

    assert not np.array_equal(short_env.reset(seed=2**40)[0], short_env.reset(seed=0)[0])
    obs, lengths = [], set()
    for seed in range(5):
        obs.append(short_env.reset(seed=seed)[0])
        lengths.add(short_env.step(action)[4]["ring_length"])
    assert len(lengths) > 1
    assert len({o.tobytes() for o in obs}) == len(obs)


def test_new_params_do_not_recompile(short_env):
    action = np.zeros(1, np.float32)
    short_env.reset(seed=0)
    reward = short_env.step(action)[1]
    short_env.params = short_env.params.replace(reward_speed=0.3)
    short_env.reset(seed=0)
    assert short_env.step(action)[1] != reward
    assert short_env._step._cache_size() == 1


def test_vector_env_steps_and_autoresets_same_step():
    envs = gymnasium.make_vec("trafjax/ring-v0", num_envs=4, **SHORT)
    assert isinstance(envs, GymnasiumVectorEnv)
    assert envs.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    assert envs.observation_space.shape == (4, 3) and envs.action_space.shape == (4, 1)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (4, 3)
    envs.action_space.seed(0)
    for t in range(1, SHORT["horizon"] + 6):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert obs.shape == (4, 3) and reward.shape == (4,) and np.isfinite(obs).all()
        assert not terminated.any()
        done = t == SHORT["horizon"]
        assert truncated.all() == done and truncated.any() == done
        assert ("final_obs" in info) == done
        if done:
            assert info["_final_obs"].all() and info["_final_info"].all()
            assert "ring_length" not in info  # all reset: as in SyncVectorEnv
            final_obs = np.stack(info["final_obs"])
            assert final_obs.shape == (4, 3) and not np.allclose(final_obs, obs)
            assert info["final_info"]["ring_length"].shape == (4,)
        else:
            assert info["_mean_speed"].all()
