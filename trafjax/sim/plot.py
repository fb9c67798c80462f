"""Matplotlib figures of recorded trajectories (numpy arrays, leading time axis).

The backend is left to matplotlib (inline in a notebook; Agg without a display), so importing
this module never changes how a notebook shows figures.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from trafjax.fileio import save_figure


def time_space_diagram(time, position, speed, active, *, ring_length=None, title=None,
                       path=None, max_speed=None, ax=None):
    """Time-space diagram coloured by speed (thesis Fig. 2.3): one dot per active vehicle-step.

    ``time`` (T,) s; ``position``, ``speed``, ``active`` (T, N). On a ring, positions are taken
    modulo ``ring_length``. Returns the figure; saved to ``path`` when given.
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
    sc = ax.scatter(t[m], x[m], c=v[m], s=0.6, cmap="RdYlGn", vmin=0.0, vmax=vmax, linewidths=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    ax.set_xlim(float(time[0]), float(time[-1]))
    if title:
        ax.set_title(title)
    fig = fig or ax.figure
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
