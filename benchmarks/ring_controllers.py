"""Hand-crafted AV controllers on ``ring-v0`` by ring length (thesis Fig. 3.5 / 3.6).

    python benchmarks/ring_controllers.py [--seeds 3] [--figures docs/figures]

Prints a markdown table (mean speed over the last 100 s against the uniform-flow speed v*(L), MPG,
mean |accel|, collisions) for the all-human ring, FollowerStopper and PI with saturation, and
writes time-space diagrams of one 260 m episode per controller.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

from trafjax.evaluate import CONTROLLERS, controller_env, evaluate_lengths, run_episode
from trafjax.sim import plot

TITLES = {"human": "all human", "follower_stopper": "FollowerStopper, U = v*(260 m)",
          "pi_saturation": "PI with saturation"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--lengths", default="220,230,240,250,260,270")
    p.add_argument("--figure-length", type=int, default=260)
    p.add_argument("--figure-warmup", type=int, default=2000,
                   help="warm-up steps of the figure episodes, long enough for a wave to form")
    p.add_argument("--figures", type=Path, default=Path("docs/figures"))
    args = p.parse_args(argv)
    lengths = [int(x) for x in args.lengths.split(",")]
    args.figures.mkdir(parents=True, exist_ok=True)
    print("| controller | L (m) | mean speed (m/s) | v*(L) (m/s) | speed / v* | MPG "
          "| mean abs accel (m/s^2) | collisions |")
    print("|---|---|---|---|---|---|---|---|")
    for controller in CONTROLLERS:
        env, params = controller_env("ring-v0", controller, "plain", 260.0)
        rows = evaluate_lengths(env, params, lengths, args.seeds, jax.random.PRNGKey(0))
        for r in rows:
            print(f"| {controller} | {r['length']} | {r['mean_speed']:.3f} | "
                  f"{r['uniform_flow_speed']:.3f} | {r['mean_speed'] / r['uniform_flow_speed']:.3f}"
                  f" | {r['mpg']:.2f} | {r['mean_abs_accel']:.3f} | {r['collisions']} |")
        env, params = controller_env("ring-v0", controller, "plain", 260.0,
                                     warmup_steps=args.figure_warmup)
        fixed = params.replace(length_min=args.figure_length, length_max=args.figure_length)
        frames = jax.jit(lambda k, e=env, q=fixed: run_episode(e, q, k))(jax.random.PRNGKey(1))
        plot.time_space_diagram(
            np.asarray(frames.time), np.asarray(frames.position), np.asarray(frames.speed),
            np.asarray(frames.active), ring_length=float(args.figure_length), max_speed=8.0,
            title=f"L = {args.figure_length} m: {TITLES[controller]}\n"
                  f"(from t = 0, after a {args.figure_warmup * 0.1:.0f} s all-human warm-up)",
            path=args.figures / f"ring_timespace_{controller}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
