"""Multi-lane simulator throughput: the I-210 network and the bottleneck, beside SUMO and
highway-env in the same run.

    python benchmarks/multilane_throughput.py [--json] [--networks i210,bottleneck] \
        [--batches 1,8,64] [--steps 100] [--sumo-steps 500] [--highway-env-vehicles 200] \
        [--devices 2] [--noise-generators threefry,box_muller]

Rows (vehicle-steps per second of wall time and of process CPU time; the CPU time is the
steadier figure on a shared machine, and for XLA it counts every thread):

- ``trafjax``: ``Simulator.step`` of ``highways.i210()`` (5 lanes, 2.4 km, the last 100 m at
  6 m/s, 2050 veh/h per lane, dt 0.4, IDM a 1.3 b 2.0 + MOBIL, noise 0.3, 1200 slots) and of
  ``highways.bottleneck(1)`` (Flow's 4 -> 2 -> 1 lanes, 2500 veh/h, dt 0.5, 400 slots), vmapped
  over ``batch`` roads, ``steps`` steps in one ``lax.scan``. Each road is first filled by one
  warm-up at batch 1 (I-210: 1500 s, until the queue behind the slow section holds about 1000
  vehicles; bottleneck: 300 s), copied over the batch; vehicle-steps count the vehicles present.
  With ``--devices 2`` each batch is split over two XLA host devices (one CPU thread each,
  ``trafjax.replicas``), the batch-1 row excepted. ``--noise-generators`` lists the
  simulator's N(0, 1) generators to time, one set of trafjax rows each (``sim.noise``:
  ``threefry`` is ``jax.random.normal``, the default; ``box_muller`` draws a different stream of
  the same distribution, cheaper on CPU); each generator fills its own road.
- ``sumo``: the same road in SUMO through libsumo (``benchmarks/sumo_multilane.py``): its own
  IDM with the same parameters + LC2013, the same inflow per lane, dt and warm-up, stepped by
  ``simulationStep`` only.
- ``highway-env``: highway-env's IDM + MOBIL vehicles (``highway-v0``, 5 lanes,
  ``--highway-env-vehicles`` vehicles, its 15 Hz simulation step), timing ``road.act()`` +
  ``road.step(dt)`` directly: ``env.step`` adds the observation and the rendering-free
  bookkeeping of one controlled vehicle. Its collision check is pairwise (O(N^2)), so it runs at
  a few hundred vehicles rather than a thousand. highway-env comes with the ``sumo`` extra.
- ``ring`` (with ``--networks ring``): the earlier 3-lane MOBIL ring of 300 vehicles, lane
  changes on and off, and a single-lane ring of the same size.

With ``--json`` it prints {"rows", "best_vehicle_steps_per_s" (trafjax on the I-210 network,
wall), "sumo_vehicle_steps_per_s", "ratio_vs_sumo", and the same three from CPU time}.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time

import jax
import jax.numpy as jnp

from trafjax import replicas
from trafjax.sim import scenarios


def _networks(noise_generator: str = "threefry"):
    """name -> (trafjax (scenario, params), SUMO edges (length m, lanes, speed m/s), inflow per
    lane veh/h, entry speed m/s, SUMO IDM parameters, warm-up s), the two roads alike."""
    from trafjax.sim import highways

    i210 = highways.i210(noise_generator=noise_generator)
    bottleneck = highways.bottleneck(1, noise_generator=noise_generator)
    flow_idm = {"v0": 30.0, "T": 1.0, "a": 1.0, "b": 1.5, "delta": 4.0, "s0": 2.0}
    return {
        "i210": (i210, [(2300.0, 5, 29.06), (100.0, 5, 6.0)], 2050.0, 25.5,
                 dict(flow_idm, a=1.3, b=2.0), 1500.0),
        "bottleneck": (bottleneck, [(length, lanes, 23.0)
                                    for length, lanes in highways.BOTTLENECK_EDGES],
                       2500.0 / 4, 10.0, flow_idm, 300.0),
    }


def _timed(fn, *args):
    """(result, wall s, CPU s) of ``fn(*args)`` blocked until ready."""
    cpu, wall = time.process_time(), time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - wall, time.process_time() - cpu


def trafjax_rows(name: str, scenario, params, warmup_s: float, batches, steps: int,
                 devices: int = 1) -> list:
    """Rows of ``scenario`` vmapped over each batch size (the filled road copied over it, each
    road with its own key), split over up to ``devices`` XLA host devices
    (``replicas.over_replicas``: the largest divisor of the batch that fits)."""
    sim = scenario.sim
    warm = round(warmup_s / float(params.dt))

    @jax.jit
    def fill(key):
        def body(s, k):
            return sim.step(params, s, k), None

        return jax.lax.scan(body, scenario.init(params), jax.random.split(key, warm))[0]

    def road(replica):
        state, key = replica

        def body(s, k):
            s = sim.step(params, s, k)
            return s, jnp.sum(s.active)

        state, present = jax.lax.scan(body, state, jax.random.split(key, steps))
        return jnp.sum(present), state.num_collisions

    filled = fill(jax.random.PRNGKey(0))
    rows = []
    for batch in batches:
        run = replicas.over_replicas(road, batch, max_devices=devices)
        state = jax.tree.map(lambda x, b=batch: jnp.broadcast_to(x, (b, *x.shape)), filled)
        _, compile_s, _ = _timed(run, (state, jax.random.split(jax.random.PRNGKey(1), batch)))
        (present, collisions), wall, cpu = _timed(
            run, (state, jax.random.split(jax.random.PRNGKey(2), batch)))
        present = float(jnp.sum(present))
        rows.append({"engine": "trafjax", "network": name, "batch": batch, "steps": steps,
                     "devices": replicas.devices_for(batch, devices),
                     "vehicles": present / (batch * steps), "compile_s": compile_s - wall,
                     "vehicle_steps_per_s": present / wall,
                     "cpu_vehicle_steps_per_s": present / cpu,
                     "collisions": int(jnp.sum(collisions))})
    return rows


def sumo_row(name: str, edges, inflow: float, speed: float, idm: dict, dt: float,
             warmup_s: float, steps: int) -> dict:
    """SUMO's row on the same road (``sumo_multilane.sumo_open_road_throughput``)."""
    import sumo_multilane  # a sibling script (benchmarks/ is on the path); needs libsumo

    r = sumo_multilane.sumo_open_road_throughput(edges, inflow, speed, idm, dt,
                                                 round(warmup_s / dt), steps)
    return {"engine": "sumo", "network": name, "batch": 1, "steps": steps, **r}


def highway_env_row(num_vehicles: int, steps: int) -> dict:
    """highway-env's IDM + MOBIL road on 5 lanes, ``road.act`` + ``road.step`` timed."""
    import gymnasium
    import highway_env  # noqa: F401  (registers highway-v0)

    env = gymnasium.make("highway-v0", config={"lanes_count": 5, "vehicles_count": num_vehicles,
                                               "duration": 1e6})
    env.reset(seed=0)
    road, freq = env.unwrapped.road, env.unwrapped.config["simulation_frequency"]
    present = 0
    cpu, wall = time.process_time(), time.perf_counter()
    for _ in range(steps):
        road.act()
        road.step(1.0 / freq)
        present += len(road.vehicles)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    return {"engine": "highway-env", "network": "highway-v0 5 lanes", "batch": 1,
            "steps": steps, "vehicles": present / steps, "vehicle_steps_per_s": present / wall,
            "cpu_vehicle_steps_per_s": present / cpu}


def ring_rows(batches, steps: int, num_vehicles: int = 300, num_lanes: int = 3) -> list:
    """The 3-lane MOBIL ring (lane changes on and off) and a single-lane ring of its size."""
    per_lane_length = 1000.0 / 22  # m per vehicle in each lane, as the default multilane ring
    rows = []
    for kind in ("multilane", "multilane no lc", "single lane"):
        if kind == "single lane":
            scenario, params = scenarios.ring(num_vehicles, 0, num_vehicles * per_lane_length,
                                              av_controller="human")
        else:
            scenario, params = scenarios.multilane_ring(
                num_vehicles, num_lanes, num_vehicles / num_lanes * per_lane_length)
            scenario = scenario.replace(sim=scenario.sim.replace(
                lane_changes=kind == "multilane"))
        for row in trafjax_rows(f"ring {kind}", scenario, params, 0.0, batches, steps):
            rows.append(row)
    return rows


def summary(rows) -> dict:
    """Best trafjax rate on the I-210 network, SUMO's, and their ratio (wall and CPU)."""
    out = {}
    for prefix in ("", "cpu_"):
        key = f"{prefix}vehicle_steps_per_s"
        ours = [r[key] for r in rows if r["engine"] == "trafjax" and r["network"] == "i210"]
        sumo = [r[key] for r in rows if r["engine"] == "sumo" and r["network"] == "i210"]
        best = max(ours) if ours else None
        out[f"best_{key}"] = best
        out[f"sumo_{key}"] = sumo[0] if sumo else None
        out[f"{prefix}ratio_vs_sumo"] = best / sumo[0] if best and sumo else None
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--networks", default="i210,bottleneck", help="i210, bottleneck, ring")
    p.add_argument("--batches", default="1,8,64")
    p.add_argument("--steps", type=int, default=100, help="timed trafjax steps")
    p.add_argument("--sumo-steps", type=int, default=500, help="timed SUMO steps")
    p.add_argument("--highway-env-vehicles", type=int, default=200, help="0: no such row")
    p.add_argument("--highway-env-steps", type=int, default=100)
    p.add_argument("--devices", type=int, default=1,
                   help="XLA host devices to split each batch over (one CPU thread each)")
    p.add_argument("--noise-generators", default="threefry",
                   help="comma-separated simulator noise generators (threefry, box_muller)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    replicas.set_host_devices(args.devices)
    batches = [int(b) for b in args.batches.split(",")]
    names = args.networks.split(",")
    rows = ring_rows(batches, args.steps) if "ring" in names else []
    roads = [n for n in names if n != "ring"]
    for generator in args.noise_generators.split(",") if roads else ():
        networks = _networks(generator)
        for name in roads:
            (scenario, params), *_, warmup_s = networks[name]
            rows += [{**row, "noise_generator": generator} for row in trafjax_rows(
                name, scenario, params, warmup_s, batches, args.steps, args.devices)]
    if roads and importlib.util.find_spec("libsumo") is not None:
        networks = _networks()
        for name in roads:
            (_, params), edges, inflow, speed, idm, warmup_s = networks[name]
            rows.append(sumo_row(name, edges, inflow, speed, idm, float(params.dt), warmup_s,
                                 args.sumo_steps))
    if args.highway_env_vehicles and importlib.util.find_spec("highway_env") is not None:
        rows.append(highway_env_row(args.highway_env_vehicles, args.highway_env_steps))
    result = {"rows": rows, **summary(rows)}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{'engine':>12} {'network':>22} {'noise':>10} {'batch':>5} {'devices':>7} "
          f"{'vehicles':>8} {'veh-steps/s':>12} {'CPU veh-steps/s':>15}")
    for r in rows:
        print(f"{r['engine']:>12} {r['network']:>22} {r.get('noise_generator', ''):>10} "
              f"{r['batch']:>5} {r.get('devices', 1):>7} "
              f"{r['vehicles']:>8.0f} {r['vehicle_steps_per_s']:>12.3g} "
              f"{r['cpu_vehicle_steps_per_s']:>15.3g}")
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}))


if __name__ == "__main__":
    main()
