"""benchmarks/flow_benchmarks.py (Table 3.1's runner): each cell's experiment and budget, and the
table's layout."""

from flow_benchmarks import THESIS, benchmark, cell_experiment, markdown


def test_cells_train_their_benchmarks_experiment_at_flows_rollouts_per_iteration():
    ppo = cell_experiment("ppo", "merge1-v0", iterations=3, seeds=2)
    assert (ppo.name, ppo.env, ppo.seeds) == ("ppo_merge0", "merge1-v0", 2)
    assert ppo.config.total_steps == 3 * 50 * 750  # 50 rollouts of 750 steps an iteration
    es = cell_experiment("es", "figureeight2-v0", iterations=7, seeds=1)
    assert (es.name, es.env, es.config.num_iterations) == ("es_figureeight0", "figureeight2-v0", 7)
    assert {benchmark(e) for e in THESIS} == {"figureeight", "merge", "grid", "bottleneck"}


def test_table_shows_ours_beside_the_thesis_and_marks_cells_not_run():
    rows = {("merge0-v0", "ppo"): {"mean": 12.5, "std": 0.25, "human": [10.0, 0.3],
                                   "iterations": 20}}
    text = markdown(rows, ["merge0-v0", "grid1-v0"], ["trpo", "ppo"])
    lines = text.splitlines()
    assert lines[0].startswith("| env | measure | TRPO | PPO | human |")
    assert ("| merge0-v0 | mean speed (m/s) | not run (14.95) | 12.5 +- 0.25 (13.66) "
            "| 10 +- 0.3 (7.39) | 20 |") in text
    assert lines[-1].startswith("| grid1-v0 |") and "not run (296)" in lines[-1]
