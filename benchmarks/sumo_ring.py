"""Reference speed of SUMO on the classic Flow ring (Sugiyama experiment).

Builds a single-lane ring of circumference ``length`` metres (four arc edges, like Flow's
``RingNetwork``), fills it with evenly spaced IDM vehicles and times two ways of running it:

* ``sumo_ring_throughput``: SUMO's own IDM car-following model, one ``simulationStep()`` per step.
* ``flow_way_throughput``: the way Flow drives SUMO, reading every vehicle's speed and leader
  through libsumo, computing the IDM acceleration in Python and commanding the new speed.

Only numpy and libsumo are used; libsumo is imported lazily so this module imports without SUMO.
libsumo supports one simulation per process, so each benchmark closes it before returning.

Usage::

    python benchmarks/sumo_ring.py --steps 3000
"""

from __future__ import annotations

import argparse
import contextlib
import math
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

EDGE_NAMES = ("bottom", "right", "top", "left")
ARC_POINTS = 40
VEH_TYPE = "idm"
WARMUP_STEPS = 100
MAX_SPEED = 30.0
LENGTH_TOLERANCE = 0.5
LEADER_LOOKAHEAD = 1000.0

IDM_PARAMS = {
    "v0": MAX_SPEED,
    "T": 1.0,
    "a": 1.0,
    "b": 1.5,
    "delta": 4.0,
    "s0": 2.0,
}
VEHICLE_LENGTH = 5.0


def _netconvert_binary() -> str:
    """Path of SUMO's ``netconvert``: the console script, else the one in ``sumo.SUMO_HOME``."""
    found = shutil.which("netconvert")
    if found:
        return found
    import sumo

    return str(Path(sumo.SUMO_HOME) / "bin" / "netconvert")


def _arc_shape(radius: float, start: float, stop: float, centre=(0.0, 0.0)) -> str:
    """SUMO ``shape`` string of a circular arc of ``radius`` metres about ``centre`` (x, y m)
    between angles in radians."""
    angles = np.linspace(start, stop, ARC_POINTS)
    cx, cy = centre
    return " ".join(f"{cx + radius * math.cos(t):.4f},{cy + radius * math.sin(t):.4f}"
                    for t in angles)


def _write_nodes(path: Path, radius: float) -> None:
    """Write the four ring nodes (bottom, right, top, left) at ``radius`` metres from the centre."""
    coords = [(0.0, -radius), (radius, 0.0), (0.0, radius), (-radius, 0.0)]
    lines = [
        f'    <node id="{name}" x="{x:.4f}" y="{y:.4f}" type="priority"/>'
        for name, (x, y) in zip(EDGE_NAMES, coords, strict=True)
    ]
    path.write_text("<nodes>\n" + "\n".join(lines) + "\n</nodes>\n")


def _write_edges(path: Path, radius: float, length: float, num_lanes: int = 1) -> None:
    """Write four quarter-circle edges of ``num_lanes`` lanes, each ``length / 4`` metres, speed
    limit ``MAX_SPEED``.

    Edge ``k`` runs counter-clockwise from node ``k`` to node ``k + 1``; its explicit ``length``
    attribute makes the lane length exact (the polyline chord would be slightly shorter).
    """
    lines = []
    for k, name in enumerate(EDGE_NAMES):
        start = -math.pi / 2 + k * math.pi / 2
        shape = _arc_shape(radius, start, start + math.pi / 2)
        lines.append(
            f'    <edge id="{name}" from="{name}" to="{EDGE_NAMES[(k + 1) % 4]}"'
            f' numLanes="{num_lanes}"'
            f' speed="{MAX_SPEED}" length="{length / 4:.6f}" shape="{shape}"/>'
        )
    path.write_text("<edges>\n" + "\n".join(lines) + "\n</edges>\n")


def idm_vtype(vtype_id: str = VEH_TYPE, params: dict = IDM_PARAMS, extra: str = "") -> str:
    """SUMO ``vType`` element of the IDM with ``params`` (keys as ``IDM_PARAMS``; ``v0`` is the
    vehicle's maximum speed, no speed deviation), vehicle length ``VEHICLE_LENGTH``; ``extra``
    adds attributes (a lane-change model, ...)."""
    p = params
    return (
        f'    <vType id="{vtype_id}" carFollowModel="IDM" maxSpeed="{p["v0"]}" tau="{p["T"]}"'
        f' accel="{p["a"]}" decel="{p["b"]}" delta="{p["delta"]}" minGap="{p["s0"]}"'
        f' length="{VEHICLE_LENGTH}" speedDev="0" speedFactor="1"{extra}/>'
    )


def _write_routes(path: Path, laps: int, vtypes: tuple[str, ...] | None = None) -> None:
    """Write the vehicle types (default: ``idm_vtype()``) and one route per starting edge,
    repeated ``laps`` times.

    SUMO routes are finite, so each route lists the ring once and ``repeat`` re-runs it; the
    caller picks ``laps`` large enough that no vehicle reaches the end during the benchmark.
    """
    routes = []
    for k, name in enumerate(EDGE_NAMES):
        edges = " ".join(EDGE_NAMES[(k + i) % 4] for i in range(4))
        routes.append(f'    <route id="route_{name}" edges="{edges}" repeat="{laps}"/>')
    lines = [*(vtypes or (idm_vtype(),)), *routes]
    path.write_text("<routes>\n" + "\n".join(lines) + "\n</routes>\n")


def netconvert(workdir: Path, name: str, *extra: str) -> Path:
    """Run netconvert on ``workdir/name.nod.xml`` and ``.edg.xml`` (``extra``: further
    options); return the ``.net.xml``."""
    net = workdir / f"{name}.net.xml"
    cmd = [
        _netconvert_binary(),
        "--node-files", str(workdir / f"{name}.nod.xml"),
        "--edge-files", str(workdir / f"{name}.edg.xml"),
        "--output-file", str(net),
        "--no-internal-links", "true",
        "--no-turnarounds", "true",
        "--no-warnings", "true",
        *extra,
    ]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True)
    return net


def build_ring(workdir: Path, length: float, laps: int, num_lanes: int = 1,
               vtypes: tuple[str, ...] | None = None) -> tuple[Path, Path]:
    """Build the ring network (``length`` metres, ``num_lanes`` lanes) and routes (vehicle types
    ``vtypes``, default the IDM's) in ``workdir``; return their paths."""
    radius = length / (2 * math.pi)
    _write_nodes(workdir / "ring.nod.xml", radius)
    _write_edges(workdir / "ring.edg.xml", radius, length, num_lanes)
    routes = workdir / "ring.rou.xml"
    _write_routes(routes, laps, vtypes)
    return netconvert(workdir, "ring"), routes


def _laps_needed(length: float, total_steps: int, dt: float) -> int:
    """Laps a vehicle at most ``MAX_SPEED`` m/s can drive in ``total_steps`` steps of ``dt`` s."""
    return math.ceil(MAX_SPEED * total_steps * dt / length) + 2


def _start_sumo(net: Path, routes: Path, dt: float, *extra: str) -> None:
    """Start libsumo headless, deterministic, without teleports, logs or warnings; ``extra``
    are further command-line options."""
    import libsumo

    libsumo.start(
        [
            "sumo",
            "-n", str(net),
            "-r", str(routes),
            "--step-length", str(dt),
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            "--time-to-teleport", "-1",
            "--collision.action", "warn",
            "--default.speeddev", "0",
            "--seed", "0",
            *extra,
        ]
    )  # fmt: skip


def ring_lane_length() -> float:
    """Total length in metres of the running simulation's non-internal lanes."""
    import libsumo

    lanes = [lane for lane in libsumo.lane.getIDList() if not lane.startswith(":")]
    return sum(libsumo.lane.getLength(lane) for lane in lanes)


def _insert_vehicles(length: float, num_vehicles: int) -> list[str]:
    """Add ``num_vehicles`` at rest, fronts evenly spaced by ``length / num_vehicles`` metres."""
    import libsumo

    edge_length = length / len(EDGE_NAMES)
    ids = []
    for i in range(num_vehicles):
        front = i * length / num_vehicles
        edge = min(int(front // edge_length), len(EDGE_NAMES) - 1)
        vid = f"veh{i}"
        libsumo.vehicle.add(
            vid,
            f"route_{EDGE_NAMES[edge]}",
            typeID=VEH_TYPE,
            depart="now",
            departLane="0",
            departPos=f"{front - edge * edge_length:.4f}",
            departSpeed="0",
        )
        ids.append(vid)
    return ids


def _check_ring_length(length: float) -> None:
    """Raise if the running ring's lanes do not add up to ``length`` metres (within 0.5 m)."""
    ring = ring_lane_length()
    if abs(ring - length) > LENGTH_TOLERANCE:
        raise RuntimeError(f"ring lane length {ring:.3f} m differs from {length} m")


def _check_count(num_vehicles: int) -> None:
    """Raise if the number of vehicles in the simulation is not ``num_vehicles``."""
    import libsumo

    count = libsumo.vehicle.getIDCount()
    if count != num_vehicles:
        raise RuntimeError(f"{count} vehicles in the simulation, expected {num_vehicles}")


@contextlib.contextmanager
def _ring_simulation(
    length: float, num_vehicles: int, total_steps: int, dt: float
) -> Iterator[list[str]]:
    """Run SUMO on a fresh ring of ``length`` m with ``num_vehicles`` inserted; yield their ids.

    ``total_steps`` steps of ``dt`` s sizes the routes; libsumo is closed on exit.
    """
    import libsumo

    with tempfile.TemporaryDirectory() as tmp:
        net, routes = build_ring(Path(tmp), length, _laps_needed(length, total_steps, dt))
        _start_sumo(net, routes, dt)
        try:
            _check_ring_length(length)
            ids = _insert_vehicles(length, num_vehicles)
            libsumo.simulationStep()
            _check_count(num_vehicles)
            yield ids
        finally:
            libsumo.close()


def _result(steps: int, num_vehicles: int, seconds: float, distance: float, dt: float) -> dict:
    """Pack the timed run's rates (steps per wall-clock second), mean speed and vehicle count.

    ``distance`` is the total metres driven by all vehicles in ``steps`` steps of ``dt`` s, so
    the mean speed (m/s) is over vehicles and simulated time; ``vehicle_count`` is read from
    SUMO after the run and should equal ``num_vehicles``.
    """
    import libsumo

    env_rate = steps / seconds
    return {
        "env_steps_per_s": env_rate,
        "vehicle_steps_per_s": env_rate * num_vehicles,
        "mean_speed": distance / (num_vehicles * steps * dt),
        "vehicle_count": libsumo.vehicle.getIDCount(),
    }


def _odometer(ids: list[str]) -> float:
    """Total distance in metres driven so far by the vehicles ``ids``."""
    import libsumo

    return sum(libsumo.vehicle.getDistance(vid) for vid in ids)


def sumo_ring_throughput(
    length: float = 260.0, num_vehicles: int = 22, steps: int = 3000, dt: float = 0.1
) -> dict:
    """Time ``steps`` steps of ``dt`` s of SUMO's own IDM on a ring of ``length`` m.

    Returns ``env_steps_per_s`` and ``vehicle_steps_per_s`` (wall-clock rates of the timed
    steps, after ``WARMUP_STEPS`` untimed ones), ``mean_speed`` (m/s, distance driven by all
    vehicles during the timed steps over vehicle count and simulated time) and
    ``vehicle_count`` (vehicles left in the simulation afterwards).
    """
    import libsumo

    with _ring_simulation(length, num_vehicles, WARMUP_STEPS + steps, dt) as ids:
        for _ in range(WARMUP_STEPS):
            libsumo.simulationStep()
        distance = -_odometer(ids)
        start = time.perf_counter()
        for _ in range(steps):
            libsumo.simulationStep()
        seconds = time.perf_counter() - start
        distance += _odometer(ids)
        return _result(steps, num_vehicles, seconds, distance, dt)


def idm_accel(
    v: float,
    v_lead: float,
    gap: float,
    v0: float = 30.0,
    T: float = 1.0,
    a: float = 1.0,
    b: float = 1.5,
    delta: float = 4.0,
    s0: float = 2.0,
) -> float:
    """IDM acceleration in m/s^2 for speed ``v`` and leader speed ``v_lead`` (m/s), ``gap`` (m).

    ``v0`` desired speed (m/s), ``T`` time headway (s), ``a`` max acceleration and ``b``
    comfortable deceleration (m/s^2), ``delta`` free-road exponent, ``s0`` jam distance (m).
    """
    s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b)))
    return a * (1.0 - (v / v0) ** delta - (s_star / max(gap, 1e-3)) ** 2)


def _flow_step(ids: list[str], dt: float) -> None:
    """One Flow-style step: read speeds and leaders, command IDM speeds, advance SUMO by ``dt`` s.

    ``getLeader`` returns the bumper-to-bumper gap minus the follower's ``minGap``, so ``s0`` is
    added back. The speed is commanded like Flow does, with ``slowDown`` over 1 ms.
    """
    import libsumo

    speeds = {vid: libsumo.vehicle.getSpeed(vid) for vid in ids}
    for vid, v in speeds.items():
        leader, gap = libsumo.vehicle.getLeader(vid, LEADER_LOOKAHEAD)
        accel = idm_accel(v, speeds[leader], gap + IDM_PARAMS["s0"], **IDM_PARAMS)
        libsumo.vehicle.slowDown(vid, max(v + accel * dt, 0.0), 1e-3)
    libsumo.simulationStep()


def flow_way_throughput(
    length: float = 260.0, num_vehicles: int = 22, steps: int = 3000, dt: float = 0.1
) -> dict:
    """Time ``steps`` Flow-style steps (Python IDM over libsumo) of ``dt`` s on the ring.

    Each vehicle's speed mode is 0, so SUMO applies the commanded speed unchecked and its own
    car-following model plays no part. Returns the same keys as ``sumo_ring_throughput``.
    """
    import libsumo

    with _ring_simulation(length, num_vehicles, WARMUP_STEPS + steps, dt) as ids:
        for vid in ids:
            libsumo.vehicle.setSpeedMode(vid, 0)
        for _ in range(WARMUP_STEPS):
            _flow_step(ids, dt)
        distance = -_odometer(ids)
        start = time.perf_counter()
        for _ in range(steps):
            _flow_step(ids, dt)
        seconds = time.perf_counter() - start
        distance += _odometer(ids)
        return _result(steps, num_vehicles, seconds, distance, dt)


def _format_table(results: dict[str, dict]) -> str:
    """Render benchmark results as a fixed-width text table."""
    header = (
        f"{'way':<10}{'env steps/s':>13}{'vehicle steps/s':>17}{'mean speed m/s':>16}"
        f"{'vehicles':>10}"
    )
    rows = [
        f"{name:<10}{r['env_steps_per_s']:>13.4g}{r['vehicle_steps_per_s']:>17.4g}"
        f"{r['mean_speed']:>16.3f}{r['vehicle_count']:>10d}"
        for name, r in results.items()
    ]
    return "\n".join([header, "-" * len(header), *rows])


def main() -> None:
    """Run both benchmarks with command-line settings and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length", type=float, default=260.0, help="ring circumference (m)")
    parser.add_argument("--vehicles", type=int, default=22, help="number of vehicles")
    parser.add_argument("--steps", type=int, default=3000, help="timed steps")
    parser.add_argument("--dt", type=float, default=0.1, help="step length (s)")
    args = parser.parse_args()
    settings = {
        "length": args.length,
        "num_vehicles": args.vehicles,
        "steps": args.steps,
        "dt": args.dt,
    }
    results = {
        "sumo": sumo_ring_throughput(**settings),
        "flow-way": flow_way_throughput(**settings),
    }
    print(_format_table(results))


if __name__ == "__main__":
    main()
