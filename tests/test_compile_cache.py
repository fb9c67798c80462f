"""The persistent compilation cache of the CLIs: where it lives, how it is turned off, and that a
second process loads what the first compiled."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from trafjax import compile_cache


@pytest.fixture
def restore_jax_cache_config():
    old = (jax.config.jax_compilation_cache_dir,
           jax.config.jax_persistent_cache_min_compile_time_secs)
    yield
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])


def test_the_folder_comes_from_the_flag_then_the_environment_then_the_default(monkeypatch,
                                                                               tmp_path):
    monkeypatch.delenv(compile_cache.ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.resolve(None) == tmp_path / "xdg" / "trafjax" / "jax"
    monkeypatch.setenv(compile_cache.ENV_VAR, str(tmp_path / "env"))
    assert compile_cache.resolve(None) == tmp_path / "env"
    assert compile_cache.resolve(str(tmp_path / "flag")) == tmp_path / "flag"
    for off in ("off", "OFF", "0", "none"):
        assert compile_cache.resolve(off) is None
    monkeypatch.setenv(compile_cache.ENV_VAR, "off")
    assert compile_cache.resolve(None) is None


def test_enable_points_jax_at_the_folder(tmp_path, restore_jax_cache_config):
    folder = compile_cache.enable(str(tmp_path / "cache"))
    assert folder == tmp_path / "cache" and folder.is_dir()
    assert jax.config.jax_compilation_cache_dir == str(folder)
    assert compile_cache.enable("off") is None


def test_a_second_process_finds_the_compiled_program(tmp_path):
    """Two fresh processes compile the same program: the first writes cache entries, the second
    adds none (it loaded them)."""
    code = ("import jax, jax.numpy as jnp\n"
            "from trafjax import compile_cache\n"
            "compile_cache.MIN_COMPILE_S = 0.0\n"
            "compile_cache.enable()\n"
            "f = jax.jit(lambda x: jax.lax.fori_loop(0, 50, lambda i, y: jnp.sin(y) @ y, x))\n"
            "f(jnp.ones((64, 64))).block_until_ready()\n")
    env = {**os.environ, compile_cache.ENV_VAR: str(tmp_path / "cache")}
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    first = sorted(Path(tmp_path / "cache").iterdir())
    assert first, "the first process wrote no cache entry"
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    assert sorted(Path(tmp_path / "cache").iterdir()) == first
