"""A grid's summary: ``grid.csv`` (one row per cell), ``grid.md`` (the same as a markdown table)
and ``grid.png`` (a heat map of the final return over a 2-D grid, learning curves per cell
otherwise), from the cells' ``summary.json`` and ``metrics.csv``.

The return is the final periodic evaluation of each seed's deterministic policy where the env has
one (``eval_return``), else the last training-episode return; mean and standard deviation over
seeds (ddof 1; blank for one seed). A cell's wall time is the training time of the program that
trained it (shared by the cells of one program, s).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from trafjax import runfolder
from trafjax.fileio import save_figure, write_text_atomic
from trafjax.grid_plan import Cell, Spec, label

GRID_FILES = ("grid.json", "grid.csv", "grid.md", "grid.png")
"""The files a grid writes into its folder besides the cell folders."""


def spread(values: list[float]) -> tuple[float, float]:
    """(mean, sample standard deviation; NaN for fewer than two) of finite ``values``."""
    finite = [v for v in values if math.isfinite(v)]
    mean = float(np.mean(finite)) if finite else float("nan")
    return mean, float(np.std(finite, ddof=1)) if len(finite) > 1 else float("nan")


def cell_row(spec: Spec, cell: Cell, program: int, out: Path) -> dict:
    """One row of grid.csv from a cell folder's summary.json."""
    summary = json.loads((out / cell.name / "summary.json").read_text())
    row = {"cell": cell.name, **{a.key: label(v) for a, v in zip(spec.axes, cell.values,
                                                                   strict=True)},
           "program": program, "status": summary["status"], "seeds": cell.run.num_seeds}
    returns = summary.get("final_eval_return", summary.get("final_mean_return", []))
    row["env_steps"] = summary.get("env_steps", float("nan"))
    row["return_mean"], row["return_std"] = spread(returns)
    row["train_return_mean"], row["train_return_std"] = spread(
        summary.get("final_mean_return", []))
    row["wall_s"] = summary.get("wall_s", float("nan"))
    return row


def rows(spec: Spec, cells: list[Cell], groups: list[list[Cell]], out: Path) -> list[dict]:
    """grid.csv's rows in grid order; ``program`` numbers the compiled programs (``groups``,
    blocks of cells) from 0."""
    program = {cell.name: i for i, group in enumerate(groups) for cell in group}
    return [cell_row(spec, c, program[c.name], out) for c in cells]


def fmt(value) -> str:
    """A table entry: floats to 4 significant digits, NaN blank."""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def markdown(spec: Spec, table: list[dict], elapsed_s: float) -> str:
    """grid.md: what the grid is, the table, the training wall time of its programs."""
    exp = spec.experiment
    keys = [a.key for a in spec.axes]
    head = ["cell", *keys, "program", "status", "env steps", "return mean", "return std",
            "train return mean", "wall (s)"]
    lines = [f"# Grid over {exp['name']} ({exp['algorithm']} on {exp['env']}): "
             f"{' x '.join(keys)}, {exp['seeds']} seeds per cell, seed {spec.seed}", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table:
        cols = [r["cell"], *[r[k] for k in keys], r["program"], r["status"], r["env_steps"],
                r["return_mean"], r["return_std"], r["train_return_mean"], r["wall_s"]]
        lines.append("| " + " | ".join(map(fmt, cols)) + " |")
    programs = {}
    for r in table:  # a program's wall time: its cells' longest (they share one clock)
        programs[r["program"]] = max(programs.get(r["program"], 0.0), r["wall_s"] if
                                     math.isfinite(r["wall_s"]) else 0.0)
    total = sum(programs.values())
    lines += ["", "return: the final periodic evaluation of each seed's deterministic policy "
              "(the last training-episode return where the env has none); std over seeds.", "",
              f"{len(table)} cells in {len(programs)} compiled program(s); training wall "
              f"time of the programs {total:.0f} s in all; this invocation took "
              f"{elapsed_s:.0f} s.", ""]
    return "\n".join(lines)


def write_csv(path: Path, table: list[dict]) -> None:
    block = io.StringIO()
    writer = csv.DictWriter(block, fieldnames=list(table[0]))
    writer.writeheader()
    writer.writerows(table)
    write_text_atomic(path, block.getvalue())


def heat_map(ax, spec: Spec, table: list[dict], axes: list[int]) -> None:
    """The mean final return over the two axes with more than one value, each cell annotated
    with mean and std (or its status)."""
    (i, j) = axes
    a, b = spec.axes[i], spec.axes[j]
    grid = np.full((len(a.texts), len(b.texts)), np.nan)
    for n, r in enumerate(table):
        y, x = (n // _stride(spec, i)) % len(a.texts), (n // _stride(spec, j)) % len(b.texts)
        grid[y, x] = r["return_mean"]
    image = ax.imshow(grid, cmap="viridis", aspect="auto")
    middle = np.nanmean(grid) if np.isfinite(grid).any() else 0.0
    for n, r in enumerate(table):
        y, x = (n // _stride(spec, i)) % len(a.texts), (n // _stride(spec, j)) % len(b.texts)
        text = (f"{r['return_mean']:.4g}\n+-{fmt(r['return_std']) or '-'}"
                if r["status"] == "done" else r["status"])
        ax.text(x, y, text, ha="center", va="center", fontsize=8,
                color="black" if grid[y, x] > middle else "white")
    ax.figure.colorbar(image, ax=ax, label="final return (mean over seeds)")
    ax.set_xticks(range(len(b.texts)), [label(v) for v in b.texts])
    ax.set_yticks(range(len(a.texts)), [label(v) for v in a.texts])
    ax.set_xlabel(b.key)
    ax.set_ylabel(a.key)


def _stride(spec: Spec, axis: int) -> int:
    """Cells between consecutive values of ``axis`` in grid order (the last axis varies
    fastest)."""
    return int(np.prod([len(a.texts) for a in spec.axes[axis + 1:]], dtype=int))


def figure(path: Path, spec: Spec, table: list[dict], out: Path) -> None:
    """grid.png: a heat map when exactly two axes have more than one value, else the learning
    curve (mean and min-max band over seeds) of every cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    varied = [i for i, a in enumerate(spec.axes) if len(a.texts) > 1]
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    if len(varied) == 2:
        heat_map(ax, spec, table, varied)
    else:
        for r in table:
            if (out / r["cell"] / "metrics.csv").is_file():
                runfolder.learning_curve(out / r["cell"], ax=ax, label=r["cell"])
    ax.set_title(f"{spec.experiment['name']}: {spec.experiment['seeds']} seeds per cell")
    fig.tight_layout()
    save_figure(fig, path)


def write_report(out: Path, spec: Spec, cells: list[Cell], groups: list[list[Cell]],
                 elapsed_s: float) -> tuple[str, list[dict]]:
    """Write grid.csv, grid.md and grid.png into ``out``; -> (the markdown, the rows)."""
    table = rows(spec, cells, groups, out)
    write_csv(out / "grid.csv", table)
    text = markdown(spec, table, elapsed_s)
    write_text_atomic(out / "grid.md", text)
    figure(out / "grid.png", spec, table, out)
    return text, table
