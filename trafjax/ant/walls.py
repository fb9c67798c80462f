"""Maze layouts as axis-aligned wall boxes, and the analytic torso-wall contact.

Geometry rule (efficient-hrl): layout cell (i, j) of size S is centred at (j S - x_r, i S - y_r),
(x_r, y_r) the centre of the start cell ``r``, so the ant starts at the origin; a wall cell is a
box of half-size (S/2, S/2) in x, y (S/4 in height, which no check here needs). Boxes are
``(x_min, x_max, y_min, y_max)`` in m. Runs of wall cells are merged into rectangles so that the
contact loops over few boxes (maze 6, four rooms 14).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

MAZE_LAYOUT = ("11111", "1r001", "11101", "10001", "11111")
MAZE_CELL = 8.0  # m

FOUR_ROOMS_LAYOUT = (
    "1111111111111",
    "1r00001000001",
    "1000001000001",
    "1000000000001",
    "1000001000001",
    "1000001000001",
    "1101111000001",
    "1000001110111",
    "1000001000001",
    "1000001000001",
    "1000000000001",
    "1000001000001",
    "1111111111111",
)
FOUR_ROOMS_CELL = 2.0  # m

GATHER_HALF_WIDTH = 11.0  # m, inner faces of the Ant Gather arena walls
GATHER_WALL_THICKNESS = 1.0  # m


def start_cell(layout: tuple[str, ...]) -> tuple[int, int]:
    """(row i, column j) of the start cell ``r``."""
    for i, row in enumerate(layout):
        if "r" in row:
            return i, row.index("r")
    raise ValueError("layout has no start cell 'r'")


def cell_centre(layout: tuple[str, ...], cell: float, i: int, j: int) -> tuple[float, float]:
    """(x, y) in m of cell (i, j)'s centre, the start cell at the origin."""
    i_r, j_r = start_cell(layout)
    return (j - j_r) * cell, (i - i_r) * cell


def layout_boxes(layout: tuple[str, ...], cell: float) -> np.ndarray:
    """(N, 4) wall boxes (x_min, x_max, y_min, y_max) of ``layout``: horizontal runs of wall
    cells, then runs of equal columns in consecutive rows merged into one rectangle."""
    runs = []  # (i0, i1, j0, j1), rows i0..i1 and columns j0..j1 inclusive
    for i, row in enumerate(layout):
        j = 0
        while j < len(row):
            if row[j] != "1":
                j += 1
                continue
            j1 = j
            while j1 + 1 < len(row) and row[j1 + 1] == "1":
                j1 += 1
            above = next((r for r in runs if r[1] == i - 1 and r[2] == j and r[3] == j1), None)
            if above is None:
                runs.append((i, i, j, j1))
            else:
                runs[runs.index(above)] = (above[0], i, j, j1)
            j = j1 + 1
    h = cell / 2
    boxes = []
    for i0, i1, j0, j1 in runs:
        x0, y0 = cell_centre(layout, cell, i0, j0)
        x1, y1 = cell_centre(layout, cell, i1, j1)
        boxes.append((x0 - h, x1 + h, y0 - h, y1 + h))
    return np.asarray(boxes, np.float32)


def arena_boxes(half_width: float = GATHER_HALF_WIDTH,
                thickness: float = GATHER_WALL_THICKNESS) -> np.ndarray:
    """(4, 4) boxes of a square arena whose inner faces are at +-``half_width`` m."""
    a, b = half_width, half_width + thickness
    return np.asarray([(-b, b, a, b), (-b, b, -b, -a), (a, b, -b, b), (-b, -a, -b, b)],
                      np.float32)


def push_out(xy, vxy, boxes: np.ndarray, radius):
    """Project a disc of ``radius`` m centred at ``xy`` (2,) out of every box of ``boxes``
    (N, 4), in order, and remove the velocity ``vxy`` (2,) m/s into each box it touched.

    A centre outside a box but closer than ``radius`` moves to distance ``radius`` along the
    normal from the nearest box point (rounded corners); a centre inside a box leaves through the
    nearest face. Returns ``(xy, vxy, hit)``, ``hit`` () bool: some box was touched. Pure jnp,
    float32, one pass over the static boxes.
    """
    xy = jnp.asarray(xy, jnp.float32)
    vxy = jnp.asarray(vxy, jnp.float32)
    hit_any = jnp.zeros((), bool)
    for x0, x1, y0, y1 in np.asarray(boxes, np.float32):
        lo, hi = jnp.array([x0, y0]), jnp.array([x1, y1])
        nearest = jnp.clip(xy, lo, hi)
        d = xy - nearest
        dist = jnp.sqrt(jnp.maximum(jnp.sum(d * d), 1e-12))
        inside = jnp.all((xy > lo) & (xy < hi))
        # Inside: leave through the face of least penetration (left, right, bottom, top).
        depth = jnp.stack([xy[0] - x0, x1 - xy[0], xy[1] - y0, y1 - xy[1]])
        face = jnp.argmin(depth)
        normals = jnp.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
        n_in = normals[face]
        exit_point = xy + n_in * depth[face]
        n = jnp.where(inside, n_in, d / dist)
        base = jnp.where(inside, exit_point, nearest)
        hit = inside | (dist < radius)
        xy = jnp.where(hit, base + n * radius, xy)
        v_n = jnp.minimum(jnp.dot(vxy, n), 0.0)
        vxy = jnp.where(hit, vxy - v_n * n, vxy)
        hit_any = hit_any | hit
    return xy, vxy, hit_any


def free_cells(layout: tuple[str, ...], cell: float) -> np.ndarray:
    """(M, 2) centres (m) of the non-wall cells of ``layout``."""
    return np.asarray([cell_centre(layout, cell, i, j) for i, row in enumerate(layout)
                       for j, c in enumerate(row) if c != "1"], np.float32)
