"""Training a grid's blocks (the cells one compiled program trains together) into cell folders,
through the runner's one loop (``runner.train_cells``).

A block starts fresh (one compiled ``init`` for all its replicas, cells x seeds) or resumes from
its cells' newest checkpoints; a finished cell gets the files ``train`` writes (learning curve,
time-space diagram, ``summary.json``, here with a ``status``), and a cell with ``summary.json``
is finished, so ``--resume`` skips it. The same ``train_block`` runs in this process (the local
backend) and inside a Ray task (``trafjax.grid_ray``), so a block gives the same numbers on both.
"""

from __future__ import annotations

import json
from pathlib import Path

from trafjax import runfolder, runner
from trafjax.checkpoint import saved_steps
from trafjax.fileio import write_text_atomic
from trafjax.grid_plan import Cell
from trafjax.guards import Interrupted
from trafjax.runfolder import LEARNING_CURVE

SUMMARY = "summary.json"


def is_done(cell_dir: Path) -> bool:
    """A cell is finished (trained, or stopped by divergence) once its summary is written."""
    return (cell_dir / SUMMARY).is_file()


def start_chunk(cell_dir: Path) -> int:
    """The chunks done as of a cell's newest checkpoint (0: it starts fresh)."""
    return max(saved_steps(cell_dir), default=0)


def pending(all_blocks: list[list[Cell]], out: Path) -> list[list[Cell]]:
    """The unfinished cells of each block, split further where an interruption left them at
    different checkpoints (cells trained together start at the same chunk)."""
    todo = []
    for block in all_blocks:
        by_start: dict[int, list[Cell]] = {}
        for cell in block:
            if not is_done(out / cell.name):
                by_start.setdefault(start_chunk(out / cell.name), []).append(cell)
        todo.extend(by_start.values())
    return todo


def block_steps(block: list[Cell], out: Path | None = None) -> tuple[int, int]:
    """(env steps per seed a block trains in all, those done as of its checkpoints in ``out``),
    summed over its cells: the grid's progress bar counts these."""
    total = done = 0
    for cell in block:
        trainer = cell.run.trainer
        per_chunk = runner.chunk_length(trainer.num_iterations) * trainer.steps_per_iteration
        total += trainer.num_iterations * trainer.steps_per_iteration
        done += 0 if out is None else start_chunk(out / cell.name) * per_chunk
    return total, done


def open_block(block: list[Cell], root: Path) -> list:
    """The runner's cells for a block: all fresh (one compiled init for every replica; the
    folders are the grid's own, so a leftover without a checkpoint is cleared) or all resumed."""
    opened = []
    try:
        if start_chunk(root / block[0].name) == 0:
            states = runner.init_replicas([c.run for c in block])
            lo = 0
            for c in block:
                hi = lo + c.run.num_seeds
                opened.append(runner.open_cell(c.run, root / c.name, overwrite=True,
                                               states=runner.take(states, lo, hi)))
                lo = hi
        else:
            opened.extend(runner.open_cell(c.run, root / c.name, resume=True) for c in block)
    except BaseException:
        for o in opened:
            o.ckpt.close()
        raise
    return opened


def train_block(block: list[Cell], root: Path, request: dict, bar, resume_hint: str,
                shown_root: Path | None = None) -> None:
    """Train one block's cells in ``root`` (one program) and finish each cell folder;
    ``shown_root``: the grid folder as its user sees it, for ``summary.json`` (default
    ``root``)."""
    opened = open_block(block, root)
    try:
        finals = runner.train_cells(opened, request, bar, resume_hint=resume_hint)
    finally:
        for o in opened:
            o.ckpt.close()
    for cell, o, states in zip(block, opened, finals, strict=True):
        finish_cell(o, states, (shown_root or root) / cell.name)


def finish_cell(cell, states, shown_dir: Path) -> None:
    """A trained cell's plots and ``summary.json`` (status ``done``, the numbers ``train``
    prints), or a diverged cell's learning curve and numbers so far and its failure (status
    ``diverged``)."""
    from trafjax.train import plot_results  # the same figures as a train run folder

    out, logged = cell.run_dir, (cell.run_dir / "metrics.csv").is_file()
    if cell.failure is None:
        plot_results(cell.run, states, out)
        result = {"run_dir": str(shown_dir), "status": "done"}
    else:
        if logged:
            runfolder.learning_curve(out, out / LEARNING_CURVE)
        result = {"run_dir": str(shown_dir), "status": "diverged", "failure": cell.failure}
    result.update(runfolder.summary(out) if logged else {})
    write_text_atomic(out / SUMMARY, json.dumps(result, indent=2))


def run_local(todo: list[list[Cell]], out: Path, request: dict, bar) -> None:
    """The local backend: the blocks one after another in this process, each one compiled
    program; SIGINT / SIGTERM (``request``) stops at the next chunk boundary of the block
    training then, with a checkpoint."""
    hint = f"python -m trafjax.grid --resume {out}"
    for block in todo:
        if request["signum"]:
            raise Interrupted(request["signum"], f"interrupted between programs; resume with: "
                              f"{hint}")
        train_block(block, out, request, bar, hint)
