"""Thesis Ch. 6 evaluations: Table 6.4 (I-24 platoons) and Table 6.3 (the bottleneck).

    python -m trafjax.evaluate --scenario platoon --trajectory DIR --controller human --json
    python -m trafjax.evaluate --scenario platoon --trajectory DIR --controller expert
    python -m trafjax.evaluate --scenario platoon --trajectory DIR --controller runs/dagger_i24

``DIR`` is any drive folder in the format of ``trafjax/data/i24/`` (``trajectory.csv``,
``speed.csv``, ``segments.json``) or a shipped drive's name. ``human``: every vehicle an IDM
human (the AV slots too); ``expert``: the global-sensing expert drives the AVs; a run folder: the
deterministic policy of each training seed of any run trained on ``platoon-imitation-v0`` (the
run's own observation options, the drive replaced). Table 6.4's columns: ``distance_km`` (mean
distance the AV slots travel over the drive), ``mpg_av`` (MPG of the AV slots: for ``human``,
the humans in those slots) and ``mpg_all`` (all 250 vehicles), RAV4 v2 fuel model.
``bottleneck_rows`` gives Table 6.3's columns (throughput at 1 km and 9 km over the control
hour, MPG of the AVs and of all vehicles on 0-12 km) for ``benchmarks/ch6_tables.py``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.envs.bottleneck import BottleneckImitationEnv
from trafjax.envs.platoon import PlatoonImitationEnv
from trafjax.rl.trainer import policy_episode
from trafjax.validation import ValidationError

BUILT_IN = ("human", "expert")


def zero_policy(env, params):
    """The policy of built-in controllers (they ignore the action)."""
    zero = jnp.zeros(env.action_space(params).shape)
    return lambda obs: zero


def fuel_record(step):
    """Per step: miles and gallons [AVs, all] of the evaluated zone, and crossings if any."""
    return step.info["miles"], step.info["gallons"], step.info.get("crossings", jnp.zeros(0))


def episode_columns(env, params, policy, key) -> dict:
    """One episode's totals: ``mpg`` (2,) [AVs, all], ``crossings`` per count position,
    ``av_distance`` (mean AV-slot distance, m; platoons), ``collisions``."""
    (miles, gallons, crossings), final = policy_episode(env, params, policy, key, fuel_record)
    miles, gallons = jnp.sum(miles, 0), jnp.sum(gallons, 0)
    out = {"mpg": miles / jnp.maximum(gallons, 1e-12), "crossings": jnp.sum(crossings, 0),
           "collisions": final.traffic.num_collisions}
    if isinstance(env, PlatoonImitationEnv):
        _, start = env.reset(key, params)
        slots = env.av_slots
        moved = final.traffic.position[slots] - start.traffic.position[slots]
        out["av_distance"] = jnp.mean(moved)
    return out


def drive_env(drive: str | Path, controller: str, expert: str = "global"):
    """(env, params, None) of ``platoon-imitation-v0`` on ``drive`` for a built-in controller
    (``expert``: which expert ``controller="expert"`` is), or for a run folder (env, params, run)
    with the run's own static and observation options."""
    drive = str(drive)
    if controller in BUILT_IN:
        env = PlatoonImitationEnv(drive=drive, controller=controller, expert=expert)
        return env, env.default_params(), None
    from trafjax import runner  # the CLI layer may load runs; nothing below it does

    if not Path(controller).is_dir():
        raise FileNotFoundError(f"--controller {controller!r}: not human, expert or a run folder")
    run = runner.load_run(controller)
    if not isinstance(run.env, PlatoonImitationEnv):
        raise ValidationError(f"{controller}: trained on {run.experiment.env}, not "
                              "platoon-imitation-v0")
    env = dataclasses.replace(run.env, drive=drive, controller="policy")
    params = env.default_params().replace(obs=run.env_params.obs)
    return env, params, run


def evaluate_drive(drive: str | Path, controller: str, seed: int = 0,
                   expert: str = "global", noise: float | None = None) -> dict:
    """Table 6.4's columns on one drive (see the module docstring); a run folder's seeds are
    averaged, each seed's numbers under ``per_seed``. ``noise``: the humans' acceleration noise
    std (m/s^2) instead of the env's 0.3 (0: the deterministic rollouts of the optimal-control
    bound)."""
    env, params, run = drive_env(drive, controller, expert)
    if noise is not None:
        params = params.replace(sim=params.sim.replace(noise=noise))
    env.check_params(params)
    key = jax.random.PRNGKey(seed)
    if run is None:
        cols = jax.jit(lambda k: episode_columns(env, params, zero_policy(env, params), k))(key)
        per_seed = [cols]
    else:
        from trafjax import runner

        states = runner.restore_final_states(run, controller)
        per = jax.jit(jax.vmap(lambda s: episode_columns(env, params, run.trainer.policy(s),
                                                         key)))(states)
        per_seed = [jax.tree.map(lambda x, i=i: x[i], per) for i in range(run.num_seeds)]
    rows = [{"distance_km": float(c["av_distance"]) / 1000.0, "mpg_av": float(c["mpg"][0]),
             "mpg_all": float(c["mpg"][1]), "collisions": int(c["collisions"])} for c in per_seed]
    result = {k: float(np.mean([r[k] for r in rows])) for k in ("distance_km", "mpg_av",
                                                                   "mpg_all")}
    result.update(drive=Path(drive).name, controller=controller,
                  collisions=int(sum(r["collisions"] for r in rows)), steps=env.horizon)
    if run is not None:
        result["per_seed"] = rows
    return result


def bottleneck_rows(T_values, controllers=BUILT_IN, seeds: int = 1, seed: int = 0,
                    **env_options) -> list[dict]:
    """Table 6.3's columns for each controller (human / expert) at each bottleneck T, averaged
    over ``seeds`` episodes; all T values and seeds of a controller run as one vmapped program.
    ``env_options`` go to ``BottleneckImitationEnv`` (e.g. a smaller road for tests)."""
    rows = []
    for controller in controllers:
        env = BottleneckImitationEnv(controller=controller, **env_options)
        params = env.default_params()
        env.check_params(params)
        hours = env.horizon * float(params.bottleneck.sim.dt) / 3600.0

        def one(T, k, env=env, params=params):
            p = params.replace(T_min=T, T_max=T)
            return episode_columns(env, p, zero_policy(env, p), k)

        Ts = jnp.asarray(T_values, jnp.float32)
        keys = jax.random.split(jax.random.PRNGKey(seed), (len(T_values), seeds))
        per = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, 0)))(Ts, keys)
        for i, T in enumerate(T_values):
            flow = np.asarray(per["crossings"][i], np.float64).mean(0) / hours
            mpg = np.asarray(per["mpg"][i]).mean(0)
            rows.append({"T": float(T), "controller": controller,
                         "throughput_1km": float(flow[0]), "throughput_9km": float(flow[1]),
                         "mpg_av": float(mpg[0]), "mpg_all": float(mpg[1]),
                         "collisions": int(np.sum(per["collisions"][i]))})
    return rows
