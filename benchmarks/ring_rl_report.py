"""Ch. 3.2.2 report: trained ring policies against the uniform-flow speed, per ring length.

    python benchmarks/ring_rl_report.py runs/ppo_ring runs/trpo_ring [--episodes 3]

Prints a markdown table (every training seed's policy drives ``--episodes`` episodes per length)
and writes ``docs/figures/ring_learning_curves.png`` and one time-space diagram per run
(``docs/figures/ring_timespace_<experiment>.png``, after the same 200 s all-human warm-up as the
hand-crafted controllers' figures of ``ring_controllers.py``, so that a wave has formed).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from trafjax import runfolder, runner  # noqa: E402
from trafjax.evaluate import evaluate_run, policy_timespace  # noqa: E402

LENGTHS = [220, 230, 240, 250, 260, 270]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--figures", type=Path, default=Path("docs/figures"))
    args = p.parse_args(argv)
    args.figures.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    print("| policy | L (m) | mean speed (m/s) | v*(L) (m/s) | speed / v* | per-seed mean speeds"
          " | MPG | mean abs accel (m/s^2) | collisions |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run_dir in args.runs:
        rows, label = evaluate_run(run_dir, LENGTHS, args.episodes, jax.random.PRNGKey(0))
        for r in rows:
            seeds = ", ".join(f"{x:.2f}" for x in r["per_seed_mean_speed"])
            print(f"| {label} | {r['length']} | {r['mean_speed']:.3f} | "
                  f"{r['uniform_flow_speed']:.3f} | "
                  f"{r['mean_speed'] / r['uniform_flow_speed']:.3f} | {seeds} | {r['mpg']:.2f} | "
                  f"{r['mean_abs_accel']:.3f} | {r['collisions']} |")
        run = runner.load_run(run_dir)
        runfolder.learning_curve(run_dir, ax=ax, label=run.experiment.name)
        states = runner.restore_final_states(run, run_dir)
        policy_timespace(run.env, run.env_params, runner.final_policy(run, states),
                         args.figures / f"ring_timespace_{run.experiment.name}.png",
                         title=f"{run.experiment.name} policy, seed 0\n(from t = 0, after a 200 s "
                               "all-human warm-up)", warmup_steps=2000)
    ax.set_title("ring-v0: return per episode (mean, min-max over seeds)")
    fig.tight_layout()
    fig.savefig(args.figures / "ring_learning_curves.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
