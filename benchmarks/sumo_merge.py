"""Flow's merge in SUMO at Ch. 7's settings, as traffic (the reference rows of
``open_merge_table.py --sumo``): throughput, speeds, the slow share and how each ramp vehicle
merges.

The network and the Flow way are ``sumo_flow_nets``'s (``build_merge``: 2000 veh/h main at 10
m/s, 100 veh/h ramp at 7.5 m/s, a priority junction 600 m in; ``flow_way_step``: IDM + N(0, 0.2)
in Python, speed mode 9). One episode: ``warmup_s`` from an empty road, then ``measure_s``
measured. Per episode:

- ``throughput``: vehicles arriving at the end per hour of the measured time;
- ``mean_speed``: the mean over measured steps of the mean speed of the vehicles present (m/s);
- ``slow_share``: the share of main-road vehicle-steps (every edge but the ramp's) below 5 m/s;
- ``waiting_end``: vehicles SUMO could not insert yet at the end (its pending insertions);
- per ramp vehicle that passed the junction in the measured time: the speed at which it entered
  the junction (m/s), the time it spent stopped (< 0.1 m/s) on the ramp (s), and the lowest
  acceleration (m/s^2) and speed drop (m/s) of the main-road vehicle behind it over
  ``follow_s`` after it reached the edge after the junction (``center``);
- with ``record``: ``frames``, every control second's (time (T,), position, speed, active, lane
  (T, M)) of the M vehicles seen, positions along our merge's axis (main road from 0, the ramp
  from 400 m: the distance driven since insertion, ``getDistance``; lane 0 on the ramp's edges,
  1 after), for ``sim.plot``'s time-space diagrams.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import sumo_flow_nets  # the sibling script benchmarks/sumo_flow_nets.py (benchmarks/ on the path)

RAMP_EDGES = ("inflow_merge", "bottom")
STOPPED = 0.1  # m/s
SLOW = 5.0  # m/s, as open_merge_table.SLOW



class _Merges:
    """What the ramp vehicles do at the junction, one record per ramp vehicle."""

    def __init__(self, dt: float, follow_s: float):
        self.dt, self.follow_steps = dt, round(follow_s / dt)
        self.stopped, self.entry_speed, self.watch, self.done = {}, {}, {}, []

    def observe(self, libsumo, ids, speeds, roads, measuring: bool) -> None:
        for vid in ids:
            if not vid.startswith("ramp"):
                continue
            road = roads[vid]
            if road in RAMP_EDGES:
                if speeds[vid] < STOPPED:
                    self.stopped[vid] = self.stopped.get(vid, 0.0) + self.dt
            elif vid not in self.entry_speed:
                self.entry_speed[vid] = speeds[vid]
            if road == "center" and vid not in self.watch and measuring:
                follower = libsumo.vehicle.getFollower(vid, 200.0)[0]
                if follower and follower in speeds:
                    self.watch[vid] = [follower, 0, 0.0, speeds[follower], speeds[follower]]
        for vid, w in list(self.watch.items()):
            if w is None:
                continue
            follower = w[0]
            if follower in speeds:
                w[2] = min(w[2], libsumo.vehicle.getAcceleration(follower))
                w[4] = min(w[4], speeds[follower])
            w[1] += 1
            if w[1] >= self.follow_steps or follower not in speeds:
                self.done.append((self.entry_speed[vid], self.stopped.get(vid, 0.0), w[2],
                                  w[3] - w[4]))
                self.watch[vid] = None

    def summary(self) -> dict:
        rec = np.array(self.done, float).reshape(-1, 4)
        out = {"merges": len(rec)}
        for k, name in enumerate(("entry_speed", "stopped_s", "follower_min_accel",
                                  "follower_speed_drop")):
            out[name] = [float(rec[:, k].mean()), float(rec[:, k].std())] if len(rec) else None
        out["share_stopped"] = float(np.mean(rec[:, 1] > 0)) if len(rec) else None
        return out


RAMP_START = 400.0  # m, where our merge's ramp lane starts (sim.highways.merge)


class _Recorder:
    """Positions, speeds and lanes of every vehicle seen, one row per recorded step."""

    def __init__(self):
        self.column, self.rows = {}, []

    def record(self, libsumo, t, ids, speeds, roads) -> None:
        for vid in ids:
            self.column.setdefault(vid, len(self.column))
        row = {}
        for vid in ids:
            ramp = vid.startswith("ramp")
            x = libsumo.vehicle.getDistance(vid) + (RAMP_START if ramp else 0.0)
            row[self.column[vid]] = (x, speeds[vid], int(roads[vid] not in RAMP_EDGES))
        self.rows.append((t, row))

    def frames(self) -> dict:
        t_n, m = len(self.rows), max(len(self.column), 1)
        out = {"time": np.array([t for t, _ in self.rows], np.float32),
               "position": np.zeros((t_n, m), np.float32), "speed": np.zeros((t_n, m), np.float32),
               "active": np.zeros((t_n, m), bool), "lane": np.zeros((t_n, m), np.int32)}
        for k, (_, row) in enumerate(self.rows):
            for c, (x, v, lane) in row.items():
                out["position"][k, c], out["speed"][k, c] = x, v
                out["active"][k, c], out["lane"][k, c] = True, lane
        return out


def merge_episode(way: str, speed_mode: int | None = None, seed: int = 0, dt: float = 0.2,
                  warmup_s: float = 100.0, measure_s: float = 600.0,
                  follow_s: float = 5.0, record: bool = False, ballistic: bool = True,
                  krauss: bool = False) -> dict:
    """One episode of Flow's merge driven the ``way`` ``"sumo"`` (SUMO's IDM, deterministic) or
    ``"flow-way"`` (noise drawn with ``seed``), every vehicle in ``speed_mode`` (None: SUMO's
    default 31, right of way kept; ``flow-way``: ``sumo_flow_nets.FLOW_SPEED_MODE``; 1:
    Flow's ``obey_safe_speed``, which ignores right of way), with SUMO's ballistic update (or
    Euler's, Flow's default) and our IDM drivers (or, ``krauss``, Flow's merge0 humans,
    ``sumo_flow_nets.MERGE_KRAUSS_VTYPE``); returns the metrics of the module docstring."""
    import libsumo

    rng = np.random.default_rng(seed)
    warm, steps = round(warmup_s / dt), round(measure_s / dt)
    merges, recorder, every = _Merges(dt, follow_s), _Recorder(), max(round(1.0 / dt), 1)
    flow_mode = sumo_flow_nets.FLOW_SPEED_MODE if speed_mode is None else speed_mode
    speed_sum, main, slow, exits, collisions = 0.0, 0, 0, 0, 0
    with (tempfile.TemporaryDirectory() as tmp,
          sumo_flow_nets._running("merge", Path(tmp), warm + steps, dt, ballistic,
                                  sumo_flow_nets.MERGE_KRAUSS_VTYPE if krauss else None)):
        for k in range(warm + steps):
            if way == "flow-way":
                sumo_flow_nets.flow_way_step(dt, rng, speed_mode=flow_mode)
            else:
                libsumo.simulationStep()
                for vid in libsumo.simulation.getDepartedIDList():
                    if speed_mode is not None:
                        libsumo.vehicle.setSpeedMode(vid, speed_mode)
            measuring = k >= warm
            ids = libsumo.vehicle.getIDList()
            speeds = {vid: libsumo.vehicle.getSpeed(vid) for vid in ids}
            roads = {vid: libsumo.vehicle.getRoadID(vid) for vid in ids}
            merges.observe(libsumo, ids, speeds, roads, measuring)
            if not measuring:
                continue
            if record and k % every == 0:
                recorder.record(libsumo, (k + 1) * dt, ids, speeds, roads)
            exits += libsumo.simulation.getArrivedNumber()
            collisions += libsumo.simulation.getCollidingVehiclesNumber()
            v = np.array([speeds[vid] for vid in ids])
            on_main = np.array([roads[vid] not in RAMP_EDGES for vid in ids], bool)
            speed_sum += float(v.mean()) if len(v) else 0.0
            main += int(on_main.sum())
            slow += int(np.sum(on_main & (v < SLOW)))
        waiting = len(libsumo.simulation.getPendingVehicles())
    out = {"throughput": exits * 3600.0 / measure_s, "mean_speed": speed_sum / steps,
           "slow_share": slow / max(main, 1), "waiting_end": waiting,
           "collisions": collisions, **merges.summary()}
    return {**out, "frames": recorder.frames()} if record else out
