"""Gymnasium adapters: any functional trafjax env as a ``gymnasium.Env`` or a ``VectorEnv``.

    import gymnasium, trafjax
    env = gymnasium.make("trafjax/ring-v0")                       # one env, numpy in/out
    envs = gymnasium.make_vec("trafjax/ring-v0", num_envs=64)     # one vmapped, jitted batch

Randomness comes from a ``jax.random`` key seeded by ``reset(seed=...)``; an unseeded reset
continues the key stream, so a seeded run is reproducible end to end.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from trafjax.envs.base import AutoReset, Env, Vmap
from trafjax.envs.registry import REGISTRY, make
from trafjax.validation import ValidationError

NAMESPACE = "trafjax"


def _to_numpy(value):
    """A jax value as a python scalar (0-d) or a numpy array."""
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array


class _KeyStream:
    """A ``jax.random`` key stream that a seed restarts and every draw advances."""

    def __init__(self):
        self._key = None

    def restart(self, seed: int | None, np_random: np.random.Generator):
        """Restart from ``seed``; without one keep going (the first time, draw a seed from
        ``np_random``). Every bit of the seed counts (``jax.random.key`` keeps 32 without x64)."""
        if seed is None and self._key is None:
            seed = int(np_random.integers(2**63))
        if seed is not None:
            high, low = np.random.SeedSequence(seed).generate_state(2)
            self._key = jax.random.fold_in(jax.random.key(high), low)

    def next(self):
        self._key, key = jax.random.split(self._key)
        return key


def finite_actions(action, shape) -> np.ndarray:
    """``action`` as a float32 array of ``shape``; a ``ValueError`` (one line) if it has a NaN or
    infinite entry, before anything reaches the traffic state."""
    action = np.asarray(action, np.float32).reshape(shape)
    if not np.all(np.isfinite(action)):
        raise ValidationError(f"action {action.tolist()} has a non-finite entry; actions must "
                              "be finite numbers")
    return action


class _JittedCalls:
    """What both adapters keep: the functional env's jitted ``reset`` / ``step``, its params, the
    key stream and the current state."""

    def _bind(self, env: Env, params) -> None:
        self.params = params
        self._reset = jax.jit(env.reset)
        self._step = jax.jit(env.step)
        self._keys = _KeyStream()
        self._state = None

    def _restart(self, seed: int | None) -> np.ndarray:
        """Reset the key stream (``seed``) and the env; -> the first observation, float32."""
        self._keys.restart(seed, self.np_random)
        obs, self._state = self._reset(self._keys.next(), self.params)
        return np.asarray(obs, np.float32)

    def _advance(self, action):
        """One jitted step with ``action`` (already checked); -> the step's jax outputs."""
        obs, self._state, reward, terminated, truncated, info = self._step(
            self._keys.next(), self._state, action, self.params)
        return obs, reward, terminated, truncated, info


class GymnasiumEnv(_JittedCalls, gymnasium.Env):
    """One functional env behind the ``gymnasium.Env`` interface (numpy in, numpy out).

    ``reset`` and ``step`` are jitted once here; ``params`` stay traced, so swapping
    ``self.params`` for another value of the same structure does not recompile. ``params`` are
    checked once (``env.check_params``). Actions of the right shape are cast to float32 and
    clipped by the env itself; an action with a NaN or infinite entry is refused with a
    ``ValueError`` (the functional API, inside ``jit``, sanitises and counts it instead).
    """

    metadata = {"render_modes": []}

    def __init__(self, env: Env, params=None):
        self.env = env
        params = env.default_params() if params is None else params
        env.check_params(params)
        self.observation_space = env.observation_space(params).to_gymnasium()
        self.action_space = env.action_space(params).to_gymnasium()
        self._bind(env, params)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        return self._restart(seed), {}

    def step(self, action):
        action = finite_actions(action, self.action_space.shape)
        obs, reward, terminated, truncated, info = self._advance(action)
        info = {k: _to_numpy(v) for k, v in info.items()}
        return (np.asarray(obs, np.float32), float(reward), bool(terminated), bool(truncated),
                info)


def _masked(info: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """Gymnasium's vector info layout: each ``key`` paired with a ``_key`` mask of the envs that
    report it."""
    out = {}
    for key, value in info.items():
        out[key], out[f"_{key}"] = value, mask.copy()
    return out


class GymnasiumVectorEnv(_JittedCalls, gymnasium.vector.VectorEnv):
    """``num_envs`` copies of a functional env stepped in one vmapped, jitted call.

    Finished episodes reset in the same step (``AutoresetMode.SAME_STEP``): the returned obs is
    the new episode's first, and ``info["final_obs"]`` (an object array, ``None`` for envs that
    did not finish) and ``info["final_info"]`` hold the finished episode's last obs and info,
    masked by ``info["_final_obs"]`` / ``info["_final_info"]``. The other info keys are masked
    to the envs that did not reset (left out when all did), as in a ``SyncVectorEnv``.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, env: Env, params=None, num_envs: int = 1):
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValidationError(f"num_envs = {num_envs!r}: must be an integer >= 1")
        self.env = AutoReset(Vmap(env, num_envs))
        params = env.default_params() if params is None else params
        env.check_params(params)
        self.num_envs = num_envs
        self.single_observation_space = env.observation_space(params).to_gymnasium()
        self.single_action_space = env.action_space(params).to_gymnasium()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._bind(self.env, params)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        return self._restart(seed), {}

    def step(self, actions):
        actions = finite_actions(actions, self.action_space.shape)
        obs, reward, terminated, truncated, info = self._advance(actions)
        terminated, truncated = np.asarray(terminated), np.asarray(truncated)
        info = {k: np.asarray(v) for k, v in info.items()}
        return (np.asarray(obs, np.float32), np.asarray(reward, np.float64), terminated,
                truncated, self._vector_info(info, terminated | truncated))

    def _vector_info(self, info: dict[str, np.ndarray], done: np.ndarray) -> dict[str, Any]:
        """The step's batched info in gymnasium's SAME_STEP layout."""
        final_obs = info.pop("final_obs").astype(np.float32)
        out = _masked(info, ~done) if not done.all() else {}
        if done.any():
            objects = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                objects[i] = final_obs[i]
            out.update(_masked({"final_obs": objects, "final_info": _masked(info, done)}, done))
        return out


def _make_env(name: str, **options) -> GymnasiumEnv:
    """``gymnasium.make`` entry point of the registered env ``name``."""
    return GymnasiumEnv(*make(name, **options))


def _make_vector_env(name: str, num_envs: int = 1, **options) -> GymnasiumVectorEnv:
    """``gymnasium.make_vec`` entry point of the registered env ``name``."""
    return GymnasiumVectorEnv(*make(name, **options), num_envs=num_envs)


def register_gymnasium_envs() -> None:
    """Register every trafjax env with gymnasium as ``trafjax/<name>``; safe to call again."""
    for name in REGISTRY:
        env_id = f"{NAMESPACE}/{name}"
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=functools.partial(_make_env, name),
            vector_entry_point=functools.partial(_make_vector_env, name),
        )
