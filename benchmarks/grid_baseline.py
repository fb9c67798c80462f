"""The fixed-light (all-human) rows of Table 3.1 for grid0 / grid1: returns of signal plans.

    python benchmarks/grid_baseline.py [--envs grid0-v0,grid1-v0] [--episodes 40] [--json]

Each plan runs ``--episodes`` episodes (one ``vmap``-ed, jitted scan over the 400-step horizon,
a different noise key each) with the lights driven by ``GridEnv.plan_action`` and prints the
mean and std of two returns: the env's reward (Flow's desired velocity, v_des 50 m/s) and
Flow's evaluation measure for the grid (``min_delay_unscaled``: mean speed / speed limit, the
quantity ``flow/benchmarks/baselines/grid0.py`` sums with ``evaluate = True``).

Plans (``trafjax.sim.lights.PlanParams``; yellow from ``LightParams``):

- ``actuated``: Flow's baseline program (green 8-45 s, gap-out after 3 s without a vehicle),
  with the env's 3 s yellow;
- ``actuated_y6``: the same with Flow's baseline 6 s yellow;
- ``fixed31``: fixed time, 31 s green, 3 s yellow (the program's nominal durations);
- ``never``: no light ever switches (the columns wait all episode), a floor for comparison;
- ``checker10``: fixed time, 10 s green, 3 s yellow, neighbouring lights half a cycle apart
  (a checkerboard of start phases): the 26 s cycle is about twice the 10 s drive between
  lights, a green wave in all four directions. Not a Flow plan: what coordination is worth.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.envs import make

PLANS = {
    "actuated": dict(plan=dict(min_green=8.0, max_green=45.0), yellow=3.0),
    "actuated_y6": dict(plan=dict(min_green=8.0, max_green=45.0), yellow=6.0),
    "fixed31": dict(plan=dict(min_green=31.0, max_green=31.0), yellow=3.0),
    "never": dict(plan=dict(min_green=600.0, max_green=600.0), yellow=3.0),
    "checker10": dict(plan=dict(min_green=10.0, max_green=10.0), yellow=3.0, checker=True),
}


def checkerboard(env, on: bool):
    """(M,) start phases: with ``on``, lights whose row + column is odd start with the columns
    green (half a cycle apart from their neighbours), else every light starts with the rows."""
    row, col = np.divmod(np.arange(env.num_lights), env.cols)
    return jnp.asarray(np.where(on & ((row + col) % 2 == 1), 2, 0), jnp.int32)


def returns_fn(env, episodes: int):
    """Jitted (params, start phases (M,), key) -> (reward return, delay return), each
    (episodes,)."""

    def episode(params, phase, key):
        _, state = env.reset(key, params)
        grid = state.grid
        state = state.replace(grid=grid.replace(lights=grid.lights.replace(phase=phase)))

        def body(state, k):
            _, state, reward, _, _, info = env.step(k, state, env.plan_action(state, params),
                                                    params)
            return state, (reward, info["delay_reward"])

        _, (reward, delay) = jax.lax.scan(body, state, jax.random.split(key, env.horizon))
        return reward.sum(), delay.sum()

    return jax.jit(lambda params, phase, key: jax.vmap(episode, (None, None, 0))(
        params, phase, jax.random.split(key, episodes)))


def plan_params(params, plan: dict, yellow: float):
    return params.replace(plan=params.plan.replace(**plan),
                          lights=params.lights.replace(yellow_time=yellow))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="grid0-v0,grid1-v0")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--plans", default=",".join(PLANS), help="comma-separated plan names")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    for name in args.envs.split(","):
        env, params = make(name)
        run = returns_fn(env, args.episodes)
        for plan in args.plans.split(","):
            spec = PLANS[plan]
            chosen = plan_params(params, spec["plan"], spec["yellow"])
            env.check_params(chosen)
            phase = checkerboard(env, spec.get("checker", False))
            reward, delay = (np.asarray(r) for r in run(chosen, phase, jax.random.key(0)))
            row = {"env": name, "plan": plan, "episodes": args.episodes,
                   "return": float(reward.mean()), "return_std": float(reward.std()),
                   "delay_return": float(delay.mean()), "delay_return_std": float(delay.std())}
            print(json.dumps(row) if args.json else
                  f"{name:9} {plan:12} return {row['return']:7.1f} +- {row['return_std']:4.1f}"
                  f"   delay-measure return {row['delay_return']:7.1f} +- "
                  f"{row['delay_return_std']:4.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
