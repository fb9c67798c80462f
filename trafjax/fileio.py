"""Atomic file writes: a file of a run folder is either its old version or its complete new one.

Each writer fills a temporary file in the same folder and renames it over the target
(``os.replace`` is atomic on POSIX and Windows), so a crash, Ctrl-C or a full disk mid-write never
leaves a truncated ``config.json``, ``summary.json``, ``metrics.json`` or figure behind.

    write_text_atomic(run_dir / "summary.json", json.dumps(summary))
    save_figure(fig, run_dir / "timespace.png")
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def new_file_mode() -> int:
    """The permissions ``open(path, "w")`` gives a new file: 0o666 less the process umask
    (``mkstemp``'s own 0o600 would hide every output from the other users of a machine)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that pick a format from
    it still work); on a clean exit it replaces ``path`` with the permissions of a plainly
    written file, on an error it is removed."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, new_file_mode())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def save_figure(fig, path: str | Path) -> None:
    """Write a matplotlib figure to ``path`` atomically (format from its suffix) and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
