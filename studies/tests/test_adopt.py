"""studies/adopt.py and studies/adopt_runs.py: a preset change retires the grid's stale diffusion runs and adopts
the study runs whose config the preset now gives."""

import dataclasses
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

import adopt  # noqa: E402

from benchmarking.runs import RunSpec, finished  # noqa: E402
from futuredd_agent.config import PRESETS, make_config  # noqa: E402
from tests.scripts_module import load_script  # noqa: E402

script = load_script("studies/adopt_runs.py")
#: The preset change the tests make: the full skip turned the other way from today's ``cpu``.
FLIPPED = not make_config("cpu").unet_full_skip
CHANGE = f"unet_full_skip={json.dumps(FLIPPED)}"


def change_the_preset(monkeypatch):
    monkeypatch.setitem(PRESETS, "cpu", {**PRESETS["cpu"], "unet_full_skip": FLIPPED})


def write_run(folder, method, seed, config="", score=10.0):
    """A result as the benchmark writes it (the fields adoption reads), trained under today's preset."""
    spec = RunSpec(method, "Hopper", "medium", "D2", seed, 100, 10, config=config)
    record = {"run_id": spec.run_id, "spec": dataclasses.asdict(spec), "scores": {"mean_normalized": score}}
    if method != "bc":
        record["config"] = make_config(spec.preset, method, **spec.overrides()).to_dict()
    path = spec.result_path(folder)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record))
    return spec, path


@pytest.fixture
def folders(tmp_path):
    grid, study = tmp_path / "grid", tmp_path / "study"
    old_dd, _ = write_run(grid, "dd", 0, score=1.0)
    write_run(grid, "futuredd", 0)
    bc, _ = write_run(grid, "bc", 0)
    for seed in (0, 1, 2):
        write_run(study, "dd", seed, config=CHANGE, score=20.0 + seed)
    write_run(study, "futuredd", 0, config="beta=0.5")  # a config the new preset does not give
    return grid, study, old_dd, bc


def test_a_preset_change_retires_the_stale_runs_and_adopts_the_study_runs_it_now_gives(folders, tmp_path,
                                                                                          monkeypatch):
    grid, study, old_dd, bc = folders
    assert adopt.drifted(grid) == [] and adopt.adoptions(study, grid) == []  # before the change: nothing to do
    change_the_preset(monkeypatch)
    stale = adopt.drifted(grid)
    assert sorted(path.relative_to(grid).as_posix() for path, _ in stale) == [
        "hopper-medium-D2/dd/seed0.json", "hopper-medium-D2/futuredd/seed0.json"]
    assert all(changed == [("unet_full_skip", not FLIPPED, FLIPPED)] for _, changed in stale)
    with pytest.raises(ValueError, match="another 'cpu' preset"):
        finished(old_dd, grid)  # what the sweep would say of the stale run
    moved = adopt.retire(grid, tmp_path / "retired")
    assert sorted(p.relative_to(tmp_path / "retired").as_posix() for p in moved) == [
        "hopper-medium-D2/dd/seed0.json", "hopper-medium-D2/futuredd/seed0.json"]
    assert finished(bc, grid) and not old_dd.result_path(grid).exists()  # the baseline stays
    assert [target.name for _, target, _ in adopt.adoptions(study, grid, seeds=[1])] == ["seed1.json"]
    written = adopt.adopt(study, grid)
    assert sorted(p.name for p in written) == ["seed0.json", "seed1.json", "seed2.json"]
    assert finished(old_dd, grid)  # the adopted seed 0 is the grid's run now
    record = json.loads(old_dd.result_path(grid).read_text())
    assert record["run_id"] == "hopper-medium-D2/dd/seed0" and record["spec"]["config"] == ""
    assert record["scores"]["mean_normalized"] == 20.0
    assert record["adopted_from"]["run_id"] == f"hopper-medium-D2/dd[{CHANGE}]/seed0"
    assert adopt.adoptions(study, grid) == []  # adopted once; beta=0.5 is no grid run


def test_two_study_configs_that_the_preset_gives_alike_are_not_adopted_as_one_run(folders, tmp_path, monkeypatch):
    grid, study, _, _ = folders
    beta = make_config("cpu").beta  # the preset's own value: a second config the changed preset gives too
    write_run(study, "dd", 2, config=f"{CHANGE},beta={beta}", score=99.0)
    change_the_preset(monkeypatch)
    adopt.retire(grid, tmp_path / "retired")
    with pytest.raises(ValueError, match=r"same grid run: .*hopper-medium-D2/dd/seed2.json"):
        adopt.adoptions(study, grid)
    assert [target.name for _, target, _ in adopt.adoptions(study, grid, seeds=[0, 1])] == ["seed0.json",
                                                                                          "seed1.json"]


def test_retiring_into_a_folder_that_holds_those_runs_moves_nothing(folders, tmp_path, monkeypatch):
    grid, _, old_dd, _ = folders
    change_the_preset(monkeypatch)
    write_run(tmp_path / "retired", "dd", 0)
    with pytest.raises(ValueError, match="already holds"):
        adopt.retire(grid, tmp_path / "retired")
    assert len(adopt.drifted(grid)) == 2 and old_dd.result_path(grid).exists()


def test_the_script_lists_without_changing_on_a_dry_run_and_then_does_it(folders, tmp_path, monkeypatch, capsys):
    grid, study, old_dd, _ = folders
    change_the_preset(monkeypatch)
    args = [str(grid), "--retire-to", str(tmp_path / "retired"), "--adopt", str(study), "--seeds", "0"]
    before = old_dd.result_path(grid).read_text()
    assert script.main(args + ["--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"retire hopper-medium-D2/dd/seed0.json (unet_full_skip: {not FLIPPED} -> {FLIPPED})" in out
    assert out.count("adopt ") == 1 and "(20.0)" in out  # seed 0 only, in the place the retire frees
    assert old_dd.result_path(grid).read_text() == before
    assert script.main(args) == 0
    assert json.loads(old_dd.result_path(grid).read_text())["scores"]["mean_normalized"] == 20.0
    assert (tmp_path / "retired" / "hopper-medium-D2" / "futuredd" / "seed0.json").exists()
    with pytest.raises(SystemExit) as stop:
        script.parse_args([str(grid)])  # nothing to do
    assert stop.value.code == 2 and "error: nothing to do" in capsys.readouterr().err
