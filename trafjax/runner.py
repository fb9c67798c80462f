"""The outer training loop shared by every algorithm: compiled chunks of iterations over vmapped
seeds, a compiled evaluation of every seed's deterministic policy after each chunk, a progress
bar, ``metrics.csv``, orbax checkpoints, resume, and plots at the end.

The host sees the run only between chunks; inside a chunk everything (env steps, buffer writes,
updates) is one XLA program. Chunking does not change the result: a run resumed from a checkpoint
ends exactly where an uninterrupted run from the same seed does.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from trafjax.checkpoint import Checkpointer
from trafjax.envs import make
from trafjax.envs.base import SYNC_AXIS
from trafjax.experiments import Experiment, algorithm_module, from_dict
from trafjax.rl.trainer import Trainer, policy_episode

TARGET_CHUNKS = 25  # about this many progress / log / checkpoint points per run


@dataclasses.dataclass
class Run:
    """Everything a run folder describes, rebuilt from ``config.json``."""

    experiment: Experiment
    env: object
    env_params: object
    trainer: Trainer
    seed: int

    @property
    def num_seeds(self) -> int:
        return self.experiment.seeds

    def init_states(self):
        keys = jax.random.split(jax.random.PRNGKey(self.seed), self.num_seeds)
        init = jax.vmap(self.trainer.init, in_axes=(0, None))
        return jax.jit(init)(keys, self.trainer.default_hparams)


def build(experiment: Experiment, seed: int = 0) -> Run:
    env, env_params = make(experiment.env, **experiment.env_options)
    if experiment.env_params:
        try:
            env_params = env_params.replace(**experiment.env_params)
        except (TypeError, ValueError) as err:
            raise ValueError(f"bad env_params {experiment.env_params}: {err}") from None
    trainer = algorithm_module(experiment.algorithm).make_train(experiment.config, env, env_params)
    return Run(experiment, env, env_params, trainer, seed)


def load_run(run_dir: str | Path) -> Run:
    """Rebuild the ``Run`` of a run folder from its ``config.json``."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run folder (no config.json)")
    saved = json.loads(path.read_text())
    exp = saved["experiment"]
    raw = {"algorithm": exp["algorithm"], "env": exp["env"], "config": exp["config"],
           "env_options": exp["env_options"], "env_params": exp["env_params"],
           "seeds": exp["seeds"], "description": exp["description"]}
    return build(from_dict(exp["name"], raw, []), saved["seed"])


def restore_final_states(run: Run, run_dir: str | Path):
    """The training states of the last checkpoint of a run folder (leading seed axis)."""
    ckpt = Checkpointer(run_dir)
    try:
        saved = ckpt.restore({"states": run.init_states(), "chunk": 0, "wall_s": 0.0})
    finally:
        ckpt.close()
    return saved["states"]


def chunk_length(num_iterations: int) -> int:
    """The divisor of ``num_iterations`` closest to num_iterations / TARGET_CHUNKS."""
    target = max(1.0, num_iterations / TARGET_CHUNKS)
    divisors = [d for d in range(1, num_iterations + 1) if num_iterations % d == 0]
    return min(divisors, key=lambda d: abs(math.log(d / target)))


def make_evaluator(run: Run):
    """Compiled periodic evaluation: one episode of each seed's deterministic policy, vmapped
    over seeds -> (seeds,) returns. None for envs without a fixed ``horizon``."""
    env, params, horizon = run.env, run.env_params, getattr(run.env, "horizon", None)
    if horizon is None:
        return None

    def episode(state, key):
        rewards, _ = policy_episode(env, params, run.trainer.policy(state), key,
                                    lambda step: jnp.where(step.alive, step.reward, 0.0))
        return jnp.sum(rewards)

    return jax.jit(jax.vmap(episode, in_axes=(0, None)))


def metric_rows(metrics: dict, first_iteration: int, wall_s: float,
                eval_returns=None) -> list[dict]:
    """(seeds, chunk) arrays of metrics -> one row per iteration and seed; ``eval_return`` (the
    periodic evaluation at the chunk's end) on the chunk's last iteration, NaN elsewhere."""
    arrays = {k: np.asarray(v) for k, v in metrics.items()}
    seeds, length = next(iter(arrays.values())).shape[:2]
    rows = []
    for i in range(length):
        for s in range(seeds):
            row = {"iteration": first_iteration + i + 1, "seed": s}
            row.update({k: float(v[s, i]) for k, v in arrays.items()})
            if eval_returns is not None:
                row["eval_return"] = float(eval_returns[s]) if i == length - 1 else float("nan")
            row["wall_s"] = wall_s
            rows.append(row)
    return rows


def write_rows(path: Path, rows: list[dict]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        if new:
            writer.writeheader()
        writer.writerows(rows)


def truncate_metrics(path: Path, last_iteration: int) -> None:
    """Drop rows after ``last_iteration`` (written after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= last_iteration]
    path.unlink()
    if rows:
        write_rows(path, rows)


def train(experiment: Experiment, run_dir: str | Path, seed: int = 0, *, resume: bool = False,
          progress: bool = True, checkpoint_every: int = 5, stop_after_chunks: int | None = None):
    """Run (or resume) an experiment into ``run_dir``; returns (Run, final states).

    ``stop_after_chunks`` stops early (as an interruption would), for testing resume.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    run = build(experiment, seed)
    trainer = run.trainer
    length = chunk_length(trainer.num_iterations)
    num_chunks = trainer.num_iterations // length
    states = run.init_states()
    ckpt = Checkpointer(run_dir)
    if not resume and ckpt.latest_step() is not None:
        ckpt.close()
        raise FileExistsError(f"{run_dir} already holds a run; continue it with --resume "
                              "or choose another --out")
    start_chunk, wall_before = 0, 0.0
    if resume and ckpt.latest_step() is not None:
        saved = ckpt.restore({"states": states, "chunk": 0, "wall_s": 0.0})
        states, start_chunk, wall_before = saved["states"], int(saved["chunk"]), float(
            saved["wall_s"])
        truncate_metrics(run_dir / "metrics.csv", start_chunk * length)
    else:
        (run_dir / "metrics.csv").unlink(missing_ok=True)
        (run_dir / "config.json").write_text(json.dumps(
            {"experiment": experiment.to_json(), "seed": seed,
             "num_iterations": trainer.num_iterations,
             "steps_per_iteration": trainer.steps_per_iteration}, indent=2))
    chunk = jax.jit(jax.vmap(lambda s: trainer.run(s, length), axis_name=SYNC_AXIS),
                    donate_argnums=0)
    evaluate = make_evaluator(run)
    total_steps = trainer.num_iterations * trainer.steps_per_iteration
    bar = tqdm(total=total_steps, initial=start_chunk * length * trainer.steps_per_iteration,
               unit="step", unit_scale=True, disable=not progress, desc=experiment.name)
    t0 = time.perf_counter()
    last_return = float("nan")
    try:
        for c in range(start_chunk, num_chunks):
            if stop_after_chunks is not None and c - start_chunk >= stop_after_chunks:
                break
            t_chunk = time.perf_counter()
            states, metrics = chunk(states)
            metrics = jax.device_get(metrics)
            evals = None if evaluate is None else np.asarray(
                evaluate(states, jax.random.PRNGKey(seed + 1_000_003 * (c + 1))))
            wall = wall_before + time.perf_counter() - t0
            write_rows(run_dir / "metrics.csv", metric_rows(metrics, c * length, wall, evals))
            returns = np.asarray(metrics["mean_return"])
            if np.isfinite(returns).any():
                last_return = float(np.nanmean(returns[:, -1])) if np.isfinite(
                    returns[:, -1]).any() else float(np.nanmean(returns))
            steps = length * trainer.steps_per_iteration
            bar.update(steps)
            bar.set_postfix(ret=f"{last_return:.4g}",
                            sps=f"{steps * run.num_seeds / (time.perf_counter() - t_chunk):.3g}")
            if (c + 1) % checkpoint_every == 0 or c + 1 == num_chunks:
                ckpt.save(c + 1, {"states": states, "chunk": c + 1, "wall_s": wall})
    finally:
        bar.close()
        ckpt.close()
    return run, states


def summary(run_dir: str | Path) -> dict:
    """Final numbers of a run folder from its metrics.csv."""
    with (Path(run_dir) / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    column = "policy_return" if "policy_return" in rows[0] else "mean_return"
    last = max(int(r["iteration"]) for r in rows)
    final = [r for r in rows if int(r["iteration"]) == last]
    seeds = sorted({int(r["seed"]) for r in rows})
    returns = [nan_forward_fill([float(r[column]) for r in rows if int(r["seed"]) == s])[-1]
               for s in seeds]
    out = {"iterations": last, "env_steps": float(final[0]["env_steps"]),
           "wall_s": float(final[0]["wall_s"]), "final_mean_return": returns}
    if "eval_return" in rows[0]:
        out["final_eval_return"] = [float(r["eval_return"]) for r in final]
    return out


def final_metric(run_dir: str | Path, name: str) -> float:
    """Mean over seeds of the last finite value of metric ``name`` (NaN if there is none)."""
    with (Path(run_dir) / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    if not rows or name not in rows[0]:
        return float("nan")
    seeds = sorted({int(r["seed"]) for r in rows})
    last = [nan_forward_fill([float(r[name]) for r in rows if int(r["seed"]) == s])[-1]
            for s in seeds]
    return float(np.nanmean(last)) if np.isfinite(last).any() else float("nan")


def final_policy(run: Run, states, seed_index: int = 0):
    """The deterministic policy (obs -> action) of one seed of ``states``."""
    state = jax.tree.map(lambda x: x[seed_index], states)
    return run.trainer.policy(state)


def nan_forward_fill(x: np.ndarray) -> np.ndarray:
    out = np.array(x, dtype=float)
    for i in range(1, len(out)):
        if not np.isfinite(out[i]):
            out[i] = out[i - 1]
    return out


def learning_curve(run_dir: str | Path, path: str | Path | None = None, ax=None, label=None,
                   column: str | None = None):
    """Mean and min-max band over seeds of ``column`` (default: the episode return,
    ``mean_return`` or ``policy_return``) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with (Path(run_dir) / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    # gradient-free learners report the unperturbed policy's return apart from the population's
    ylabel = column or "episode return"
    column = column or ("policy_return" if "policy_return" in rows[0] else "mean_return")
    seeds = sorted({int(r["seed"]) for r in rows})
    steps = np.array(sorted({float(r["env_steps"]) for r in rows}))
    curves = np.full((len(seeds), len(steps)), np.nan)
    index = {s: i for i, s in enumerate(steps)}
    for r in rows:
        curves[int(r["seed"]), index[float(r["env_steps"])]] = float(r[column])
    curves = np.stack([nan_forward_fill(c) for c in curves])
    if not np.isfinite(curves).any():
        curves = np.zeros_like(curves)  # no episode finished yet: an empty curve
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6, 3.8), dpi=120)
    with warnings.catch_warnings():  # iterations before the first finished episode are NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, low, high = np.nanmean(curves, 0), np.nanmin(curves, 0), np.nanmax(curves, 0)
    line, = ax.plot(steps, mean, label=label or f"{len(seeds)} seeds, mean")
    ax.fill_between(steps, low, high, alpha=0.25, color=line.get_color())
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.legend()
    if own:
        fig.tight_layout()
        if path is not None:
            fig.savefig(path)
        plt.close(fig)
    return ax

