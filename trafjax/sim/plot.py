"""Matplotlib figures of recorded trajectories (numpy arrays, leading time axis).

The backend is left to matplotlib (inline in a notebook; Agg without a display), so importing
this module never changes how a notebook shows figures.
"""

from __future__ import annotations

import dataclasses

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize

from trafjax.fileio import save_figure

SPEED_CMAP = "RdYlGn"  # slow red, fast green: every speed-coloured figure


@dataclasses.dataclass(frozen=True)
class RoadLayout:
    """Where the lanes of a road are, for drawing: ``lane_start`` / ``lane_end`` (L,) m, lane 0
    the rightmost; ``length`` (m) the road's (or ring's) length; on a ``ring`` positions wrap
    and every lane runs the whole way round; ``change_from`` (L,) m where each lane opens to
    lane changes (None: everywhere), so an on-ramp beside the road is separated up to there."""

    lane_start: np.ndarray
    lane_end: np.ndarray
    length: float
    ring: bool = False
    change_from: np.ndarray | None = None

    @classmethod
    def of(cls, road, ring: bool) -> RoadLayout:
        """The layout of a ``network.RoadParams`` (unbatched)."""
        start = np.asarray(road.lane_start, float).reshape(-1)
        change_from = np.broadcast_to(np.asarray(road.lane_change_from, float).reshape(-1),
                                      start.shape)
        return cls(start, np.asarray(road.lane_end, float).reshape(-1), float(road.length),
                   ring, change_from)

    @property
    def num_lanes(self) -> int:
        return len(self.lane_start)

    def span(self, lane: int) -> tuple[float, float]:
        """(start, end) m of ``lane`` within [0, length] (the whole ring on a ring)."""
        if self.ring:
            return 0.0, self.length
        return (float(np.clip(self.lane_start[lane], 0.0, self.length)),
                float(np.clip(self.lane_end[lane], 0.0, self.length)))


def time_space_diagram(time, position, speed, active, *, ring_length=None, title=None,
                       path=None, max_speed=None, ax=None, marked=None, colorbar=True):
    """Time-space diagram coloured by speed (thesis Fig. 2.3): one dot per active vehicle-step.

    ``time`` (T,) s; ``position``, ``speed``, ``active`` (T, N). On a ring, positions are taken
    modulo ``ring_length``. ``marked`` (T, N) bool (e.g. the AVs) is drawn on top in black.
    Returns the figure; saved to ``path`` when given.
    """
    time, position = np.asarray(time), np.asarray(position)
    speed, active = np.asarray(speed), np.asarray(active, bool)
    if ring_length is not None:
        position = np.mod(position, ring_length)
    stride = max(1, len(time) // 1500)
    t = np.broadcast_to(time[:, None], position.shape)[::stride]
    x, v, m = position[::stride], speed[::stride], active[::stride]
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    vmax = max_speed if max_speed is not None else max(float(v[m].max(initial=1.0)), 1.0)
    sc = ax.scatter(t[m], x[m], c=v[m], s=0.6, cmap=SPEED_CMAP, vmin=0.0, vmax=vmax,
                    linewidths=0)
    if marked is not None:
        av = m & np.broadcast_to(np.asarray(marked, bool), position.shape)[::stride]
        ax.scatter(t[av], x[av], color="black", s=0.8, linewidths=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    ax.set_xlim(float(time[0]), float(time[-1]))
    if title:
        ax.set_title(title)
    fig = fig or ax.figure
    if colorbar:
        fig.colorbar(sc, ax=ax, label="speed (m/s)")
    if path is not None:
        fig.tight_layout()
        save_figure(fig, path)
    return fig


def speed_plot(time, speed, active, *, highlight=None, title=None, path=None):
    """Speed of every vehicle against time (grey) with the ``highlight`` (N,) bool mask in red
    (e.g. the AVs). Returns the figure; saved to ``path`` when given."""
    time, speed, active = np.asarray(time), np.asarray(speed), np.asarray(active, bool)
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=120)
    masked = np.where(active, speed, np.nan)
    hl = np.zeros(speed.shape[1], bool) if highlight is None else np.asarray(highlight, bool)
    if (~hl).any():
        ax.plot(time, masked[:, ~hl], color="0.6", lw=0.5)
    if hl.any():
        ax.plot(time, masked[:, hl], color="tab:red", lw=1.2)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/s)")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig


def lane_time_space_diagrams(time, position, speed, active, lane, layout: RoadLayout, *,
                             marked=None, title=None, path=None, max_speed=None):
    """One time-space panel per lane (lane 0, the rightmost, at the bottom), shared axes and one
    speed colour scale; where a lane does not exist (an on-ramp past its end, a dropped lane) its
    panel is shaded grey.

    ``time`` (T,) s; ``position``, ``speed``, ``active``, ``lane`` (T, N); ``marked`` (T, N) bool
    (the AVs) drawn in black. Returns the figure; saved to ``path`` when given.
    """
    position, speed = np.asarray(position), np.asarray(speed)
    active, lane = np.asarray(active, bool), np.asarray(lane)
    num_lanes = layout.num_lanes
    vmax = max_speed if max_speed is not None else max(float(speed[active].max(initial=1.0)), 1.0)
    fig, axes = plt.subplots(num_lanes, 1, sharex=True, sharey=True, squeeze=False, dpi=120,
                             figsize=(8, 1.0 + 1.5 * num_lanes), layout="constrained")
    ring_length = layout.length if layout.ring else None
    for k in range(num_lanes):
        ax = axes[num_lanes - 1 - k, 0]
        in_lane = active & (lane == k)
        time_space_diagram(time, position, speed, in_lane, ring_length=ring_length, ax=ax,
                           max_speed=vmax, colorbar=False,
                           marked=None if marked is None else in_lane & np.asarray(marked, bool))
        start, end = layout.span(k)
        for lo, hi in ((0.0, start), (end, layout.length)):
            if hi > lo:
                ax.axhspan(lo, hi, color="0.85", zorder=0)
        ax.set_ylim(0.0, layout.length)
        ax.set_ylabel(f"lane {k}\nposition (m)")
        ax.set_xlabel("time (s)" if k == 0 else "")
    if title:
        axes[0, 0].set_title(title)
    fig.colorbar(ScalarMappable(Normalize(0.0, vmax), SPEED_CMAP), ax=axes[:, 0],
                 label="speed (m/s)")
    if path is not None:
        save_figure(fig, path)
    return fig
