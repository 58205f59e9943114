"""studies/diagnose_data.py: flipped episodes, and the share of [-1, 1] each normalizer gives a dim's bulk."""

import numpy as np
import pytest

from futuredd_agent.data import OBS_NORMALIZERS, Episodes
from tests.scripts_module import load_script

NAMES = ["qpos[0]", "qpos[1]", "qvel[0]"]


@pytest.fixture(scope="module")
def diagnose_data():
    return load_script("studies/diagnose_data.py")


def cheetahs(n_episodes=10, steps=200, flipped=(0,), seed=0) -> Episodes:
    """Upright episodes (pitch ~ N(0, 0.1)) but for ``flipped``, which roll onto their backs (3 rad) in 20 steps."""
    rng = np.random.default_rng(seed)
    observations = []
    for i in range(n_episodes):
        obs = rng.normal(0, [1.0, 0.1, 1.0], size=(steps + 1, 3)).astype(np.float32)
        if i in flipped:
            obs[:, 1] += 3.0 * np.minimum(np.arange(steps + 1) / 20, 1)
        observations.append(obs)
    zeros = [np.zeros((steps, 1), np.float32)] * n_episodes
    return Episodes(observations, zeros, [np.zeros(steps, np.float32)] * n_episodes, [False] * n_episodes)


def test_a_rare_flip_squeezes_the_upright_pitch_under_limits_but_not_under_the_cdf(diagnose_data):
    record = diagnose_data.diagnose(cheetahs(), NAMES, flip_angle=2.0)
    assert record["flipped_episodes"] == 1 and record["episodes"] == 10
    assert set(record["spread"]) == set(OBS_NORMALIZERS)
    pitch = {kind: spread["qpos[1]"] for kind, spread in record["spread"].items()}
    assert pitch["limits"] < 0.15  # 90% of N(0, 0.1) is ~0.33 rad of a ~3.3 rad range
    assert 0.75 < pitch["cdf"] < 0.86  # 90% of the upright steps, which are ~91% of all: ~0.82
    assert record["spread"]["limits"]["qpos[0]"] > 0.4  # an unflipped dim keeps most of [-1, 1]


def test_without_flips_every_step_is_upright_and_the_cdf_spread_is_the_bulk_share(diagnose_data):
    record = diagnose_data.diagnose(cheetahs(flipped=()), NAMES, flip_angle=2.0)
    assert record["flipped_episodes"] == 0 and record["upright_steps_share"] == 1.0
    assert all(abs(s - 0.9) < 0.01 for s in record["spread"]["cdf"].values())


def test_the_table_names_the_narrowest_of_the_kept_dims(diagnose_data):
    record = diagnose_data.diagnose(cheetahs(), NAMES, flip_angle=2.0, kept=["qpos[0]", "qvel[0]"])
    row = diagnose_data.table_row("pomdp/halfcheetah/medium-v0", record).split(" | ")
    assert row[1] == "1 of 10"
    assert "(qpos[1])" not in row[3] and row[2] == f"{record['spread']['limits']['qpos[1]']:.2f}"


def test_a_flip_angle_must_be_positive(diagnose_data, capsys):
    with pytest.raises(SystemExit) as stop:
        diagnose_data.parse_args(["--flip-angle", "0"])
    assert stop.value.code == 2 and "error: --flip-angle must be positive; got 0.0" in capsys.readouterr().err
