"""Where the time of a ring step goes: the 22-vehicle all-human IDM ring (noise 0.2, dt 0.1)
with parts of the step swapped or removed, interleaved in one process, best of ``--reps``.

    python benchmarks/ring_step_profile.py [--batch 2048] [--steps 200] [--reps 5] [--json]

Variants: the noise generator (``threefry`` = ``jax.random.normal``, ``box_muller`` =
``noise.normal``, ``none`` = no draw at all), each with the human failsafe on and off. Times are
both wall and process CPU seconds (the CPU time is steadier on a shared machine); ratios are
against ``threefry`` with the failsafe on, the simulator's default. XLA flags are read from
``XLA_FLAGS`` as usual, so a flag is compared by running the script twice.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from trafjax.sim import noise, scenarios

noise.GENERATORS.setdefault("none", lambda key, shape: jnp.zeros(shape))  # profiling only


def program(scenario, params, generator: str, failsafe: bool, batch: int, steps: int):
    sim = scenario.sim.replace(noise_generator=generator, human_failsafe=failsafe)

    def run(key):
        states = jax.vmap(lambda k: scenario.init(params))(jax.random.split(key, batch))

        def body(s, k):
            step = jax.vmap(lambda s, k: sim.step(params, s, k))
            return step(s, jax.random.split(k, batch)), None

        final, _ = jax.lax.scan(body, states, jax.random.split(key, steps))
        return final.position.sum()

    return jax.jit(run)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=2048)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--generators", default="threefry,box_muller,none")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    scenario, params = scenarios.ring(22, 0, 260.0, noise=0.2, av_controller="human",
                                      pi_history_steps=1)
    variants = {(g, f): program(scenario, params, g, f, args.batch, args.steps)
                for g in args.generators.split(",") for f in (True, False)}
    compile_s = {}
    for name, run in variants.items():
        t = time.perf_counter()
        run(jax.random.PRNGKey(0)).block_until_ready()
        compile_s[name] = time.perf_counter() - t
    wall = dict.fromkeys(variants, float("inf"))
    cpu = dict.fromkeys(variants, float("inf"))
    for rep in range(args.reps):
        for name, run in variants.items():
            t, c = time.perf_counter(), time.process_time()
            run(jax.random.PRNGKey(rep + 1)).block_until_ready()
            wall[name] = min(wall[name], time.perf_counter() - t)
            cpu[name] = min(cpu[name], time.process_time() - c)
    work = args.batch * args.steps * 22
    base = ("threefry", True) if ("threefry", True) in variants else next(iter(variants))
    rows = [{"generator": g, "human_failsafe": f, "first_call_s": compile_s[(g, f)],
             "wall_vehicle_steps_per_s": work / wall[(g, f)],
             "cpu_vehicle_steps_per_s": work / cpu[(g, f)],
             "cpu_speedup": cpu[base] / cpu[(g, f)]} for g, f in variants]
    if args.json:
        print(json.dumps({"batch": args.batch, "steps": args.steps, "rows": rows}))
        return 0
    print(f"22-vehicle ring, batch {args.batch}, {args.steps} steps, best of {args.reps}")
    print(f"{'generator':<11} {'failsafe':>8} {'1st call s':>10} {'wall veh-st/s':>14} "
          f"{'cpu veh-st/s':>13} {'cpu x':>6}")
    for r in rows:
        print(f"{r['generator']:<11} {str(r['human_failsafe']):>8} {r['first_call_s']:>10.1f} "
              f"{r['wall_vehicle_steps_per_s']:>14.3e} {r['cpu_vehicle_steps_per_s']:>13.3e} "
              f"{r['cpu_speedup']:>6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
