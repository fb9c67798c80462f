"""Simulator throughput: the 22-vehicle IDM ring with noise (dt 0.1) against SUMO.

    python benchmarks/sim_throughput.py [--json] [--steps 1000] [--batches 1,64,1024,4096]
        [--noise-generators threefry,box_muller]

Rows:
- ``trafjax sim``: ``Simulator.step`` (the code every env uses) of all-human rings, vmapped over
  ``batch`` rings, ``steps`` steps in one ``lax.scan``; compile time reported separately; with
  the default noise generator (``threefry``, ``jax.random.normal``), and as ``trafjax sim
  box_muller`` with ``Simulator.noise_generator="box_muller"`` (``sim/noise.py``);
- ``trafjax sim x2 dev``: the same batch split over the machine's two cores as two XLA host
  devices (``XLA_FLAGS=--xla_force_host_platform_device_count=2``, set by this script);
- ``trafjax ring-v0``: the same through ``ring-v0``'s ``env.step`` (1 AV, observation, reward);
- ``sumo`` and ``flow way``: the same ring in SUMO through libsumo (SUMO's IDM; and IDM computed in
  Python per vehicle, applied through libsumo), if the ``sumo`` extra is installed.

With ``--json`` it prints {"rows": [...], "best_vehicle_steps_per_s", "sumo_vehicle_steps_per_s",
"ratio_vs_sumo"}.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

from trafjax.envs import make  # noqa: E402
from trafjax.sim import scenarios  # noqa: E402

NUM_VEHICLES = 22


def timed(fn, *args):
    """(seconds of the first call incl. compile, seconds of a second call) of a jitted fn."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    t1 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return t1 - t0, time.perf_counter() - t1


def sim_row(batch: int, steps: int, devices: int = 1, generator: str = "threefry") -> dict:
    """All-human rings through ``Simulator.step``; with ``devices`` > 1 the batch is split over
    that many host devices with ``shard_map`` (one XLA CPU thread each)."""
    scenario, params = scenarios.ring(NUM_VEHICLES, 0, 260.0, noise=0.2, av_controller="human",
                                      noise_generator=generator)
    sim = scenario.sim
    local = batch // devices

    def run(key):
        key = key[0] if key.ndim == 2 else key  # a (1, 2) block of keys under shard_map
        k_init, k_run = jax.random.split(key)
        state = jax.vmap(lambda k: scenario.init(params, k))(jax.random.split(k_init, local))

        def body(s, k):
            keys = jax.random.split(k, local)
            return jax.vmap(lambda si, ki: sim.step(params, si, ki))(s, keys), None

        state, _ = jax.lax.scan(body, state, jax.random.split(k_run, steps))
        return jnp.mean(state.speed, keepdims=True)

    keys = jax.random.split(jax.random.PRNGKey(0), devices)
    if devices > 1:
        mesh = jax.make_mesh((devices,), ("batch",))
        run = jax.shard_map(run, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"),
                            check_vma=False)
        keys = jax.device_put(keys, NamedSharding(mesh, P("batch")))
    else:
        keys = keys[0]
    first, second = timed(jax.jit(run), keys)
    name = "trafjax sim" if devices == 1 else f"trafjax sim x{devices} dev"
    name += "" if generator == "threefry" else f" {generator}"
    return row(name, batch, steps, first - second, second)


def env_row(batch: int, steps: int) -> dict:
    env, params = make("ring-v0", warmup_steps=1)
    action = jnp.zeros((batch, 1))

    @jax.jit
    def run(key):
        k_init, k_run = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_init, batch), params)

        def body(s, k):
            step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
            _, s, reward, *_ = step(jax.random.split(k, batch), s, action, params)
            return s, None

        state, _ = jax.lax.scan(body, state, jax.random.split(k_run, steps))
        return jnp.mean(state.traffic.speed)

    first, second = timed(run, jax.random.PRNGKey(0))
    return row("trafjax ring-v0", batch, steps, first - second, second)


def row(name, batch, steps, compile_s, run_s) -> dict:
    env_steps = batch * steps / run_s
    return {"engine": name, "batch": batch, "steps": steps, "compile_s": compile_s,
            "env_steps_per_s": env_steps, "vehicle_steps_per_s": env_steps * NUM_VEHICLES}


def sumo_rows(steps: int) -> list[dict]:
    """SUMO rows via benchmarks/sumo_ring.py; empty when libsumo is not installed."""
    if importlib.util.find_spec("libsumo") is None:
        return []
    import sumo_ring  # the sibling script (benchmarks/ is on the path); needs libsumo

    rows = []
    for name, fn in (("sumo", sumo_ring.sumo_ring_throughput),
                     ("flow way", sumo_ring.flow_way_throughput)):
        r = fn(length=260.0, num_vehicles=NUM_VEHICLES, steps=steps, dt=0.1)
        rows.append({"engine": name, "batch": 1, "steps": steps, "compile_s": 0.0,
                     "env_steps_per_s": r["env_steps_per_s"],
                     "vehicle_steps_per_s": r["vehicle_steps_per_s"]})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="steps per timed run (batch >= 64)")
    p.add_argument("--batches", default="1,64,1024,4096")
    p.add_argument("--sumo-steps", type=int, default=20000)
    p.add_argument("--noise-generators", default="threefry,box_muller",
                   help="Simulator.noise_generator values of the trafjax sim rows")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    rows = []
    for batch in batches:
        steps = args.steps * 10 if batch == 1 else args.steps
        for generator in args.noise_generators.split(","):
            rows.append(sim_row(batch, steps, generator=generator))
            if batch > 1 and len(jax.devices()) > 1:
                rows.append(sim_row(batch, steps, len(jax.devices()), generator))
        rows.append(env_row(batch, steps))
    rows += sumo_rows(args.sumo_steps)
    best = max(r["vehicle_steps_per_s"] for r in rows if r["engine"].startswith("trafjax sim"))
    sumo = next((r["vehicle_steps_per_s"] for r in rows if r["engine"] == "sumo"), None)
    result = {"rows": rows, "best_vehicle_steps_per_s": best, "sumo_vehicle_steps_per_s": sumo,
              "ratio_vs_sumo": best / sumo if sumo else None,
              "device": str(jax.devices()[0]), "num_vehicles": NUM_VEHICLES}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"22-vehicle IDM ring with noise, dt 0.1, on {result['device']}")
    print(f"{'engine':<28} {'batch':>6} {'steps':>6} {'compile s':>10} {'env steps/s':>12} "
          f"{'veh steps/s':>12}")
    for r in rows:
        print(f"{r['engine']:<28} {r['batch']:>6} {r['steps']:>6} {r['compile_s']:>10.2f} "
              f"{r['env_steps_per_s']:>12.3e} {r['vehicle_steps_per_s']:>12.3e}")
    print(f"best trafjax: {best:.3e} vehicle steps/s"
          + (f"; SUMO {sumo:.3e}; ratio {best / sumo:.1f}x" if sumo else "; SUMO not installed"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
