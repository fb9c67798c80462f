"""Thesis Ch. 6 tables for the human baseline and the global-sensing expert.

    python benchmarks/ch6_tables.py --table platoon [--figure docs/figures/ch6_timespace.png]
    python benchmarks/ch6_tables.py --table bottleneck [--seeds 1] [--small]

``platoon``: Table 6.4's columns (distance travelled by the AV slots, MPG of the AVs, MPG of all)
on every shipped I-24 drive, human, the global-sensing expert and the downstream-U
FollowerStopper (Ch. 5's expert), the averages, and the thesis's averages beside.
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
from trafjax.envs.platoon import PlatoonImitationEnv
from trafjax.evaluate_ch6 import bottleneck_rows, evaluate_drive, zero_policy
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
SMALL = {"length": 3000.0, "start": 2000.0, "num_slots": 300, "warmup_steps": 6000,
         "horizon": 6000, "count_at": (500.0, 1500.0)}


def platoon_table(figure: Path | None) -> list[dict]:
    rows = []
    for drive in data.i24_drives():
        for controller, expert in CONTROLLERS:
            start = time.perf_counter()
            row = evaluate_drive(drive, controller, expert=expert)
            row["controller"] = controller if expert == "global" else f"{controller} ({expert})"
            row["wall_s"] = time.perf_counter() - start
            rows.append(row)
    print("| drive | controller | distance (km) | MPG AVs | MPG all | collisions |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        human = next(h for h in rows if h["drive"] == r["drive"] and h["controller"] == "human")
        gain = "" if r is human else f" ({r['mpg_all'] / human['mpg_all'] - 1:+.1%})"
        print(f"| {r['drive']} | {r['controller']} | {r['distance_km']:.2f} | {r['mpg_av']:.2f} | "
              f"{r['mpg_all']:.2f}{gain} | {r['collisions']} |")
    for controller in dict.fromkeys(r["controller"] for r in rows):
        mine = [r for r in rows if r["controller"] == controller]
        d, a, m = (np.mean([r[k] for r in mine]) for k in ("distance_km", "mpg_av", "mpg_all"))
        td, ta, tm = THESIS_64.get(controller, ("-", None, "-"))
        print(f"| **average** | {controller} | {d:.2f} | {a:.2f} | {m:.2f} | thesis: {td} km, "
              f"{ta if ta else '-'} / {tm} mpg |")
    if figure is not None:
        timespace_pair(data.i24_drives()[4], figure)
    return rows


def timespace_pair(drive: str, path: Path) -> None:
    """Time-space diagrams of one drive, human (top) and expert (bottom)."""
    import matplotlib.pyplot as plt

    from trafjax.fileio import save_figure

    fig, axes = plt.subplots(2, 1, figsize=(9, 8), dpi=110, sharex=True)
    for ax, controller in zip(axes, ("human", "expert"), strict=True):
        env = PlatoonImitationEnv(drive=drive, controller=controller)
        params = env.default_params()
        frames, _ = jax.jit(lambda k, env=env, params=params: policy_episode(
            env, params, zero_policy(env, params), k, lambda s: (
                s.state.traffic.time, s.state.traffic.position, s.state.traffic.speed,
                s.state.traffic.active)))(jax.random.PRNGKey(0))
        t, x, v, act = (np.asarray(a) for a in frames)
        plot.time_space_diagram(t, x, v, act, max_speed=35.0, ax=ax,
                                title=f"{controller}: I-24 drive {drive}")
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
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    compile_cache.enable()
    jnp.zeros(())  # initialise the backend before timing
    if args.table == "platoon":
        rows = platoon_table(args.figure)
    else:
        rows = bottleneck_table(args.seeds, args.small)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
