"""Does the manager's critic reach its fixed point? Q against r_m / (1 - gamma) over training.

    python benchmarks/hrl_critic_tracking.py --runs runs/cher_ring,runs/hrl_ring
        [--figure docs/figures/hrl_ring_5e5/hrl_manager_critic.png]

For each hierarchical run folder (its ``metrics.csv`` and ``config.json``) and each 10% of its
training, per seed: the manager critic's mean Q over its replay batches (``manager_q_mean``) and
the value its targets converge to when the policy is held fixed, r_m / (1 - gamma). r_m is the
mean manager reward per meta-period of the training episodes, ``mean_return`` / (horizon /
meta_period) x ``manager_reward_scale``, averaged over the last ``--window`` iterations: the
environment reward summed over a meta-period, as the manager is paid it. The episodes end by
truncation, so the targets bootstrap and the fixed point is the infinite-horizon one. The
cooperative term of CHER (lambda r_w, about 0.1% of r_m on the ring) is left out. Prints a table
(the mean over seeds of Q and of the fixed point, and their ratio) and plots both.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from trafjax.envs import make  # noqa: E402
from trafjax.envs.traffic import fixed_horizon  # noqa: E402


def read_run(run_dir: Path) -> tuple[str, dict[str, np.ndarray], float]:
    """-> (name, columns as (seeds, iterations) arrays, meta-periods per episode / (1 - gamma)
    / the manager's reward scale)."""
    spec = json.loads((run_dir / "config.json").read_text())["experiment"]
    config = spec["config"]
    env, _ = make(spec["env"], **spec.get("env_options", {}))
    periods = fixed_horizon(env) / config["meta_period"]
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    seeds = sorted({int(r["seed"]) for r in rows})

    def column(name):
        return np.array([[float(r[name]) for r in rows if int(r["seed"]) == s] for s in seeds])

    cols = {k: column(k) for k in ("env_steps", "manager_q_mean", "mean_return")}
    scale = config.get("manager_reward_scale", 1.0)
    return spec["name"], cols, periods * (1.0 - config["gamma"]) / scale


def trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the finite entries of the last ``window`` iterations, along the last axis
    (iterations with no finished episode log NaN; ring lengths make single returns vary 3x)."""
    finite = np.isfinite(x)
    total = np.cumsum(np.where(finite, x, 0.0), -1)
    count = np.cumsum(finite, -1)

    def lagged(c):
        return np.concatenate([np.zeros_like(c[..., :window]), c[..., :-window]], -1)

    with np.errstate(invalid="ignore"):
        return (total - lagged(total)) / (count - lagged(count))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", required=True, help="comma-separated hierarchical run folders")
    p.add_argument("--figure", default=None)
    p.add_argument("--window", type=int, default=50, help="iterations averaged for r_m")
    args = p.parse_args(argv)
    fig, ax = plt.subplots(figsize=(7, 4))
    print(f"{'run':>16} {'env steps':>10} {'Q_m':>8} {'r_m/(1-g)':>10} {'ratio':>6}")
    for run in args.runs.split(","):
        name, cols, denominator = read_run(Path(run))
        steps = cols["env_steps"][0]
        q = cols["manager_q_mean"]
        target = trailing_mean(cols["mean_return"], args.window) / denominator
        for i in np.linspace(len(steps) // 10, len(steps) - 1, 10).astype(int):
            qm, tm = np.nanmean(q[:, i]), np.nanmean(target[:, i])
            print(f"{name:>16} {steps[i]:>10.0f} {qm:>8.1f} {tm:>10.1f} {qm / tm:>6.2f}")
        learning = np.isfinite(q).all(0) & np.isfinite(target).all(0)  # after the random steps
        steps, q, target = steps[learning], q[:, learning], target[:, learning]
        line, = ax.plot(steps, q.mean(0), label=f"{name}: Q_m")
        ax.fill_between(steps, q.min(0), q.max(0), color=line.get_color(), alpha=0.2)
        ax.plot(steps, target.mean(0), "--", color=line.get_color(),
                label=f"{name}: r_m / (1 - gamma)")
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("manager value")
    ax.set_title("manager critic against its fixed point (mean, min-max over seeds)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    if args.figure:
        Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.figure, dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
