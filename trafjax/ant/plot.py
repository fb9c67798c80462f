"""Top-down figures of the ant tasks (thesis Fig. 4.1 / 4.6 style): walls, apples and bombs, the
ant's (x, y) path, the task goal and the manager's goals."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Rectangle


def plot_topdown(env, path=None, goal=None, manager_goals=None, objects=None, collected=None,
                 ax=None, title: str | None = None):
    """Draw one episode of ``env`` seen from above; returns the axes.

    Args:
      env: an ant env (its ``walls`` (N, 4) boxes (x_min, x_max, y_min, y_max) in m are drawn).
      path: (T, 2) torso (x, y) in m, e.g. ``obs[:, :2]`` of a rollout.
      goal: (2,) task goal (Maze / Four Rooms), drawn as a star with the 5 m success circle.
      manager_goals: (K, 2) absolute (x, y) goals the manager set, drawn as crosses.
      objects: (M, 2) Ant Gather objects, apples first (``env.num_apples`` of them).
      collected: (M,) bool, caught objects are drawn hollow.
      ax: matplotlib axes; a new 5 x 5 inch figure when None.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    walls = np.asarray(env.walls)
    for x0, x1, y0, y1 in walls:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.35", zorder=1))
    if objects is not None:
        objects = np.asarray(objects)
        caught = np.zeros(len(objects), bool) if collected is None else np.asarray(collected)
        for k, (x, y) in enumerate(objects):
            colour = "tab:green" if k < env.num_apples else "tab:red"
            ax.add_patch(Circle((x, y), 0.5, facecolor="none" if caught[k] else colour,
                                edgecolor=colour, zorder=2))
    if goal is not None:
        gx, gy = np.asarray(goal)
        ax.add_patch(Circle((gx, gy), 5.0, facecolor="gold", alpha=0.2, zorder=1))
        ax.plot(gx, gy, "*", color="goldenrod", markersize=14, zorder=4, label="goal")
    if manager_goals is not None:
        mg = np.asarray(manager_goals)
        ax.plot(mg[:, 0], mg[:, 1], "x", color="tab:purple", zorder=4, label="manager goals")
    if path is not None:
        p = np.asarray(path)
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=1.5, zorder=3, label="ant")
        ax.plot(p[0, 0], p[0, 1], "o", color="tab:blue", zorder=4)
    ax.set_xlim(walls[:, 0].min(), walls[:, 1].max())
    ax.set_ylim(walls[:, 2].min(), walls[:, 3].max())
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or env.name)
    if path is not None or goal is not None or manager_goals is not None:
        ax.legend(loc="upper right", fontsize=8)
    return ax
