"""ES / ARS on ring-v0: return of each training seed's deterministic policy less the zero-action
AV's, on the same episodes, per ring length, with mean speeds against the zero action and the
all-human ring.

    python benchmarks/population_ring_report.py runs/es_ring runs/ars_ring [--episodes 3]

For every length L (220-270 m by default) and seed, ``--episodes`` episodes on keys split from
``--key`` (the same keys for every policy): the return (3000 control steps of ring-v0's reward
0.2 mean v - 4 |a_AV|) and the mean speed of all vehicles over the control steps, as a fraction
of v*(L), for the trained policy, the zero action (the AV keeps its speed; the failsafe brakes
it) and the AV driving as a human (``evaluate.human_twin``). Prints one JSON object per run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax import runner
from trafjax.evaluate import human_twin, parse_lengths, ring_at, uniform_flow_speed
from trafjax.rl.trainer import policy_episode


def record(step):
    """Reward, mean speed of all vehicles and whether the episode was still running."""
    return step.reward, step.info["mean_speed"], step.alive


def episode_outcome(env, params, policy, key):
    """(return, mean speed over the control steps (m/s)) of one episode."""
    (reward, speed, alive), _ = policy_episode(env, params, policy, key, record)
    steps = jnp.maximum(jnp.sum(alive), 1)
    return jnp.sum(jnp.where(alive, reward, 0.0)), jnp.sum(jnp.where(alive, speed, 0.0)) / steps


def length_outcomes(run, states, params, keys):
    """Returns and mean speeds: trained (seeds, episodes), zero action and human (episodes,)."""
    env, zero = run.env, jnp.zeros(run.env.action_space(run.env_params).shape)

    def episodes(env, policy):
        return jax.vmap(lambda k: episode_outcome(env, params, policy, k))(keys)

    trained = jax.vmap(lambda s: episodes(env, run.trainer.policy(s)))(states)
    return trained, episodes(env, lambda o: zero), episodes(human_twin(env), lambda o: zero)


def report(run_dir: Path, lengths, num_episodes: int, key) -> dict:
    run = runner.load_run(run_dir)
    states = runner.restore_final_states(run, run_dir)
    keys = jax.random.split(key, num_episodes)
    outcome = jax.jit(lambda states, params, keys: length_outcomes(run, states, params, keys))
    gain, rows = [], []
    for length in lengths:
        params = ring_at(run.env_params, length)
        (ret, speed), (zero_ret, zero_speed), (_, human_speed) = outcome(states, params, keys)
        v_star = float(uniform_flow_speed(run.env, params, length))
        gain.append(np.asarray(ret - zero_ret[None]).mean(1))  # (seeds,)
        rows.append({"length": length, "return_less_zero": float(gain[-1].mean()),
                     "zero_return": float(zero_ret.mean()),
                     "speed_over_vstar": float(speed.mean()) / v_star,
                     "zero_speed_over_vstar": float(zero_speed.mean()) / v_star,
                     "human_speed_over_vstar": float(human_speed.mean()) / v_star})
    per_seed = np.mean(gain, axis=0)
    return {"run": str(run_dir), "experiment": run.experiment.name, "episodes": num_episodes,
            "return_less_zero": float(per_seed.mean()),
            "per_seed_return_less_zero": [float(x) for x in per_seed],
            "speed_over_vstar": float(np.mean([r["speed_over_vstar"] for r in rows])),
            "zero_speed_over_vstar": float(np.mean([r["zero_speed_over_vstar"] for r in rows])),
            "human_speed_over_vstar": float(np.mean([r["human_speed_over_vstar"]
                                                     for r in rows])),
            "lengths": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--lengths", default="220:270:10")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--key", type=int, default=0)
    args = p.parse_args(argv)
    for run_dir in args.runs:
        print(json.dumps(report(run_dir, parse_lengths(args.lengths), args.episodes,
                                jax.random.PRNGKey(args.key))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
