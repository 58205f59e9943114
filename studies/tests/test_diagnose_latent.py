"""studies/diagnose_latent.py: a trained or loaded agent's latent and planning diagnostics, written as JSON."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

from diagnose_latent import main  # noqa: E402

from conftest import HOPPER_FULL_DIM  # noqa: E402


def test_diagnose_script_trains_saves_and_reloads(tiny_hopper, tmp_path):
    _, env_id, root = tiny_hopper
    common = ["--dataset", "pomdp/hopper/medium-v0", "--env", env_id, "--root", str(root), "--windows", "16"]
    main([*common, "--train-steps", "2", "--set", "beta=0.5", "batch_size=4", "--save", str(tmp_path / "agent"),
          "--out", str(tmp_path / "trained.json")])
    main([*common, "--model", str(tmp_path / "agent"), "--out", str(tmp_path / "loaded.json")])
    trained, loaded = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("trained", "loaded"))
    assert trained["config"]["beta"] == 0.5 and trained["config"]["batch_size"] == 4
    for key in ("kl_standard", "kl_prior", "encoder_mu_std", "prior_mu_std"):  # the same EMA nets and windows
        assert loaded["latent"][key] == pytest.approx(trained["latent"][key], rel=1e-5)
    assert loaded["latent"]["inverse_mse"] == pytest.approx(trained["latent"]["inverse_mse"], rel=1e-5)
    assert loaded["planning"]["plan_action_mse"] == pytest.approx(trained["planning"]["plan_action_mse"], rel=1e-5)
    main([*common, "--train-steps", "2", "--set", "latent_dim=0", "batch_size=4", "--out", str(tmp_path / "dd.json")])
    dd = json.loads((tmp_path / "dd.json").read_text())
    assert "latent" not in dd and dd["planning"]["plan_action_mse"] > 0  # DD has no latent, but plans
    masked = ["--dataset", "pomdp/hopper/medium-v0", "--env", "pomdp_envs/Hopper-v0", "--mask", "drop:0,1",
              "--root", str(root), "--windows", "16", "--train-steps", "2", "--set", "latent_dim=0", "batch_size=4"]
    main([*masked, "--out", str(tmp_path / "drop.json")])
    drop = json.loads((tmp_path / "drop.json").read_text())
    per_dim = drop["planning"]["obs_eps_mse_per_dim"]
    assert drop["mask"] == "drop:0,1" and {len(v) for v in per_dim.values()} == {HOPPER_FULL_DIM - 2}
