"""How far above all-human a controller can get on ring-hrl-v0's evaluation episodes.

    python benchmarks/hrl_ring_ceiling.py [--lengths 220:270:10] [--episodes 3] [--seed 0]
        [--warmup-steps N] [--json]

``python -m trafjax.evaluate --run DIR --json`` scores a trained policy by the mean speed of all
vehicles over the 1500 control steps (300 s) after ring-hrl-v0's 300 s warm-up, against the same
episodes with the AV driving as a human. This script puts the hand-crafted controllers of Ch. 3
on the same episodes, to say what gain that metric allows:

- ``human``: the baseline (the AV is an IDM human);
- ``pi_saturation``: PI with saturation (tracks its own running mean speed);
- ``follower_stopper``: FollowerStopper with U = v*(L) of the episode's own ring, the
  equilibrium speed of evenly spaced humans (an oracle: it is told the ring length);
- ``v*(L)``: the uniform-flow speed itself, what every vehicle would drive if the wave were gone
  from the first control step on (no controller reaches it over a whole episode: the wave formed
  in the warm-up must first be damped).

The AV's acceleration bound is the env's (0.5 m/s^2). One row per ring length (``--episodes``
episodes each, the same keys for every controller) and a row ``all`` with the means over the
lengths, each with its gain over all-human.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.envs import make
from trafjax.evaluate import (
    episode_mean_speed,
    parse_lengths,
    ring_at,
    uniform_flow_speed,
)

CONTROLLERS = ("human", "pi_saturation", "follower_stopper")


def controller_speeds(controller: str, length: int, keys, options: dict) -> np.ndarray:
    """(episodes,) mean speeds (m/s) of ring-hrl-v0 at ``length`` m with ``controller``;
    ``options``: further env options (e.g. ``warmup_steps``)."""
    env, params = make("ring-hrl-v0", av_controller=controller, **options)
    params = ring_at(params, length)
    if controller == "follower_stopper":
        u = uniform_flow_speed(env, params, length)
        params = params.replace(sim=params.sim.replace(
            follower_stopper=params.sim.follower_stopper.replace(U=u)))
    zero = jnp.zeros(env.action_space(params).shape)
    run = jax.jit(jax.vmap(lambda k: episode_mean_speed(env, params, lambda o: zero, k)))
    return np.asarray(run(keys))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lengths", default="220:270:10")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup-steps", type=int, default=None,
                   help="all-human steps (0.2 s each) before control; default: the env's 1500")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    options = {} if args.warmup_steps is None else {"warmup_steps": args.warmup_steps}
    env, params = make("ring-hrl-v0", **options)
    rows = []
    for length in parse_lengths(args.lengths):
        row = {"length": length,
               "v*(L)": float(uniform_flow_speed(env, params, length))}
        row.update({c: float(controller_speeds(c, length, keys, options).mean())
                    for c in CONTROLLERS})
        rows.append(row)
    names = ("v*(L)", *CONTROLLERS)
    rows.append({"length": "all", **{n: float(np.mean([r[n] for r in rows])) for n in names}})
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"ring-hrl-v0, {args.episodes} episodes per length, {env.warmup_steps} warm-up "
          "steps: mean speed of all vehicles over "
          "the control steps (m/s), gain over all-human")
    print(f"{'L (m)':>6}" + "".join(f"{n:>26}" for n in names))
    for r in rows:
        cells = "".join(f"{r[n]:>17.3f} ({r[n] / r['human'] - 1:+6.1%})" for n in names)
        print(f"{r['length']:>6}{cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
