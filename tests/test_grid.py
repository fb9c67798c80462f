"""python -m trafjax.grid: float cells train as one vmapped program, shape cells as one program
each; every cell is a run folder equal to the plain ``train`` run with the same overrides;
grid.csv / grid.md / grid.png; ``--resume`` skips finished cells; bad input is one line, exit 2,
nothing written; the Ray backend gives the local backend's numbers."""

import csv
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from experiment_files import TINY_PPO_RING

from trafjax import experiments, grid, grid_plan, runner, train
from trafjax.checkpoint import saved_steps

TINY = TINY_PPO_RING.format(total_steps=320)
GRID = ["--grid", "policy_hidden=[8],[16]", "--grid", "lr=1e-3,3e-4", "--seeds", "2"]
"""Hidden sizes change the program's shapes, lr is traced: two programs of two cells."""
CELL = "policy_hidden=8,lr=0.001"
CACHE: list[Path] = []  # the module's compilation cache folder, given to every CLI run


@pytest.fixture(scope="module", autouse=True)
def compile_cache(jax_compilation_cache, tmp_path_factory):
    """One persistent compilation cache for this module's CLI runs (``--compile-cache``; the
    same programs compile again in the plain train run, the 1-cell grid and the Ray tasks):
    the folder this process compiles into (conftest), so that the Ray tasks load the programs
    the local grid compiled; a fresh folder when that cache is off."""
    path = jax_compilation_cache or tmp_path_factory.mktemp("jax_cache")
    old = (jax.config.jax_compilation_cache_dir,
           jax.config.jax_persistent_cache_min_compile_time_secs)
    CACHE[:] = [path]
    yield path
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("exp") / "tiny_grid.toml"
    path.write_text(TINY)
    return path


def run_grid(capsys, *argv) -> tuple[int, str, list[str]]:
    """The grid CLI in-process -> (exit status, stdout, stderr lines)."""
    status = grid.main([*map(str, argv), "--no-progress", "--compile-cache", str(CACHE[0])])
    captured = capsys.readouterr()
    return status, captured.out, captured.err.strip().splitlines()


@pytest.fixture(scope="module")
def local_grid(tiny, tmp_path_factory) -> Path:
    """The 2 x 2 grid of ``GRID`` on the local backend (finished; copy before changing)."""
    out = tmp_path_factory.mktemp("local") / "grid"
    assert grid.main(["--exp", str(tiny), *GRID, "--out", str(out), "--no-progress",
                      "--compile-cache", str(CACHE[0])]) == 0
    return out


def table(out: Path) -> dict[str, dict]:
    with (out / "grid.csv").open() as f:
        return {r["cell"]: r for r in csv.DictReader(f)}


def metric_rows(path: Path) -> list[dict]:
    """A metrics.csv without its wall times (none: a cell that diverged in its first chunk)."""
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def final_states(cell: Path):
    return runner.restore_final_states(runner.load_run(cell), cell)


def assert_same_states(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_float_cells_share_a_program_shape_cells_do_not(local_grid):
    rows = table(local_grid)
    assert list(rows) == [CELL, "policy_hidden=8,lr=0.0003", "policy_hidden=16,lr=0.001",
                          "policy_hidden=16,lr=0.0003"]
    assert [int(r["program"]) for r in rows.values()] == [0, 0, 1, 1]
    for r in rows.values():
        assert r["status"] == "done" and float(r["env_steps"]) == 320
        assert np.isfinite(float(r["return_mean"])) and np.isfinite(float(r["wall_s"]))
    for name in ("grid.json", "grid.csv", "grid.md", "grid.png"):
        assert (local_grid / name).is_file(), name
    assert "| cell | policy_hidden | lr |" in (local_grid / "grid.md").read_text()


def test_a_diverging_cell_stops_alone(local_grid, tiny, tmp_path, capsys):
    """lr = 1e30 diverges in the first iteration: that cell is recorded as diverged, and its
    neighbour in the program trains on, bit-identical to the same cell beside lr = 3e-4 (the
    same program: cells never mix)."""
    out = tmp_path / "grid"
    status, text, err = run_grid(capsys, "--exp", tiny, "--seeds", 2, "--set", "policy_hidden=[8]",
                                 "--grid", "lr=1e-3,1e30", "--out", out)
    assert status == 0, err
    rows = table(out)
    assert [r["status"] for r in rows.values()] == ["done", "diverged"] and "diverged" in text
    failure = json.loads((out / "lr=1e+30" / "summary.json").read_text())["failure"]
    assert "training diverged at iteration 1" in failure and "no checkpoint" in failure
    assert metric_rows(out / "lr=0.001" / "metrics.csv") == metric_rows(
        local_grid / CELL / "metrics.csv")


def test_a_float_the_trainer_reads_outside_hparams_gets_its_own_program(tiny):
    """The programs are compared as traced, not by field type: lr is a traced hyperparameter,
    PPO's init_log_std (a float too) sets the initial log std inside init."""
    base = experiments.load(str(tiny)).to_json()
    for item, programs in (("lr=1e-3,3e-4", 1), ("init_log_std=-1.0,-0.5", 2)):
        axis, values = grid_plan.parse_axis(item, "ppo")
        cells = grid_plan.cells_of(grid_plan.Spec(base, (axis,)), [values])
        assert len(grid_plan.programs(cells)) == programs, item


def test_a_cell_is_the_run_train_makes(local_grid, tiny, tmp_path, capsys):
    """A cell's folder holds the run of ``train --seeds 2 --set policy_hidden=[8] --set
    lr=1e-3``: the same experiment and seeds. In a program of one cell it is bit-identical; in
    a program of two cells (4 replicas) XLA may sum in another order, so it agrees to float32
    rounding."""
    cell = local_grid / CELL
    run = runner.load_run(cell)
    overrides = ["policy_hidden=[8]", "lr=1e-3"]
    assert run.experiment == experiments.load(str(tiny), [*overrides, "seeds=2"])
    plain = tmp_path / "plain"
    assert train.main(["--exp", str(tiny), "--seeds", "2", "--out", str(plain), "--no-progress",
                       "--compile-cache", str(CACHE[0]),
                       *[x for o in overrides for x in ("--set", o)]]) == 0
    status, _, _ = run_grid(capsys, "--exp", tiny, "--seeds", 2, "--set", overrides[0],
                            "--grid", overrides[1], "--out", tmp_path / "one")
    assert status == 0
    assert metric_rows(tmp_path / "one" / "lr=0.001" / "metrics.csv") == metric_rows(
        plain / "metrics.csv")
    assert_same_states(final_states(tmp_path / "one" / "lr=0.001"), final_states(plain))
    ours, theirs = metric_rows(cell / "metrics.csv"), metric_rows(plain / "metrics.csv")
    assert [(r["iteration"], r["seed"], r["env_steps"]) for r in ours] == [
        (r["iteration"], r["seed"], r["env_steps"]) for r in theirs]
    for name in ("mean_return", "eval_return", "value_loss", "entropy"):
        np.testing.assert_allclose([float(r[name]) for r in ours],
                                   [float(r[name]) for r in theirs], rtol=1e-4, err_msg=name)


def test_resume_trains_only_unfinished_cells(local_grid, tmp_path, capsys):
    """Program 0's cells cut back to their checkpoint of iteration 5 (as an interruption leaves
    them) resume and end bit-identical; program 1's finished cells are not touched."""
    out = Path(shutil.copytree(local_grid, tmp_path / "grid"))
    cut = [n for n, r in table(out).items() if r["program"] == "0"]
    for name in cut:
        for file in ("summary.json", "learning_curve.png", "timespace.png"):
            (out / name / file).unlink()
        shutil.rmtree(out / name / "checkpoints" / "8")
    kept = {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.parts[
        len(out.parts)] not in cut and p.parent != out}
    status, _, err = run_grid(capsys, "--resume", out)
    assert status == 0, err
    assert "2 cells done, 2 to train" in err[0], err
    assert kept == {p: p.read_bytes() for p in kept}
    for name in cut:
        assert saved_steps(out / name) == [5, 8] and (out / name / "summary.json").is_file()
        assert metric_rows(out / name / "metrics.csv") == metric_rows(
            local_grid / name / "metrics.csv")  # rows after the checkpoint are not doubled
        assert_same_states(final_states(out / name), final_states(local_grid / name))
    assert (out / "grid.csv").read_text().count("done") == 4


@pytest.mark.parametrize("argv, needle", [
    (["--grid", "learning_rate=1e-3"], "--grid learning_rate: unknown key"),
    (["--grid", "lr=fast"], "--grid lr=fast: expected float"),
    (["--grid", "num_envs=2,2.5"], "--grid num_envs=2.5: expected int"),
    (["--grid", "lr="], "no values"),
    (["--grid", "lr=1e-3,,3e-4"], "an empty value"),
    (["--grid", "lr"], "use KEY=V1,V2"),
    (["--grid", "lr=1e-3", "--grid", "lr=3e-4"], "--grid lr is given twice"),
    (["--grid", "lr=1e-3,0.001"], "1e-3 and 0.001 are the same value"),
    (["--grid", "lr=1e-3", "--set", "lr=3e-4"], "both --set and --grid"),
    (["--grid", "seeds=1,2"], "--seeds"),
    (["--grid", "lr=-1,1e-3"], "cell lr=-1.0: "),
    (["--grid", "num_minibatches=2,3"], "cell num_minibatches=3: "),
    ([], "give one or more --grid"),
    (["--grid", "lr=1e-3", "--address", "127.0.0.1:6379"], "go with --backend ray"),
    (["--grid", "lr=1e-3", "--seeds", "x"], "invalid int value"),
    (["--grid", "lr=1e-3", "--seeds", "0"], "--seeds 0"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tiny, tmp_path, capsys, argv, needle):
    out = tmp_path / "grid"
    status, _, err = run_grid(capsys, "--exp", tiny, *argv, "--out", out)
    assert status == 2
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert not out.exists()


def test_a_grid_folder_is_never_mixed(local_grid, tiny, tmp_path, capsys):
    before = {p: p.read_bytes() for p in local_grid.rglob("*") if p.is_file()}
    for argv, needle in (
            (["--exp", tiny, *GRID, "--out", local_grid],
             f"already holds a grid of tiny_grid; finish it with --resume {local_grid}"),
            (["--exp", tiny, *GRID, "--out", local_grid / CELL], "is not empty"),
            (["--resume", local_grid, "--grid", "lr=1e-3"], "--resume finishes the grid"),
            (["--resume", local_grid / CELL], "not a grid folder"),
            (["--exp", tmp_path / "missing.toml", *GRID], "no experiment file")):
        status, _, err = run_grid(capsys, *argv)
        assert status == 2 and len(err) == 1 and needle in err[0], err
    assert before == {p: p.read_bytes() for p in local_grid.rglob("*") if p.is_file()}


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray's fork + exec of its daemons
def test_ray_backend_gives_the_local_numbers(local_grid, tiny, tmp_path, capsys):
    """Each program is one Ray task on a local Ray instance; the cell folders come back
    bit-identical to the local backend's. One CPU: the two tasks run in turn in Ray's one
    worker process, which pays Python's, JAX's and trafjax's start-up once."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=1, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:
        status, _, err = run_grid(capsys, "--exp", tiny, *GRID, "--backend", "ray", "--out",
                                  tmp_path / "ray")
    finally:
        ray.shutdown()
    assert status == 0, err
    for name, row in table(local_grid).items():
        assert metric_rows(tmp_path / "ray" / name / "metrics.csv") == metric_rows(
            local_grid / name / "metrics.csv"), name
        assert table(tmp_path / "ray")[name]["return_mean"] == row["return_mean"]
    assert_same_states(final_states(tmp_path / "ray" / CELL), final_states(local_grid / CELL))
