"""All-human highway-hrl-v0 under different warm-ups and slot counts.

    python benchmarks/hrl_highway_baseline.py [--warmups 500,1500] [--slots 200,400]
        [--episodes 3] [--seed 0] [--json]

``python -m trafjax.evaluate`` scores a highway policy by the mean speed of all vehicles over the
1500 control steps after the warm-up, against the same episodes with the AVs driving as
humans. This script prints that all-human baseline for each pair of ``warmup_steps`` and
``num_slots`` (the same episode keys for every pair). It also prints the vehicles on the road
when control starts and the most at any control step: when the most equals the slot count, the
slots, not the road, cap the queue behind the 6 m/s segment (vehicles without a slot wait to
enter). And it prints the episode return (the sum of the control-range mean speeds).
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.envs import make
from trafjax.evaluate import mean_while_alive, speed_record
from trafjax.rl.trainer import policy_episode


def record(step):
    """Per step: ``evaluate.speed_record`` (mean speed, running), vehicles present, reward."""
    return speed_record(step), step.info["num_vehicles"], step.reward


def all_human(warmup: int, slots: int, keys) -> dict:
    """Means over the episodes of ``keys`` of the all-human highway with these options."""
    env, params = make("highway-hrl-v0", warmup_steps=warmup, num_slots=slots,
                       av_controller="human")
    zero = jnp.zeros(env.action_space(params).shape)

    def episode(key):
        ((speed, alive), count, reward), _ = policy_episode(env, params, lambda o: zero, key,
                                                            record)
        return (mean_while_alive(speed, alive), count[0], jnp.max(count),
                jnp.sum(jnp.where(alive, reward, 0.0)))

    speed, start, most, ret = (np.asarray(x) for x in jax.jit(jax.vmap(episode))(keys))
    return {"warmup_steps": warmup, "num_slots": slots, "mean_speed": float(speed.mean()),
            "vehicles_at_start": float(start.mean()), "most_vehicles": int(most.max()),
            "return": float(ret.mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--warmups", default="500,1500", help="warm-up steps (0.4 s each)")
    p.add_argument("--slots", default="200,400", help="vehicle slot counts")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    rows = [all_human(int(w), int(n), keys) for w in args.warmups.split(",")
            for n in args.slots.split(",")]
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"highway-hrl-v0, all human, {args.episodes} episodes (seed {args.seed})")
    print("| warm-up | slots | vehicles at the start of control | most vehicles | "
          "mean speed (m/s) | return |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['warmup_steps']} | {r['num_slots']} | {r['vehicles_at_start']:.0f} | "
              f"{r['most_vehicles']} | {r['mean_speed']:.2f} | {r['return']:.4g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
