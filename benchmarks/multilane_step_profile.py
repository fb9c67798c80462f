"""Where the multi-lane step's time goes: the pieces of ``Simulator.step`` on the filled I-210
network, each timed alone under ``jit`` + ``vmap``, with the position order kept in the state
(``trafjax.sim.order``) and sorted afresh (``position_order`` None, the earlier path); the
lane changes with MOBIL evaluated for every slot and for the due ones only
(``Simulator.lane_change_capacity``, which the whole step uses).

    python benchmarks/multilane_step_profile.py [--batches 1,64] [--steps 30] [--warmup-s 1500]

Each piece runs ``steps`` times in one ``lax.scan`` on the same filled road (one warm-up at
batch 1, copied over the batch; its output is folded into the carried positions, lanes and kept
order by terms that are always 0 but unknown to XLA, so that nothing is hoisted out of the
loop); best of 3, in microseconds per road and step, of wall time and of process CPU time (XLA
may use both cores at larger batches). Pieces measured alone include work that the whole step
shares between them, so they do not add up to the step.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from trafjax.sim import highways, inflow, lane_change, neighbours
from trafjax.sim import order as position_order
from trafjax.sim import step as sim_step


def pieces(sim, params):
    """name -> fn(state, key) of the step's parts (``None``: the whole step)."""
    net, road = sim.network, params.road

    def moved(s):
        return sim_step.apply_outflow(road, sim_step.integrate(s, jnp.zeros_like(s.speed),
                                                               params.dt))

    return {
        "whole step": None,
        "neighbours (order, lane counts, 3 lanes)": lambda s, k: neighbours.find_neighbours(
            net, road, s),
        "lane changes (neighbours + MOBIL + conflicts)": lambda s, k: lane_change.change_lanes(
            sim.accel_fn, net, params, s).lane,
        "lane changes, due slots only (capacity)": lambda s, k: lane_change.change_lanes(
            sim.accel_fn, net, params, s, sim.lane_change_capacity).lane,
        "own-lane leaders (update_leaders)": lambda s, k: sim_step.update_leaders(
            net, road, s).gap,
        "move + outflow + order repair + inflow": lambda s, k: inflow.apply_lane_inflow(
            sim.accel_fn, params, position_order.repair(moved(s)), 0).position,
        "human accelerations + noise": lambda s, k: sim.human_accel(params, s, k),
    }


def time_piece(sim, params, fn, state, batch: int, steps: int):
    """(wall us, CPU us) per road and step, best of 3."""
    @jax.jit
    def run(state, key):
        def body(carry, k):
            s, acc = carry
            keys = jax.random.split(k, batch)
            if fn is None:
                s = jax.vmap(lambda si, ki: sim.step(params, si, ki))(s, keys)
                return (s, acc + jnp.sum(s.position)), None
            out = sum(jnp.sum(jnp.asarray(x, jnp.float32))
                      for x in jax.tree.leaves(jax.vmap(fn)(s, keys)))
            never = (out > 3e38).astype(jnp.int32)  # 0, but XLA cannot know it: nothing in
            # the piece is loop-invariant (a kept order and unchanged lanes would be hoisted)
            s = s.replace(position=s.position + 1e-9 * out, lane=s.lane + never,
                          position_order=None if s.position_order is None
                          else s.position_order + never)
            return (s, acc + out), None

        return jax.lax.scan(body, (state, jnp.float32(0.0)), jax.random.split(key, steps))[0][1]

    batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), state)
    jax.block_until_ready(run(batched, jax.random.PRNGKey(1)))
    best = (float("inf"), float("inf"))
    for _ in range(3):
        cpu, wall = time.process_time(), time.perf_counter()
        jax.block_until_ready(run(batched, jax.random.PRNGKey(2)))
        best = min(best, (time.perf_counter() - wall, time.process_time() - cpu))
    return tuple(t / (batch * steps) * 1e6 for t in best)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="1,64")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup-s", type=float, default=1500.0)
    args = p.parse_args(argv)
    scenario, params = highways.i210()
    sim = scenario.sim

    @jax.jit
    def fill(key):
        def body(s, k):
            return sim.step(params, s, k), None

        steps = round(args.warmup_s / float(params.dt))
        return jax.lax.scan(body, scenario.init(params), jax.random.split(key, steps))[0]

    filled = fill(jax.random.PRNGKey(0))
    print(f"I-210 filled: {int(jnp.sum(filled.active))} vehicles in {filled.num_slots} slots")
    print(f"{'piece':>46} {'order':>7} {'batch':>5} {'wall us':>8} {'CPU us':>8}")
    for name, fn in pieces(sim, params).items():
        for kept in (True, False):
            state = filled if kept else filled.replace(position_order=None)
            for batch in (int(b) for b in args.batches.split(",")):
                wall, cpu = time_piece(sim, params, fn, state, batch, args.steps)
                print(f"{name:>46} {'kept' if kept else 'sorted':>7} {batch:>5} {wall:8.1f} "
                      f"{cpu:8.1f}", flush=True)


if __name__ == "__main__":
    main()
