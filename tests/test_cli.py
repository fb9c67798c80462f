"""The command-line tools: outputs, JSON keys and clean errors (exit status 2, no traceback)."""

import json

import numpy as np
import pytest

from trafjax import evaluate, simulate


def test_simulate_writes_trajectory_plots_and_metrics(tmp_path, capsys):
    out = tmp_path / "ring"
    rc = simulate.main(["--scenario", "ring", "--length", "260", "--vehicles", "22",
                        "--steps", "200", "--seed", "0", "--out", str(out), "--json"])
    assert rc == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["collisions"] == 0 and metrics["mean_speed"] > 0
    data = np.load(out / "trajectory.npz")
    assert data["time"].shape == (200,)
    for name in ("position", "speed", "accel", "lane", "active"):
        assert data[name].shape == (200, 22)
    assert (out / "timespace.png").stat().st_size > 0
    assert json.loads((out / "metrics.json").read_text())["steps"] == 200


def test_simulate_open_road_conserves_vehicles(tmp_path, capsys):
    rc = simulate.main(["--scenario", "open_road", "--steps", "300", "--out", str(tmp_path),
                        "--json"])
    assert rc == 0
    data = np.load(tmp_path / "trajectory.npz")
    assert data["active"][-1].sum() > 0


def test_simulate_platoon_needs_a_trajectory(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        simulate.main(["--scenario", "platoon", "--out", str(tmp_path)])
    assert err.value.code == 2
    assert "--trajectory" in capsys.readouterr().err


def test_evaluate_json_keys_and_uniform_flow_speed(capsys):
    rc = evaluate.main(["--env", "ring-v0", "--controller", "follower_stopper",
                        "--lengths", "260", "--seeds", "1", "--json"])
    assert rc == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert set(row) == {"length", "controller", "mean_speed", "uniform_flow_speed", "mpg",
                        "mean_abs_accel", "collisions", "numerically_invalid_episodes"}
    assert row["numerically_invalid_episodes"] == 0
    assert row["length"] == 260 and row["controller"] == "follower_stopper"
    assert row["uniform_flow_speed"] == pytest.approx(4.816, abs=0.01)
    # calibrated at 260 m, FollowerStopper holds the uniform flow there
    assert row["mean_speed"] == pytest.approx(row["uniform_flow_speed"], rel=0.02)
    assert row["collisions"] == 0


@pytest.mark.parametrize("spec, expected", [("220:270:10", [220, 230, 240, 250, 260, 270]),
                                            ("230,260", [230, 260]), ("260", [260])])
def test_parse_lengths(spec, expected):
    assert evaluate.parse_lengths(spec) == expected


@pytest.mark.parametrize("argv", [["--lengths", "270:220:10"], ["--lengths", "abc"],
                                  ["--seeds", "0"], ["--controller", "rl"],
                                  ["--env", "nope-v0"]])
def test_evaluate_bad_input_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as err:
        evaluate.main(argv)
    assert err.value.code == 2
    assert "Traceback" not in capsys.readouterr().err
