"""The Figure-2 grid: what the sweep runs, and that the committed results are runs of it."""

import json
from collections import Counter
from pathlib import Path

from scripts_module import load_script

from benchmarking import figure2
from benchmarking.report import load_results
from benchmarking.runs import ONLINE, RunSpec, finished

RESULTS = Path(__file__).resolve().parent.parent / "results" / "figure2"


def test_the_grid_is_seed_major_with_full_state_dd_on_three_seeds_and_the_online_row_last():
    specs = figure2.figure2_specs()
    cells = len(figure2.TASKS) * len(figure2.KINDS)
    offline_per_seed = cells * (len(figure2.DIFFUSION) + len(figure2.BASELINES) + len(figure2.STACKED_BASELINES))
    assert len(specs) == (len(figure2.SEEDS) * offline_per_seed + figure2.FULL_STATE_SEEDS * cells
                          + len(figure2.SEEDS) * len(figure2.TASKS))
    assert len({s.run_id for s in specs}) == len(specs)
    offline = [s for s in specs if s.kind != ONLINE]
    assert [s.seed for s in offline] == sorted(s.seed for s in offline)  # seed-major
    assert all(s.kind == ONLINE for s in specs[len(offline):])
    full = [s for s in specs if s.mask == figure2.FULL_STATE_MASK]
    assert {s.method for s in full} == {"dd"} and {s.seed for s in full} == set(range(figure2.FULL_STATE_SEEDS))
    steps = Counter((s.method, s.steps) for s in offline)
    assert {m for m, n in steps if n == figure2.DIFFUSION_STEPS} == set(figure2.DIFFUSION)
    assert {m for m, n in steps if n == figure2.BASELINE_STEPS} == {*figure2.BASELINES, *figure2.STACKED_BASELINES}
    assert all(s.eval_episodes == figure2.EPISODES and s.preset == "cpu" and not s.config for s in specs)


def test_the_stacked_baselines_come_after_each_seeds_other_offline_runs_in_every_d2_cell():
    """So that the grid without them keeps its order, and the stacked runs alone are seed-major."""
    specs = [s for s in figure2.figure2_specs() if s.kind != ONLINE]
    stacked = [s for s in specs if s.method in figure2.STACKED_BASELINES]
    assert len(stacked) == len(figure2.SEEDS) * len(figure2.TASKS) * len(figure2.KINDS) * 2
    assert {(s.mask, s.steps) for s in stacked} == {(figure2.MASK, figure2.BASELINE_STEPS)}
    assert [s.seed for s in stacked] == sorted(s.seed for s in stacked)
    for seed in figure2.SEEDS:
        others = [i for i, s in enumerate(specs) if s.seed == seed and s.method not in figure2.STACKED_BASELINES]
        ours = [i for i, s in enumerate(specs) if s.seed == seed and s.method in figure2.STACKED_BASELINES]
        assert max(others) < min(ours) and max(ours) - min(ours) == len(ours) - 1
        assert {s.row for s in specs if s.seed == seed and s.method == "td3bc"} == {specs[i].row for i in ours}


def test_every_committed_figure2_result_is_a_finished_run_of_the_grid():
    """The sweep skips them rather than running them again, and none was trained under another preset."""
    grid = {s.run_id: s for s in figure2.figure2_specs()}
    records = load_results(RESULTS)
    assert records, f"no results under {RESULTS}"
    for record in records:
        spec = RunSpec(**record["spec"])
        assert spec.run_id in grid, f"{spec.run_id} is not a run of the Figure-2 grid"
        assert finished(grid[spec.run_id], RESULTS)


def test_the_sweep_script_can_run_some_methods_of_the_grid_alone():
    script = load_script("scripts/figure2_sweep.py")
    everything = script.specs_of(script.parse_args([]))
    assert [s.run_id for s in everything] == [s.run_id for s in figure2.figure2_specs()]
    baselines = script.specs_of(script.parse_args(["--methods", *figure2.BASELINES, "--seeds", "1"]))
    assert baselines == [s for s in everything if s.method in figure2.BASELINES and s.seed == 1] and baselines


def test_the_sweep_script_can_fill_one_datasets_cells_first():
    script = load_script("scripts/figure2_sweep.py")
    everything = script.specs_of(script.parse_args([]))
    kind = figure2.KINDS[-1]
    one = script.specs_of(script.parse_args(["--methods", "futuredd", figure2.ONLINE_METHOD, "--kinds", kind]))
    assert one == [s for s in everything if s.method == "futuredd" and s.kind == kind]
    assert len(one) == len(figure2.TASKS) * len(figure2.SEEDS)  # and no online run, which has no dataset


def test_left_lists_the_runs_without_a_result_and_marks_those_that_resume(tmp_path, capsys):
    from dataclasses import asdict

    script = load_script("scripts/figure2_sweep.py")
    args = ["--methods", "bc", "--tasks", "Hopper", "--seeds", "0", "--out", str(tmp_path)]
    done, cut, *rest = script.specs_of(script.parse_args(args))
    done.result_path(tmp_path).parent.mkdir(parents=True)
    done.result_path(tmp_path).write_text(json.dumps({"spec": asdict(done), "config": {}}))
    cut.checkpoint_path(tmp_path).mkdir(parents=True)
    assert script.main([*args, "--left"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{1 + len(rest)} of {2 + len(rest)} runs left in {tmp_path}: bc (D2) {1 + len(rest)}"
    assert out[1] == f"  {cut.run_id}  (resumes from its checkpoint)"
    assert out[2:] == [f"  {spec.run_id}" for spec in rest] and done.run_id not in " ".join(out)
