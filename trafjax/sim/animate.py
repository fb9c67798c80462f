"""Top-down animation of a stretch of road, written as a GIF, from recorded trajectories.

    trajectory = np.load("runs/merge/trajectory.npz")
    write_gif("merge.gif", trajectory, plot.RoadLayout.of(params.road, ring=False),
              window=(400.0, 900.0))

The road is drawn straight with traffic moving to the right and lane 0 (the rightmost) at the
bottom; a ring is drawn unrolled (positions modulo its length). Each lane is a grey band over the
stretch where it exists (``RoadLayout``: an on-ramp lane that ends where it has merged, a dropped
lane), with a red bar where a lane ends before the road does; each vehicle is a rectangle of its
length coloured by speed (the colours of the time-space diagrams), AVs outlined in blue, and the
clock is above the road. Frames are subsampled to one per ``frame_every`` s of simulated time, at
most ``MAX_FRAMES``. Nothing here simulates: every function reads NumPy arrays.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.collections import PolyCollection

from trafjax.fileio import atomic_path
from trafjax.sim.plot import SPEED_CMAP, RoadLayout
from trafjax.sim.state import AV
from trafjax.validation import ValidationError

MAX_FRAMES = 120  # a 5-lane road 800 m long at 120 frames is about 2 MB
MAX_FPS = 50
CAR_HALF_WIDTH = 0.3  # lanes: a vehicle is drawn 0.6 lane widths wide
DPI = 80
TRAJECTORY_KEYS = ("time", "position", "speed", "lane", "active", "kind")


def frame_indices(num_steps: int, dt: float, frame_every: float = 1.0,
                  max_frames: int = MAX_FRAMES) -> np.ndarray:
    """Recorded steps to draw: every ``frame_every`` s (steps of ``dt`` s), thinned further so
    that there are at most ``max_frames``; ``ceil(num_steps / stride)`` indices from 0."""
    stride = max(1, round(frame_every / dt), math.ceil(num_steps / max_frames))
    return np.arange(0, num_steps, stride)


def check_window(window, layout: RoadLayout) -> None:
    """Refuse a drawn stretch ``(x0, x1)`` (m) that is not ``0 <= x0 < x1 <= length``
    (``ValidationError``, one line); ``None`` is the whole road."""
    if window is None:
        return
    x0, x1 = (float(x) for x in window)
    if not (np.isfinite(x0) and np.isfinite(x1) and 0.0 <= x0 < x1 <= layout.length):
        raise ValidationError(f"--animate-window {x0:g} {x1:g}: must satisfy 0 <= X0 < X1 <= "
                              f"{layout.length:g} m (the road's length)")


def check_path(path, overwrite: bool = False) -> None:
    """Refuse a GIF path that does not end in ``.gif``, is a folder, or names an existing file
    without ``overwrite`` (``ValidationError``, one line)."""
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValidationError(f"--animate {path}: must name a .gif file")
    if path.is_dir():
        raise ValidationError(f"--animate {path}: is a folder, not a file")
    if path.exists() and not overwrite:
        raise ValidationError(f"--animate {path}: exists; pass --overwrite to replace it")


def check_fps(fps: int) -> None:
    """Refuse a frame rate outside [1, ``MAX_FPS``] (``ValidationError``, one line)."""
    if not 1 <= fps <= MAX_FPS:
        raise ValidationError(f"--animate-fps {fps}: must be an integer in [1, {MAX_FPS}]")


def draw_road(ax, layout: RoadLayout, window: tuple[float, float]) -> None:
    """Lane bands (lane k spans y in [k - 0.5, k + 0.5]) clipped to ``window`` (m), markings
    between neighbouring lanes where both exist (solid where changes between them are not yet
    allowed, ``RoadLayout.change_from``, dashed after), a red bar at each early lane end."""
    x0, x1 = window
    spans = [layout.span(k) for k in range(layout.num_lanes)]
    for k, (start, end) in enumerate(spans):
        lo, hi = max(start, x0), min(end, x1)
        if hi > lo:
            ax.add_patch(plt.Rectangle((lo, k - 0.5), hi - lo, 1.0, color="0.45", zorder=0))
        if not layout.ring and x0 <= end < min(layout.length, x1):
            ax.plot([end, end], [k - 0.45, k + 0.45], color="tab:red", lw=3, zorder=1)
    opens = np.zeros(layout.num_lanes) if layout.change_from is None else layout.change_from
    for k in range(layout.num_lanes - 1):
        lo = max(spans[k][0], spans[k + 1][0], x0)
        hi = min(spans[k][1], spans[k + 1][1], x1)
        barrier = min(max(opens[k], opens[k + 1], lo), hi)
        if barrier > lo:
            ax.plot([lo, barrier], [k + 0.5, k + 0.5], color="white", lw=1.5, zorder=1)
        if hi > barrier:
            ax.plot([barrier, hi], [k + 0.5, k + 0.5], color="white", lw=0.8, ls=(0, (6, 6)),
                    zorder=1)


def vehicle_boxes(position, lane, vehicle_length: float) -> np.ndarray:
    """(M, 4, 2) rectangle corners (x m, y lanes) of vehicles with fronts at ``position`` (M,)
    m in lanes ``lane`` (M,)."""
    rear, y = position - vehicle_length, lane.astype(float)
    xs = np.stack([rear, position, position, rear], axis=-1)
    ys = np.stack([y - CAR_HALF_WIDTH, y - CAR_HALF_WIDTH, y + CAR_HALF_WIDTH,
                   y + CAR_HALF_WIDTH], axis=-1)
    return np.stack([xs, ys], axis=-1)


def visible(position, active, window, vehicle_length: float):
    """(N,) bool: active vehicles with some of their length inside ``window`` (m)."""
    return active & (position > window[0]) & (position - vehicle_length < window[1])


def road_figure(layout: RoadLayout, window, vmax: float, title: str | None):
    """(figure, axes, vehicle collection, clock text) of an empty stretch of road."""
    width = min(12.0, max(6.0, (window[1] - window[0]) / 60.0))
    fig, ax = plt.subplots(figsize=(width, 1.3 + 0.4 * layout.num_lanes), dpi=DPI,
                           layout="constrained")
    ax.set_facecolor("#dfe8d6")
    draw_road(ax, layout, window)
    cars = PolyCollection(np.zeros((0, 4, 2)), cmap=SPEED_CMAP, clim=(0.0, vmax), zorder=2)
    ax.add_collection(cars)
    fig.colorbar(cars, ax=ax, label="speed (m/s)", pad=0.01, fraction=0.03)
    ax.set_xlim(*window)
    ax.set_ylim(-0.7, layout.num_lanes - 0.3)
    ax.set_yticks(range(layout.num_lanes), [f"lane {k}" for k in range(layout.num_lanes)])
    ax.set_xlabel("position (m)" + (", ring unrolled" if layout.ring else ""))
    if title:
        ax.set_title(title, fontsize=10, loc="left")
    clock = ax.text(1.0, 1.02, "", transform=ax.transAxes, ha="right", va="bottom",
                    fontsize=10, family="monospace")
    return fig, ax, cars, clock


def write_gif(path, trajectory, layout: RoadLayout, *, window=None, fps: int = 10,
              frame_every: float = 1.0, vehicle_length: float = 5.0, max_speed=None,
              title=None) -> int:
    """Write the animation of ``trajectory`` (a mapping with the ``trajectory.npz`` arrays
    ``time`` (T,) s and ``position`` m, ``speed`` m/s, ``lane``, ``active``, ``kind`` (T, N))
    over ``window`` (x0, x1) m (default the whole road) to the GIF ``path`` atomically, at
    ``fps`` frames per second. Returns the number of frames."""
    time, position, speed, lane, active, kind = (np.asarray(trajectory[k])
                                                 for k in TRAJECTORY_KEYS)
    active = active.astype(bool)
    if layout.ring:
        position = np.mod(position, layout.length)
    check_window(window, layout)
    check_fps(fps)
    window = (0.0, layout.length) if window is None else tuple(float(x) for x in window)
    vmax = max_speed if max_speed is not None else max(float(speed[active].max(initial=1.0)), 1.0)
    dt = float(time[1] - time[0]) if len(time) > 1 else 1.0
    frames = frame_indices(len(time), dt, frame_every)
    fig, _, cars, clock = road_figure(layout, window, vmax, title)
    writer = PillowWriter(fps=fps)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, writer.saving(fig, tmp, DPI):
        for i in frames:
            shown = visible(position[i], active[i], window, vehicle_length)
            cars.set_verts(vehicle_boxes(position[i][shown], lane[i][shown], vehicle_length))
            cars.set_array(speed[i][shown])
            av = kind[i][shown] == AV
            cars.set_edgecolor(np.where(av[:, None], [[0.0, 0.2, 1.0, 1.0]], [[0, 0, 0, 0.0]]))
            cars.set_linewidth(np.where(av, 2.0, 0.0))
            clock.set_text(f"t = {time[i]:6.1f} s   vehicles shown {int(shown.sum()):4d}")
            writer.grab_frame()
    plt.close(fig)
    return len(frames)
