"""Atomic writes keep the permissions a plainly written file would have."""

import os
import stat

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from trafjax import fileio  # noqa: E402


def test_atomic_writes_get_the_mode_of_a_plain_write(tmp_path):
    old = os.umask(0o022)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        fileio.write_text_atomic(tmp_path / "a.json", "{}")
        fileio.write_bytes_atomic(tmp_path / "b.bin", b"\x00")
        fileio.save_figure(plt.figure(), tmp_path / "c.png")
        expect = stat.S_IMODE(plain.stat().st_mode)
        assert expect == 0o644
        for name in ("a.json", "b.bin", "c.png"):
            assert stat.S_IMODE((tmp_path / name).stat().st_mode) == expect, name
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.bin", "c.png",
                                                              "plain.txt"]  # no temp file left
    finally:
        os.umask(old)
