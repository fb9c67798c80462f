"""Multi-lane simulator throughput: a 3-lane IDM + MOBIL ring of a few hundred vehicles.

    python benchmarks/multilane_throughput.py [--json] [--vehicles 300] [--steps 500] \
        [--batches 1,8,64]

Rows, each ``Simulator.step`` vmapped over ``batch`` rings, ``steps`` steps in one ``lax.scan``
(compile time reported separately):
- ``multilane``: ``multilane_ring`` (3 lanes, length 15 m per vehicle per lane as in the default
  scenario's 1000 m for 22 per lane, every fourth driver slower), lane changes on;
- ``multilane no lc``: the same with ``lane_changes=False`` (the sorted own-lane leader search
  alone), which shows what the lane-change step costs;
- ``single lane``: a single-lane ring of the same number of vehicles (leaders by a shift), the
  fast path the multi-lane one is measured against.

With ``--json`` it prints {"rows": [...], "best_vehicle_steps_per_s"}. The I-210 network, the
bottleneck and the SUMO / highway-env rows are still to come.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from trafjax.sim import scenarios


def build(kind: str, num_vehicles: int, num_lanes: int):
    """(scenario, params) of one row's ring."""
    per_lane_length = 1000.0 / 22  # m per vehicle in each lane, as the default multilane ring
    if kind == "single lane":
        return scenarios.ring(num_vehicles, 0, num_vehicles * per_lane_length,
                              av_controller="human")
    scenario, params = scenarios.multilane_ring(
        num_vehicles, num_lanes, num_vehicles / num_lanes * per_lane_length)
    if kind == "multilane no lc":
        scenario = scenario.replace(sim=scenario.sim.replace(lane_changes=False))
    return scenario, params


def measure(kind: str, num_vehicles: int, num_lanes: int, batch: int, steps: int) -> dict:
    """One row: compile time and vehicle-steps/s of ``batch`` rings x ``steps`` steps."""
    scenario, params = build(kind, num_vehicles, num_lanes)
    sim = scenario.sim

    @jax.jit
    def run(key):
        state = jax.vmap(lambda _: scenario.init(params))(jnp.arange(batch))

        def body(s, k):
            keys = jax.random.split(k, batch)
            return jax.vmap(lambda si, ki: sim.step(params, si, ki))(s, keys), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return jnp.mean(state.speed), jnp.sum(state.num_collisions)

    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    t1 = time.perf_counter()
    _, collisions = jax.block_until_ready(run(jax.random.PRNGKey(1)))
    run_s = time.perf_counter() - t1
    return {"engine": kind, "vehicles": num_vehicles, "lanes": 1 if kind == "single lane"
            else num_lanes, "batch": batch, "steps": steps, "compile_s": t1 - t0 - run_s,
            "vehicle_steps_per_s": batch * steps * num_vehicles / run_s,
            "collisions": int(collisions)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicles", type=int, default=300)
    p.add_argument("--lanes", type=int, default=3)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--batches", default="1,8,64")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = [measure(kind, args.vehicles, args.lanes, int(b), args.steps)
            for b in args.batches.split(",")
            for kind in ("multilane", "multilane no lc", "single lane")]
    best = max(r["vehicle_steps_per_s"] for r in rows if r["engine"] == "multilane")
    if args.json:
        print(json.dumps({"rows": rows, "best_vehicle_steps_per_s": best}))
        return
    print(f"{'engine':>16} {'veh':>5} {'lanes':>5} {'batch':>5} {'compile s':>9} "
          f"{'veh-steps/s':>12} {'collisions':>10}")
    for r in rows:
        print(f"{r['engine']:>16} {r['vehicles']:>5} {r['lanes']:>5} {r['batch']:>5} "
              f"{r['compile_s']:>9.1f} {r['vehicle_steps_per_s']:>12.3g} {r['collisions']:>10}")


if __name__ == "__main__":
    main()
