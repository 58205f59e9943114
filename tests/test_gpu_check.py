"""scripts/gpu_check.py runs its whole path (train, checkpoint, resume, save, load onto the device, plan) on
the CPU, so that the script is ready when a GPU is."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))

import gpu_check  # noqa: E402


def test_gpu_check_runs_on_the_cpu_and_writes_its_figures(tmp_path):
    out = tmp_path / "check.json"
    report = gpu_check.main(["--device", "cpu", "--config", "cpu", "--seconds", "0.5", "--batch", "4",
                             "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    for variant in ("futuredd", "dd"):
        figures = report["variants"][variant]
        assert figures["resumed_at_step"] == figures["steps"] + 2  # the warm-up's 2 steps, then the timed ones
        assert figures["resumed_weights_match"]  # a resume that started again (from seed 1) would differ
        assert figures["reloaded_plans_the_same"]
        assert {(r["sampler"], r["n_envs"]) for r in figures["planning"]} == {
            ("ddim", 1), ("ddim", 10), ("warm", 1), ("warm", 10)}
