"""Data that ships with trafjax: eight real I-24 leader drives (``trafjax/data/i24/``; see its
README for the source, the columns and the licence).

    from trafjax import data
    data.i24_drives()                      # the drive names, sorted
    folder = data.i24_drive("2021-03-08-22-35-14_0_4597")
    scenarios.load_i24_trajectory(folder)  # time, position, speed, accel arrays
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

I24 = importlib.resources.files(__name__) / "i24"


def i24_drives() -> list[str]:
    """The names of the shipped I-24 drives (folders holding ``trajectory.csv``), sorted."""
    return sorted(p.name for p in I24.iterdir() if (p / "trajectory.csv").is_file())


def i24_drive(name: str) -> Path:
    """The folder of the shipped drive ``name`` (``FileNotFoundError`` naming the drives when
    there is none)."""
    folder = I24 / name
    if not (folder / "trajectory.csv").is_file():
        raise FileNotFoundError(f"no shipped I-24 drive {name!r}; drives: "
                                f"{', '.join(i24_drives())}")
    return Path(str(folder))
