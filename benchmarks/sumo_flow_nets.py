"""Flow's benchmark networks in SUMO, timed through libsumo (issue 15's speed table).

    python benchmarks/sumo_flow_nets.py [--networks merge,figure_eight,grid0,bottleneck0,...]
        [--episodes 1] [--json]

Each network is the road of one of our benchmark envs, generated as plain XML and converted with
``netconvert`` (``sumo_ring.netconvert``), driven by SUMO's IDM with our humans' parameters
(``sumo_ring.IDM_PARAMS``: v0 30, T 1, a 1, b 1.5, delta 4, s0 2; length 5 m) at the env's dt:

- ``merge`` (merge0/1/2-v0): Flow's merge, a 100 + 500 + 100 m single-lane main road and a
  100 + 100 m on-ramp at 45 degrees joining it at a priority junction 600 m in; 2000 veh/h in
  at 10 m/s and 100 veh/h at 7.5 m/s; dt 0.5 s, one env step = 2 simulation steps, 750 env steps
  an episode from an empty road.
- ``figure_eight`` (figureeight0/1/2-v0): two 270-degree loops of radius 30 m and four 30 m
  straights through one priority crossing (the vertical direction has the right of way), 402.7 m
  a lap (no junction-internal lanes, so the lap is ours exactly); 14 vehicles at rest evenly
  spaced; dt 0.1 s, 1500 env steps an episode.
- ``grid0`` / ``grid1`` (grid0/1-v0): 3 x 3 / 5 x 5 lights 300 m apart on single-lane two-way
  roads at 35 m/s, each row and column fed 300 veh/h per direction at 30 m/s 300 m before its
  first light and left 100 m after its last (as ``trafjax.sim.grid_network``), vehicles going
  straight; SUMO's actuated lights with a 3 s yellow (ours: an actuated plan in Python, the
  agent's in the env); drivers SUMO's Krauss with Flow's grid parameters (``KRAUSS_VTYPE``);
  dt 1 s, 400 env steps from an empty grid; no Flow way (Flow's grid humans are SUMO's).
- ``bottleneck0`` / ``bottleneck2`` (bottleneck0/1-v0, bottleneck2-v0): the straight lane-drop
  road of ``sumo_multilane.sumo_open_road_throughput`` (IDM + LC2013), 625 veh/h per entry lane
  at 10 m/s, dt 0.5 s, 40 untimed warm-up steps, then 1500 env steps.

Two ways of driving the merge and the figure eight are timed: ``sumo`` (SUMO's own IDM, one
``simulationStep`` per simulation step, its fastest way) and ``flow-way`` (Flow's: every
vehicle's speed and leader read through libsumo, the IDM acceleration with N(0, 0.2) noise
computed in Python, the new speed commanded with ``slowDown`` over 1 ms, as Flow's
``apply_acceleration``; speed mode 9: SUMO keeps its safe speed and right of way but may brake
harder than ``decel``; Flow's merge files ask for speed mode 1, right of way ignored, which
``sumo_merge.py`` measures as traffic). The
time counted is the stepping of whole episodes, not SUMO's start or Flow's per-episode restart,
which flatters SUMO. Rows: env steps/s, simulation steps/s, vehicle steps/s (vehicles present,
summed over simulation steps, per s) and the mean vehicles present.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from trafjax.sim.highways import BOTTLENECK_EDGES


def _load(name: str):
    """Import the sibling script ``benchmarks/<name>.py`` (``benchmarks`` is not a package)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


sumo_ring = _load("sumo_ring")
sumo_multilane = _load("sumo_multilane")
VTYPE = "human"
RADIUS = 30.0  # figure eight loop radius (m)
FIGURE_EIGHT_VEHICLES = 14
FLOW_SPEED_MODE = 9  # SUMO's safe speed and right of way, no decel cap (Flow's merge files: 1)
FLOW_NOISE = 0.2  # std of the Flow-way IDM's acceleration noise (m/s^2, unscaled, Flow 2018)


def _write_xml(path: Path, root: str, lines: list[str]) -> None:
    """Write ``lines`` inside ``<root>`` ... ``</root>`` to ``path``."""
    path.write_text(f"<{root}>\n" + "\n".join(lines) + f"\n</{root}>\n")


def _edge(eid: str, src: str, dst: str, length: float, priority: int, shape: str = "",
          speed: float = sumo_ring.MAX_SPEED) -> str:
    """A one-lane ``<edge>`` of exact ``length`` m (SUMO's lane length, whatever the shape)."""
    shape_attr = f' shape="{shape}"' if shape else ""
    return (f'    <edge id="{eid}" from="{src}" to="{dst}" numLanes="1" speed="{speed}"'
            f' priority="{priority}" length="{length:.4f}"{shape_attr}/>')


def _nodes(coords: dict[str, tuple[float, float]]) -> list[str]:
    """``<node>`` lines of priority junctions at ``coords`` (id -> (x, y) m)."""
    return [f'    <node id="{n}" x="{x:.4f}" y="{y:.4f}" type="priority"/>'
            for n, (x, y) in coords.items()]


def build_merge(workdir: Path, main_inflow: float = 2000.0, ramp_inflow: float = 100.0,
                main_speed: float = 10.0, ramp_speed: float = 7.5,
                vtype: str | None = None) -> tuple[Path, Path]:
    """Flow's merge (edge names as Flow's ``MergeNetwork``): main road ``inflow_highway`` (100
    m) + ``left`` (500 m) + ``center`` (100 m after the junction), ramp ``inflow_merge`` (100 m)
    + ``bottom`` (100 m) at 45 degrees; the main road has the right of way. Flows of
    ``main_inflow`` / ``ramp_inflow`` veh/h entering at ``main_speed`` / ``ramp_speed`` m/s;
    the drivers: the ``vType`` line ``vtype`` (id ``VTYPE``; default our IDM's). Returns the
    net and routes paths."""
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    _write_xml(workdir / "merge.nod.xml", "nodes", _nodes({
        "inflow_highway": (-100.0, 0.0), "left": (0.0, 0.0), "center": (500.0, 0.0),
        "right": (600.0, 0.0), "inflow_merge": (500.0 - 200.0 * c, -200.0 * s),
        "bottom": (500.0 - 100.0 * c, -100.0 * s)}))
    _write_xml(workdir / "merge.edg.xml", "edges", [
        _edge("inflow_highway", "inflow_highway", "left", 100.0, 2),
        _edge("left", "left", "center", 500.0, 2),
        _edge("center", "center", "right", 100.0, 2),
        _edge("inflow_merge", "inflow_merge", "bottom", 100.0, 1),
        _edge("bottom", "bottom", "center", 100.0, 1)])
    routes = workdir / "merge.rou.xml"
    _write_xml(routes, "routes", [
        vtype or sumo_ring.idm_vtype(VTYPE),
        '    <route id="main" edges="inflow_highway left center"/>',
        '    <route id="ramp" edges="inflow_merge bottom center"/>',
        f'    <flow id="main" type="{VTYPE}" route="main" begin="0" end="1e6"'
        f' vehsPerHour="{main_inflow}" departSpeed="{main_speed}"/>',
        f'    <flow id="ramp" type="{VTYPE}" route="ramp" begin="0" end="1e6"'
        f' vehsPerHour="{ramp_inflow}" departSpeed="{ramp_speed}"/>'])
    return sumo_ring.netconvert(workdir, "merge"), routes


FIGURE_EIGHT_LOOP = ("bottom", "top", "upper_ring", "right", "left", "lower_ring")
"""The figure eight's edges in driving order: up through the crossing, the upper 270-degree
loop, right to left through the crossing, the lower loop."""


def figure_eight_lengths(r: float = RADIUS) -> dict[str, float]:
    """Edge id -> length (m): straights ``r``, loops 3 pi r / 2 (402.7 m a lap at r = 30 m)."""
    return {e: (1.5 * math.pi * r if e.endswith("ring") else r) for e in FIGURE_EIGHT_LOOP}


def build_figure_eight(workdir: Path, laps: int, r: float = RADIUS) -> tuple[Path, Path]:
    """The figure eight of radius ``r``: the crossing at (0, 0), the vertical straights
    (``bottom``, ``top``, priority) and the horizontal ones (``right``, ``left``) meet there;
    ``upper_ring`` turns 270 degrees about (r, r), ``lower_ring`` about (-r, -r). One route per
    starting edge (``route_<edge>``), the lap repeated ``laps`` times. Returns net, routes."""
    _write_xml(workdir / "eight.nod.xml", "nodes", _nodes({
        "center": (0.0, 0.0), "n_bottom": (0.0, -r), "n_top": (0.0, r), "n_right": (r, 0.0),
        "n_left": (-r, 0.0)}))
    length = figure_eight_lengths(r)
    upper = sumo_ring._arc_shape(r, math.pi, -math.pi / 2, centre=(r, r))
    lower = sumo_ring._arc_shape(r, math.pi / 2, 2 * math.pi, centre=(-r, -r))
    _write_xml(workdir / "eight.edg.xml", "edges", [
        _edge("bottom", "n_bottom", "center", length["bottom"], 2),
        _edge("top", "center", "n_top", length["top"], 2),
        _edge("upper_ring", "n_top", "n_right", length["upper_ring"], 2, upper),
        _edge("right", "n_right", "center", length["right"], 1),
        _edge("left", "center", "n_left", length["left"], 1),
        _edge("lower_ring", "n_left", "n_bottom", length["lower_ring"], 2, lower)])
    n = len(FIGURE_EIGHT_LOOP)
    routes = workdir / "eight.rou.xml"
    _write_xml(routes, "routes", [sumo_ring.idm_vtype(VTYPE), *(
        f'    <route id="route_{e}" edges="'
        + " ".join(FIGURE_EIGHT_LOOP[(k + i) % n] for i in range(n)) + f'" repeat="{laps}"/>'
        for k, e in enumerate(FIGURE_EIGHT_LOOP))])
    return sumo_ring.netconvert(workdir, "eight"), routes


GRID_INNER, GRID_ENTRY, GRID_EXIT = 300.0, 300.0, 100.0  # m, as GridGeometry's defaults
GRID_INFLOW, GRID_SPEED_IN, GRID_SPEED = 300.0, 30.0, 35.0  # veh/h per line, m/s, m/s
MERGE_KRAUSS_VTYPE = (f'    <vType id="{VTYPE}" carFollowModel="Krauss" accel="2.6" decel="4.5"'
                      ' sigma="0.5" tau="1.0" minGap="2.5" maxSpeed="30" length="5"'
                      ' speedFactor="1" speedDev="0"/>')
"""Flow's merge0 humans (``SimCarFollowingController``: SUMO's Krauss with Flow's
``SumoCarFollowingParams`` defaults: accel 2.6, decel 4.5, sigma 0.5, tau 1, min gap 2.5)."""
KRAUSS_VTYPE = (f'    <vType id="{VTYPE}" carFollowModel="Krauss" accel="2.6" decel="7.5"'
                ' minGap="2.5" maxSpeed="30" length="5" speedFactor="1" speedDev="0"/>')
"""Flow's grid humans (SUMO's Krauss with Flow's min gap and decel, sigma SUMO's 0.5; capped at
30 m/s), whose parameters our grid's Gipps drivers take (acc 2.6, decel 7.5, min gap 2.5)."""


def _grid_lines(rows: int, cols: int) -> dict[str, list[tuple[float, float]]]:
    """Line name -> its node coordinates (m) in driving order: entry point ``GRID_ENTRY`` before
    the first light, the lights ``GRID_INNER`` apart (light (r, c) at (c, r) x GRID_INNER), the
    exit point ``GRID_EXIT`` after the last; each row and column both ways (as grid_network)."""
    xs, ys = np.arange(cols) * GRID_INNER, np.arange(rows) * GRID_INNER
    lines = {}
    for r, y in enumerate(ys):
        lines[f"row{r}_east"] = [(xs[0] - GRID_ENTRY, y), *((x, y) for x in xs),
                                 (xs[-1] + GRID_EXIT, y)]
        lines[f"row{r}_west"] = [(xs[-1] + GRID_ENTRY, y), *((x, y) for x in xs[::-1]),
                                 (xs[0] - GRID_EXIT, y)]
    for c, x in enumerate(xs):
        lines[f"col{c}_north"] = [(x, ys[0] - GRID_ENTRY), *((x, y) for y in ys),
                                  (x, ys[-1] + GRID_EXIT)]
        lines[f"col{c}_south"] = [(x, ys[-1] + GRID_ENTRY), *((x, y) for y in ys[::-1]),
                                  (x, ys[0] - GRID_EXIT)]
    return lines


def build_grid(workdir: Path, rows: int, cols: int) -> tuple[Path, Path]:
    """Flow's light grid (``grid0``: 3 x 3, ``grid1``: 5 x 5): single-lane two-way roads at
    ``GRID_SPEED``, a light at every crossing (SUMO's actuated program, 3 s yellow), each row
    and column fed ``GRID_INFLOW`` veh/h per direction at ``GRID_SPEED_IN``, vehicles going
    straight (one route per line: entry, inner and exit edges). Returns net, routes."""
    lines = _grid_lines(rows, cols)
    light = {(x, y): f"J{int(y // GRID_INNER)}_{int(x // GRID_INNER)}"
             for pts in lines.values() for x, y in pts[1:-1]}
    nodes = [f'    <node id="{n}" x="{x:.1f}" y="{y:.1f}" type="traffic_light"'
             ' tlType="actuated"/>' for (x, y), n in light.items()]
    edges, routes = [], [KRAUSS_VTYPE]
    for name, pts in lines.items():
        ends = {0: f"{name}_in", len(pts) - 1: f"{name}_out"}
        nodes += [f'    <node id="{ends[k]}" x="{pts[k][0]:.1f}" y="{pts[k][1]:.1f}"'
                  ' type="priority"/>' for k in ends]
        ids = [ends.get(k) or light[pt] for k, pt in enumerate(pts)]
        for k in range(len(pts) - 1):
            length = math.dist(pts[k], pts[k + 1])
            edges.append(_edge(f"{name}_{k}", ids[k], ids[k + 1], length, 1, speed=GRID_SPEED))
        routes += [f'    <route id="{name}" edges="'
                   + " ".join(f"{name}_{k}" for k in range(len(pts) - 1)) + '"/>',
                   f'    <flow id="{name}" type="{VTYPE}" route="{name}" begin="0" end="1e6"'
                   f' vehsPerHour="{GRID_INFLOW}" departSpeed="{GRID_SPEED_IN}"/>']
    _write_xml(workdir / "grid.nod.xml", "nodes", nodes)
    _write_xml(workdir / "grid.edg.xml", "edges", edges)
    _write_xml(workdir / "grid.rou.xml", "routes", routes)
    return (sumo_ring.netconvert(workdir, "grid", "--tls.yellow.time", "3"),
            workdir / "grid.rou.xml")


def insert_on_loop(num_vehicles: int, lengths: dict[str, float]) -> list[str]:
    """Add ``num_vehicles`` at rest, fronts evenly spaced over the loop of edges ``lengths``
    (in driving order), each on the route that starts on its edge; returns their ids."""
    import libsumo

    starts = np.concatenate([[0.0], np.cumsum(list(lengths.values()))])
    ids = []
    for i in range(num_vehicles):
        front = i * starts[-1] / num_vehicles
        k = int(np.searchsorted(starts, front, side="right")) - 1
        edge = list(lengths)[k]
        libsumo.vehicle.add(f"veh{i}", f"route_{edge}", typeID=VTYPE, depart="now",
                            departPos=f"{front - starts[k]:.4f}", departSpeed="0")
        ids.append(f"veh{i}")
    return ids


def flow_way_step(dt: float, rng: np.random.Generator, idm: dict = sumo_ring.IDM_PARAMS,
                  speed_mode: int = FLOW_SPEED_MODE) -> None:
    """One Flow-style simulation step of ``dt`` s over every vehicle present: read its speed and
    leader (gap + s0: ``getLeader`` subtracts the follower's minGap), IDM acceleration + N(0,
    ``FLOW_NOISE``) in Python (no leader: the free-road term), ``slowDown`` to the new speed
    over 1 ms, then ``simulationStep``; vehicles that entered get ``speed_mode`` (default 9;
    Flow's merge files ask for ``obey_safe_speed``, speed mode 1, which ignores right of way)."""
    import libsumo

    ids = libsumo.vehicle.getIDList()
    speeds = {vid: libsumo.vehicle.getSpeed(vid) for vid in ids}
    noise = rng.normal(0.0, FLOW_NOISE, len(ids))
    for vid, eps in zip(ids, noise, strict=True):
        v = speeds[vid]
        leader = libsumo.vehicle.getLeader(vid, sumo_ring.LEADER_LOOKAHEAD)
        if leader and leader[0]:
            v_lead = speeds.get(leader[0], v)
            accel = sumo_ring.idm_accel(v, v_lead, leader[1] + idm["s0"], **idm)
        else:
            accel = idm["a"] * (1.0 - (v / idm["v0"]) ** idm["delta"])
        libsumo.vehicle.slowDown(vid, max(v + (accel + eps) * dt, 0.0), 1e-3)
    libsumo.simulationStep()
    for vid in libsumo.simulation.getDepartedIDList():
        libsumo.vehicle.setSpeedMode(vid, speed_mode)


@contextlib.contextmanager
def _running(network: str, workdir: Path, total_sim_steps: int, dt: float,
             ballistic: bool = True, vtype: str | None = None) -> Iterator[None]:
    """Build ``network`` in ``workdir``, start libsumo on it (figure eight: insert the 14
    vehicles), and close libsumo on exit. ``ballistic``: SUMO's ballistic update (ours; Flow's
    default is SUMO's Euler update); ``vtype``: the merge's drivers (``build_merge``)."""
    import libsumo

    if network == "merge":
        net, routes = build_merge(workdir, vtype=vtype)
    elif network in GRIDS:
        net, routes = build_grid(workdir, GRIDS[network], GRIDS[network])
    else:
        lap = sum(figure_eight_lengths().values())
        net, routes = build_figure_eight(
            workdir, math.ceil(sumo_ring.MAX_SPEED * total_sim_steps * dt / lap) + 2)
    sumo_ring._start_sumo(net, routes, dt, "--step-method.ballistic", str(ballistic).lower(),
                          "--collision.mingap-factor", "0")
    try:
        if network == "figure_eight":
            insert_on_loop(FIGURE_EIGHT_VEHICLES, figure_eight_lengths())
        yield
    finally:
        libsumo.close()


NETWORKS = {  # name -> (dt s, simulation steps per env step, env steps per episode, ways)
    "merge": (0.5, 2, 750, ("sumo", "flow-way")),
    "figure_eight": (0.1, 1, 1500, ("sumo", "flow-way")),
    "grid0": (1.0, 1, 400, ("sumo",)),
    "grid1": (1.0, 1, 400, ("sumo",)),
}
GRIDS = {"grid0": 3, "grid1": 5}  # name -> lights per row and column
BOTTLENECKS = {"bottleneck0": 1, "bottleneck2": 2}  # name -> Flow's scaling factor N


def time_network(network: str, way: str, episodes: int = 1, seed: int = 0) -> dict:
    """Time ``episodes`` whole episodes of ``network`` (``NETWORKS``) driven the ``way``
    ``"sumo"`` or ``"flow-way"``; returns one row (see the module docstring)."""
    import libsumo

    dt, per_env_step, horizon, _ = NETWORKS[network]
    sim_steps, present, wall = horizon * per_env_step, 0, 0.0
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        with tempfile.TemporaryDirectory() as tmp, _running(network, Path(tmp), sim_steps, dt):
            t0 = time.perf_counter()
            for _ in range(sim_steps):
                if way == "flow-way":
                    flow_way_step(dt, rng)
                else:
                    libsumo.simulationStep()
                present += libsumo.vehicle.getIDCount()
            wall += time.perf_counter() - t0
    return _row(network, way, episodes * horizon, episodes * sim_steps, present, wall)


def time_bottleneck(name: str, steps: int = 1500, warmup_steps: int = 40) -> dict:
    """SUMO's IDM + LC2013 on Flow's bottleneck ``name`` (``BOTTLENECKS``), one simulation step
    of 0.5 s per env step (``sumo_multilane.sumo_open_road_throughput``); returns one row."""
    n = BOTTLENECKS[name]
    edges = [(length, lanes * n, 23.0) for length, lanes in BOTTLENECK_EDGES]
    r = sumo_multilane.sumo_open_road_throughput(edges, 625.0, 10.0, sumo_ring.IDM_PARAMS, 0.5,
                                                 warmup_steps, steps)
    wall = steps / r["env_steps_per_s"]
    return _row(name, "sumo", steps, steps, r["vehicles"] * steps, wall)


def _row(network, way, env_steps, sim_steps, present, wall) -> dict:
    return {"network": network, "way": way, "env_steps": env_steps, "run_s": wall,
            "env_steps_per_s": env_steps / wall, "sim_steps_per_s": sim_steps / wall,
            "vehicle_steps_per_s": present / wall, "vehicles": present / sim_steps}


def rows(networks, episodes: int = 1) -> list[dict]:
    """The rows of every network in ``networks``: SUMO and the Flow way for the merge and the
    figure eight, SUMO for the grids and the bottlenecks (Flow's humans there are SUMO's)."""
    out = []
    for name in networks:
        if name in BOTTLENECKS:
            out.append(time_bottleneck(name))
        else:
            out += [time_network(name, way, episodes) for way in NETWORKS[name][3]]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--networks", default="merge,figure_eight,grid0,grid1,bottleneck0,bottleneck2")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    for r in rows(args.networks.split(","), args.episodes):
        print(json.dumps(r) if args.json else
              f"{r['network']:14} {r['way']:9} {r['env_steps_per_s']:10.4g} env steps/s "
              f"{r['vehicle_steps_per_s']:10.4g} veh steps/s {r['vehicles']:6.1f} vehicles",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
