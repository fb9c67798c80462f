"""Metrics after warm-up of ``python -m trafjax.simulate`` runs on multi-lane open roads.

    python -m trafjax.simulate --scenario i210 --steps 3000 --out runs/i210
    python benchmarks/open_multilane_report.py runs/i210 --at 2000 --warmup 600 [--json]

Reads ``trajectory.npz`` and ``metrics.json`` of each run folder and prints, over the frames
after ``--warmup`` s: the mean speed (m/s), the throughput at ``--at`` m (veh/h), lane changes
per vehicle-hour (a slot freed and refilled between two frames is not a change), the vehicles on
the road, and a stop-and-go measure: how many times the mean speed of the 100 m cell starting at
``--wave-at`` m (default: 40% of the road) fell below 5 m/s after having been above 10 m/s
(stop-and-go cycles; 0 means no wave passed). The waiting count: its mean after warm-up (from
``trajectory.npz``, where the run saved it), at the end and over the whole run (``metrics.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

CELL = 100.0  # m, the cell whose speed shows the waves
STOP, GO = 5.0, 10.0  # m/s: a cycle is a fall below STOP after a rise above GO


def stop_and_go_cycles(time, speed, position, active, x0, window=10.0) -> int:
    """Stop-and-go cycles in the cell [x0, x0 + CELL): its mean speed over ``window`` s bins
    falling below ``STOP`` after being above ``GO``."""
    inside = active & (position >= x0) & (position < x0 + CELL)
    bins = ((time - time[0]) // window).astype(int)
    cycles, moving = 0, False
    for b in np.unique(bins):
        sel = inside[bins == b]
        if not sel.any():
            continue
        v = float(speed[bins == b][sel].mean())
        if v > GO:
            moving = True
        elif v < STOP and moving:
            cycles, moving = cycles + 1, False
    return cycles


def report(folder: Path, at: float, warmup: float, wave_at: float | None) -> dict:
    data = np.load(folder / "trajectory.npz")
    path = folder / "metrics.json"
    metrics = json.loads(path.read_text()) if path.exists() else {}
    t, x, v, lane, act = (data[k] for k in ("time", "position", "speed", "lane", "active"))
    keep = t >= t[0] + warmup
    waiting = data["waiting"][keep] if "waiting" in data else None  # older runs lack it
    t, x, v, lane, act = t[keep], x[keep], v[keep], lane[keep], act[keep]
    dt = float(t[1] - t[0])
    hours = act.sum() * dt / 3600.0
    both = act[1:] & act[:-1] & (x[1:] >= x[:-1])  # the same vehicle in both frames
    crossed = both & (x[:-1] < at) & (x[1:] >= at)
    changes = both & (lane[1:] != lane[:-1])
    length = float(np.max(x[act])) if act.any() else 0.0
    x0 = 0.4 * length if wave_at is None else wave_at
    return {
        "run": str(folder), "scenario": metrics.get("scenario"),
        "seconds_after_warmup": float(t[-1] - t[0]), "warmup_s": warmup,
        "mean_speed": float(v[act].mean()),
        "throughput_veh_per_h": float(crossed.sum() / ((len(t) - 1) * dt) * 3600.0),
        "throughput_at_m": at,
        "lane_changes_per_vehicle_hour": float(changes.sum() / max(hours, 1e-9)),
        "vehicles_mean": float(act.sum(1).mean()), "vehicles_max": int(act.sum(1).max()),
        "stop_and_go_cycles": stop_and_go_cycles(t, v, x, act, x0), "wave_cell_m": x0,
        "waiting_final": metrics.get("waiting_to_enter_final"),
        "waiting_mean_after_warmup": None if waiting is None else float(waiting.mean()),
        "waiting_mean_whole_run": metrics.get("waiting_to_enter_mean"),
        "slots_full_steps": metrics.get("slots_full_steps"),
        "collisions": metrics.get("collisions"),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--at", type=str, required=True,
                   help="throughput position per run, m (comma-separated, one per run)")
    p.add_argument("--warmup", type=float, default=300.0, help="s left out at the start")
    p.add_argument("--wave-at", type=float, default=None, help="m, the cell's start")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    at = [float(a) for a in args.at.split(",")]
    if len(at) != len(args.runs):
        p.error(f"--at needs one position per run ({len(args.runs)})")
    rows = [report(r, a, args.warmup, args.wave_at) for r, a in zip(args.runs, at, strict=True)]
    if args.json:
        print(json.dumps(rows))
        return
    for row in rows:
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                       for k, v in row.items()))


if __name__ == "__main__":
    main()
