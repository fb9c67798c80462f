"""Run a traffic scenario and write its trajectory, a time-space diagram and metrics.

    python -m trafjax.simulate --scenario ring --length 260 --vehicles 22 --steps 3000 --seed 0 \
        --out runs/ring260
    python -m trafjax.simulate --scenario multilane_ring --lanes 3 --out runs/multilane \
        --animate runs/multilane.gif --animate-window 0 500

Writes ``trajectory.npz`` (``time`` (T,), ``position``, ``speed``, ``accel``, ``lane``, ``active``,
``kind`` (T, N), ``waiting`` (T,): vehicles waiting to enter a multi-lane open road),
``timespace.png``, ``speed.png``, on multi-lane roads ``timespace_lanes.png`` (one time-space
panel per lane) and ``metrics.json`` into ``--out``, and prints the metrics
(``--json`` for machine-readable output). Bad arguments (a NaN or negative length,
more vehicles than fit, ``--dt 0``, a malformed trajectory, ``--out`` at a file or at earlier
outputs without ``--overwrite``) are refused with one line and exit status 2 before anything runs;
a simulation whose state became non-finite exits 1 (its outputs are kept for inspection).
``--animate run.gif`` also writes a top-down animation of the road (``trafjax.sim.animate``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax import compile_cache
from trafjax.fileio import atomic_path, write_text_atomic
from trafjax.sim import animate, energy, highways, metrics, models, plot, scenarios
from trafjax.sim.state import AV
from trafjax.sim.step import rollout

CONTROLLERS = ("human", "follower_stopper", "pi_saturation")
OUTPUTS = ("trajectory.npz", "timespace.png", "timespace_lanes.png", "speed.png", "metrics.json")
MAX_SEED = 2**31


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m trafjax.simulate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", choices=("ring", "multilane_ring", "open_road", "platoon",
                                          *highways.SCENARIOS), default="ring")
    p.add_argument("--length", type=float, default=None,
                   help="ring circumference or road length, m (ring 260, multilane ring 1000, "
                        "open road 2800)")
    p.add_argument("--vehicles", type=int, default=None,
                   help="vehicles on the ring / platoon, slots on the open road (22, multilane "
                        "ring 66 / 250 / 200)")
    p.add_argument("--lanes", type=int, default=None, help="lanes (multilane ring 3, i210 5)")
    p.add_argument("--scale", type=int, default=1, help="bottleneck scaling factor N")
    p.add_argument("--merge-model", choices=highways.MERGE_MODELS, default="lane_change",
                   help="merge: how ramp vehicles join (the merge envs use forced)")
    p.add_argument("--slow-speed", type=float, default=6.0,
                   help="i210: speed limit of the last 100 m, m/s")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dt", type=float, default=None, help="s (ring and platoon 0.1, open road 0.4)")
    p.add_argument("--noise", type=float, default=None, help="human acceleration noise std, m/s^2")
    p.add_argument("--noise-form", choices=("sqrt_dt", "unscaled"), default="sqrt_dt")
    p.add_argument("--human-model", choices=sorted(models.HUMAN_MODELS), default="idm")
    p.add_argument("--num-av", type=int, default=0, help="AVs among the vehicles (ring, platoon)")
    p.add_argument("--av-controller", choices=CONTROLLERS, default="follower_stopper")
    p.add_argument("--av-speed", type=float, default=None,
                   help="FollowerStopper desired speed U, m/s (default: the ring's uniform-flow "
                        "speed, 15 elsewhere)")
    p.add_argument("--inflow", type=float, default=None,
                   help="inflow, veh/h: open road 2215; i210 per lane 2050; merge main road 2000 "
                        "(ramp 100); bottleneck total 2500 N")
    p.add_argument("--av-fraction", type=float, default=0.0, help="open road AV share of inflow")
    p.add_argument("--trajectory", type=Path, default=None,
                   help="platoon: folder with the leader's trajectory.csv (an I-24 drive)")
    p.add_argument("--throughput-at", type=float, default=None,
                   help="position (m) where throughput is counted (default: mid-road)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier simulation in --out")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--animate", type=Path, default=None, metavar="RUN.gif",
                   help="also write a top-down animation of the road (one frame per second)")
    p.add_argument("--animate-window", type=float, nargs=2, default=None, metavar=("X0", "X1"),
                   help="the stretch of road animated, m (default: all of it)")
    p.add_argument("--animate-fps", type=int, default=10, metavar="N",
                   help="frames per second of the GIF")
    return p


def given(value, default):
    """``value`` unless it was not given (None): 0 is a value to check, not a default."""
    return default if value is None else value


def build_scenario(args):
    """(scenario, params) from the parsed arguments; a bad value is a ``ValueError`` (one line)
    from the scenario's own checks."""
    sim_opts = {"noise_form": args.noise_form, "human_model": args.human_model,
                "av_controller": args.av_controller if args.num_av else "human"}
    extra = {k: v for k, v in (("dt", args.dt), ("noise", args.noise)) if v is not None}
    if args.scenario == "ring":
        scenario, params = scenarios.ring(given(args.vehicles, 22), args.num_av,
                                          given(args.length, 260.0), **extra, **sim_opts)
    elif args.scenario == "multilane_ring":
        scenario, params = scenarios.multilane_ring(given(args.vehicles, 66),
                                                    given(args.lanes, 3),
                                                    given(args.length, 1000.0), args.num_av,
                                                    **extra, **sim_opts)
    elif args.scenario == "open_road":
        sim_opts["av_controller"] = args.av_controller if args.av_fraction else "human"
        scenario, params = scenarios.open_road(given(args.vehicles, 200),
                                               given(args.length, 2800.0),
                                               inflow_rate=given(args.inflow, 2215.0),
                                               av_fraction=args.av_fraction, **extra, **sim_opts)
    elif args.scenario in highways.SCENARIOS:
        scenario, params = build_highway(args, {**extra, **sim_opts})
    else:
        if args.trajectory is None:
            raise ValueError("--scenario platoon needs --trajectory FOLDER (e.g. an I-24 drive)")
        trajectory = scenarios.load_i24_trajectory(args.trajectory)
        scenario, params = scenarios.platoon(trajectory, given(args.vehicles, 250), args.num_av,
                                             **extra, **sim_opts)
    params = with_av_speed(scenario, params, args.av_speed)
    scenario.check_params(params)
    return scenario, params


def build_highway(args, options: dict):
    """(scenario, params) of a multi-lane open road (``highways.SCENARIOS``)."""
    options["av_controller"] = args.av_controller if args.av_fraction else "human"
    options["av_fraction"] = args.av_fraction
    if args.vehicles is not None:
        options["num_slots"] = args.vehicles
    if args.scenario == "i210":
        road = {"length": given(args.length, 2400.0), "slow_speed": args.slow_speed,
                "inflow_per_lane": given(args.inflow, 2050.0)}
        return highways.i210(given(args.lanes, 5), **road, **options)
    if args.scenario == "merge":
        return highways.merge(main_inflow=given(args.inflow, 2000.0),
                              merge_model=args.merge_model, **options)
    return highways.bottleneck(args.scale, inflow=args.inflow, **options)


def check_arguments(args) -> None:
    """Refuse arguments no scenario check covers: the step count, the seed, the output folder
    (a file, or earlier outputs that ``--overwrite`` must allow replacing)."""
    if args.steps < 1:
        raise ValueError(f"--steps {args.steps}: must be >= 1")
    if not 0 <= args.seed < MAX_SEED:
        raise ValueError(f"--seed {args.seed}: must be in [0, 2^31)")
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out}: is a file, not a folder")
    earlier = [name for name in OUTPUTS if (args.out / name).exists()]
    if earlier and not args.overwrite:
        raise ValueError(f"--out {args.out} already holds {', '.join(earlier)}; pass "
                         "--overwrite to replace them or choose another folder")
    if args.animate is not None:
        animate.check_path(args.animate, args.overwrite)
        animate.check_fps(args.animate_fps)


def with_av_speed(scenario, params, av_speed):
    """Set FollowerStopper's U: given, or the ring's uniform-flow speed, or Flow's 15 m/s."""
    if av_speed is None and scenario.sim.network.topology == "ring":
        per_lane = scenario.num_slots / scenario.sim.network.num_lanes
        gap = params.road.length / per_lane - scenarios.VEHICLE_LENGTH
        av_speed = models.equilibrium_speed(scenario.sim.accel_fn, params.human, jnp.float32(gap))
    if av_speed is None:
        return params
    return params.replace(follower_stopper=params.follower_stopper.replace(U=av_speed))


def summarize(frames, params, scenario, x_count) -> dict:
    """Metrics of a recorded run (numbers as Python floats)."""
    dt = params.dt
    ring_length = params.road.length if scenario.sim.network.topology == "ring" else None
    act = frames.active
    out = {
        "mean_speed": metrics.mean_speed(frames.speed, act),
        "mean_abs_accel": metrics.mean_abs_accel(frames.accel, act),
        "speed_std": metrics.speed_std(frames.speed, act),
        "mpg": energy.mpg(energy.RAV4_V2, frames.speed, frames.accel, dt, act),
        "throughput_veh_per_h": metrics.throughput(frames.position, act, x_count, dt, ring_length),
        "collisions": jnp.sum(frames.collided),
        "min_speed": jnp.min(jnp.where(act, frames.speed, jnp.inf)),
        "lane_changes_per_vehicle_hour": metrics.lane_change_rate(frames.lane, act, dt),
        "waiting_to_enter_mean": jnp.mean(frames.waiting),
        "waiting_to_enter_final": frames.waiting[-1],
    }
    result = {k: float(v) for k, v in out.items()}
    result["numerically_invalid"] = bool(jnp.any(frames.invalid))
    return result


def write_outputs(out: Path, frames, layout: plot.RoadLayout, scenario_name: str,
                  result: dict) -> dict:
    """``trajectory.npz``, the figures and ``metrics.json``, each written atomically; returns
    the trajectory arrays."""
    out.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(getattr(frames, k)) for k in
              ("time", "position", "speed", "accel", "lane", "active", "kind", "waiting")}
    with atomic_path(out / "trajectory.npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    ring_length = layout.length if layout.ring else None
    title = f"{scenario_name}: mean speed {result['mean_speed']:.2f} m/s"
    plot.time_space_diagram(arrays["time"], arrays["position"], arrays["speed"], arrays["active"],
                            ring_length=ring_length, title=title, path=out / "timespace.png")
    plot.speed_plot(arrays["time"], arrays["speed"], arrays["active"],
                    highlight=arrays["kind"][0] == AV, title=title, path=out / "speed.png")
    if layout.num_lanes > 1:
        plot.lane_time_space_diagrams(arrays["time"], arrays["position"], arrays["speed"],
                                      arrays["active"], arrays["lane"], layout,
                                      marked=arrays["kind"] == AV, title=title,
                                      path=out / "timespace_lanes.png")
    write_text_atomic(out / "metrics.json", json.dumps(result, indent=2))
    return arrays


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    compile_cache.enable()
    try:
        check_arguments(args)
        scenario, params = build_scenario(args)
        layout = plot.RoadLayout.of(params.road, ring=scenario.sim.network.topology == "ring")
        animate.check_window(args.animate_window, layout)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    key = jax.random.PRNGKey(args.seed)
    start = time.perf_counter()
    state = scenario.init(params, key)
    run = jax.jit(lambda p, s, k: rollout(scenario.sim, p, s, k, args.steps))
    final, frames = jax.block_until_ready(run(params, state, key))
    wall = time.perf_counter() - start
    share = 0.95 if args.scenario in highways.SCENARIOS else 0.5  # past the merges and drops
    x_count = given(args.throughput_at, share * params.road.length)
    result = {"scenario": args.scenario, "steps": args.steps, "seed": args.seed,
              **summarize(frames, params, scenario, x_count), "wall_s": wall}
    if final.entry is not None:  # multi-lane open road: a full road is reported, never hidden
        result["slots_full_steps"] = int(final.entry.full_steps)
        # lane changes as counted when made (a slot freed and refilled in one step is none)
        hours = float(jnp.sum(frames.active)) * float(params.dt) / 3600.0
        result["lane_changes_per_vehicle_hour"] = int(final.lane_memory.count) / max(hours, 1e-9)
    arrays = write_outputs(args.out, frames, layout, args.scenario, result)
    if args.animate is not None:
        animate.write_gif(args.animate, arrays, layout, window=args.animate_window,
                          fps=args.animate_fps, title=f"{args.scenario}, seed {args.seed}")
    if result["numerically_invalid"]:
        print(f"error: the simulation became numerically invalid at t = "
              f"{first_invalid_time(frames):.1f} s (a non-finite position or speed); its "
              f"metrics are not results (written to {args.out} for inspection)", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>22}: {v:.4g}" if isinstance(v, float) else f"{k:>22}: {v}")
        print(f"{'written':>22}: {args.out}/trajectory.npz, timespace.png, speed.png")
        if args.animate is not None:
            print(f"{'animation':>22}: {args.animate}")
    return 0


def first_invalid_time(frames) -> float:
    """Time (s) of the first recorded step whose state is numerically invalid."""
    invalid = np.asarray(frames.invalid)
    return float(np.asarray(frames.time)[np.argmax(invalid)])


if __name__ == "__main__":
    sys.exit(main())
