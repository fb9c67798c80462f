"""benchmarks/flow_benchmarks.py (Table 3.1's runner): each cell's experiment and budget, Flow's
measures by hand, and the table's layout."""

import numpy as np
import pytest
from flow_benchmarks import THESIS, benchmark, cell_experiment, flow_measure, markdown


def test_cells_train_their_benchmarks_experiment_at_flows_rollouts_per_iteration():
    ppo = cell_experiment("ppo", "merge1-v0", iterations=3, seeds=2)
    assert (ppo.name, ppo.env, ppo.seeds) == ("ppo_merge0", "merge1-v0", 2)
    assert ppo.config.total_steps == 3 * 50 * 750  # 50 rollouts of 750 steps an iteration
    es = cell_experiment("es", "figureeight2-v0", iterations=7, seeds=1)
    assert (es.name, es.env, es.config.num_iterations) == ("es_figureeight0", "figureeight2-v0", 7)
    assert {benchmark(e) for e in THESIS} == {"figureeight", "merge", "grid", "bottleneck"}


def test_flow_measures_by_hand():
    values = np.array([4.0, 6.0, 8.0, 100.0], np.float32)
    alive = np.array([True, True, True, False])  # the episode ended after 3 steps
    assert float(flow_measure("merge", values, alive, 0, 0.5)) == pytest.approx(6.0)
    assert float(flow_measure("grid", values, alive, 0, 1.0)) == pytest.approx(18.0)
    exits = np.array([1.0, 0.0, 2.0, 1.0], np.float32)  # last 2 steps of 0.5 s: 3 vehicles
    outflow = flow_measure("bottleneck", exits, np.ones(4, bool), 2, 0.5)
    assert float(outflow) == pytest.approx(3 * 3600.0 / 1.0)
    # a window longer than the episode counts every step over the episode's length
    assert float(flow_measure("bottleneck", exits, np.ones(4, bool), 10, 0.5)) == pytest.approx(
        4 * 3600.0 / 2.0)


def test_table_shows_ours_beside_the_thesis_and_marks_cells_not_run():
    rows = {("merge0-v0", "ppo"): {"mean": 12.5, "std": 0.25, "human": [10.0, 0.3],
                                   "iterations": 20}}
    text = markdown(rows, ["merge0-v0", "grid1-v0"], ["trpo", "ppo"])
    lines = text.splitlines()
    assert lines[0].startswith("| env | measure | TRPO | PPO | human |")
    assert ("| merge0-v0 | mean speed (m/s) | not run (14.95) | 12.5 +- 0.25 (13.66) "
            "| 10 +- 0.3 (7.39) | 20 |") in text
    assert lines[-1].startswith("| grid1-v0 |") and "not run (296)" in lines[-1]
