"""The outer training loop shared by every algorithm: compiled chunks of iterations over vmapped
seeds, a compiled evaluation of every seed's deterministic policy after each chunk, a progress
bar, ``metrics.csv``, orbax checkpoints, resume, and plots at the end.

The replicas (seeds, or cells x seeds) are vmapped, and split over XLA host devices when the
process has several (``trafjax.replicas``; ``python -m trafjax.train --devices D``).
The host sees the run only between chunks; inside a chunk everything (env steps, buffer writes,
updates) is one XLA program. Chunking does not change the result: a run resumed from a checkpoint
ends exactly where an uninterrupted run from the same seed does. ``train_cells`` runs the same
loop for several run folders at once (a grid's cells, which differ only in traced
hyperparameters), as one program over cells x seeds.

No silent wrong answers, no lost data. Every check (config, env, seed, the run folder) happens
before anything is written; a fresh run refuses a non-empty folder unless ``overwrite``, which
removes only a run's own files (``RUN_FILES``, ``checkpoints/``). After each chunk the training
states and metrics are checked for non-finite values (``NonFiniteError``; that state is not
checkpointed). SIGINT / SIGTERM stop the run at the next chunk boundary with a checkpoint
(``Interrupted``). A resume never rewrites ``metrics.csv``: it appends the rows it lacks.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from trafjax.checkpoint import Checkpointer, CheckpointError, damage, open_checkpoints, saved_steps
from trafjax.envs import make
from trafjax.envs.base import SYNC_AXIS
from trafjax.envs.registry import (
    UNRECORDED_STATIC_OPTIONS,
    pinned_options,
    static_options,
    with_overrides,
)
from trafjax.envs.traffic import fixed_horizon
from trafjax.experiments import Experiment, algorithm_module, from_dict
from trafjax.fileio import write_text_atomic
from trafjax.guards import Interrupted, NonFiniteError, stop_requests
from trafjax.replicas import over_replicas
from trafjax.rl.trainer import Trainer, policy_episode
from trafjax.runfolder import (
    Cell,
    RunFolderError,
    check_fresh_folder,
    checkpoint_tree,
    clear_run_files,
    logged_progress,
    one_line,
    record_chunk,
)
from trafjax.validation import ValidationError

TARGET_CHUNKS = 25  # about this many progress / log / checkpoint points per run
SEED_LIMIT = 2**31  # seeds are 0 <= seed < SEED_LIMIT (larger ones would wrap in a PRNG key)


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
        return init_replicas([self])


def init_replicas(runs: list[Run]):
    """The initial states of every seed of every run (of one ``program``), stacked on one
    replica axis (runs x seeds), from one compiled ``init``: a run's seeds get the keys
    ``train`` gives them (split from its seed) and its own hyperparameters."""
    keys = jnp.concatenate([jax.random.split(jax.random.PRNGKey(r.seed), r.num_seeds)
                            for r in runs])
    hparams = {k: jnp.concatenate([jnp.full(r.num_seeds, r.trainer.default_hparams[k])
                                   for r in runs]) for k in runs[0].trainer.default_hparams}
    return jax.jit(jax.vmap(runs[0].trainer.init, axis_name=SYNC_AXIS))(keys, hparams)


def stack_cells(cells: list[Cell]):
    """-> (the cells' states on one replica axis, each cell's (first, end) replica); the
    cells give their states up (they are donated to the compiled chunk)."""
    bounds = np.cumsum([0] + [c.run.num_seeds for c in cells])
    states = cells[0].states if len(cells) == 1 else jax.tree.map(
        lambda *x: jnp.concatenate(x), *[c.states for c in cells])
    for c in cells:
        c.states = None
    return states, [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]


def take(states, lo: int, hi: int):
    """Replicas ``lo:hi`` of stacked states."""
    return jax.tree.map(lambda x: x[lo:hi], states)


def check_seed(seed) -> None:
    """Raise ``ValidationError`` unless ``seed`` is an integer in [0, SEED_LIMIT)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not (
            0 <= seed < SEED_LIMIT):
        raise ValidationError(f"seed {seed}: must be an integer in [0, {SEED_LIMIT - 1}] "
                              "(a PRNG key holds 32 bits)")


def build(experiment: Experiment, seed: int = 0, prepare: bool = True) -> Run:
    """The env, env params and trainer of ``experiment``: every config check happens here,
    before anything is compiled or written. ``prepare``: run the env's one-off
    ``prepare_params`` (off for evaluations that do not need it, e.g. a warm-start bank)."""
    check_seed(seed)
    env, env_params = make(experiment.env, **experiment.env_options)
    if experiment.env_params:
        try:
            env_params = with_overrides(env_params, experiment.env_params)
        except (TypeError, ValueError) as err:
            raise ValueError(f"bad env_params {experiment.env_params}: {err}") from None
        env.check_params(env_params)
    if prepare:
        env_params = env.prepare_params(env_params)
    config, inputs = experiment.config, {}
    if experiment.algorithm == "hierarchy" and config.frozen_worker:  # worker transfer
        inputs["frozen_worker"] = load_frozen_worker(config.frozen_worker,
                                                     config.frozen_worker_seed)
    if experiment.algorithm == "trpo" and config.init_policy:  # warm start (Ch. 7.3.2)
        inputs["initial_policy"] = load_final_policy(config.init_policy, config.init_policy_seed)
    trainer = algorithm_module(experiment.algorithm).make_train(config, env, env_params, **inputs)
    return Run(experiment, env, env_params, trainer, seed)


def final_state_of_seed(run_dir: str | Path, seed: int, algorithm: str, option: str, select):
    """``select(final states)`` of seed ``seed`` of the ``algorithm`` run in ``run_dir`` at its
    last checkpoint, as host arrays: what a config ``option`` (a run folder, with
    ``<option>_seed``) starts from. A run of another algorithm or a missing seed is a
    ``ValueError`` naming the option."""
    run = load_run(run_dir)
    if run.experiment.algorithm != algorithm:
        raise ValueError(f"{option} {run_dir} is a {run.experiment.algorithm} run, not a "
                         f"{algorithm} run")
    if not 0 <= seed < run.num_seeds:
        raise ValueError(f"{option}_seed {seed} is not a seed of {run_dir} "
                         f"({run.num_seeds} seeds)")
    picked = select(restore_final_states(run, run_dir))
    return jax.tree.map(lambda x: np.asarray(x[seed]), picked)


def load_frozen_worker(run_dir: str | Path, seed: int):
    """The final worker (``TD3Learner``) and worker observation statistics of seed ``seed`` of
    the hierarchy run in ``run_dir`` (host arrays), for a hierarchy's ``frozen_worker``."""
    return final_state_of_seed(run_dir, seed, "hierarchy", "frozen_worker",
                               lambda states: (states.worker, states.worker_stats))


def load_final_policy(run_dir: str | Path, seed: int):
    """(policy params, observation statistics) of seed ``seed`` of the TRPO run in
    ``run_dir`` at its last checkpoint (host arrays), for a TRPO ``init_policy``."""
    return final_state_of_seed(run_dir, seed, "trpo", "init_policy",
                               lambda states: (states.policy, states.obs_stats))


def read_config(run_dir: str | Path) -> tuple[Experiment, int]:
    """The experiment and seed recorded in a run folder's ``config.json``; ``RunFolderError``
    if there is none or it is damaged (invalid JSON, missing keys, wrong types). The env's
    recorded static options (for a folder older than the record,
    ``registry.UNRECORDED_STATIC_OPTIONS``) that are no longer its defaults join
    ``env_options``, so the env is rebuilt as it was trained."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise RunFolderError(f"{run_dir} is not a run folder (no config.json)")
    try:
        saved = json.loads(path.read_text())
        exp, seed = saved["experiment"], saved["seed"]
        raw = {key: exp[key] for key in ("algorithm", "env", "config", "env_options",
                                         "env_params", "seeds", "description")}
        recorded = saved.get("env_static_options", UNRECORDED_STATIC_OPTIONS.get(exp["env"]))
        if recorded is not None:  # the env as trained, whatever today's defaults
            raw["env_options"] = pinned_options(exp["env"], raw["env_options"], recorded)
        check_seed(seed)
        return from_dict(exp["name"], raw, []), seed
    except OSError as err:
        raise RunFolderError(f"{path} cannot be read ({err.strerror})") from None
    except KeyError as err:
        raise RunFolderError(f"{path} is damaged (no {err} entry)") from None
    except (ValueError, TypeError, AttributeError) as err:
        raise RunFolderError(f"{path} is damaged ({one_line(err)})") from None


def load_run(run_dir: str | Path, prepare: bool = True) -> Run:
    """Rebuild the ``Run`` of a run folder from its ``config.json`` (``prepare``: as ``build``)."""
    return build(*read_config(run_dir), prepare=prepare)


def restore_final_states(run: Run, run_dir: str | Path):
    """The training states of the last checkpoint of a run folder (leading seed axis)."""
    ckpt = open_checkpoints(Path(run_dir))
    try:
        saved = ckpt.restore(checkpoint_tree(run.init_states()))
    finally:
        ckpt.close()
    return saved["states"]


def chunk_length(num_iterations: int) -> int:
    """The divisor of ``num_iterations`` closest to num_iterations / TARGET_CHUNKS."""
    target = max(1.0, num_iterations / TARGET_CHUNKS)
    divisors = [d for d in range(1, num_iterations + 1) if num_iterations % d == 0]
    return min(divisors, key=lambda d: abs(math.log(d / target)))


def make_chunk(trainer: Trainer, length: int, num_replicas: int,
               max_devices: int | None = None):
    """The compiled chunk: ``length`` iterations of every replica (seeds, or cells x seeds),
    vmapped and split over the host devices (``replicas.over_replicas``, at most
    ``max_devices``), the states donated; ``(states,) -> (states, metrics)``."""
    return over_replicas(lambda s: trainer.run(s, length), num_replicas, donate=True,
                         max_devices=max_devices)


def make_evaluator(run: Run, num_replicas: int | None = None):
    """Compiled periodic evaluation: one episode of each replica's deterministic policy (the
    run's seeds unless ``num_replicas`` is given), vmapped over replicas and split over the host
    devices as the chunk is -> (replicas,) returns. None for envs without a fixed ``horizon``."""
    env, params, horizon = run.env, run.env_params, fixed_horizon(run.env)
    if horizon is None:
        return None

    def episode(state, key):
        rewards, _ = policy_episode(env, params, run.trainer.policy(state), key,
                                    lambda step: jnp.where(step.alive, step.reward, 0.0))
        return jnp.sum(rewards)

    return over_replicas(episode, run.num_seeds if num_replicas is None else num_replicas)


def start_fresh(run: Run, run_dir: Path, overwrite: bool, states=None):
    """Check the folder, and only then clear it (``overwrite``) and write ``config.json``;
    -> the initial states (``states``, default ``run.init_states()``)."""
    check_fresh_folder(run_dir, run.experiment.name, overwrite)
    states = run.init_states() if states is None else states
    if overwrite and run_dir.is_dir():
        clear_run_files(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_dir / "config.json", json.dumps(
        {"experiment": run.experiment.to_json(), "seed": run.seed,
         "num_iterations": run.trainer.num_iterations,
         "steps_per_iteration": run.trainer.steps_per_iteration,
         "env_static_options": static_options(run.env)}, indent=2))
    return states


def restore_point(run: Run, run_dir: Path, ckpt: Checkpointer, fallback: bool):
    """(the step a resume starts from, its restored checkpoint tree): the newest checkpoint,
    with ``fallback`` the newest intact one."""
    if read_config(run_dir) != (run.experiment, run.seed):
        raise RunFolderError(f"{run_dir} holds a run configured otherwise; a resume continues "
                             "it as configured (start a new run to change it)")
    step = ckpt.latest_step()
    if fallback:
        intact = ckpt.intact_steps()
        if not intact:
            raise CheckpointError(f"no intact checkpoint in {ckpt.path}; start the run afresh "
                                  "with --overwrite")
        step = intact[0]
    return step, ckpt.restore(checkpoint_tree(run.init_states()), step)


def drop_damaged_after(ckpt: Checkpointer, step: int) -> None:
    """Remove the checkpoints newer than ``step`` (damaged ones a fallback resume passed over
    and recomputes), each with a note on stderr."""
    for newer in (s for s in saved_steps(ckpt.run_dir) if s > step):
        print(f"note: checkpoint {newer} is damaged ({damage(ckpt.path / str(newer))}); "
              f"removed it, resuming from checkpoint {step}", file=sys.stderr)
        ckpt.remove(newer)


def latest_return(metrics: dict, last: float) -> float:
    """The progress bar's return: the mean over seeds of the chunk's last finite returns."""
    returns = np.asarray(metrics["mean_return"])
    if not np.isfinite(returns).any():
        return last
    final = returns[:, -1]
    return float(np.nanmean(final if np.isfinite(final).any() else returns))


def open_cell(run: Run, run_dir: str | Path, *, resume: bool = False, overwrite: bool = False,
              fallback: bool = False, states=None) -> Cell:
    """A run folder ready to train. Fresh: the folder is checked, then (``overwrite``) cleared
    and given ``config.json``; it starts from ``states`` (default ``run.init_states()``).
    ``resume``: restored from the newest checkpoint (``fallback``: the newest intact one).
    Every check (config, checkpoint, metrics.csv) comes before the first change."""
    run_dir = Path(run_dir)
    if not resume:
        states = start_fresh(run, run_dir, overwrite, states)
        return Cell(run, run_dir, Checkpointer(run_dir), states)
    ckpt = open_checkpoints(run_dir)
    try:
        step, saved = restore_point(run, run_dir, ckpt, fallback)
        chunk = int(saved["chunk"])
        last, started = logged_progress(run_dir / "metrics.csv",
                                        chunk * chunk_length(run.trainer.num_iterations),
                                        run.num_seeds)
        drop_damaged_after(ckpt, step)
    except BaseException:
        ckpt.close()
        raise
    return Cell(run, run_dir, ckpt, saved["states"], chunk, float(saved["wall_s"]), last, started)


def train(experiment: Experiment | Run, run_dir: str | Path, seed: int = 0, *,
          resume: bool = False, overwrite: bool = False, fallback: bool = False,
          progress: bool = True, checkpoint_every: int = 5,
          stop_after_chunks: int | None = None):
    """Run (or resume) an experiment into ``run_dir``; returns (Run, final states).

    ``experiment`` may be the ``Run`` already built from it and ``seed`` (the CLI builds first,
    so that a config error is reported before the folder is touched). A fresh run refuses a
    non-empty folder unless ``overwrite``; ``resume`` continues from the newest checkpoint
    (``fallback``: the newest intact one). Raises ``RunFolderError`` / ``CheckpointError``
    before writing anything, ``NonFiniteError`` when training diverges, ``Interrupted`` on
    SIGINT / SIGTERM (after checkpointing the chunk boundary). ``stop_after_chunks`` stops
    early (as an interruption would), for testing resume.
    """
    run = experiment if isinstance(experiment, Run) else build(experiment, seed)
    cell = open_cell(run, run_dir, resume=resume, overwrite=overwrite, fallback=fallback)
    trainer = run.trainer
    bar = tqdm(total=trainer.num_iterations * trainer.steps_per_iteration,
               initial=cell.chunk * chunk_length(trainer.num_iterations)
               * trainer.steps_per_iteration, unit="step", unit_scale=True,
               disable=not progress, desc=run.experiment.name)
    try:
        with stop_requests(cell.run_dir) as request:
            [states] = train_cells([cell], request, bar, checkpoint_every, stop_after_chunks,
                                   f"python -m trafjax.train --resume {cell.run_dir}")
    finally:
        bar.close()
        cell.ckpt.close()
    if cell.failure is not None:
        raise NonFiniteError(cell.failure)
    return run, states


def train_cells(cells: list[Cell], request: dict, bar, checkpoint_every: int = 5,
                stop_after_chunks: int | None = None, resume_hint: str = ""):
    """The loop of ``train`` for cells of one program (their runs differ at most in traced
    hyperparameters: the caller checks, as ``trafjax.grid_plan`` does) that share a seed and
    start at the same chunk: their replicas (cells x seeds) run every chunk as one vmapped
    program, and each cell checks, logs and checkpoints its own seeds. A cell that diverges
    stops there, its ``failure`` set, while the others go on; SIGINT / SIGTERM (``request``)
    checkpoints every cell and raises ``Interrupted`` naming ``resume_hint``. ``bar`` counts env
    steps (one per cell and iteration step). -> each cell's final states."""
    run, start = cells[0].run, cells[0].chunk
    if any((c.run.seed, c.chunk) != (run.seed, start) for c in cells):
        raise ValueError("cells trained together share the seed and the chunk they start at")
    trainer = run.trainer
    length = chunk_length(trainer.num_iterations)
    states, bounds = stack_cells(cells)
    chunk = make_chunk(trainer, length, bounds[-1][1])
    evaluate = make_evaluator(run, bounds[-1][1])
    steps = length * trainer.steps_per_iteration
    t0, last_return = time.perf_counter(), float("nan")
    for c in range(start, trainer.num_iterations // length):
        if stop_after_chunks is not None and c - start >= stop_after_chunks:
            break
        t_chunk = time.perf_counter()
        states, metrics = chunk(states)
        metrics = jax.device_get(metrics)
        evals = None if evaluate is None else np.asarray(
            evaluate(states, jax.random.PRNGKey(run.seed + 1_000_003 * (c + 1))))
        # read once per boundary: a signal after this (while the chunk is logged or saved)
        # stops the run at the next boundary, so the iteration it names is always checkpointed
        stop = request["signum"]
        save = bool(stop) or (c + 1) % checkpoint_every == 0 or (
            (c + 1) * length == trainer.num_iterations)
        elapsed = time.perf_counter() - t0
        for cell, (lo, hi) in zip(cells, bounds, strict=True):
            if cell.failure is None:
                cell_metrics = {k: v[lo:hi] for k, v in metrics.items()}
                record_chunk(cell, c, length, cell_metrics, None if evals is None else
                             evals[lo:hi], take(states, lo, hi), elapsed, save)
        if all(cell.failure for cell in cells):
            break
        last_return = latest_return(metrics, last_return)
        rate = steps * bounds[-1][1] / (time.perf_counter() - t_chunk)
        bar.update(steps * len(cells))
        bar.set_postfix(ret=f"{last_return:.4g}", sps=f"{rate:.3g}")
        if stop:
            raise Interrupted(stop, f"interrupted at iteration {(c + 1) * length}; "
                              f"resume with: {resume_hint}")
    return [take(states, lo, hi) for lo, hi in bounds]


def final_policy(run: Run, states, seed_index: int = 0):
    """The deterministic policy (obs -> action) of one seed of ``states``."""
    state = jax.tree.map(lambda x: x[seed_index], states)
    return run.trainer.policy(state)
