"""scripts/compare_runs.py: two results folders' cells set side by side on their common seeds, with Welch tests."""

import dataclasses
import json

import pytest
from scripts_module import load_script

from benchmarking.runs import RunSpec

compare = load_script("scripts/compare_runs.py")


def write_runs(folder, method, scores, config="", kind="medium-expert", sha256=None, steps=100):
    """One result JSON per seed (the benchmark's layout, the fields the comparison reads); ``sha256``: the dataset
    fingerprint of every seed's run, or a dict of them by seed."""
    for seed, score in scores.items():
        spec = RunSpec(method, "Hopper", kind, "D2", seed, steps, 10, config=config)
        path = spec.result_path(folder)
        path.parent.mkdir(parents=True, exist_ok=True)
        digest = sha256.get(seed) if isinstance(sha256, dict) else sha256
        record = {"spec": dataclasses.asdict(spec), "scores": {"mean_normalized": score}}
        path.write_text(json.dumps(record | ({"dataset": {"sha256": digest}} if digest else {})))


def test_cells_meet_across_configs_on_their_common_seeds_and_the_tests_point_both_ways(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_runs(a, "dd", {0: 10.0, 1: 11.0, 2: 12.0, 3: 50.0})
    write_runs(b, "dd", {0: 20.0, 1: 21.0, 2: 22.0}, config="obs_normalization=cdf")
    write_runs(a, "bc", {0: 5.0, 1: 6.0})  # B has no BC: no row
    [row] = compare.comparisons(a, b)
    assert row["seeds"] == [0, 1, 2] and row["a"] == [10.0, 11.0, 12.0]  # seed 3 is A's alone
    assert row["config_a"] == "" and row["config_b"] == "obs_normalization=cdf"
    assert row["diff"] == pytest.approx(10.0)
    assert row["p_b_above"] < 0.01 and row["p_b_below"] > 0.99
    table = compare.markdown([row], a, b)
    assert "| +10.0 |" in table and "[obs_normalization=cdf]" in table
    assert row["other_data"] == [] and table.splitlines()[2].endswith("| none |")


def test_seeds_whose_two_runs_trained_on_different_data_are_named(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_runs(a, "dd", {0: 10.0, 1: 11.0, 2: 12.0}, sha256={0: "old", 1: "new"})  # seed 2 predates the hash
    write_runs(b, "dd", {0: 20.0, 1: 21.0, 2: 22.0}, config="unet_full_skip=true", sha256="new")
    [row] = compare.comparisons(a, b)
    assert row["other_data"] == [0]
    assert compare.markdown([row], a, b).splitlines()[2].endswith("| 0 |")


def test_too_few_common_seeds_leave_a_cell_out_and_nothing_left_is_an_error(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_runs(a, "dd", {0: 10.0, 1: 11.0})
    write_runs(b, "dd", {1: 20.0, 2: 21.0})
    assert compare.comparisons(a, b) == []  # one common seed
    [row] = compare.comparisons(a, b, min_seeds=1)
    assert row["p_b_above"] is None  # no test on one seed
    with pytest.raises(SystemExit, match="compare_runs.py: error: .* share no cell"):
        compare.main([str(a), str(b)])


def test_two_runs_of_one_cell_config_and_seed_in_a_folder_are_an_error(tmp_path):
    write_runs(tmp_path / "x", "dd", {0: 1.0})
    write_runs(tmp_path / "copy", "dd", {0: 2.0})
    with pytest.raises(ValueError, match="two runs of"):
        compare.seed_scores(tmp_path)


def test_the_table_is_written_where_asked(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    write_runs(a, "futuredd", {0: 1.0, 1: 2.0})
    write_runs(b, "futuredd", {0: 3.0, 1: 4.0})
    assert compare.main([str(a), str(b), "--out", str(tmp_path / "t.md")]) == 0
    assert (tmp_path / "t.md").read_text().strip() == capsys.readouterr().out.strip()


def test_two_methods_meet_within_one_folder_on_the_chosen_seeds(tmp_path):
    write_runs(tmp_path, "dd", {0: 0.0, 1: 19.0, 2: 20.0, 3: 21.0}, config="unet_full_skip=true")
    write_runs(tmp_path, "futuredd", {0: 30.0, 1: 15.0, 2: 16.0, 3: 17.0}, config="unet_full_skip=true")
    write_runs(tmp_path, "bc", {1: 5.0, 2: 6.0})  # not one of the two methods: no row
    [row] = compare.comparisons(tmp_path, methods=("dd", "futuredd"), seeds=[1, 2, 3])
    assert (row["method_a"], row["method_b"], row["seeds"]) == ("dd", "futuredd", [1, 2, 3])
    assert row["diff"] == pytest.approx(-4.0) and row["p_b_below"] < 0.01
    [all_seeds] = compare.comparisons(tmp_path, methods=("dd", "futuredd"))
    assert all_seeds["seeds"] == [0, 1, 2, 3] and all_seeds["p_b_below"] > 0.5  # seed 0 turns it round
    assert "| A: DD, B: FutureDD (100 steps) |" in compare.markdown([row], tmp_path)
    assert compare.comparisons(tmp_path) == []  # without --methods each method meets only itself


def test_seeds_restrict_a_two_folder_comparison_and_bad_arguments_say_what_is_expected(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    write_runs(a, "dd", {0: 10.0, 1: 11.0, 2: 12.0})
    write_runs(b, "dd", {0: 20.0, 1: 21.0, 2: 22.0})
    [row] = compare.comparisons(a, b, seeds=[0, 2, 7])
    assert row["seeds"] == [0, 2]
    assert compare.comparisons(a, b, seeds=[1]) == []  # one seed is below --min-seeds
    with pytest.raises(ValueError, match="unknown methods"):
        compare.comparisons(a, methods=("dd", "nope"))
    with pytest.raises(SystemExit) as stop:
        compare.parse_args([str(a)])  # one folder needs --methods
    assert stop.value.code == 2 and "--methods to compare two methods" in capsys.readouterr().err


def test_runs_of_different_steps_meet_only_when_asked(tmp_path):
    write_runs(tmp_path, "dd", {0: 10.0, 1: 11.0, 2: 12.0})
    write_runs(tmp_path, "bc", {0: 20.0, 1: 22.0, 2: 21.0}, steps=1000)
    write_runs(tmp_path / "short", "bc", {0: 1.0, 1: 2.0}, steps=100)  # BC at DD's steps: a side of its own
    [equal] = compare.comparisons(tmp_path, methods=("dd", "bc"))
    assert (equal["steps_a"], equal["steps_b"], equal["b"]) == (100, 100, [1.0, 2.0])
    rows = compare.comparisons(tmp_path, methods=("dd", "bc"), any_steps=True)
    assert [r["steps_b"] for r in rows] == [100, 1000]
    assert rows[1]["diff"] == pytest.approx(10.0) and rows[1]["p_b_above"] < 0.01
    assert "| A: DD, B: BC (A 100 steps, B 1000 steps) |" in compare.markdown(rows, tmp_path)
    assert compare.parse_args([str(tmp_path), "--methods", "dd", "bc", "--any-steps"]).any_steps


def test_a_stacked_baseline_meets_its_one_frame_method(tmp_path):
    write_runs(tmp_path, "bc", {0: 10.0, 1: 12.0, 2: 11.0})
    write_runs(tmp_path, "bc_stack4", {0: 20.0, 1: 22.0, 2: 21.0})
    [row] = compare.comparisons(tmp_path, methods=("bc", "bc_stack4"))
    assert row["diff"] == 10.0 and row["seeds"] == [0, 1, 2]
    assert "| A: BC, B: BC (4 frames) (100 steps) |" in compare.markdown([row], tmp_path)
    assert compare.parse_args([str(tmp_path), "--methods", "td3bc", "td3bc_stack4"]).methods == ["td3bc",
                                                                                                "td3bc_stack4"]
