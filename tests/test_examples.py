"""Every script in examples/ runs at its tiny size (``--tiny``), from an empty working directory, and leaves what it
says it leaves."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pomdp_envs.headless import INSTALL_HINT, headless_backend

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = sorted(p.stem for p in (REPO / "examples").glob("*.py"))


def run(name: str, cwd: Path) -> str:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, str(REPO / "examples" / f"{name}.py"), "--tiny"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    return done.stdout


def test_there_are_the_five_examples_and_each_says_how_to_run_it():
    assert EXAMPLES == ["collect_dataset", "online_sac_masked", "play_pretrained", "td3bc_same_data",
                        "train_futuredd"]
    for name in EXAMPLES:
        text = (REPO / "examples" / f"{name}.py").read_text()
        assert f"python examples/{name}.py --tiny" in text, f"{name}'s docstring does not show its --tiny run"


def test_online_sac_on_a_masked_env(tmp_path):
    out = run("online_sac_masked", tmp_path)
    assert "observations (9,)" in out and re.search(r"SAC after 300 env steps: return [\d.]+", out)
    assert (tmp_path / "runs" / "examples" / "sac-hopper-d2.zip").is_file()


def test_collect_a_dataset_and_load_it_masked(tmp_path):
    out = run("collect_dataset", tmp_path)
    assert "pomdp/hopper/medium-v1" in out and re.search(r"observations \(\d+, 9\)", out)


def test_train_evaluate_save_and_load_futuredd(tmp_path):
    out = run("train_futuredd", tmp_path)
    assert re.search(r"FutureDD after 20 gradient steps: return -?[\d.]+ ± [\d.]+", out)
    saved = tmp_path / "runs" / "examples" / "futuredd-hopper-d2"
    assert {p.name for p in saved.iterdir()} == {"agent.json", "weights.safetensors"}


def test_td3bc_on_the_same_data(tmp_path):
    out = run("td3bc_same_data", tmp_path)
    assert re.search(r"TD3\+BC: normalized score -?[\d.]+ over 2 episodes", out)
    assert (tmp_path / "runs" / "examples" / "td3bc-hopper-d2" / "baseline.json").is_file()


@pytest.mark.skipif(headless_backend() is None and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"),
                    reason=f"no headless OpenGL library on this machine: {INSTALL_HINT}")
def test_play_a_pretrained_agent_and_record_a_video(tmp_path):
    out = run("play_pretrained", tmp_path)
    videos = out.split("videos: ")[1].strip().split(", ")
    assert len(videos) == 1 and Path(videos[0]).suffix == ".mp4" and Path(videos[0]).stat().st_size > 1000
