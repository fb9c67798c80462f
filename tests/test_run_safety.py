"""No silent wrong answers, no lost data: the training CLI refuses what would destroy or mix data
(one line, exit 2, nothing written), stops diverging training (exit 1), refuses damaged
checkpoints and falls back to intact ones, and stops cleanly on SIGINT / SIGTERM (130 / 143) so
that a resumed run ends bit-identical to an uninterrupted one."""

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from experiment_files import TINY_PPO_RING
from flax import struct

from trafjax import compile_cache as compile_cache_lib
from trafjax import experiments, guards, runner, train
from trafjax.checkpoint import Checkpointer, CheckpointError, saved_steps

RING = TINY_PPO_RING
ITERATIONS = 30  # one iteration per chunk (as for any count up to ~37), checkpoints every 5;
# the signal tests' subprocesses are signalled after iteration 1: 29 iterations of window
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def compile_cache(jax_compilation_cache, tmp_path_factory):
    """One persistent compilation cache for this module's runs and subprocesses: every run
    here compiles the same programs (chunks of one iteration; the learning rate is traced).
    It is the folder this process compiles into (conftest; JAX keeps the folder it opened
    first), so that the subprocesses load the programs the finished run compiled; a fresh
    folder when that cache is off. Every program is kept (no minimum compile time)."""
    path = jax_compilation_cache or tmp_path_factory.mktemp("jax_cache")
    old = (jax.config.jax_compilation_cache_dir,
           jax.config.jax_persistent_cache_min_compile_time_secs)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    yield path
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])


def ring_toml(folder: Path) -> Path:
    path = folder / "safe_ring.toml"
    path.write_text(RING.format(total_steps=40 * ITERATIONS))
    return path


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """(experiment file, a finished run folder of it, its final states); copy before changing."""
    folder = tmp_path_factory.mktemp("finished")
    toml = ring_toml(folder)
    _, states = runner.train(experiments.load(str(toml)), folder / "run", progress=False)
    return toml, folder / "run", states


@pytest.fixture
def copy(finished, tmp_path):
    """A private copy of the finished run folder."""
    return Path(shutil.copytree(finished[1], tmp_path / "run"))


def cli(capsys, *argv) -> tuple[int, list[str]]:
    """Run the training CLI in-process -> (exit status, stderr lines)."""
    status = train.main([*map(str, argv), "--no-progress"])
    return status, capsys.readouterr().err.strip().splitlines()


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error(lines: list[str], *needles: str) -> str:
    """The single ``error:`` line of a refusal, holding every needle."""
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert all(n in lines[0] for n in needles), (lines[0], needles)
    return lines[0]


def assert_same_states(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def rows_without_wall(path: Path) -> list[dict]:
    with path.open() as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


# --- never destroy data -------------------------------------------------------------------


def test_non_run_folder_is_refused_and_untouched(finished, tmp_path, capsys):
    out = tmp_path / "notes"
    (out / "sub").mkdir(parents=True)
    (out / "thesis.tex").write_text("\\chapter{Results}\n")
    (out / "sub" / "data.bin").write_bytes(bytes(range(256)))
    before = snapshot(out)
    status, err = cli(capsys, "--exp", finished[0], "--out", out)
    assert status == 2
    one_error(err, str(out), "not empty", "--overwrite")
    assert snapshot(out) == before


def test_a_run_of_the_same_experiment_suggests_resume(copy, finished, capsys):
    before = snapshot(copy)
    status, err = cli(capsys, "--exp", finished[0], "--out", copy)
    assert status == 2
    one_error(err, f"--resume {copy}", "safe_ring")
    assert snapshot(copy) == before


def test_overwrite_replaces_only_the_runs_own_files(copy, finished, capsys):
    (copy / "notes.txt").write_text("keep me")
    (copy / "extra.png").write_bytes(b"not a run figure")
    old_metrics = (copy / "metrics.csv").read_bytes()
    status = train.main(["--exp", str(finished[0]), "--out", str(copy), "--overwrite",
                         "--seed", "7", "--no-progress"])
    out = capsys.readouterr().out.strip().splitlines()[-1]
    assert status == 0
    assert (copy / "notes.txt").read_text() == "keep me"
    assert (copy / "extra.png").read_bytes() == b"not a run figure"
    assert json.loads((copy / "config.json").read_text())["seed"] == 7
    assert (copy / "metrics.csv").read_bytes() != old_metrics
    assert len(rows_without_wall(copy / "metrics.csv")) == 2 * ITERATIONS
    assert saved_steps(copy) == [25, 30]
    # the final line prints plain numbers (no numpy reprs)
    assert "np." not in out and re.search(r"per seed \[-?[\d.]+, -?[\d.]+\]", out), out
    assert all(type(r) is float for r in json.loads(
        (copy / "summary.json").read_text())["final_mean_return"])


@pytest.mark.parametrize("emptied", ["empty", "missing"])
def test_resume_without_a_checkpoint_is_refused(copy, capsys, emptied):
    shutil.rmtree(copy / "checkpoints")
    if emptied == "empty":
        (copy / "checkpoints").mkdir()
    before = snapshot(copy)
    status, err = cli(capsys, "--resume", copy)
    assert status == 2
    one_error(err, "no checkpoint", "--overwrite")
    assert snapshot(copy) == before  # metrics.csv untouched, nothing created
    assert (copy / "checkpoints").exists() == (emptied == "empty")


def test_out_at_a_file_is_refused(finished, tmp_path, capsys):
    target = tmp_path / "results.txt"
    target.write_text("precious")
    for out in (target, target / "run"):
        status, err = cli(capsys, "--exp", finished[0], "--out", out)
        assert status == 2
        one_error(err, str(target), "is a file")
    assert target.read_text() == "precious" and sorted(os.listdir(tmp_path)) == ["results.txt"]


@pytest.mark.parametrize("args, needle", [
    (["--set", "lr=abc"], "expected float"),
    (["--set", "num_minibatches=3"], "num_minibatches"),
    (["--set", "env_params.no_such_param=1.0"], "no_such_param"),
    (["--seed", str(2**40)], "--seed"),
    (["--seed", "-1"], "--seed"),
    (["--seeds", "0"], "seeds"),
])
def test_user_errors_leave_no_folder(finished, tmp_path, capsys, args, needle):
    out = tmp_path / "never"
    status, err = cli(capsys, "--exp", finished[0], "--out", out, *args)
    assert status == 2
    one_error(err, needle)
    assert not out.exists() and os.listdir(tmp_path) == []


@pytest.mark.parametrize("damage", ["{not json", '{"seed": 0}', "[1, 2]", "seed-type",
                                    "config-type"])
def test_a_damaged_config_json_refuses_resume(copy, capsys, damage):
    saved = json.loads((copy / "config.json").read_text())
    if damage == "seed-type":
        saved["seed"] = "zero"
        damage = json.dumps(saved)
    elif damage == "config-type":
        saved["experiment"]["config"] = ["lr", 1]
        damage = json.dumps(saved)
    (copy / "config.json").write_text(damage)
    before = snapshot(copy)
    status, err = cli(capsys, "--resume", copy)
    assert status == 2
    one_error(err, "config.json is damaged")
    assert snapshot(copy) == before


@pytest.mark.parametrize("extra", [["--set", "lr=1e-3"], ["--seeds", "3"], ["--seed", "1"],
                                   ["--exp", "ppo_ring"], ["--out", "elsewhere"],
                                   ["--overwrite"]])
def test_resume_refuses_changes_to_the_run(copy, capsys, extra):
    before = snapshot(copy)
    status, err = cli(capsys, "--resume", copy, *extra)
    assert status == 2
    one_error(err, "--resume continues the run as it was configured", extra[0])
    assert snapshot(copy) == before


# --- checkpoint integrity -----------------------------------------------------------------


def largest_data_file(step_dir: Path) -> Path:
    """The largest file of a step's array data (orbax's OCDBT data files)."""
    return max((p for p in (step_dir / "default" / "ocdbt.process_0" / "d").iterdir()),
               key=lambda p: p.stat().st_size)


def test_a_flipped_byte_is_refused_and_fallback_restores_the_intact_checkpoint(
        copy, finished, capsys):
    data = largest_data_file(copy / "checkpoints" / "30")
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    data.write_bytes(bytes(raw))
    metrics = (copy / "metrics.csv").read_bytes()
    status, err = cli(capsys, "--resume", copy)
    assert status == 2
    name = data.relative_to(copy / "checkpoints" / "30").as_posix()
    one_error(err, "checkpoint 30", name, "SHA-256", f"--resume {copy.resolve()} --fallback")
    assert (copy / "metrics.csv").read_bytes() == metrics
    status, err = cli(capsys, "--resume", copy, "--fallback")
    assert status == 0, err
    assert len(err) == 1 and "checkpoint 30 is damaged" in err[0] and "checkpoint 25" in err[0]
    assert (copy / "metrics.csv").read_bytes() == metrics  # every row was already there
    run = runner.load_run(copy)
    assert_same_states(runner.restore_final_states(run, copy), finished[2])


@pytest.mark.parametrize("harm", ["truncate", "delete", "unsealed"])
def test_truncated_missing_or_unsealed_checkpoints_are_refused(copy, harm):
    step_dir = copy / "checkpoints" / "30"
    data = largest_data_file(step_dir)
    if harm == "truncate":
        data.write_bytes(data.read_bytes()[:-7])
    elif harm == "delete":
        data.unlink()
    else:
        (step_dir / "trafjax_manifest.json").unlink()
    message = {"truncate": "bytes", "delete": "is missing", "unsealed": "no trafjax_manifest"}
    run = runner.load_run(copy)
    with pytest.raises(CheckpointError, match=message[harm]) as info:
        runner.restore_final_states(run, copy)
    assert "checkpoint 30" in str(info.value) and "\n" not in str(info.value)
    ckpt = Checkpointer(copy)
    try:
        assert ckpt.intact_steps() == [25]
    finally:
        ckpt.close()


@struct.dataclass
class SavedState:  # a state as an older version saved it
    speed: jax.Array
    pair: tuple


@struct.dataclass
class GrownState:  # the same state after gaining a field that is None here
    speed: jax.Array
    pair: tuple
    entry: object = None


def test_a_state_that_gained_a_none_field_restores_its_older_checkpoint(tmp_path):
    old = SavedState(speed=np.arange(3.0, dtype=np.float32),
                     pair=(np.int32(7), np.ones((2, 2), np.float32)))
    ckpt = Checkpointer(tmp_path)
    try:
        ckpt.save(1, {"states": old, "chunk": 4})
        template = {"states": GrownState(speed=np.zeros(3, np.float32),
                                         pair=(np.int32(0), np.zeros((2, 2), np.float32))),
                    "chunk": 0}
        got = ckpt.restore(template)
        assert isinstance(got["states"], GrownState) and got["states"].entry is None
        np.testing.assert_array_equal(got["states"].speed, [0.0, 1.0, 2.0])
        assert int(got["states"].pair[0]) == 7 and got["chunk"] == 4
        np.testing.assert_array_equal(got["states"].pair[1], np.ones((2, 2)))
        # a field the template needs and the step lacks, or a changed shape, is still refused
        needs_more = dict(template, states=template["states"].replace(entry=np.zeros(2)))
        with pytest.raises(CheckpointError, match="entry"):
            ckpt.restore(needs_more)
        reshaped = dict(template, states=template["states"].replace(speed=np.zeros(4)))
        with pytest.raises(CheckpointError, match="shape"):
            ckpt.restore(reshaped)
    finally:
        ckpt.close()


# --- non-finite training ------------------------------------------------------------------


@pytest.mark.parametrize("lr, kept", [("1e30", "no checkpoint was saved"),
                                      ("8", "is intact")])
def test_diverging_training_stops_and_names_the_iteration(finished, tmp_path, capsys, lr, kept):
    """A real divergence (an absurd but finite learning rate): exit 1, one line naming the
    iteration, the seed and the metric, and the last checkpoint before it (at lr 8 the
    divergence comes after the first chunk; at which iteration depends on the last bits of the
    float arithmetic); nothing after it is written or checkpointed."""
    out = tmp_path / "run"
    status, err = cli(capsys, "--exp", finished[0], "--out", out, "--set", f"lr={lr}")
    assert status == 1
    line = one_error(err, "training diverged at iteration", kept)
    iteration = int(re.search(r"iteration (\d+) \(seed [01]\): \w+ = (nan|inf|-inf)",
                              line).group(1))
    assert not (out / "summary.json").exists()
    logged = [int(r["iteration"]) for r in rows_without_wall(out / "metrics.csv")] if (
        out / "metrics.csv").exists() else []
    assert max(logged, default=0) == iteration - 1
    steps = saved_steps(out)
    assert all(s < iteration for s in steps) and bool(steps) == (lr == "8")
    if steps:
        assert f"the checkpoint of iteration {max(steps)} is intact" in line
    if steps:  # the checkpoint before the divergence is intact and finite
        states = runner.restore_final_states(runner.load_run(out), out)
        assert all(np.isfinite(x).all() for x in jax.tree.leaves(states)
                   if np.issubdtype(np.asarray(x).dtype, np.floating))


def test_metrics_may_be_nan_only_where_they_are_undefined():
    """Episode returns may be NaN anywhere (no episode ended); update losses only before their
    first finite value; inf never."""
    nan, inf = float("nan"), float("inf")
    ok = {"mean_return": np.array([[nan, 1.0, nan]]), "critic_loss": np.array([[nan, nan, 2.0]])}
    found, started = guards.first_bad_metric(ok, {})
    assert found is None and started["critic_loss"].tolist() == [True]
    found, _ = guards.first_bad_metric({"critic_loss": np.array([[nan]])}, started)
    assert found == (0, 0, "critic_loss", pytest.approx(nan, nan_ok=True))
    found, _ = guards.first_bad_metric({"mean_return": np.array([[1.0], [-inf]])}, {})
    assert found[:3] == (0, 1, "mean_return")


# --- interrupts ---------------------------------------------------------------------------


def test_stop_requests_record_the_first_signal_and_abort_on_the_second(tmp_path):
    previous = signal.getsignal(signal.SIGINT)
    with guards.stop_requests(tmp_path) as request:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert request["signum"] == signal.SIGTERM
        with pytest.raises(guards.Interrupted, match="aborted at once") as info:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        assert info.value.signum == signal.SIGINT
    assert signal.getsignal(signal.SIGINT) is previous


def test_a_signal_while_a_chunk_is_logged_stops_at_a_checkpointed_boundary(
        finished, tmp_path, monkeypatch):
    """SIGINT arriving after the loop decided whether a chunk is checkpointed (here while the
    chunk's progress is reported; the subprocess tests below hit this window only by chance,
    under load): the run still stops at a boundary it checkpointed (this one or the next), and
    the resume ends bit-identical."""
    toml, full_dir, full_states = finished
    report, sent = runner.latest_return, []

    def signalled(metrics, last):
        if not sent:
            sent.append(signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        return report(metrics, last)

    monkeypatch.setattr(runner, "latest_return", signalled)
    out = tmp_path / "cut"
    with pytest.raises(guards.Interrupted) as info:
        runner.train(experiments.load(str(toml)), out, progress=False)
    match = re.fullmatch(r"interrupted at iteration (\d+); resume with: "
                         r"python -m trafjax\.train --resume (.+)", str(info.value))
    assert match and info.value.signum == signal.SIGINT, info.value
    stopped = int(match.group(1))
    assert stopped in (1, 2) and stopped in saved_steps(out), (stopped, saved_steps(out))
    assert max(int(r["iteration"]) for r in rows_without_wall(out / "metrics.csv")) == stopped
    monkeypatch.undo()
    _, states = runner.train(experiments.load(str(toml)), out, resume=True, progress=False)
    assert_same_states(states, full_states)
    assert rows_without_wall(out / "metrics.csv") == rows_without_wall(
        full_dir / "metrics.csv")


def interrupted_run(toml: Path, out: Path, signum: int, cache: Path) -> tuple[int, list[str]]:
    """Train in a subprocess and send ``signum`` once the first metrics row exists. The CLI
    sets its compilation cache itself (``compile_cache.enable``), from ``TRAFJAX_COMPILE_CACHE``:
    this module's cache, not the user's."""
    env = {**os.environ, compile_cache_lib.ENV_VAR: str(cache)}
    proc = subprocess.Popen([sys.executable, "-m", "trafjax.train", "--exp", str(toml), "--out",
                             str(out), "--no-progress"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.csv"
    deadline = time.monotonic() + 240
    while proc.poll() is None and time.monotonic() < deadline:
        if metrics.exists() and metrics.read_text().count("\n") >= 2:
            proc.send_signal(signum)
            break
        time.sleep(0.01)
    _, err = proc.communicate(timeout=240)
    return proc.returncode, err.strip().splitlines()


def test_sigint_then_resume_ends_bit_identical(finished, tmp_path, compile_cache, capsys):
    """The subprocess trains the finished run's experiment (the signal comes after its first of
    ``ITERATIONS`` iterations); resumed, it ends as the finished run ended."""
    toml, full_dir, full_states = finished
    out = tmp_path / "cut"
    status, err = interrupted_run(toml, out, signal.SIGINT, compile_cache)
    assert status == 130, err
    assert len(err) == 1, err
    match = re.fullmatch(r"interrupted at iteration (\d+); resume with: "
                         r"python -m trafjax\.train --resume (.+)", err[0])
    assert match and Path(match.group(2)) == out, err
    stopped = int(match.group(1))
    assert 1 <= stopped < ITERATIONS and stopped in saved_steps(out)
    assert max(int(r["iteration"]) for r in rows_without_wall(out / "metrics.csv")) == stopped
    status, err = cli(capsys, "--resume", out)
    assert status == 0, err
    assert_same_states(runner.restore_final_states(runner.load_run(out), out), full_states)
    assert rows_without_wall(out / "metrics.csv") == rows_without_wall(full_dir / "metrics.csv")


def test_sigterm_stops_at_a_checkpoint_with_143(finished, tmp_path, compile_cache):
    out = tmp_path / "cut"
    status, err = interrupted_run(finished[0], out, signal.SIGTERM, compile_cache)
    assert status == 143, err
    assert len(err) == 1 and err[0].startswith("interrupted at iteration "), err
    stopped = int(err[0].split()[3].rstrip(";"))
    assert stopped in saved_steps(out) and not (out / "summary.json").exists()
