"""SUMO cross-check of the multi-lane simulator: a multi-lane ring swept over density.

    python benchmarks/sumo_multilane.py [--json] [--lanes 3] [--vehicles-per-lane 30] \
        [--densities 10,20,30,40,50,60] [--warmup 300] [--measure 600] [--noise 0]

The same ring in trafjax (``scenarios.multilane_ring``: IDM + MOBIL with highway-env's defaults)
and in SUMO through libsumo (its own IDM and LC2013 lane-change model), with matched IDM
parameters (v0 30, T 1, a 1, b 1.5, delta 4, s0 2; SUMO's ``minGap`` is s0), vehicle length 5 m,
dt 0.1 s and ballistic integration (``--step-method.ballistic``, trafjax's update); vehicle i
starts at rest in lane i mod L at i L / N, and every fourth driver wants 70% of v0 (a second
SUMO vehicle type with maxSpeed 21 m/s), as ``multilane_ring`` does. SUMO's IDM has no noise,
so trafjax runs without noise unless ``--noise`` says otherwise. Each lane holds
``--vehicles-per-lane`` vehicles and the ring's circumference sets the density (vehicles per km
per lane; trafjax runs all densities in one program, vmapped over the length). Each density is
warmed up for ``--warmup`` s and measured over ``--measure`` s:

- mean speed (m/s) over vehicles and time (SUMO: odometers; trafjax: mean of the speeds);
- flow (veh/h per lane) = density x mean speed, exact on a ring;
- lane changes per vehicle-hour (SUMO: each step's lane index against the step before);
- the share of vehicle-time spent in the rightmost lane (lane 0), and collisions.

SUMO runs twice per density: LC2013 with its defaults (lcKeepRight 1) and with the keep-right
motivation off (lcKeepRight 0), since MOBIL as configured here has no keep-right term. The
ring net comes from ``benchmarks/sumo_ring.py`` (``build_ring``); libsumo is imported lazily.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import sumo_ring  # the sibling script benchmarks/sumo_ring.py (benchmarks/ is on the path)

from trafjax.sim import scenarios

SLOW_FACTOR = 0.7  # every fourth driver's share of v0, as multilane_ring's v0_factors
SLOW_EVERY = 4


def lc2013_vtypes(keep_right: float = 1.0) -> tuple[str, str]:
    """SUMO vehicle types ``fast`` and ``slow`` (v0 and 0.7 v0): IDM + LC2013, with
    ``lcKeepRight`` = ``keep_right`` (SUMO's default 1) and the other LC2013 defaults."""
    extra = f' laneChangeModel="LC2013" lcKeepRight="{keep_right:g}"'
    slow = dict(sumo_ring.IDM_PARAMS, v0=SLOW_FACTOR * sumo_ring.IDM_PARAMS["v0"])
    return (sumo_ring.idm_vtype("fast", extra=extra),
            sumo_ring.idm_vtype("slow", slow, extra=extra))


def _insert(length: float, num_vehicles: int, num_lanes: int) -> list[str]:
    """Add vehicle i at rest in lane i mod ``num_lanes``, front at i ``length / num_vehicles``."""
    import libsumo

    edge_length = length / len(sumo_ring.EDGE_NAMES)
    ids = []
    for i in range(num_vehicles):
        front = i * length / num_vehicles
        edge = min(int(front // edge_length), len(sumo_ring.EDGE_NAMES) - 1)
        vid = f"veh{i}"
        libsumo.vehicle.add(
            vid, f"route_{sumo_ring.EDGE_NAMES[edge]}",
            typeID="slow" if i % SLOW_EVERY == SLOW_EVERY - 1 else "fast", depart="now",
            departLane=str(i % num_lanes), departPos=f"{front - edge * edge_length:.4f}",
            departSpeed="0")
        ids.append(vid)
    return ids


def _lanes(ids: list[str]) -> np.ndarray:
    """Lane index of each vehicle in ``ids`` (lane 0 the rightmost)."""
    import libsumo

    return np.array([libsumo.vehicle.getLaneIndex(v) for v in ids])


def sumo_lc2013_ring(num_vehicles: int, length: float, num_lanes: int, warmup_steps: int,
              measure_steps: int, dt: float, keep_right: float = 1.0) -> dict:
    """Metrics (see the module docstring) of SUMO's IDM + LC2013 on the ring."""
    import libsumo

    total = warmup_steps + measure_steps
    with tempfile.TemporaryDirectory() as tmp:
        net, routes = sumo_ring.build_ring(
            Path(tmp), length, sumo_ring._laps_needed(length, total, dt), num_lanes,
            lc2013_vtypes(keep_right))
        sumo_ring._start_sumo(net, routes, dt, "--step-method.ballistic", "true")
        try:
            ids = _insert(length, num_vehicles, num_lanes)
            for _ in range(warmup_steps):
                libsumo.simulationStep()
            sumo_ring._check_count(num_vehicles)
            distance = -sumo_ring._odometer(ids)
            lane, changes, right, collisions = _lanes(ids), 0, 0, 0
            for _ in range(measure_steps):
                libsumo.simulationStep()
                new = _lanes(ids)
                changes += int(np.sum(new != lane))
                right += int(np.sum(new == 0))
                collisions += libsumo.simulation.getCollidingVehiclesNumber()
                lane = new
            distance += sumo_ring._odometer(ids)
            sumo_ring._check_count(num_vehicles)
        finally:
            libsumo.close()
    return _metrics(num_vehicles, length, num_lanes, measure_steps, dt,
                    distance / (num_vehicles * measure_steps * dt), changes, right, collisions)


def _metrics(n, length, num_lanes, steps, dt, mean_speed, changes, right, collisions) -> dict:
    """The row's numbers from totals over ``steps`` measured steps of ``dt`` s."""
    density = n / (num_lanes * length / 1000.0)
    vehicle_hours = n * steps * dt / 3600.0
    return {"vehicles": n, "density_veh_per_km_lane": density, "mean_speed": float(mean_speed),
            "flow_veh_per_h_lane": density * float(mean_speed) * 3.6,
            "lane_changes_per_veh_h": changes / vehicle_hours,
            "right_lane_share": right / (n * steps), "collisions": int(collisions)}


def trafjax_rings(num_vehicles: int, lengths, num_lanes: int, warmup_steps: int,
                  measure_steps: int, dt: float, noise: float = 0.0, seed: int = 0) -> list[dict]:
    """Metrics (see the module docstring) of trafjax's IDM + MOBIL ``multilane_ring`` of each
    circumference in ``lengths`` (m): one compiled program, vmapped over the ring length."""
    scenario, params = scenarios.multilane_ring(num_vehicles, num_lanes, float(lengths[0]),
                                                dt=dt, noise=noise)
    sim = scenario.sim

    def run(length, key):
        p = params.replace(road=params.road.replace(length=length))
        k1, k2 = jax.random.split(key)

        def warm(s, k):
            return sim.step(p, s, k), None

        state, _ = jax.lax.scan(warm, scenario.init(p), jax.random.split(k1, warmup_steps))

        def measure(s, k):
            s = sim.step(p, s, k)
            return s, (jnp.mean(s.speed), jnp.sum(s.lane == 0))

        final, (speed, right) = jax.lax.scan(measure, state, jax.random.split(k2, measure_steps))
        changes = final.lane_memory.count - state.lane_memory.count
        return jnp.mean(speed), changes, jnp.sum(right), final.num_collisions - state.num_collisions

    lengths = jnp.asarray(lengths, jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(seed), lengths.shape[0])
    out = jax.device_get(jax.jit(jax.vmap(run))(lengths, keys))
    return [_metrics(num_vehicles, float(length), num_lanes, measure_steps, dt, speed,
                     int(changes), int(right), collisions)
            for length, speed, changes, right, collisions in zip(lengths, *out, strict=True)]


def cross_check(densities, vehicles_per_lane: int, num_lanes: int, warmup_s: float,
                measure_s: float, dt: float, noise: float) -> list[dict]:
    """One row per (density in veh/km per lane, engine): trafjax, SUMO LC2013, SUMO LC2013
    without keep-right; ``vehicles_per_lane`` vehicles in each lane, the ring's length set by
    the density."""
    warmup, measure = round(warmup_s / dt), round(measure_s / dt)
    n = vehicles_per_lane * num_lanes
    lengths = [1000.0 * vehicles_per_lane / d for d in densities]
    rows = []
    ours = trafjax_rings(n, lengths, num_lanes, warmup, measure, dt, noise)
    for length, mine in zip(lengths, ours, strict=True):
        ring = (n, length, num_lanes, warmup, measure, dt)
        rows += [dict(engine="trafjax MOBIL", **mine),
                 dict(engine="sumo LC2013", **sumo_lc2013_ring(*ring)),
                 dict(engine="sumo LC2013 keepRight 0", **sumo_lc2013_ring(*ring, keep_right=0.0))]
    return rows


def build_open_road(workdir: Path, edges, inflow_per_lane: float, depart_speed: float,
                    vtype: str) -> tuple[Path, Path]:
    """A straight SUMO road of ``edges`` ((length m, lanes, speed limit m/s) in driving order;
    netconvert joins lanes where their number drops), one vehicle type ``vtype`` and a flow of
    ``inflow_per_lane`` veh/h into each lane of the first edge at ``depart_speed`` m/s; returns
    the paths of the net and the routes."""
    xs = np.concatenate([[0.0], np.cumsum([e[0] for e in edges])])
    nodes = [f'    <node id="n{i}" x="{x:.2f}" y="0" type="priority"/>' for i, x in enumerate(xs)]
    (workdir / "road.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    lines = [f'    <edge id="e{i}" from="n{i}" to="n{i + 1}" numLanes="{lanes}" speed="{speed}"'
             f' length="{length}"/>' for i, (length, lanes, speed) in enumerate(edges)]
    (workdir / "road.edg.xml").write_text("<edges>\n" + "\n".join(lines) + "\n</edges>\n")
    route = " ".join(f"e{i}" for i in range(len(edges)))
    flows = [f'    <flow id="lane{k}" type="{VTYPE_ID}" route="road" begin="0" end="1e6"'
             f' vehsPerHour="{inflow_per_lane}" departLane="{k}" departPos="base"'
             f' departSpeed="{depart_speed}"/>' for k in range(edges[0][1])]
    routes = workdir / "road.rou.xml"
    routes.write_text("<routes>\n" + "\n".join([vtype, f'    <route id="road" edges="{route}"/>',
                                                 *flows]) + "\n</routes>\n")
    return sumo_ring.netconvert(workdir, "road"), routes


VTYPE_ID = "human"


def sumo_open_road_throughput(edges, inflow_per_lane: float, depart_speed: float, idm: dict,
                              dt: float, warmup_steps: int, steps: int) -> dict:
    """SUMO's own IDM (``idm``: keys as ``sumo_ring.IDM_PARAMS``) + LC2013 on the open road of
    ``build_open_road``, stepped by ``simulationStep`` only (its fastest way): ``warmup_steps``
    untimed steps that fill the road, then ``steps`` timed ones. Returns the vehicles present
    (mean over the timed steps), env steps and vehicle-steps per second of wall and of process
    CPU time (SUMO runs on one thread), and the vehicles that left during the timed steps."""
    import libsumo

    vtype = sumo_ring.idm_vtype(VTYPE_ID, idm, extra=' laneChangeModel="LC2013"')
    with tempfile.TemporaryDirectory() as tmp:
        net, routes = build_open_road(Path(tmp), edges, inflow_per_lane, depart_speed, vtype)
        sumo_ring._start_sumo(net, routes, dt, "--step-method.ballistic", "true")
        try:
            for _ in range(warmup_steps):
                libsumo.simulationStep()
            present, arrived = 0, 0
            cpu, wall = time.process_time(), time.perf_counter()
            for _ in range(steps):
                libsumo.simulationStep()
                present += libsumo.vehicle.getIDCount()
                arrived += libsumo.simulation.getArrivedNumber()
            cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        finally:
            libsumo.close()
    return {"vehicles": present / steps, "env_steps_per_s": steps / wall,
            "vehicle_steps_per_s": present / wall, "cpu_vehicle_steps_per_s": present / cpu,
            "arrived": arrived}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lanes", type=int, default=3)
    p.add_argument("--vehicles-per-lane", type=int, default=30)
    p.add_argument("--densities", default="10,20,30,40,50,60", help="veh/km per lane")
    p.add_argument("--warmup", type=float, default=300.0, help="s before measuring")
    p.add_argument("--measure", type=float, default=600.0, help="s measured")
    p.add_argument("--dt", type=float, default=0.1)
    p.add_argument("--noise", type=float, default=0.0, help="trafjax's acceleration noise std")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = cross_check([float(d) for d in args.densities.split(",")], args.vehicles_per_lane,
                       args.lanes, args.warmup, args.measure, args.dt, args.noise)
    if args.json:
        print(json.dumps({"rows": rows}))
        return
    print(f"{'density':>8} {'engine':>24} {'speed m/s':>9} {'flow/lane':>9} {'LC/veh-h':>9} "
          f"{'right':>6} {'coll':>5}")
    for r in rows:
        print(f"{r['density_veh_per_km_lane']:>8.1f} {r['engine']:>24} {r['mean_speed']:>9.2f} "
              f"{r['flow_veh_per_h_lane']:>9.0f} {r['lane_changes_per_veh_h']:>9.1f} "
              f"{r['right_lane_share']:>6.2f} {r['collisions']:>5}")


if __name__ == "__main__":
    main()
