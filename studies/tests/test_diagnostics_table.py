"""studies/diagnostics_table.py: diagnose_latent.py reports grouped by config, with ranges and means over seeds."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

from diagnostics_table import group_reports, main, markdown_table, summarize  # noqa: E402

from futuredd_agent.experimental import make_study_config as make_config  # noqa: E402


def _report(path, next_obs, action, *, variant="futuredd", oracle=None, kl=None, drop_field=None, **overrides):
    config = make_config("cpu", variant, **overrides).to_dict()
    if drop_field:
        del config[drop_field]  # a report written before the field existed
    planning = {"plan_next_obs_mse": next_obs, "plan_action_mse": action}
    if oracle is not None:
        planning["plan_with_encoder_z"] = {"next_obs_mse": oracle[0], "action_mse": oracle[1]}
    report = {"dataset": "pomdp/walker2d/medium-v0", "env": "pomdp_envs/Walker2d-D2-v0", "config": config,
              "planning": planning}
    if kl is not None:
        report["latent"] = {"kl_standard": kl[0], "kl_prior": kl[1]}
    path.write_text(json.dumps(report))
    return path


def test_reports_group_by_config_with_ranges_and_means(tmp_path):
    paths = [
        _report(tmp_path / "w_futuredd_seed0.json", 0.05, 0.08, oracle=(0.04, 0.07), kl=(3.0, 0.2)),
        _report(tmp_path / "w_futuredd_seed1.json", 0.07, 0.10, oracle=(0.06, 0.09), kl=(4.0, 0.4)),
        _report(tmp_path / "w_dd_seed0.json", 0.06, 0.09, variant="dd"),
        _report(tmp_path / "w_dd_seed1.json", 0.08, 0.07, variant="dd", drop_field="prior_history"),
    ]
    groups = group_reports(paths)
    assert list(groups) == ["w_futuredd", "w_dd"] and [len(g) for g in groups.values()] == [2, 2]
    fdd = summarize(groups["w_futuredd"])
    assert fdd["plans"]["prior"]["next_obs_mse"] == pytest.approx({"min": 0.05, "max": 0.07, "mean": 0.06})
    assert fdd["plans"]["plan_with_encoder_z"]["action_mse"] == pytest.approx({"min": 0.07, "max": 0.09,
                                                                               "mean": 0.08})
    assert fdd["kl_prior"]["mean"] == pytest.approx(0.3) and fdd["kl_standard"]["max"] == 4.0
    dd = summarize(groups["w_dd"])
    assert set(dd["plans"]) == {"prior"} and "kl_prior" not in dd
    table = markdown_table(groups).splitlines()
    assert table[2].startswith("| `w_futuredd` | 2 | 3.000–4.000, 3.5000 | 0.200–0.400, 0.3000 | "
                               "0.050–0.070, 0.0600 (0.080–0.100, 0.0900) | 0.040–0.060, 0.0500")
    assert table[3] == "| `w_dd` | 2 | – | – | 0.060–0.080, 0.0700 (0.070–0.090, 0.0800) | – | – |"


def test_a_plan_some_seeds_lack_is_left_out(tmp_path):
    paths = [_report(tmp_path / "a_seed0.json", 0.05, 0.08, oracle=(0.04, 0.07)),
             _report(tmp_path / "a_seed1.json", 0.07, 0.10)]
    assert set(summarize(group_reports(paths)["a"])["plans"]) == {"prior"}


def test_two_configs_under_one_label_a_repeated_report_and_a_foreign_file_are_refused(tmp_path):
    (tmp_path / "x").mkdir()
    paths = [_report(tmp_path / "a_seed0.json", 0.05, 0.08),
             _report(tmp_path / "x" / "a_seed1.json", 0.05, 0.08, free_bits=0.5)]
    with pytest.raises(ValueError, match="two configs"):
        group_reports(paths)
    run = tmp_path / "seed0.json"
    run.write_text(json.dumps({"spec": {}, "scores": {}}))
    with pytest.raises(ValueError, match=r"lacks \['dataset', 'env', 'config', 'planning'\]"):
        group_reports([run])
    with pytest.raises(ValueError, match="repeats"):
        group_reports([paths[0], paths[0]])
    twin = json.loads(paths[0].read_text())
    first = {**twin, "model": "agents/a/seed0"}
    paths[0].write_text(json.dumps(first))
    (tmp_path / "a_seed9.json").write_text(json.dumps({**first, "model": "agents/b/../a/seed0"}))  # the same agent
    with pytest.raises(ValueError, match="agents/a/seed0"):
        group_reports([paths[0], tmp_path / "a_seed9.json"])
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match="not a readable"):
        group_reports([tmp_path / "broken.json"])


def test_the_script_prints_and_writes_the_table_and_the_summary(tmp_path, capsys):
    paths = [_report(tmp_path / "a_seed0.json", 0.05, 0.08), _report(tmp_path / "a_seed1.json", 0.07, 0.10)]
    out, summary = tmp_path / "t" / "table.md", tmp_path / "summary.json"
    main([*map(str, paths), "--out", str(out), "--json", str(summary)])
    printed = capsys.readouterr().out
    assert "| `a` | 2 |" in printed and out.read_text() == printed
    assert json.loads(summary.read_text())["a"]["plans"]["prior"]["next_obs_mse"]["mean"] == pytest.approx(0.06)
