"""A run folder's files besides its checkpoints' contents: the rules that keep a new run from
mixing with, or destroying, what a folder holds; ``metrics.csv``; and the bookkeeping of a folder
while a program trains it (``Cell``, ``record_chunk``: check, log and checkpoint each chunk);
what a finished folder reports (``summary``, ``final_metric``, ``learning_curve``).

A fresh run goes only into a missing or empty folder (``check_fresh_folder``); ``--overwrite``
removes a run's own files (``RUN_FILES``, ``checkpoints/``) and nothing else. ``metrics.csv``
grows by appended blocks of rows and is never rewritten. Checkpoints are ``trafjax.checkpoint``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import shutil
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from trafjax.fileio import save_figure
from trafjax.guards import non_finite

if TYPE_CHECKING:
    from trafjax.checkpoint import Checkpointer
    from trafjax.runner import Run

LEARNING_CURVE, TIMESPACE = "learning_curve.png", "timespace.png"
RUN_FILES = ("config.json", "metrics.csv", "summary.json", LEARNING_CURVE, TIMESPACE)
"""The files a run writes into its folder besides ``checkpoints/``: what ``--overwrite`` removes."""


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (occupied, damaged, nothing to resume): printed
    as one line, exit status 2."""


def one_line(err: BaseException, limit: int = 200) -> str:
    """The first line of an exception's message, at most ``limit`` characters."""
    text = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return text if len(text) <= limit else text[:limit - 3] + "..."


def recorded_name(run_dir: Path) -> str | None:
    """The experiment name in a folder's ``config.json``, if it has a readable one."""
    try:
        return str(json.loads((run_dir / "config.json").read_text())["experiment"]["name"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_fresh_folder(run_dir: Path, experiment_name: str, overwrite: bool) -> None:
    """Refuse (``RunFolderError``) a fresh run in ``run_dir`` where it would mix with or destroy
    what is there: a file in the way, or a non-empty folder unless ``overwrite``."""
    existing = next((p for p in (run_dir, *run_dir.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise RunFolderError(f"{existing} is a file, not a folder; choose another --out")
    if overwrite or not run_dir.is_dir() or not any(run_dir.iterdir()):
        return
    name = recorded_name(run_dir)
    if name == experiment_name:
        raise RunFolderError(f"{run_dir} already holds a run of {name}; continue it with "
                             f"--resume {run_dir}, or start it afresh with --overwrite")
    held = f"a run of {name}" if name else "other files"
    raise RunFolderError(f"{run_dir} is not empty (it holds {held}); choose another --out, or "
                         "give --overwrite to remove a run's own files there and start afresh")


def clear_run_files(run_dir: Path) -> None:
    """Remove a run's own files (``RUN_FILES`` and ``checkpoints/``); other files stay."""
    for name in RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    if (run_dir / "checkpoints").is_dir():
        shutil.rmtree(run_dir / "checkpoints")


def write_rows(path: Path, rows: list[dict]) -> None:
    """Append ``rows`` to the CSV file ``path`` in one write (with a header if it is new)."""
    block = io.StringIO()
    writer = csv.DictWriter(block, fieldnames=list(rows[0]))
    if not path.exists():
        writer.writeheader()
    writer.writerows(rows)
    with path.open("a", newline="") as f:
        f.write(block.getvalue())


def read_rows(path: Path) -> list[dict]:
    """The rows of a CSV file (none if it does not exist)."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def logged_progress(path: Path, upto: int, seeds: int) -> tuple[int, dict]:
    """For a resume: (the last iteration in ``metrics.csv``, name -> (seeds,) bool: the metric
    was finite for that seed in a row up to iteration ``upto``, ``guards.first_bad_metric``'s
    ``started``)."""
    try:
        rows = read_rows(path)
        started = {}
        for r in (r for r in rows if int(r["iteration"]) <= upto):
            for name, text in r.items():
                if name not in ("iteration", "seed", "wall_s") and math.isfinite(float(text)):
                    started.setdefault(name, np.zeros(seeds, bool))[int(r["seed"])] = True
        return max((int(r["iteration"]) for r in rows), default=0), started
    except (ValueError, KeyError, TypeError, IndexError) as err:
        raise RunFolderError(f"{path} is damaged ({one_line(err)})") from None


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


def nan_forward_fill(x: np.ndarray) -> np.ndarray:
    out = np.array(x, dtype=float)
    for i in range(1, len(out)):
        if not np.isfinite(out[i]):
            out[i] = out[i - 1]
    return out


def checkpoint_tree(states, chunk: int = 0, wall_s: float = 0.0) -> dict:
    """What a checkpoint holds: the training states, the chunks done and the wall time (s)."""
    return {"states": states, "chunk": chunk, "wall_s": wall_s}


@dataclasses.dataclass
class Cell:
    """One run folder that a compiled program trains: its run, folder and checkpoints; the
    states it starts from (leading seed axis; consumed by ``train_cells``); the chunks done as of
    its newest checkpoint; its wall time (s) then; the last iteration in its metrics.csv and
    ``guards.first_bad_metric``'s ``started``; why it stopped early (diverged), once it has."""

    run: Run
    run_dir: Path
    ckpt: Checkpointer
    states: object
    chunk: int = 0
    wall_s: float = 0.0
    last_logged: int = 0
    started: dict = dataclasses.field(default_factory=dict)
    failure: str | None = None


def record_chunk(cell: Cell, c: int, length: int, metrics: dict, evals, states, elapsed: float,
                 save: bool) -> None:
    """After chunk ``c``: check one cell's metrics, evaluation and states (a non-finite one sets
    ``failure`` and keeps that chunk out of the folder), append its rows to metrics.csv and, if
    ``save``, checkpoint its states. ``elapsed``: seconds since this session's first chunk."""
    wall = cell.wall_s + elapsed
    problem, cell.started = non_finite(metrics, evals, states, cell.started, c * length)
    if problem is not None:
        kept = (f"the checkpoint of iteration {cell.chunk * length} is intact" if cell.chunk
                else "no checkpoint was saved")
        cell.failure = (f"{problem}; stopped without checkpointing it ({kept}); change the "
                        "config and start a new run")
        return
    rows = [r for r in metric_rows(metrics, c * length, wall, evals)
            if r["iteration"] > cell.last_logged]
    if rows:
        write_rows(cell.run_dir / "metrics.csv", rows)
    if save:
        cell.ckpt.save(c + 1, checkpoint_tree(states, c + 1, wall))
        cell.chunk = c + 1


def summary(run_dir: str | Path) -> dict:
    """Final numbers of a run folder from its metrics.csv."""
    with (Path(run_dir) / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    column = "policy_return" if "policy_return" in rows[0] else "mean_return"
    last = max(int(r["iteration"]) for r in rows)
    final = [r for r in rows if int(r["iteration"]) == last]
    seeds = sorted({int(r["seed"]) for r in rows})
    returns = [float(nan_forward_fill([float(r[column]) for r in rows
                                       if int(r["seed"]) == s])[-1]) for s in seeds]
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


def trailing_mean(curves: np.ndarray, window: int) -> np.ndarray:
    """(seeds, points) -> each point's mean over the last ``window`` points up to it (fewer at
    the start), NaNs skipped."""
    with warnings.catch_warnings():  # a window of NaNs only (before the first episode) stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.stack([np.nanmean(curves[:, max(0, i + 1 - window):i + 1], axis=1)
                         for i in range(curves.shape[1])], axis=1)


def learning_curve(run_dir: str | Path, path: str | Path | None = None, ax=None, label=None,
                   column: str | None = None, smooth: int = 1):
    """Mean and min-max band over seeds of ``column`` (default: the episode return,
    ``mean_return`` or ``policy_return``) against env steps; with ``smooth`` > 1 each seed's
    curve is first its trailing mean over that many logged iterations."""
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
    if smooth > 1:
        curves = trailing_mean(curves, smooth)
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
        if path is None:
            plt.close(fig)
        else:
            save_figure(fig, path)
    return ax

