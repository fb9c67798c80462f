"""Env steps/s of the Flow benchmark envs (issue 15's speed table), batch 1 and 64.

    python benchmarks/flow_env_throughput.py [--envs figureeight0-v0,...] [--batches 1,64]
        [--steps 1500] [--repeats 3] [--json]

For each registered env name and batch size it compiles one ``lax.scan`` of ``--steps`` steps of
``AutoReset(Vmap(env, batch))`` with uniformly random actions (what a learner's rollout runs:
env step, action sampling, resets at the horizon), runs it once to compile, then ``--repeats``
times, and reports the best run: env steps/s (batch x steps / s) and vehicle steps/s (times the
env's vehicle slots). Add envs with ``--envs``; rows are printed as a table or, with ``--json``,
one JSON object per row.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from trafjax.envs import make
from trafjax.envs.base import AutoReset, Vmap
from trafjax.envs.traffic import HasScenario

DEFAULT_ENVS = ("figureeight0-v0,figureeight1-v0,figureeight2-v0,grid0-v0,grid1-v0,merge0-v0,"
                "bottleneck0-v0")


def rollout_fn(env, params, batch: int, steps: int):
    """Jitted (key) -> summed reward of ``steps`` random-action steps of ``batch`` envs."""
    batched = AutoReset(Vmap(env, batch))
    space = env.action_space(params)

    def run(key):
        k_reset, k_run = jax.random.split(key)
        _, state = batched.reset(k_reset, params)

        def body(carry, k):
            s, total = carry
            k_act, k_step = jax.random.split(k)
            action = jax.vmap(space.sample)(jax.random.split(k_act, batch))
            _, s, reward, *_ = batched.step(k_step, s, action, params)
            return (s, total + reward.sum()), None

        (_, total), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(k_run, steps))
        return total

    return jax.jit(run)


def measure(name: str, batch: int, steps: int, repeats: int) -> dict:
    env, params = make(name)
    run = rollout_fn(env, params, batch, steps)
    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(i + 1)))
        best = min(best, time.perf_counter() - t0)
    env_steps = batch * steps
    unwrapped = env.unwrapped  # the grid has no single scenario: its lines x slots
    slots = (unwrapped.scenario.num_slots if isinstance(unwrapped, HasScenario)
             else unwrapped.num_slots)
    return {"env": name, "batch": batch, "steps": steps, "compile_s": compile_s - best,
            "run_s": best, "env_steps_per_s": env_steps / best,
            "vehicle_steps_per_s": env_steps * slots / best, "device": jax.devices()[0].platform}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=DEFAULT_ENVS, help="comma-separated registered env names")
    p.add_argument("--batches", default="1,64")
    p.add_argument("--steps", type=int, default=1500, help="steps per env per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if not args.json:
        print(f"{'env':20} {'batch':>5} {'compile s':>9} {'run s':>7} {'env steps/s':>12} "
              f"{'veh steps/s':>12}")
    for name in args.envs.split(","):
        for batch in map(int, args.batches.split(",")):
            row = measure(name, batch, args.steps, args.repeats)
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                print(f"{name:20} {batch:5d} {row['compile_s']:9.1f} {row['run_s']:7.3f} "
                      f"{row['env_steps_per_s']:12.4g} {row['vehicle_steps_per_s']:12.4g}",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
