"""studies/unet_capacity.py: how well a U-Net of each width learns eps ~ x_k, with and without the full skip."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

import unet_capacity  # noqa: E402


def test_the_full_skip_lets_a_narrow_unet_pass_eps_through():
    """Diffuser's U-Net drops its first stage's features, so everything it outputs has passed the down-sampled
    stages: with more channels than those hold, it cannot learn eps ~ x_k (docs/studies.md, "The U-Net's full skip")."""
    errors = {skip: unet_capacity.channel_errors(12, 16, skip, steps=120, seed=0, batch=32, horizon=8,
                                                 learning_rate=1e-3).mean() for skip in (False, True)}
    assert errors[True] < 0.7 * errors[False], errors


def test_the_capacity_script_writes_a_record_per_net_and_skips_it_on_a_rerun(tmp_path, capsys):
    argv = ["--channels", "6", "--widths", "8", "--steps", "2", "--out", str(tmp_path)]
    assert unet_capacity.main(argv) == 0
    record = json.loads((tmp_path / "c6-w8-skip-s0-2.json").read_text())
    assert record["full_skip"] and len(record["errors"]) == 6
    assert "| 6 | 8 | yes | 2 |" in (tmp_path / "table.md").read_text()
    capsys.readouterr()
    unet_capacity.main(argv)
    assert "c6-w8" not in capsys.readouterr().out.split("| channels")[0]  # nothing retrained
