"""Thesis Ch. 6 tables for the human baseline, the global-sensing expert and imitated policies.

    python benchmarks/ch6_tables.py --table platoon [--figure docs/figures/ch6_timespace.png]
    python benchmarks/ch6_tables.py --table platoon --run runs/dagger_i24 [--no-fs] [--noise 0]
    python benchmarks/ch6_tables.py --table bottleneck [--seeds 1] [--small]

``platoon``: Table 6.4's columns (distance travelled by the AV slots, MPG of the AVs, MPG of all)
on every shipped I-24 drive, human, the global-sensing expert and the downstream-U
FollowerStopper (Ch. 5's expert; ``--no-fs`` leaves it out), the averages, and the thesis's
averages beside. ``--run DIR`` adds the trained policy of a ``platoon-imitation-v0`` run folder
(every training seed: the mean, and the spread over seeds as min-max); ``--noise`` sets the
humans' acceleration noise (0: the setting of ``benchmarks/optimal_bound.py``). ``--figure``
draws the time-space diagrams of ``--figure-drive``, one panel per controller (human, expert and
the run's seed 0 with ``--run``).
``bottleneck``: Table 6.3's columns (throughput at 1 km and 9 km over the control hour, MPG of
the AVs and of all vehicles on 0-12 km) at T = 1.4 ... 1.8 s, after a 3600 s warm-up (``--small``:
a 3 km road with the bottleneck at 2 km, 600 s + 600 s, counts at 0.5 and 1.5 km, to try it).
Markdown tables on stdout; ``--json FILE`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax import compile_cache, data
from trafjax.evaluate_ch6 import bottleneck_rows, drive_env, evaluate_drive, zero_policy
from trafjax.rl.trainer import policy_episode
from trafjax.sim import plot

T_VALUES = (1.4, 1.5, 1.6, 1.7, 1.8)
THESIS_63 = {1.4: (1858, 1862, 42.32, 57.93, 58.15), 1.5: (1740, 1709, 43.10, 52.20, 52.21),
             1.6: (1638, 1592, 41.95, 47.40, 47.37), 1.7: (1512, 1500, 39.47, 43.56, 43.56),
             1.8: (1458, 1425, 38.71, 40.49, 40.50)}
"""T -> human throughput at 1 km, at 9 km (veh/h), human MPG all, expert MPG AVs, expert MPG all."""
THESIS_64 = {"human": (13.53, None, 39.23), "expert": (13.44, 46.0, 45.73)}
CONTROLLERS = (("human", "global"), ("expert", "global"), ("expert", "follower_stopper"))
"""(controller, expert) of the platoon rows: the human baseline, the global-sensing expert and
FollowerStopper with gap recovery whose U is the mean segment speed of the 3000 m ahead."""
FIGURE_DRIVE = "2021-04-07-12-33-03_0_11294"  # the most congested shipped drive
SMALL = {"length": 3000.0, "start": 2000.0, "num_slots": 300, "warmup_steps": 6000,
         "horizon": 6000, "count_at": (500.0, 1500.0)}


def platoon_table(figure: Path | None, run: str | None = None, fs: bool = True,
                  noise: float | None = None, figure_drive: str = FIGURE_DRIVE) -> list[dict]:
    controllers = [c for c in CONTROLLERS if fs or c[1] == "global"]
    if run is not None:
        controllers.append((run, "global"))
    rows = []
    for drive in data.i24_drives():
        for controller, expert in controllers:
            start = time.perf_counter()
            row = evaluate_drive(drive, controller, expert=expert, noise=noise)
            row["controller"] = controller if expert == "global" else f"{controller} ({expert})"
            row["wall_s"] = time.perf_counter() - start
            rows.append(row)
    print_platoon(rows)
    if figure is not None:
        timespace(figure_drive, [c for c, e in controllers if e == "global"], figure, noise)
    return rows


def spread(row: dict, key: str) -> str:
    """' [min-max]' over a run's training seeds ('' for built-in controllers)."""
    if "per_seed" not in row:
        return ""
    values = [r[key] for r in row["per_seed"]]
    return f" [{min(values):.2f}-{max(values):.2f}]"


def print_platoon(rows: list[dict]) -> None:
    """The per-drive rows (gain over the drive's human row), then each controller's average."""
    print("| drive | controller | distance (km) | MPG AVs | MPG all | collisions |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        human = next(h for h in rows if h["drive"] == r["drive"] and h["controller"] == "human")
        gain = "" if r is human else f" ({r['mpg_all'] / human['mpg_all'] - 1:+.1%})"
        print(f"| {r['drive']} | {r['controller']} | {r['distance_km']:.2f}"
              f"{spread(r, 'distance_km')} | {r['mpg_av']:.2f}{spread(r, 'mpg_av')} | "
              f"{r['mpg_all']:.2f}{gain}{spread(r, 'mpg_all')} | {r['collisions']} |")
    for controller in dict.fromkeys(r["controller"] for r in rows):
        mine = [r for r in rows if r["controller"] == controller]
        d, a, m = (np.mean([r[k] for r in mine]) for k in ("distance_km", "mpg_av", "mpg_all"))
        td, ta, tm = THESIS_64.get(controller, ("-", None, "-"))
        print(f"| **average** | {controller} | {d:.2f} | {a:.2f} | {m:.2f} | thesis: {td} km, "
              f"{ta if ta else '-'} / {tm} mpg |")


def timespace(drive: str, controllers: list[str], path: Path, noise: float | None) -> None:
    """Time-space diagrams of one drive, one panel per controller (a run folder: seed 0)."""
    import matplotlib.pyplot as plt

    from trafjax.fileio import save_figure

    fig, axes = plt.subplots(len(controllers), 1, figsize=(9, 3.2 * len(controllers)), dpi=90,
                             sharex=True, squeeze=False)
    for ax, controller in zip(axes[:, 0], controllers, strict=True):
        env, params, run = drive_env(drive, controller)
        if noise is not None:
            params = params.replace(sim=params.sim.replace(noise=noise))
        if run is None:
            policy, label = zero_policy(env, params), controller
        else:
            from trafjax import runner

            states = runner.restore_final_states(run, controller)
            policy = run.trainer.policy(jax.tree.map(lambda x: x[0], states))
            label = f"imitated ({run.experiment.name}, seed 0)"
        frames, _ = jax.jit(lambda k, env=env, params=params, policy=policy: policy_episode(
            env, params, policy, k, lambda s: (
                s.state.traffic.time, s.state.traffic.position, s.state.traffic.speed,
                s.state.traffic.active)))(jax.random.PRNGKey(0))
        t, x, v, act = (np.asarray(a) for a in frames)
        plot.time_space_diagram(t, x, v, act, max_speed=35.0, ax=ax,
                                title=f"{label}: I-24 drive {drive}")
    fig.tight_layout()
    save_figure(fig, path)
    print(f"figure: {path}")


def bottleneck_table(seeds: int, small: bool) -> list[dict]:
    start = time.perf_counter()
    rows = bottleneck_rows(T_VALUES, seeds=seeds, **(SMALL if small else {}))
    wall = time.perf_counter() - start
    print("| T (s) | controller | throughput 1 km -> 9 km (veh/h) | MPG AVs | MPG all | "
          "thesis (veh/h; MPG AVs / all) | collisions |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        q1, q9, mh, ma, me = THESIS_63[r["T"]]
        thesis = (f"{q1} -> {q9}; - / {mh}" if r["controller"] == "human"
                  else f"{ma} / {me}")
        print(f"| {r['T']:.1f} | {r['controller']} | {r['throughput_1km']:.0f} -> "
              f"{r['throughput_9km']:.0f} | {r['mpg_av']:.2f} | {r['mpg_all']:.2f} | {thesis} | "
              f"{r['collisions']} |")
    print(f"wall time {wall:.0f} s (both controllers, {len(T_VALUES)} T x {seeds} seeds each, "
          "compile included)")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--table", choices=("platoon", "bottleneck"), required=True)
    p.add_argument("--seeds", type=int, default=1, help="bottleneck episodes per T")
    p.add_argument("--small", action="store_true", help="bottleneck: the small road")
    p.add_argument("--figure", type=Path, default=None, help="platoon: time-space figure path")
    p.add_argument("--figure-drive", default=FIGURE_DRIVE, help="platoon: the figure's drive")
    p.add_argument("--run", default=None, help="platoon: a platoon-imitation-v0 run folder")
    p.add_argument("--no-fs", action="store_true",
                   help="platoon: leave out the downstream-U FollowerStopper rows")
    p.add_argument("--noise", type=float, default=None,
                   help="platoon: the humans' acceleration noise std (m/s^2; default the env's)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    compile_cache.enable()
    jnp.zeros(())  # initialise the backend before timing
    if args.table == "platoon":
        rows = platoon_table(args.figure, args.run, not args.no_fs, args.noise,
                             args.figure_drive)
    else:
        rows = bottleneck_table(args.seeds, args.small)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
