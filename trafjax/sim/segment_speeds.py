"""Macroscopic segment speeds: the traffic-state estimates the Ch. 6 expert reads.

A speed profile is a set of (position (S,) m, speed (S,) m/s) points, read as a piecewise-linear
function of position, constant beyond its ends (``jnp.interp``). Profiles come from the
simulation (``simulated_segment_speeds``: the mean speed of the vehicles in each segment, the
bottleneck) or from a drive's ``speed.csv`` (``load_i24_segment_speeds``, the I-24 platoons:
one row of segment speeds per 60 s, some drives per 300 s; ``profile_at`` picks the row in force).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.validation import ValidationError


def profile_integral(positions, speeds, x):
    """Integral (m^2/s) of the piecewise-linear profile from ``positions[0]`` to ``x`` (negative
    below it): exact, cumulative trapezoids up to the knot below ``x`` plus the partial piece."""
    dp = jnp.diff(positions)
    knots = jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (speeds[1:] + speeds[:-1]) * dp)])
    i = jnp.clip(jnp.searchsorted(positions, x, side="right") - 1, 0, positions.shape[0] - 1)
    inside = (x > positions[0]) & (i < positions.shape[0] - 1)
    j = jnp.minimum(i + 1, positions.shape[0] - 1)
    slope = (speeds[j] - speeds[i]) / jnp.maximum(positions[j] - positions[i], 1e-6)
    d = x - positions[i]
    partial = speeds[i] * d + jnp.where(inside, 0.5 * slope * d**2, 0.0)
    return knots[i] + partial


def window_mean_speed(positions, speeds, x, window):
    """Eq. 6.6: mean (m/s) of the profile over [x, x + window] (m). ``positions`` (S,)
    increasing, ``speeds`` (S,); ``x`` a scalar (vmap for many)."""
    upper = profile_integral(positions, speeds, x + window)
    return (upper - profile_integral(positions, speeds, x)) / window


def profile_at(times, table, t):
    """The row (S,) of ``table`` (R, S) in force at time ``t`` (s): the last with times <= t,
    the first before ``times[0]``."""
    i = jnp.clip(jnp.sum(times <= t) - 1, 0, times.shape[0] - 1)
    return table[i]


def simulated_segment_speeds(edges, position, speed, mask, empty_speed):
    """Mean speed (m/s) of the vehicles (``mask``) in each segment [edges[k], edges[k+1]):
    (S,) for S + 1 ``edges``; a segment without vehicles gets ``empty_speed``."""
    seg = jnp.searchsorted(edges, position, side="right") - 1
    inside = mask & (seg >= 0) & (seg < edges.shape[0] - 1)
    seg = jnp.where(inside, seg, edges.shape[0] - 1)
    count = jax.ops.segment_sum(inside.astype(jnp.float32), seg, edges.shape[0])[:-1]
    total = jax.ops.segment_sum(jnp.where(inside, speed, 0.0), seg, edges.shape[0])[:-1]
    return jnp.where(count > 0, total / jnp.maximum(count, 1.0), empty_speed)


def load_i24_segment_speeds(folder: str | Path) -> dict[str, np.ndarray]:
    """A drive's segment speeds: ``times`` (R,) s relative to the drive's start, ``positions``
    (S,) m in the drive's frame (its start at 0), ``speeds`` (R, S) m/s, from ``speed.csv`` and
    ``segments.json``. A missing file, a malformed row, non-increasing times or positions, a
    negative or non-finite speed: one line (``FileNotFoundError`` / ``ValidationError``)."""
    folder = Path(folder)
    for name in ("speed.csv", "segments.json"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"no {name} in {folder}")
    try:
        positions = np.asarray(json.loads((folder / "segments.json").read_text()), np.float64)
        with (folder / "speed.csv").open(newline="") as f:
            rows = [[float(x) for x in row] for row in list(csv.reader(f))[1:] if row]
        table = np.asarray(rows, np.float64)
    except (ValueError, TypeError):
        raise ValidationError(f"{folder}: speed.csv or segments.json holds a value that is not "
                              "a number (or rows of different lengths)") from None
    if positions.ndim != 1 or positions.size < 2 or np.any(np.diff(positions) <= 0):
        raise ValidationError(f"{folder}/segments.json: needs >= 2 increasing positions (m)")
    if table.ndim != 2 or table.shape[0] < 1 or table.shape[1] != positions.size + 1:
        raise ValidationError(f"{folder}/speed.csv: needs rows of a time and {positions.size} "
                              "segment speeds (one per segments.json position)")
    if not np.all(np.isfinite(table)) or np.any(table[:, 1:] < 0):
        raise ValidationError(f"{folder}/speed.csv: speeds must be finite and >= 0")
    if np.any(np.diff(table[:, 0]) <= 0):
        raise ValidationError(f"{folder}/speed.csv: times must increase from row to row")
    return {"times": table[:, 0].astype(np.float32), "positions": positions.astype(np.float32),
            "speeds": table[:, 1:].astype(np.float32)}
